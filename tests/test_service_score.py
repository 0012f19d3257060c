"""The real engine (shipped weights) behind REST and gRPC on loopback: Score, empty initial, deadlines.

The other service tests use the stub engine; these check what only the real one can: that
``/v1/score`` and ``Score`` return exactly ``Refiner.assess`` of the same frame, that an empty
initial segmentation is answered (not refused) with the engine's note, and that a request's
deadline stops the real sample-tree search with a partial result.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

import rice_engine
from rice_engine import Frame, Intrinsics
from rice_engine import io as rio
from rice_engine.data import read_frame
from rice_engine.refiner import Refiner
from service.client import GrpcClient, RestClient, RiceError
from service.config import Settings
from service.runtime.pool import DEADLINE_GRACE_S
from service.server import ThreadedServer

from scenes import box_scene

DEMO = Path(rice_engine.__file__).resolve().parent / "assets" / "demo"


@pytest.fixture(scope="module")
def server():
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1,
                 queue_size=4, heartbeat_interval_s=0.2, log_level="warning")  # the default engine and weights
    srv = ThreadedServer(s).start(wait_ready_s=120)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def engine() -> Refiner:
    return Refiner.load(device="cpu")


@pytest.fixture(scope="module")
def scene():
    """The box scene with object 3 left out of the labels: one missed region."""
    frame, gt = box_scene()
    return frame, gt, np.where(gt == 3, 0, gt).astype(np.uint16)


def frame_kw(frame) -> dict:
    i = frame.intrinsics
    return dict(rgb=frame.rgb, depth=frame.depth, intrinsics=(i.fx, i.fy, i.cx, i.cy))  # float32 depth: sent raw


# --------------------------------------------------------------------------- score
def test_score_over_rest_and_grpc_is_the_engines(server, engine, scene) -> None:
    frame, gt, labels = scene
    fg = gt > 0
    ref = engine.assess(frame, labels, foreground=fg)
    assert ref.missed and 0.0 <= ref.score <= 1.0
    with RestClient(server.http_url) as rest, GrpcClient(server.grpc_target) as g:
        outs = {"rest-json": rest.score(labels=labels, foreground=fg, **frame_kw(frame)),
                "rest-protobuf": rest.score(labels=labels, foreground=fg, body="protobuf", accept="protobuf",
                                            **frame_kw(frame)),
                "grpc": g.score(labels=labels, foreground=fg, timeout_s=60, **frame_kw(frame))}
    for name, out in outs.items():
        assert out.score == pytest.approx(ref.score, abs=1e-6), name
        assert out.model_version == engine.version, name
        assert [o["id"] for o in out.objects] == [o.id for o in ref.objects], name
        for o, r in zip(out.objects, ref.objects):
            assert o["area"] == r.area and tuple(o["bbox"]) == r.bbox, name
            assert o["keep"] == pytest.approx(r.keep, abs=1e-6), name
        assert [(m["area"], tuple(m["bbox"])) for m in out.missed] == [(m.area, m.bbox) for m in ref.missed], name
        assert [m["keep"] for m in out.missed] == pytest.approx([m.keep for m in ref.missed], abs=1e-6), name
        assert np.array_equal(out.missed_labels, ref.missed_labels), name
        assert {"queue_wait", "worker", "total", "engine"} <= set(out.timings), name
        assert out.request_id, name


def test_score_of_a_merge_is_lower_over_the_wire(server, scene) -> None:
    """Boxes 1 and 2 touch; moved 2 cm forward, box 2's face stands 3 cm before box 1's, a step the
    judge can see (at the scene's 1 cm the seam term counts the boundary as barely supported, and the
    objects-target SGS-Net scores the merge within 0.003 of the truth)."""
    frame, gt, _ = scene
    depth = frame.depth.copy()
    depth[gt == 2] -= 0.02
    frame = Frame(frame.rgb, depth=depth, intrinsics=frame.intrinsics)
    merged = np.where(gt == 2, 1, gt).astype(np.uint16)
    with RestClient(server.http_url) as rest:
        good = rest.score(labels=gt, **frame_kw(frame)).score
        bad = rest.score(labels=merged, **frame_kw(frame)).score
    assert good > bad + 0.05, (good, bad)


def test_wrong_labels_size_is_refused_naming_the_field(server, scene) -> None:
    frame, gt, _ = scene
    pool = server.server.pool
    accepted = pool.counters["accepted"]
    small = rio.encode_labels(gt[:-8])
    with httpx.Client(base_url=server.http_url, timeout=30) as http:
        i = frame.intrinsics
        r = http.post("/v1/score", files={
            "rgb": ("rgb.png", rio.encode_rgb(frame.rgb), "image/png"),
            "depth": ("depth.png", rio.encode_depth(frame.depth, 0.001), "image/png"),
            "labels": ("labels.png", small, "image/png"),
            "params": (None, json.dumps({"intrinsics": {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}}),
                       "application/json")})
    assert r.status_code == 400 and r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["field"] == "labels" and "does not match rgb" in r.json()["detail"]
    with GrpcClient(server.grpc_target) as g:
        with pytest.raises(RiceError) as ei:
            g.score(labels=gt[:-8], timeout_s=30, **frame_kw(frame))
    assert ei.value.code == "INVALID_ARGUMENT" and ei.value.field == "labels"
    assert pool.counters["accepted"] == accepted, "a bad request reached the pool"


# --------------------------------------------------------------------------- empty initial
def test_empty_initial_is_answered_with_a_note(server, scene) -> None:
    frame, gt, _ = scene
    empty = np.zeros_like(gt)
    nothing = np.zeros(gt.shape, bool)  # no foreground: Add has nothing to find
    with RestClient(server.http_url) as rest, GrpcClient(server.grpc_target) as g:
        outs = {"rest": rest.refine(initial=empty, foreground=nothing, seed=0, **frame_kw(frame)),
                "grpc": g.refine(initial=empty, foreground=nothing, seed=0, timeout_s=60, **frame_kw(frame))}
    for name, out in outs.items():
        assert out.num_objects == 0 and out.objects == [] and not out.labels.any(), name
        assert any("initial segmentation was empty" in n and "nothing was added" in n for n in out.notes), name
        assert not out.partial, name


# --------------------------------------------------------------------------- deadlines
def _demo_corner():
    """The top-left 320×240 of the demo frame and its initial segmentation (6 objects): a cheap root,
    a search of many expansions."""
    frame, _, initial = read_frame(DEMO)
    i = frame.intrinsics
    crop = Frame(np.ascontiguousarray(frame.rgb[:240, :320]), depth=np.ascontiguousarray(frame.depth[:240, :320]),
                 intrinsics=Intrinsics(i.fx, i.fy, i.cx, i.cy))
    return crop, np.ascontiguousarray(initial[:240, :320])


def test_deadline_stops_the_real_search_with_a_partial_result(server) -> None:
    """A refinement that would run for many expansions comes back at its deadline, partial, on both
    transports. The long search does not depend on what the model accepts: every perturbation
    allowed (threshold 0) and every child kept (use_sgs false, the SO-Nets-only ablation), K=10,
    the server's largest tree budget: hundreds of expansions. The deadline is set from the cost
    of what precedes the first expansion (backbone, foreground, graph; measured with
    ``tree.iterations=0``)."""
    frame, initial = _demo_corner()
    kw = dict(initial=initial, seed=0, **frame_kw(frame))
    long_search = {"iterations": 10, "threshold": 0.0, "use_sgs": False, "max_nodes": 2000, "max_edges": 10000}
    with RestClient(server.http_url) as rest, GrpcClient(server.grpc_target) as g:
        root = rest.refine(params={"iterations": 0, "use_sgs": False}, **kw)
        assert not root.partial and root.stats["expansions"] == 0
        t_root = root.timings["worker"]
        # room for a first expansion of unknown cost (later ones the engine times: it does not start
        # one that would end past the deadline); the whole search takes ~5 × t_root (0.87 s against
        # t_root 0.19 s on a fast 2-core machine), so a deadline of 2 × t_root stops it on any machine
        deadline_s = 2.0 * t_root + 0.1
        t = time.monotonic()
        out = rest.refine(params=long_search, deadline_ms=deadline_s * 1000, **kw)
        rest_s = time.monotonic() - t
        t = time.monotonic()
        # budget.deadline_ms over gRPC too (the client's own gRPC deadline, a hard cut-off with no
        # grace, is left generous here: see test_service_grpc for that path)
        out_g = g.refine(params=long_search, deadline_ms=deadline_s * 1000, timeout_s=deadline_s + 10, **kw)
        grpc_s = time.monotonic() - t
    for name, o, took in (("rest", out, rest_s), ("grpc", out_g, grpc_s)):
        assert o.partial, (name, o.stats, o.timings, deadline_s)
        assert any("stopped early" in n for n in o.notes), name
        assert o.labels is not None and o.labels.shape == initial.shape, name  # (the last graph drawn)
        assert o.stats["expansions"] >= 1, (name, o.stats)  # it did search, then stopped
        assert took < deadline_s + 0.75, (name, took, deadline_s)
        assert o.timings["worker"] < deadline_s + DEADLINE_GRACE_S, (name, o.timings, deadline_s)  # engine kept time
    pool = server.server.pool
    assert pool.busy_count == 0, "the worker kept searching after the deadline"
