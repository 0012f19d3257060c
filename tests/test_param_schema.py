"""One parameter schema: ``RefineParams`` (rice_engine/types.py, its field metadata: ``param_specs()``) is the
single declaration of every tree / budget parameter, and every surface that carries one is held to it here.

Surfaces: the REST model (``pipeline.operations.TreeIn`` / ``BudgetIn`` / ``OptionsIn.seed``, with their ranges)
and the error-path map ``operations._PARAM_PATH``; the proto (``rice.v1.TreeParams`` / ``Budget`` / ``RefineRequest.seed``,
with field types and presence) and the server's mapping of it (``pipeline.proto._TREE`` / ``_BUDGET``); the light
client (``rice_client.TREE_FIELDS`` / ``BUDGET_FIELDS`` / ``_ENGINE_ONLY``, and what ``build_options`` and
``build_request`` make of each field); the CLI flags of ``rice client``, ``rice refine`` and ``rice eval``; the
/ui viewer's form (the page GET /ui serves, with its inputs' min / max). The REST model, the proto mapping,
the CLI flags of ``rice client`` / ``rice refine`` and the viewer's controls for fields service/ui/index.html
does not lay out by hand (service/api/routes/ui.py) are derived from the schema; the client's field lists
from the proto's messages (it must not import rice_engine); the proto and ``rice eval`` are only checked. A field missing from any one of
them fails its case below, naming the surface and the field.
"""

from __future__ import annotations

import argparse
import math
from html.parser import HTMLParser

import pytest

from rice_engine.types import ALL_OPS, RefineParams, param_spec, param_specs


SPECS = param_specs()
TREE = {s.name for s in SPECS if s.wire == "tree"}
BUDGET = {s.name for s in SPECS if s.wire == "budget"}
TOP = {s.name for s in SPECS if s.wire == "top"}
WIRE = TREE | BUDGET | TOP
ENGINE_ONLY = {s.name for s in SPECS if s.wire is None}
OPERATING_POINT = {s.name for s in SPECS if s.operating_point}


# --------------------------------------------------------------------------- the schema itself
def test_every_field_has_its_metadata():
    import dataclasses

    assert [s.name for s in SPECS] == [f.name for f in dataclasses.fields(RefineParams)]
    defaults = RefineParams()
    for s in SPECS:
        assert s.kind in ("int", "float", "bool", "ops"), s
        assert s.doc and s.source in ("paper", "checkpoint", "engine", "server"), s
        assert s.wire in ("tree", "budget", "top", None), s
        assert getattr(defaults, s.name) == s.default, s  # the dataclass default is the schema's
        if s.kind in ("int", "float"):
            assert s.lo is not None, f"{s.name}: a number needs its range"
            if s.default is not None:
                assert (s.lo < s.default if s.lo_open else s.lo <= s.default) and (s.hi is None or s.default <= s.hi)
        if s.source == "checkpoint":
            assert s.default is None, f"{s.name}: a checkpoint default is resolved from None"
    assert param_spec("threshold").fallback == 0.7  # the paper's value, for a checkpoint without one


@pytest.mark.parametrize("spec", [s for s in SPECS if s.kind in ("int", "float")], ids=lambda s: s.name)
def test_the_engine_enforces_the_declared_range(spec):
    from rice_engine.types import InputError

    bad = [spec.lo if spec.lo_open else spec.lo - 1]
    if spec.hi is not None:
        bad.append(spec.hi + 1)
    for v in bad:
        with pytest.raises(InputError, match=f"params.{spec.name}"):
            RefineParams(**{spec.name: int(v) if spec.kind == "int" else float(v)})
    RefineParams(**{spec.name: spec.hi if spec.hi is not None else (spec.lo + 1)})


# --------------------------------------------------------------------------- what each surface carries
def _rest() -> dict[str, set[str]]:
    from service.pipeline import operations as codecs

    return {"tree": set(codecs.TreeIn.model_fields), "budget": set(codecs.BudgetIn.model_fields),
            "top": TOP & set(codecs.OptionsIn.model_fields)}


def _rest_paths() -> dict[str, set[str]]:
    from service.pipeline import operations as codecs

    out: dict[str, set[str]] = {"tree": set(), "budget": set(), "top": set()}
    for name, path in codecs._PARAM_PATH.items():
        group, _, leaf = path.rpartition(".")
        assert leaf == name, path
        out[group or "top"].add(name)
    return out


def _proto() -> dict[str, set[str]]:
    from rice_client.proto import refiner_pb2 as pb

    return {"tree": {f.name for f in pb.TreeParams.DESCRIPTOR.fields},
            "budget": {f.name for f in pb.Budget.DESCRIPTOR.fields},
            "top": TOP & {f.name for f in pb.RefineRequest.DESCRIPTOR.fields}}


def _server_proto() -> dict[str, set[str]]:
    from service.pipeline import proto

    return {"tree": set(proto._TREE) | {"ops"}, "budget": set(proto._BUDGET), "top": TOP}


def _client() -> dict[str, set[str]]:
    import rice_client
    from rice_client import client

    assert set(client._ENGINE_ONLY) == ENGINE_ONLY, "rice_client.client._ENGINE_ONLY"
    return {"tree": set(rice_client.TREE_FIELDS), "budget": set(rice_client.BUDGET_FIELDS), "top": {"seed"}}


def _value(spec) -> object:
    """A valid value that is not the default."""
    if spec.kind == "ops":
        return ["merge", "add"]
    if spec.kind == "bool":
        return not spec.default
    hi = spec.hi if spec.hi is not None else spec.lo + 10
    v = spec.lo + (hi - spec.lo) / 4 if spec.kind == "float" else math.floor(spec.lo + 1)
    return int(v) if spec.kind == "int" else float(v)


def _client_built() -> dict[str, set[str]]:
    """Where ``build_options`` puts each field, and that ``build_request`` sets it in the protobuf."""
    from rice_client import build_options, build_request

    out: dict[str, set[str]] = {"tree": set(), "budget": set(), "top": set()}
    for s in SPECS:
        if s.wire is None:
            continue
        try:
            d = build_options(params={s.name: _value(s)})
        except ValueError:
            continue  # "unknown params": the client lacks it
        req = build_request({}, d)
        for group in ("tree", "budget"):
            if s.name in d.get(group, {}):
                msg = getattr(req, group)
                if s.kind == "ops" or msg.HasField(s.name):
                    out[group].add(s.name)
        if s.name in d and s.name in TOP and req.HasField(s.name):
            out["top"].add(s.name)
    return out


def _flags(command: str) -> set[str]:
    """The RefineParams fields a ``rice`` subcommand has a flag for."""
    import importlib

    module = {"client": "service.tools.client_cli", "refine": "rice_engine.commands.refine",
              "eval": "rice_engine.commands.evaluate"}
    parser = argparse.ArgumentParser(prog="rice")
    sub = parser.add_subparsers(dest="command")
    importlib.import_module(module[command]).register(sub)
    options = {o for a in sub.choices[command]._actions for o in a.option_strings}
    return {s.name for s in SPECS if s.flag in options}


class _Form(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.inputs: list[dict[str, str]] = []

    def handle_starttag(self, tag, attrs):
        if tag in ("input", "select"):
            self.inputs.append({k: v or "" for k, v in attrs})


def _ui_inputs() -> list[dict[str, str]]:
    """The inputs and selects of the page GET /ui serves (index.html plus the controls the server adds)."""
    from service.api.routes.ui import page_html

    form = _Form()
    form.feed(page_html())
    return form.inputs


def _ui() -> dict[str, set[str]]:
    out: dict[str, set[str]] = {"tree": set(), "budget": set(), "top": set()}
    ops = set()
    for el in _ui_inputs():
        name = el.get("name", "")
        if name == "op" and el.get("type") == "checkbox":
            ops.add(el.get("value"))
            continue
        group, _, key = name.rpartition(".")
        if group in ("tree", "budget"):
            out[group].add(key)
        elif name in TOP:
            out["top"].add(name)
    if ops == set(ALL_OPS):  # the ops field is one checkbox per operation
        out["tree"].add("ops")
    return out


SURFACES = {
    "rest-model": (_rest, WIRE),
    "rest-error-paths": (_rest_paths, WIRE),
    "proto": (_proto, WIRE),
    "proto-codec": (_server_proto, WIRE),
    "client-fields": (_client, WIRE),
    "client-build": (_client_built, WIRE),
    "ui-form": (_ui, WIRE),
}


@pytest.mark.parametrize("surface", list(SURFACES))
def test_every_surface_carries_every_field(surface):
    get, expected = SURFACES[surface]
    got = get()
    want = {"tree": TREE, "budget": BUDGET, "top": TOP}
    for group in ("tree", "budget", "top"):
        missing = sorted((want[group] & expected) - got[group])
        extra = sorted(got[group] - want[group])
        assert not missing, f"{surface}: {group} lacks {missing} (declared in RefineParams)"
        assert not extra, f"{surface}: {group} has {extra}, which RefineParams does not declare (or not there)"


CLI = {"client": WIRE, "refine": {s.name for s in SPECS}, "eval": OPERATING_POINT}


@pytest.mark.parametrize("command", list(CLI))
def test_every_cli_carries_its_fields(command):
    """``rice client``: every field a request carries; ``rice refine``: every field; ``rice eval``: the
    operating point (the calibrated rules its experiments run at)."""
    missing = sorted(CLI[command] - _flags(command))
    assert not missing, f"rice {command}: no flag for {[param_spec(n).flag for n in missing]}"


# --------------------------------------------------------------------------- ranges and types agree
def test_rest_ranges_are_the_schema_ranges():
    from service.pipeline import operations as codecs

    for s in SPECS:
        if s.wire is None or s.kind not in ("int", "float"):
            continue
        model = {"tree": codecs.TreeIn, "budget": codecs.BudgetIn, "top": codecs.OptionsIn}[s.wire]
        bounds = {type(m).__name__: getattr(m, type(m).__name__.lower()) for m in model.model_fields[s.name].metadata
                  if type(m).__name__ in ("Ge", "Gt", "Le")}
        assert bounds.get("Gt" if s.lo_open else "Ge") == s.lo, (s.name, bounds)
        assert bounds.get("Le") == s.hi, (s.name, bounds)


def test_proto_types_and_presence_match_the_schema():
    from google.protobuf.descriptor import FieldDescriptor as F
    from rice_client.proto import refiner_pb2 as pb

    msgs = {"tree": pb.TreeParams, "budget": pb.Budget, "top": pb.RefineRequest}
    types = {"int": (F.TYPE_UINT32, F.TYPE_UINT64), "float": (F.TYPE_DOUBLE,), "bool": (F.TYPE_BOOL,),
             "ops": (F.TYPE_STRING,)}
    for s in SPECS:
        if s.wire is None:
            continue
        f = msgs[s.wire].DESCRIPTOR.fields_by_name.get(s.name)
        assert f is not None, f"proto: {msgs[s.wire].DESCRIPTOR.name} lacks {s.name}"
        assert f.type in types[s.kind], (s.name, f.type)
        if s.kind == "ops":
            assert f.is_repeated, s.name
        else:
            assert f.has_presence, f"proto: {s.name} must be `optional` (an explicit 0 is a value)"
        if s.kind == "int" and s.hi is not None:
            assert s.hi <= (2**32 - 1 if f.type == F.TYPE_UINT32 else 2**64 - 1), s.name


def test_ui_ranges_are_the_schema_ranges():
    """A number input's min is the schema's lower bound (above it for an open one); its max is the upper
    bound, required unless that is only a sanity limit (a field the server clamps, or one of 10**6 or more)."""
    for el in _ui_inputs():
        group, _, key = el.get("name", "").rpartition(".")
        name = key if group in ("tree", "budget") else el.get("name", "")
        if el.get("type") != "number" or name not in WIRE:
            continue
        s = param_spec(name)
        if "min" in el or not s.lo_open:
            lo = float(el.get("min", "nan"))
            assert (lo > s.lo if s.lo_open else lo == s.lo), f"ui: {name} min={el.get('min')}, schema {s.range_text()}"
        if "max" in el or (s.hi is not None and not s.clamped and s.hi < 10**6):
            assert float(el.get("max", "nan")) == s.hi, f"ui: {name} max={el.get('max')}, schema {s.range_text()}"
        if s.kind == "int":
            assert el.get("step") == "1", f"ui: {name} is an integer"
