"""Answers beat the caller's deadline: the server keeps the reply's time out of the search.

- ``ReplyBudget`` (unit): what it reserves before and after it has seen replies, scaled to the
  frame, capped to a share of the time left.
- The reserve shrinks the search (stub engine): after slow replies are observed, the engine is
  told to stop that much earlier.
- The real engine on the 640×480 demo frame, with a CPU-hungry process beside the server: REST
  (``budget.deadline_ms``) and gRPC (the client's own deadline) answers of 0.3, 0.6 and 2 s
  arrive before the deadline, partial (a search that keeps every child SGS-Net scores).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

import rice_engine
from rice_engine.data import read_frame
from service.client import GrpcClient, RestClient
from service.config import Settings
from service.runtime.pool import ReplyBudget
from service.server import ThreadedServer
from service.testing import fault_seed, synthetic_frame

DEMO = Path(rice_engine.__file__).resolve().parent / "assets" / "demo"
VGA = 640 * 480


# --------------------------------------------------------------------------- the budget
def test_reply_budget_prior_then_learned_and_scaled():
    b = ReplyBudget(floor_s=0.01, safety=2.0, prior_s=0.02, prior_s_per_mpx=0.1, quantile=1.0)
    assert b.estimate(VGA) == pytest.approx(0.01 + 2 * (0.02 + 0.1 * VGA / 1e6))
    b.observe(VGA, 0.05)
    assert b.estimate(VGA) == pytest.approx(0.01 + 2 * 0.05)
    # a frame 4× larger: the tail scaled up; a smaller one: not scaled down (fixed costs)
    assert b.estimate(4 * VGA) == pytest.approx(0.01 + 2 * 0.2)
    assert b.estimate(VGA // 4) == pytest.approx(0.01 + 2 * 0.05)
    # slower replies (a loaded machine) raise it
    b.observe(VGA, 0.15)
    assert b.estimate(VGA) == pytest.approx(0.01 + 2 * 0.15)
    # never more than max_share of the time left
    assert b.reserve(VGA, 0.2) == pytest.approx(0.4 * 0.2)
    assert b.reserve(VGA, 10.0) == pytest.approx(b.estimate(VGA))
    assert b.reserve(VGA, 0.0) == 0.0


def test_reply_budget_window_forgets_old_replies():
    b = ReplyBudget(window=4, quantile=1.0, floor_s=0.0, safety=1.0)
    b.observe(1000, 1.0)
    for _ in range(4):
        b.observe(1000, 0.01)
    assert b.observations == 4 and b.estimate(1000) == pytest.approx(0.01)
    with pytest.raises(ValueError):
        ReplyBudget(max_share=1.5)


def test_reply_budget_shrinks_the_search(stub_server):
    """The stub engine works until its deadline: the time it ran is the search's share."""
    rgb, depth, initial, intr = synthetic_frame(120, 160, 4)
    budget = stub_server.server.pool.reply_budget
    with RestClient(stub_server.http_url) as c:
        def engine_s() -> float:
            out = c.refine(rgb=rgb, initial=initial, depth=depth, intrinsics=intr, seed=fault_seed("sleep", 5000),
                           deadline_ms=1500)
            assert out.partial
            return out.timings["engine"]

        quick = engine_s()
        for _ in range(80):  # the window fills with replies that took 0.25 s after the engine
            budget.observe(120 * 160, 0.25)
        slow = engine_s()
    assert budget.estimate(120 * 160) >= 0.5
    assert quick - slow >= 0.35, (quick, slow)  # 0.03 + 2 × 0.25 = 0.53 s kept for the reply
    assert slow >= 0.5  # the cap (40 % of the time left) leaves the search the rest


# --------------------------------------------------------------------------- the real engine, loaded machine
@pytest.fixture(scope="module")
def real_server():
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1,
                 heartbeat_interval_s=0.2, log_level="warning")
    srv = ThreadedServer(s).start(wait_ready_s=120)
    yield srv
    srv.stop()


@pytest.fixture
def cpu_hog():
    """Another CPU-heavy process beside the server for the test's duration (bounded: 120 s)."""
    p = subprocess.Popen([sys.executable, "-c", "import time\nend = time.time() + 120\nwhile time.time() < end: pass"])
    try:
        yield p
    finally:
        p.kill()
        p.wait()


# hundreds of expansions: every proposal allowed, every child SGS-Net scores kept (margins −1), K = 10
LONG_SEARCH = {"iterations": 10, "threshold": 0.0, "margin": -1.0, "merge_margin": -1.0, "delete_margin": -1.0,
               "add_margin": -1.0, "max_nodes": 2000, "max_edges": 10000}


# Reliable since 2026-12-24 (AMD EPYC, 6 of 6 runs of the three cases, with the hog and with a second
# CPU-bound process beside it): the worker's thread governor drops to one torch thread once the cores
# are shared (two OpenMP threads beside a busy process made single network calls up to 10× slower), and
# the encoder stops a large expansion part-way instead of overrunning by its whole length.
@pytest.mark.parametrize("deadline_s", [0.3, 0.6, 2.0])
def test_real_engine_answers_before_the_deadline(real_server, cpu_hog, deadline_s):
    frame, _, initial = read_frame(DEMO)
    i = frame.intrinsics
    kw = dict(rgb=frame.rgb, depth=frame.depth, initial=initial, intrinsics=(i.fx, i.fy, i.cx, i.cy), seed=0,
              params=LONG_SEARCH)
    with RestClient(real_server.http_url) as rest, GrpcClient(real_server.grpc_target) as g:
        rest.refine(**{**kw, "params": {}})  # warm: a worker's first request pays one-off costs; a reply observed
        for _ in range(2):
            t = time.monotonic()
            out = rest.refine(deadline_ms=deadline_s * 1000, **kw)
            rest_s = time.monotonic() - t
            t = time.monotonic()
            out_g = g.refine(timeout_s=deadline_s, **kw)
            grpc_s = time.monotonic() - t
            for name, o, took in (("rest", out, rest_s), ("grpc", out_g, grpc_s)):
                # partial: cut by the deadline (a fast machine may finish the 2 s search: then complete)
                assert o.partial or (deadline_s >= 2 and not o.partial and o.stats["budget_exhausted"]), \
                    (name, deadline_s, o.timings, o.stats)
                assert o.labels is not None and o.labels.shape == initial.shape
                assert took < deadline_s, (name, deadline_s, took, o.timings)
