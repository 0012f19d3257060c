"""Every tree field the client carries reaches the engine, over REST (multipart JSON and protobuf
bodies) and gRPC (unary and streaming): a real server on loopback runs an engine that echoes the
``RefineParams`` it was called with (tests/echo_engine.py)."""

from __future__ import annotations

import pytest

from rice_client import GrpcClient, RestClient, build_options
from rice_client.client import TREE_FIELDS

from echo_engine import echoed

# a value for every field, none of them the engine's default, and all exact in float32 (protobuf floats)
TREE = {"iterations": 2, "branch": 4, "perturbations": 5, "threshold": 0.375, "ops": ["merge", "add"],
        "min_size": 77, "use_sgs": False, "margin": -0.125, "add_margin": 0.25, "merge_margin": 0.625,
        "delete_margin": -0.75, "min_cut_step": 0.0078125, "split_pool": 3, "foreground_gate": 0.875,
        "seam_weight": 2.5, "add_min_seen": 0.375, "outline_weight": 1.5}
BUDGET = {"max_nodes": 123, "max_edges": 456}
SEED = 98765
APIS = ["rest-multipart", "rest-protobuf", "grpc-unary", "grpc-stream"]


def test_the_table_covers_every_client_field():
    assert set(TREE) == set(TREE_FIELDS)
    from rice_engine import RefineParams

    defaults = RefineParams().to_dict()
    assert all(defaults[k] != v for k, v in TREE.items() if k != "ops"), "a default value proves nothing"


@pytest.fixture(scope="module")
def echo_server():
    from service.config import Settings
    from service.server import ThreadedServer

    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1,
                 engine="echo_engine:EchoRefiner", heartbeat_interval_s=0.2, log_level="warning")
    srv = ThreadedServer(s).start(wait_ready_s=60)
    yield srv
    srv.stop()


def _frame():
    from service.testing import synthetic_frame

    rgb, depth, initial, intr = synthetic_frame(48, 64, 3, seed=1)
    fg = initial > 0
    return {"rgb": rgb, "depth": depth, "initial": initial, "intrinsics": intr, "foreground": fg}


def _call(srv, api: str, **kw):
    if api.startswith("rest"):
        body = api.split("-")[1]
        with RestClient(srv.http_url, timeout_s=30) as rest:
            return rest.refine(**kw, body=body, accept="protobuf" if body == "protobuf" else "json")
    with GrpcClient(srv.grpc_target) as g:
        if api == "grpc-unary":
            return g.refine(**kw, timeout_s=30)
        (out,) = list(g.stream([kw], timeout_s=30))
        assert out.error is None, out.error
        return out


@pytest.mark.parametrize("api", APIS)
def test_every_tree_field_reaches_the_engine(echo_server, api):
    frame = _frame()
    out = _call(echo_server, api, **frame, params={**TREE, **BUDGET}, seed=SEED, deadline_ms=20000)
    got = echoed(out.notes)
    p = got["params"]
    for k, v in TREE.items():
        if isinstance(v, float):
            assert p[k] == pytest.approx(v, abs=1e-7), (api, k, p[k])
        else:
            assert p[k] == v, (api, k, p[k])
    assert (p["max_nodes"], p["max_edges"], p["seed"]) == (123, 456, SEED), api
    assert 0 < p["deadline_ms"] <= 20000, api
    assert got["foreground_px"] == int(frame["foreground"].sum()), api  # the foreground came with them


@pytest.mark.parametrize("api", APIS)
def test_fields_left_unset_arrive_unset(echo_server, api):
    """No margin, threshold or cut step in the request: the engine gets None (the checkpoint's value);
    split_pool and foreground_gate their defaults; a 0 is a value, not "unset"."""
    frame = _frame()
    out = _call(echo_server, api, **frame, params={"merge_margin": 0.0, "foreground_gate": 0.0})
    p = echoed(out.notes)["params"]
    for k in ("threshold", "margin", "add_margin", "delete_margin", "min_cut_step"):
        assert p[k] is None, (api, k, p[k])
    assert p["merge_margin"] == 0.0 and p["foreground_gate"] == 0.0, api
    assert p["split_pool"] == 1, api


@pytest.mark.parametrize("api", APIS)
@pytest.mark.parametrize("field, value", [("foreground_gate", 0.25), ("delete_margin", 0.5), ("split_pool", 4),
                                          ("merge_margin", -0.5), ("add_margin", 0.75)])
def test_each_rule_travels_alone(echo_server, api, field, value):
    from rice_engine import RefineParams

    p = echoed(_call(echo_server, api, **_frame(), params={field: value}).notes)["params"]
    assert p[field] == pytest.approx(value), (api, field, p[field])
    # and as a RefineParams, the way an engine user passes it
    p2 = echoed(_call(echo_server, api, **_frame(), params=RefineParams(**{field: value})).notes)["params"]
    assert p2[field] == pytest.approx(value), (api, field, p2[field])


def test_build_options_keeps_every_tree_field():
    d = build_options(params={**TREE, **BUDGET}, seed=SEED)
    assert d["tree"] == TREE and d["budget"] == BUDGET and d["seed"] == SEED
    import rice_client

    req = rice_client.build_request({}, d)
    for k, v in TREE.items():
        got = list(getattr(req.tree, k)) if k == "ops" else getattr(req.tree, k)
        assert got == pytest.approx(v) if isinstance(v, float) else got == v, k
