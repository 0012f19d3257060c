"""The committed generated protobuf code (in the client, ``clients/python/rice_client/_proto``, the one copy that
client and server import) matches protos/ (``make protos``), the client's runtime floors match it, and the schema
carries the contract."""

from __future__ import annotations

import filecmp
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from service import protogen

REPO = Path(__file__).resolve().parents[1]
CLIENT = REPO / "clients" / "python"


def test_generated_code_is_fresh(tmp_path: Path) -> None:
    pytest.importorskip("grpc_tools")
    written = protogen.generate(tmp_path)
    assert written, "protogen wrote nothing"
    committed = protogen.DEFAULT_OUT
    for fresh in written:
        rel = fresh.relative_to(tmp_path)
        old = committed / rel
        assert old.is_file(), f"{rel} is generated but not committed; run `make protos`"
        assert filecmp.cmp(fresh, old, shallow=False), f"{rel} is stale; run `make protos`"
    generated = {p.relative_to(committed) for p in committed.rglob("*") if p.is_file() and p.suffix in (".py", ".pyi")}
    assert generated == {p.relative_to(tmp_path) for p in written}, f"stray files in {committed}"
    assert committed == CLIENT / "rice_client" / "_proto"
    assert not (REPO / "service" / "_proto").exists(), "a second generated copy: the server imports rice_client._proto"


def _floor(deps: list[str], name: str) -> tuple[int, ...]:
    (spec,) = [d for d in deps if re.match(rf"{name}\s*[<>=!~]", d)]
    return tuple(int(x) for x in re.search(r">=\s*([\d.]+)", spec).group(1).split("."))


def test_client_requires_the_runtimes_the_generated_code_needs() -> None:
    """The generated modules refuse a grpcio older than the grpcio-tools that wrote them and a protobuf older
    than their gencode version: the client's floors must say so, or `pip install rice-client` builds a client
    that fails at import."""
    pb2 = (protogen.DEFAULT_OUT / "rice/v1/refiner_pb2.py").read_text()
    grpc_py = (protogen.DEFAULT_OUT / "rice/v1/refiner_pb2_grpc.py").read_text()
    gencode = tuple(int(x) for x in re.search(r"Protobuf Python Version: ([\d.]+)", pb2).group(1).split("."))
    grpc_gen = tuple(int(x) for x in re.search(r"GRPC_GENERATED_VERSION = '([\d.]+)'", grpc_py).group(1).split("."))
    deps = tomllib.loads((CLIENT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert _floor(deps, "protobuf") == gencode, (deps, gencode)
    assert _floor(deps, "grpcio") == grpc_gen, (deps, grpc_gen)
    (pb_spec,) = [d for d in deps if d.startswith("protobuf")]
    assert f"<{gencode[0] + 1}" in pb_spec.replace(" ", ""), "the gencode refuses another protobuf major"


def test_generated_code_imports_from_anywhere(tmp_path: Path) -> None:
    """The grpc module imports its pb2 relatively: the package works from any working directory."""
    code = ("from rice_client._proto.rice.v1 import refiner_pb2, refiner_pb2_grpc; "
            "print(refiner_pb2.DESCRIPTOR.services_by_name['Refiner'].full_name)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         env={"PYTHONPATH": str(CLIENT), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "rice.v1.Refiner"
    text = (protogen.DEFAULT_OUT / "rice/v1/refiner_pb2_grpc.py").read_text()
    assert "from rice.v1 import" not in text


def test_schema_has_the_contract() -> None:
    from rice_client._proto.rice.v1 import refiner_pb2 as pb

    svc = pb.DESCRIPTOR.services_by_name["Refiner"]
    refine, stream = svc.methods_by_name["Refine"], svc.methods_by_name["RefineStream"]
    assert not refine.client_streaming and not refine.server_streaming
    assert stream.client_streaming and stream.server_streaming
    req = pb.RefineRequest.DESCRIPTOR.fields_by_name
    for name in ("request_id", "rgb", "depth", "xyz", "initial", "foreground", "intrinsics", "depth_scale", "tree",
                 "budget", "seed", "outputs"):
        assert name in req, name
    assert set(pb.Image.Encoding.keys()) >= {"PNG", "JPEG", "RAW"}
    assert {"dtype", "shape", "data", "encoding"} <= set(pb.Image.DESCRIPTOR.fields_by_name)
    tree = pb.TreeParams.DESCRIPTOR.fields_by_name
    rules = ("margin", "add_margin", "merge_margin", "delete_margin", "min_cut_step", "foreground_gate", "seam_weight", "add_min_seen", "outline_weight")
    assert {"iterations", "branch", "perturbations", "threshold", *rules} <= set(tree)
    assert all(tree[f].has_presence for f in rules), \
        "unset = the checkpoint's (or the engine's) value"
    assert {"max_nodes", "max_edges", "deadline_ms"} <= set(pb.Budget.DESCRIPTOR.fields_by_name)
    resp = pb.RefineResponse.DESCRIPTOR.fields_by_name
    for name in ("request_id", "labels", "uncertainty", "objects", "score", "stats", "timings", "partial",
                 "model_version", "error"):
        assert name in resp, name
    score = svc.methods_by_name["Score"]
    assert not score.client_streaming and not score.server_streaming
    assert score.input_type.name == "ScoreRequest" and score.output_type.name == "ScoreResponse"
    sreq = pb.ScoreRequest.DESCRIPTOR.fields_by_name
    for name in ("request_id", "rgb", "depth", "xyz", "labels", "foreground", "intrinsics", "depth_scale",
                 "min_size", "deadline_ms"):
        assert name in sreq, name
    assert "initial" not in sreq
    sresp = pb.ScoreResponse.DESCRIPTOR.fields_by_name
    for name in ("request_id", "score", "objects", "missed", "missed_labels", "notes", "timings", "model_version"):
        assert name in sresp, name
    assert pb.ScoredObject.DESCRIPTOR.fields_by_name["keep"].has_presence  # unset = not scored


def test_round_trip_keeps_presence() -> None:
    from rice_client._proto.rice.v1 import refiner_pb2 as pb

    msg = pb.RefineRequest(request_id="r1", seed=7)
    msg.tree.iterations = 0  # explicit zero must survive (proto3 optional)
    back = pb.RefineRequest.FromString(msg.SerializeToString())
    assert back.HasField("seed") and back.seed == 7
    assert back.tree.HasField("iterations") and back.tree.iterations == 0
    assert not back.tree.HasField("branch")
