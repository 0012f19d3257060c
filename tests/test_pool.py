"""WorkerPool with real spawned worker processes running the stub engine (service.testing)."""

from __future__ import annotations

import asyncio
import os
import signal
import threading
import time
from multiprocessing import get_context

import numpy as np
import pytest

from rice_engine.types import Frame, Intrinsics, RefineParams
from service.config import Settings
from service.errors import (DeadlineExceeded, Draining, EngineFailed, EngineOutOfMemory, InvalidRequest,
                            NoHealthyWorker, Overloaded, WorkerFailed)
from service.runtime.pool import WorkerPool
from service.testing import fault_seed, synthetic_frame
from service.runtime.jobs import recv_msg, send_msg
from helpers import wait_for

STUB = "service.testing:StubRefiner"


class LoopThread:
    """An event loop in a background thread, so a pool outlives single tests."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def run(self, coro, timeout: float = 30.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def submit(self, coro):
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


def settings(**kw) -> Settings:
    base = dict(devices="cpu", workers_per_device=2, engine=STUB, queue_size=2, heartbeat_interval_s=0.2,
                stall_timeout_s=1.5, restart_backoff_s=0.2, retry_after_s=0.5, log_format="text",
                log_level="warning")
    base.update(kw)
    return Settings(**base)


def payload(seed: int = 0) -> dict:
    rgb, depth, initial, intr = synthetic_frame(48, 64, 3)
    return {"frame": Frame(rgb=rgb, depth=depth, intrinsics=Intrinsics(*intr)), "initial": initial,
            "foreground": None, "params": RefineParams(seed=seed)}




@pytest.fixture(scope="module")
def lt():
    t = LoopThread()
    yield t
    t.stop()


@pytest.fixture(scope="module")
def pool(lt):
    p = WorkerPool(settings())
    lt.run(p.start())
    assert lt.run(p.wait_ready(30))
    yield p
    lt.run(p.close())


@pytest.fixture(autouse=True)
def ledger(request):
    """After every test on the shared pool: nothing pending, every accepted request answered exactly once."""
    yield
    if "pool" in request.fixturenames:
        p = request.getfixturevalue("pool")
        assert wait_for(lambda: p.busy_count == 0 and p.queue_depth == 0, 10)
        assert p.counters["accepted"] == p.counters["answered"], p.counters


def refine(lt, pool, seed=0, timeout_s=5.0):
    return lt.run(pool.refine(payload(seed), timeout_s=timeout_s, request_id=f"t{seed}"), timeout=30)


def full_strength(pool, timeout=10.0) -> bool:
    return wait_for(lambda: pool.ready_count == pool.size and pool.ready, timeout)


# --------------------------------------------------------------------------- the pipe framing (jobs.py)
def test_transport_sends_arrays_out_of_band() -> None:
    a, b = get_context("spawn").Pipe()
    sizes: list[int] = []
    orig = a.send_bytes
    a.send_bytes = lambda buf, *args: (sizes.append(len(memoryview(buf).cast("B"))), orig(buf, *args))[1]
    arr = np.arange(480 * 640 * 3, dtype=np.float32).reshape(480, 640, 3)
    done = threading.Thread(target=send_msg, args=(a, {"xyz": arr, "n": 3}))
    done.start()
    got = recv_msg(b)
    done.join()
    assert np.array_equal(got["xyz"], arr) and got["n"] == 3
    assert got["xyz"].flags.writeable
    assert sizes[0] < 1024, "the array was pickled in-band"
    assert sizes[1] == arr.nbytes


# --------------------------------------------------------------------------- normal operation
def test_refine_returns_result(lt, pool) -> None:
    out = refine(lt, pool, seed=3)
    init = payload()["initial"]
    assert out.result.labels.shape == init.shape and out.result.labels.dtype == np.uint16
    assert set(np.unique(out.result.labels)) == set(range(len(np.unique(init))))
    assert (out.result.labels > 0).sum() == (init > 0).sum()
    assert out.attempts == 1 and out.queue_wait_s >= 0 and out.run_s > 0
    assert pool.model_version == "stub-1"
    again = refine(lt, pool, seed=3)
    assert np.array_equal(again.result.labels, out.result.labels)


def test_full_queue_is_refused_with_retry_hint(lt, pool) -> None:
    futs = [lt.submit(pool.refine(payload(fault_seed("sleep", 800)), timeout_s=10)) for _ in range(4)]
    assert wait_for(lambda: pool.busy_count == 2 and pool.queue_depth == 2, 5)
    assert not pool.ready, "a saturated queue must make the pool not ready"
    with pytest.raises(Overloaded) as ei:
        refine(lt, pool)
    assert ei.value.retry_after_s >= 0.5 and "queue full" in ei.value.message
    assert pool.queue_depth == 2, "the queue grew past queue_size"
    results = [f.result(15) for f in futs]
    assert all(not r.result.partial for r in results)
    assert pool.metrics.rejected.labels("overloaded")._value.get() >= 1


def test_deadline_gives_partial_result(lt, pool) -> None:
    t = time.monotonic()
    out = lt.run(pool.refine(payload(fault_seed("sleep", 5000)), timeout_s=0.4))
    assert out.result.partial
    assert time.monotonic() - t < 3.0


def test_deadline_passing_in_the_queue_is_an_error(lt, pool) -> None:
    busy = [lt.submit(pool.refine(payload(fault_seed("sleep", 2500)), timeout_s=10)) for _ in range(2)]
    assert wait_for(lambda: pool.busy_count == 2, 5)
    t = time.monotonic()
    with pytest.raises(DeadlineExceeded) as ei:
        lt.run(pool.refine(payload(), timeout_s=0.3))
    assert time.monotonic() - t < 1.5, "a queued request must not wait past its deadline"
    assert "waiting for a worker" in ei.value.message
    for f in busy:
        f.result(10)


def test_engine_errors_are_distinct_and_the_worker_survives(lt, pool) -> None:
    pids = dict(pool.worker_pids())
    with pytest.raises(EngineFailed):
        refine(lt, pool, seed=fault_seed("raise"))
    with pytest.raises(EngineOutOfMemory) as ei:
        refine(lt, pool, seed=fault_seed("oom"))
    assert ei.value.retry_after_s and "out of memory" in ei.value.message
    with pytest.raises(InvalidRequest) as ei2:
        refine(lt, pool, seed=fault_seed("input"))
    assert ei2.value.field == "initial"
    assert pool.worker_pids() == pids, "an engine exception must not cost a worker"


def test_cancel_frees_the_slot(lt, pool) -> None:
    before = pool.counters["cancelled"]
    fut = lt.submit(pool.refine(payload(fault_seed("sleep", 5000)), timeout_s=10))
    assert wait_for(lambda: pool.busy_count == 1, 5)
    t = time.monotonic()
    fut.cancel()
    assert wait_for(lambda: pool.busy_count == 0, 3), "the worker kept refining a cancelled request"
    assert time.monotonic() - t < 3.0
    assert pool.counters["cancelled"] == before + 1


# --------------------------------------------------------------------------- faults
def test_killed_worker_request_is_retried_and_pool_recovers(lt, pool) -> None:
    restarts = pool.metrics.worker_restarts.labels("exit")._value.get()
    fut = lt.submit(pool.refine(payload(fault_seed("sleep", 1200)), timeout_s=10))
    assert wait_for(lambda: pool.busy_count == 1, 5)
    victim = next(w for w in pool._workers.values() if w.job is not None)
    os.kill(victim.pid, signal.SIGKILL)
    out = fut.result(15)
    assert out.attempts == 2 and not out.result.partial
    assert full_strength(pool)
    assert victim.pid not in pool.worker_pids().values()
    assert pool.metrics.worker_restarts.labels("exit")._value.get() == restarts + 1
    assert pool.metrics.retries._value.get() >= 1


def test_request_killing_every_worker_fails_after_one_retry(lt, pool) -> None:
    restarts = pool.metrics.worker_restarts.labels("exit")._value.get()
    with pytest.raises(WorkerFailed) as ei:
        refine(lt, pool, seed=fault_seed("exit"))
    assert "retry" in ei.value.message and ei.value.retry_after_s
    assert pool.metrics.worker_restarts.labels("exit")._value.get() == restarts + 2
    assert full_strength(pool)


def test_hung_engine_is_a_stall_answered_and_replaced(lt, pool) -> None:
    stalls = pool.metrics.worker_stalls.labels("deadline")._value.get()
    pid_before = set(pool.worker_pids().values())
    t = time.monotonic()
    with pytest.raises(DeadlineExceeded):
        lt.run(pool.refine(payload(fault_seed("hang", 6000)), timeout_s=0.3))
    assert time.monotonic() - t < 2.5, "the client waited on a hung engine"
    assert wait_for(lambda: pool.metrics.worker_stalls.labels("deadline")._value.get() == stalls + 1, 5)
    assert full_strength(pool)
    assert set(pool.worker_pids().values()) != pid_before


def test_frozen_worker_is_noticed_by_heartbeat(lt, pool) -> None:
    """A SIGSTOPped worker sends nothing: the pool marks it stalled (not ready), kills and replaces it."""
    stalls = pool.metrics.worker_stalls.labels("heartbeat")._value.get()
    seen: list[tuple[bool, list[str]]] = []
    pool.on_change = lambda: seen.append((pool.ready, [w.state for w in pool._workers.values()]))
    try:
        fut = lt.submit(pool.refine(payload(fault_seed("freeze")), timeout_s=20))
        with pytest.raises(WorkerFailed):  # the retry freezes its worker too
            fut.result(20)
    finally:
        pool.on_change = None
    assert any(not ready and "stalled" in states for ready, states in seen), seen
    assert pool.metrics.worker_stalls.labels("heartbeat")._value.get() == stalls + 2
    assert full_strength(pool)


# --------------------------------------------------------------------------- own pools
def test_load_failure_means_no_healthy_worker_and_backoff(lt) -> None:
    p = WorkerPool(settings(workers_per_device=1, weights="fail_load=1", restart_backoff_s=0.3))
    lt.run(p.start())
    try:
        assert wait_for(lambda: p.metrics.worker_restarts.labels("load_failed")._value.get() >= 2, 10)
        with pytest.raises(NoHealthyWorker) as ei:
            lt.run(p.refine(payload(), timeout_s=1))
        assert "0 of 1 ready" in ei.value.message and ei.value.retry_after_s
        assert not p.ready
        # back-off: restarts slow down (0.3, 0.6, 1.2 s …), they do not spin
        n = p.metrics.worker_restarts.labels("load_failed")._value.get()
        time.sleep(1.0)
        assert p.metrics.worker_restarts.labels("load_failed")._value.get() - n <= 2
    finally:
        lt.run(p.close())


def test_not_ready_until_loaded_then_drain(lt) -> None:
    p = WorkerPool(settings(workers_per_device=1, weights="load_s=1.0", queue_size=4))
    lt.run(p.start())
    try:
        assert not p.ready
        assert lt.run(p.wait_ready(10))
        futs = [lt.submit(p.refine(payload(fault_seed("sleep", 300)), timeout_s=10)) for _ in range(3)]
        assert wait_for(lambda: p.busy_count == 1 and p.queue_depth == 2, 5)
        drain = lt.submit(p.drain(5.0))
        assert wait_for(lambda: not p.ready, 1)
        with pytest.raises(Draining):
            lt.run(p.refine(payload(), timeout_s=1))
        assert drain.result(10) == 0
        assert all(not f.result(1).result.partial for f in futs), "drain must finish queued work"
    finally:
        lt.run(p.close())
        assert p.counters["accepted"] == p.counters["answered"]


def test_drain_timeout_answers_unfinished_work(lt) -> None:
    p = WorkerPool(settings(workers_per_device=1))
    lt.run(p.start())
    try:
        assert lt.run(p.wait_ready(10))
        fut = lt.submit(p.refine(payload(fault_seed("hang", 3000)), timeout_s=20))
        assert wait_for(lambda: p.busy_count == 1, 5)
        t = time.monotonic()
        assert lt.run(p.drain(0.3)) == 1
        assert time.monotonic() - t < 2.0
        with pytest.raises(Draining) as ei:
            fut.result(2)
        assert ei.value.retry_after_s
    finally:
        lt.run(p.close())
    assert p.counters["accepted"] == p.counters["answered"] == 1
