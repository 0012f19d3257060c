"""The worker pool's GPU path, without a GPU: the stub engine raises the exceptions torch raises
(same types by name, same messages) and records what the worker asked of it (service.testing).

Covers: a sticky CUDA error replaces the worker; after an out-of-memory error the failed
request's tensors are gone before the cache is emptied; each worker binds its own device before
loading; one warm-up inference runs before a worker reports ready; the real engine's hooks
(device binding, full fp32) and the error classification.
"""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from rice_engine.types import Frame, Intrinsics, RefineParams
from service.config import Settings
from service.errors import EngineFailed, EngineOutOfMemory, NoHealthyWorker
from service.runtime.pool import WorkerPool
from service.testing import (DEVICE_ASSERT, ILLEGAL_ADDRESS, AcceleratorError, OutOfMemoryError, fault_seed,
                             stub_report, synthetic_frame)
from service.runtime.worker import is_sticky_cuda_error
from helpers import wait_for

STUB = "service.testing:StubRefiner"


class LoopThread:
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


@pytest.fixture(scope="module")
def lt():
    t = LoopThread()
    yield t
    t.stop()


def settings(**kw) -> Settings:
    base = dict(devices="cuda:0", workers_per_device=1, engine=STUB, queue_size=4, heartbeat_interval_s=0.2,
                stall_timeout_s=3.0, restart_backoff_s=0.2, retry_after_s=0.5, log_format="text", log_level="warning")
    base.update(kw)
    return Settings(**base)


def payload(seed: int = 0) -> dict:
    rgb, depth, initial, intr = synthetic_frame(48, 64, 3)
    return {"frame": Frame(rgb=rgb, depth=depth, intrinsics=Intrinsics(*intr)), "initial": initial,
            "foreground": None, "params": RefineParams(seed=seed)}


def report(lt, pool) -> dict:
    return stub_report(lt.run(pool.refine(payload(fault_seed("report")), timeout_s=10), timeout=30).result)


@pytest.fixture
def pool(lt, request):
    kw = getattr(request, "param", {})
    p = WorkerPool(settings(**kw))
    lt.run(p.start())
    assert lt.run(p.wait_ready(30))
    yield p
    lt.run(p.close())
    assert p.counters["accepted"] == p.counters["answered"], p.counters


# --------------------------------------------------------------------------- sticky CUDA errors
@pytest.mark.parametrize("fault", ["illegal", "assert"])
def test_a_sticky_cuda_error_replaces_the_worker(lt, pool, fault) -> None:
    before = report(lt, pool)["pid"]
    restarts = pool.metrics.worker_restarts.labels("cuda_error")._value.get()
    bad = lt.submit(pool.refine(payload(fault_seed(fault, 1000)), timeout_s=10))  # works 1 s, then fails
    assert wait_for(lambda: pool.busy_count == 1, 5)
    after = lt.submit(pool.refine(payload(fault_seed("report")), timeout_s=20))  # queued behind it
    assert wait_for(lambda: pool.queue_depth == 1, 5)
    with pytest.raises(EngineFailed) as ei:
        bad.result(15)
    assert "unrecoverable device error" in ei.value.message and "CUDA error" in ei.value.message
    # the request queued behind it ran on a fresh process, not on the broken context
    new = stub_report(after.result(25).result)
    assert new["pid"] != before
    assert pool.metrics.worker_restarts.labels("cuda_error")._value.get() == restarts + 1
    assert wait_for(lambda: pool.ready and pool.ready_count == 1, 10)
    assert before not in pool.worker_pids().values()


def test_an_engine_error_that_is_not_sticky_keeps_the_worker(lt, pool) -> None:
    before = report(lt, pool)["pid"]
    with pytest.raises(EngineFailed):
        lt.run(pool.refine(payload(fault_seed("raise")), timeout_s=10))
    assert report(lt, pool)["pid"] == before


# --------------------------------------------------------------------------- out of memory
def test_out_of_memory_frees_the_requests_tensors_before_emptying_the_cache(lt, pool) -> None:
    before = report(lt, pool)
    assert before["releases"] == []
    with pytest.raises(EngineOutOfMemory) as ei:
        lt.run(pool.refine(payload(fault_seed("oom")), timeout_s=10))
    assert "CUDA out of memory" in ei.value.message
    after = report(lt, pool)
    assert after["pid"] == before["pid"], "an OOM must not cost the worker"
    # release_memory ran once, and when it ran none of the failed request's buffers was alive
    # (called inside the `except`, the traceback would still hold them: still_alive 4)
    assert after["releases"] == [{"held": 4, "still_alive": 0}]


# --------------------------------------------------------------------------- device per worker
@pytest.mark.parametrize("pool", [{"devices": "cuda:0,cuda:1"}], indirect=True)
def test_each_worker_binds_its_own_device_before_loading(lt, pool) -> None:
    snap = pool.snapshot()["workers"]
    assert [w["device"] for w in snap] == ["cuda:0", "cuda:1"]
    assert [w["engine_device"] for w in snap] == ["cuda:0", "cuda:1"]
    assert [pool._workers[s].info["bound_device"] for s in (0, 1)] == ["cuda:0 (stub)", "cuda:1 (stub)"]
    seen = {}
    for _ in range(2):  # an idle pool hands work to the least recently used worker: one each
        r = report(lt, pool)
        seen[r["pid"]] = (r["device"], r["bound_at_load"])
    assert sorted(seen.values()) == [("cuda:0", "cuda:0"), ("cuda:1", "cuda:1")]


def test_worker_threads_and_devices_per_slot() -> None:
    s = settings(devices="cuda:0,cuda:1", workers_per_device=2)
    assert s.slots() == ["cuda:0", "cuda:0", "cuda:1", "cuda:1"]
    assert s.threads_for("cuda:1", 4) == 1


# --------------------------------------------------------------------------- warm-up
def test_a_worker_is_ready_only_after_its_warm_up_inference(lt) -> None:
    p = WorkerPool(settings(weights="warmup_s=1.5"))
    t0 = time.monotonic()
    lt.run(p.start())
    try:
        time.sleep(0.5)
        assert not p.ready, "ready before the warm-up finished"
        assert lt.run(p.wait_ready(30))
        assert time.monotonic() - t0 >= 1.5
        assert p._workers[0].info["warm_up_s"] >= 1.5
        r = report(lt, p)
        assert r["warmed_up"] is True and r["refines"] == 2  # the warm-up's inference, then this request
    finally:
        lt.run(p.close())


def test_a_failing_warm_up_is_a_load_failure(lt) -> None:
    p = WorkerPool(settings(weights="fail_warmup=1", restart_backoff_s=0.3))
    lt.run(p.start())
    try:
        assert wait_for(lambda: p.metrics.worker_restarts.labels("load_failed")._value.get() >= 1, 15)
        assert not p.ready
        with pytest.raises(NoHealthyWorker):
            lt.run(p.refine(payload(), timeout_s=1))
    finally:
        lt.run(p.close())


# --------------------------------------------------------------------------- classification
@pytest.mark.parametrize("exc, sticky", [
    (AcceleratorError(ILLEGAL_ADDRESS), True),
    (AcceleratorError(DEVICE_ASSERT), True),
    (RuntimeError("CUDA error: unspecified launch failure"), True),
    (OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB"), False),
    (RuntimeError("CUDA error: out of memory"), False),  # recoverable: an OOM, not a corrupt context
    (RuntimeError("stub engine asked to raise"), False),
    (ValueError("an illegal memory access in my own code"), False),  # not CUDA's
])
def test_sticky_cuda_errors_are_told_from_the_rest(exc, sticky) -> None:
    assert is_sticky_cuda_error(exc) is sticky


# --------------------------------------------------------------------------- the real engine's hooks
def test_refiner_bind_device_sets_the_current_cuda_device(monkeypatch) -> None:
    import torch

    from rice_engine.refiner import Refiner

    calls = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "set_device", lambda i: calls.append(i))
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda i=None: f"Fake GPU {i}")
    assert Refiner.bind_device("cuda:3") == "cuda:3 (Fake GPU 3)"
    assert Refiner.bind_device("cpu") is None and Refiner.bind_device("auto") is None
    assert calls == [3]


def test_refiner_computes_in_full_fp32_not_tf32(monkeypatch) -> None:
    import torch

    from rice_engine.refiner import Refiner

    conv, mm = torch.backends.cudnn.conv, torch.backends.cuda.matmul
    old = conv.fp32_precision, mm.fp32_precision
    try:
        conv.fp32_precision = mm.fp32_precision = "tf32"
        r = Refiner.load(device="cpu")
        assert (conv.fp32_precision, mm.fp32_precision) == ("ieee", "ieee")
        assert torch.get_float32_matmul_precision() == "highest"
        assert r.sync_timers is False
    finally:
        conv.fp32_precision, mm.fp32_precision = old
