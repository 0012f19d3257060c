"""Same seed → the same labels over REST multipart, REST protobuf, gRPC unary and gRPC streaming as
``Refiner.refine`` called directly (real engine with random weights when none are shipped; and the stub)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from rice_engine import io as rio
from rice_engine.types import Frame, Intrinsics, RefineParams
from service.client import GrpcClient, RestClient
from service.config import Settings
from service.server import ThreadedServer
from service.testing import synthetic_frame

ENGINES = {"real": "rice_engine.refiner:Refiner", "stub": "service.testing:StubRefiner"}
SEEDS = (0, 2)
DEPTH_SCALE = 0.001


def small_params(seed: int) -> RefineParams:
    # threshold 0 + no SGS: every sampled child is kept, so the seed decides the result
    return RefineParams(iterations=2, branch=2, threshold=0.0, use_sgs=False, min_size=50, seed=seed)


@pytest.fixture(scope="module")
def inputs():
    rgb, depth, initial, intr = synthetic_frame(120, 160, 4)
    wire = {"rgb": rio.encode_rgb(rgb), "depth": rio.encode_depth(depth, DEPTH_SCALE),
            "initial": rio.encode_labels(initial)}
    # what the server decodes from those bytes: the direct call must see the same arrays
    frame = Frame(rgb=rio.decode_rgb(wire["rgb"]), depth=rio.decode_depth(wire["depth"], DEPTH_SCALE),
                  intrinsics=Intrinsics(*intr))
    return wire, frame, rio.decode_labels(wire["initial"]), intr


@pytest.fixture(scope="module", params=sorted(ENGINES))
def engine(request):
    spec = ENGINES[request.param]
    mod, _, attr = spec.partition(":")
    if request.param == "real":
        pytest.importorskip("torch")
        try:
            factory = getattr(__import__(mod, fromlist=[attr]), attr)
        except ImportError as e:
            pytest.skip(f"real engine not importable: {e}")
    else:
        factory = getattr(__import__(mod, fromlist=[attr]), attr)
    torch = None
    if request.param == "real":
        import torch

        old_threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as in the worker (torch_threads=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # "no shipped weights: random init"
        direct = factory.load(weights=None, device="cpu")
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1, torch_threads=1,
                 engine=spec, queue_size=8, log_level="warning")
    srv = ThreadedServer(s).start(wait_ready_s=120)
    yield request.param, direct, srv
    srv.stop()
    if torch is not None:
        torch.set_num_threads(old_threads)


def test_every_api_returns_what_refine_returns(engine, inputs) -> None:
    name, direct, srv = engine
    wire, frame, initial, intr = inputs
    expected = {s: direct.refine(frame, initial, None, small_params(s)) for s in SEEDS}
    if name == "real":
        assert not np.array_equal(expected[SEEDS[0]].labels, expected[SEEDS[1]].labels), \
            "pick seeds that give different results, or the test proves little"
    opts = dict(intrinsics=intr, depth_scale=DEPTH_SCALE)
    got: dict[str, dict[int, object]] = {}
    with RestClient(srv.http_url) as rest:
        got["rest multipart"] = {s: rest.refine(**wire, params=small_params(s), **opts) for s in SEEDS}
        got["rest protobuf"] = {s: rest.refine(**wire, params=small_params(s), body="protobuf", accept="protobuf",
                                               float_encoding="raw", **opts) for s in SEEDS}
    with GrpcClient(srv.grpc_target) as g:
        got["grpc unary"] = {s: g.refine(**wire, params=small_params(s), timeout_s=60, **opts) for s in SEEDS}
        outs = list(g.stream([dict(**wire, params=small_params(s), request_id=f"seed-{s}", **opts) for s in SEEDS],
                             timeout_s=120))
        got["grpc stream"] = dict(zip(SEEDS, outs))
        assert [o.request_id for o in outs] == [f"seed-{s}" for s in SEEDS]
    for api, by_seed in got.items():
        for s in SEEDS:
            out, ref = by_seed[s], expected[s]
            assert out.error is None if hasattr(out, "error") else True
            assert np.array_equal(out.labels, ref.labels), f"{api}, seed {s}: labels differ from Refiner.refine"
            assert out.num_objects == len(ref.objects) and not out.partial
            assert out.model_version == ref.model_version
            assert [o["area"] for o in out.objects] == [o.area for o in ref.objects]
            if api == "rest protobuf":  # raw float32: exact
                assert np.array_equal(out.uncertainty, ref.uncertainty)
            else:  # PNG: value × 255, rounded
                assert np.array_equal(np.round(out.uncertainty * 255), np.round(np.clip(ref.uncertainty, 0, 1) * 255))
