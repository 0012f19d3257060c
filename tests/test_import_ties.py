"""Ties that run one way (issue 27, item 3): what imports what, read from the source (no import is run).

- the server imports only public names of the light client: the generated code as ``rice_client.proto``,
  never ``rice_client._proto`` or the client's image code;
- adjacency is the graph module's: ``graph.py`` imports nothing from ``ops/`` (``ops/merge.py`` re-exports
  ``touching_pairs`` / ``neighbour_pairs`` from it);
- ``types.py`` imports no other module of the project (``geometry.py`` imports it; ``depth_to_xyz`` lives
  there and ``geometry`` re-exports it);
- the metrics module knows nothing of the pool (the pool registers a ``PoolCollector``);
- no module of the project is named like a standard-library one (``rice_engine.io`` is ``image_io``,
  still reachable as the attribute ``rice_engine.io``);
- the engine's commands sit apart from the method (issue 27, item 4): every ``rice`` subcommand the engine
  defines is a module of ``rice_engine/commands/``, and nothing else under ``rice_engine/`` imports one.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path
from typing import Iterable

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {"rice_engine": REPO / "rice_engine", "service": REPO / "service",
            "rice_client": REPO / "clients" / "python" / "rice_client"}


def _module(path: Path) -> str:
    for pkg, root in PACKAGES.items():
        if path.is_relative_to(root):
            parts = [pkg, *path.relative_to(root).with_suffix("").parts]
            return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    raise ValueError(path)


def imports(path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports (module level and inside functions)."""
    mod = _module(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module != "__future__":
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(parent + ([base] if base else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def _sources(pkg: str) -> list[Path]:
    return sorted(p for p in PACKAGES[pkg].rglob("*.py") if "__pycache__" not in p.parts and "_proto" not in p.parts)


def test_the_server_imports_only_public_client_names():
    bad = {}
    for path in _sources("service"):
        private = sorted(n for n in imports(path) if n.startswith("rice_client.")
                         and (any(p.startswith("_") and not p.startswith("__") for p in n.split("."))
                              or n.startswith("rice_client.images")))
        if private:
            bad[str(path.relative_to(REPO))] = private
    assert not bad, f"the server imports the client's private code: {bad} (use rice_client.proto)"


def test_the_public_proto_module_is_the_generated_code():
    from rice_client import proto
    from rice_client._proto.rice.v1 import refiner_pb2, refiner_pb2_grpc  # the old path keeps working

    assert proto.refiner_pb2 is refiner_pb2 and proto.refiner_pb2_grpc is refiner_pb2_grpc


@pytest.mark.parametrize("module, forbidden", [
    ("rice_engine/graph.py", "rice_engine.ops"),
    ("rice_engine/types.py", "rice_engine."),
    ("service/metrics.py", "service.runtime.pool"),
])
def test_base_modules_import_nothing_above_them(module, forbidden):
    found = sorted(n for n in imports(REPO / module) if n.startswith(forbidden))
    assert not found, f"{module} imports {found}"


def test_moved_names_stay_importable():
    import rice_engine
    from rice_engine import geometry, graph, image_io, io, types
    from rice_engine.ops import merge

    assert io is image_io and rice_engine.io is image_io
    assert merge.touching_pairs is graph.touching_pairs and merge.neighbour_pairs is graph.neighbour_pairs
    assert geometry.depth_to_xyz is types.depth_to_xyz


# modules that still share a standard-library name; inside their package they shadow nothing (absolute imports),
# and renaming them is left open (issue 27: types.py is the name DESIGN.md gives the data types). No new one.
STILL_NAMED_LIKE_STDLIB = {"rice_engine/types.py", "rice_engine/ops/select.py"}


def test_no_module_is_named_like_the_standard_library():
    clashes = {str(p.relative_to(REPO)) for pkg in PACKAGES for p in _sources(pkg)
               if p.stem in sys.stdlib_module_names and p.stem != "__init__"}
    assert "rice_engine/io.py" not in clashes and (REPO / "rice_engine" / "image_io.py").is_file()
    new = sorted(clashes - STILL_NAMED_LIKE_STDLIB)
    assert not new, f"named like a standard-library module: {new}"


def test_pool_gauges_come_from_a_registered_collector():
    from service.metrics import PoolCollector, ServiceMetrics

    m = ServiceMetrics()
    assert not hasattr(m, "pool")
    snap = {"queue_depth": 2, "queue_size": 8, "busy_workers": 1, "ready_workers": 1, "ready": True,
            "workers": [{"slot": 0, "state": "busy", "rss_bytes": 123}]}
    m.registry.register(PoolCollector(lambda: snap))
    assert m.registry.get_sample_value("rice_queue_depth") == 2
    assert m.registry.get_sample_value("rice_workers", {"state": "busy"}) == 1
    assert m.registry.get_sample_value("rice_worker_rss_bytes", {"slot": "0"}) == 123


def _import_graph() -> dict[str, set[str]]:
    mods = {_module(p): p for pkg in PACKAGES for p in _sources(pkg)}
    # an import of one's own package (``from . import errors`` names it) is not an edge: the package's
    # __init__ runs before any of its modules anyway
    return {m: {t for t in imports(p) if t in mods and t != m and not m.startswith(t + ".")} for m, p in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (each an import circle)."""
    import networkx as nx

    g = nx.DiGraph([(a, b) for a, targets in graph.items() for b in targets])
    return sorted(sorted(c) for c in nx.strongly_connected_components(g) if len(c) > 1)


def test_no_import_circle_remains():
    """Module-level and in-function imports alike: a lazy import back is still a circle of responsibilities
    (``data/scenes.py`` dispatches the styles, ``experiments/frames.py`` holds what the experiments share)."""
    assert cycles(_import_graph()) == []
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]  # the check can fail


def test_the_engine_imports_no_service_module():
    graph = _import_graph()
    assert {m: sorted(t for t in ts if t.startswith("service")) for m, ts in graph.items()
            if m.startswith("rice_engine") and any(t.startswith("service") for t in ts)} == {}


def test_the_server_imports_no_tool():
    """``service/tools/`` (client CLI, load tester, bench, bag) sits apart: only the ``rice`` entry point names it."""
    graph = _import_graph()
    users = {m for m, ts in graph.items() if any(t.startswith("service.tools") for t in ts)
             and not m.startswith("service.tools")}
    assert users == set(), users




def engine_commands() -> list[str]:
    """The modules the ``rice`` dispatcher registers (``ENGINE_COMMANDS`` in rice_engine/commands/__init__.py)."""
    tree = ast.parse((REPO / "rice_engine" / "commands" / "__init__.py").read_text())
    (listed,) = [ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
                 and any(isinstance(t, ast.Name) and t.id == "ENGINE_COMMANDS" for t in n.targets)]
    return listed


def command_importers(graph: dict[str, set[str]], commands: Iterable[str]) -> dict[str, list[str]]:
    """Modules of ``rice_engine`` that are no command but import one: {module: [the commands it imports]}."""
    commands = set(commands)
    return {m: sorted(ts & commands) for m, ts in graph.items()
            if m.startswith("rice_engine") and m not in commands and ts & commands}


def test_every_engine_command_is_in_the_commands_package():
    listed = engine_commands()
    outside = {m for m in listed if not m.startswith("rice_engine.commands.")}
    assert outside == set(), f"commands outside rice_engine/commands/: {sorted(outside)}"
    assert all((REPO / Path(*m.split("."))).with_suffix(".py").is_file() for m in listed), listed


def test_the_method_imports_no_command():
    """The method, the data and training code and the utilities (viz, image_io, metrics …) import no command:
    ``rice_engine.commands`` (the dispatcher) and its modules, and whatever else the dispatcher lists."""
    graph = _import_graph()
    commands = {m for m in graph if m == "rice_engine.commands" or m.startswith("rice_engine.commands.")}
    commands |= set(engine_commands())
    assert command_importers(graph, commands) == {}
    # the check can fail: a method module that imports a command's helpers
    bench = "rice_engine.commands.bench"
    toy = {"rice_engine.tree": {bench}, bench: {"rice_engine.tree"}, "service.tools.bench": {bench}}
    assert command_importers(toy, {bench}) == {"rice_engine.tree": [bench]}
