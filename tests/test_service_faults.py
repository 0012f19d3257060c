"""Faults seen from the client: killed and stalled workers, no healthy worker, SIGTERM drain."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from rice_engine import io as rio
from service.client import GrpcClient, RestClient, RiceError
from service.config import Settings
from service.server import ThreadedServer
from service.testing import fault_seed, synthetic_frame
from helpers import metric as counter, wait_for

REPO = Path(__file__).resolve().parents[1]
STUB = "service.testing:StubRefiner"
FRAME = synthetic_frame(96, 128, 3)


def base_settings(**kw) -> Settings:
    d = dict(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1, engine=STUB,
             queue_size=4, heartbeat_interval_s=0.2, stall_timeout_s=1.5, restart_backoff_s=0.1, log_level="warning")
    d.update(kw)
    return Settings(**d)


def kw(seed=0):
    rgb, depth, initial, intr = FRAME
    return dict(rgb=rgb, initial=initial, depth=depth, intrinsics=intr, seed=seed)






@pytest.fixture(scope="module")
def server():
    srv = ThreadedServer(base_settings()).start(wait_ready_s=30)
    yield srv
    srv.stop()


def ready(url: str) -> bool:
    return httpx.get(url + "/readyz").status_code == 200


def _kill_busy_worker(pool) -> int:
    assert wait_for(lambda: pool.busy_count == 1, 5)
    pid = next(w.pid for w in pool._workers.values() if w.job is not None)
    os.kill(pid, signal.SIGKILL)
    return pid


@pytest.mark.parametrize("api", ["rest", "grpc"])
def test_sigkill_mid_request_still_answers(server, api) -> None:
    pool = server.server.pool
    url = server.http_url
    restarts = counter(url, "rice_worker_restarts_total")
    with ThreadPoolExecutor(1) as ex:
        if api == "rest":
            fut = ex.submit(lambda: RestClient(url).refine(**kw(fault_seed("sleep", 1000))))
        else:
            fut = ex.submit(lambda: GrpcClient(server.grpc_target).refine(**kw(fault_seed("sleep", 1000))))
        victim = _kill_busy_worker(pool)
        out = fut.result(20)
    assert out.labels is not None and not out.partial
    assert out.timings["attempts"] == 2
    assert wait_for(lambda: ready(url), 10), "the pool did not come back to full strength"
    assert victim not in pool.worker_pids().values() and pool.ready_count == pool.size
    assert counter(url, "rice_worker_restarts_total") == restarts + 1
    assert counter(url, "rice_retries_total") >= 1


def test_stalled_worker_flips_readiness_and_is_replaced(server) -> None:
    url = server.http_url
    assert wait_for(lambda: ready(url), 10)
    seen = {"not_ready": False, "health": None}
    stop = threading.Event()
    channel = grpc.insecure_channel(server.grpc_target)
    health = health_pb2_grpc.HealthStub(channel)

    def watch():
        while not stop.is_set():
            if httpx.get(url + "/readyz").status_code == 503:
                seen["not_ready"] = True
                st = health.Check(health_pb2.HealthCheckRequest(service="rice.v1.Refiner"), timeout=2).status
                seen["health"] = seen["health"] or (st == health_pb2.HealthCheckResponse.NOT_SERVING)
            time.sleep(0.02)

    t = threading.Thread(target=watch)
    t.start()
    try:
        with pytest.raises(RiceError) as ei:
            RestClient(url).refine(**kw(fault_seed("freeze")))  # freezes the worker, and then its replacement
        assert ei.value.status == 502 and ei.value.type.endswith("/worker-failed")
        assert wait_for(lambda: ready(url), 10)
    finally:
        stop.set()
        t.join()
        channel.close()
    assert seen["not_ready"], "/readyz stayed green while the only worker was stalled"
    assert seen["health"], "gRPC health stayed SERVING while the only worker was stalled"
    assert counter(url, "rice_worker_stalls_total", reason="heartbeat") == 2
    assert counter(url, "rice_worker_restarts_total", reason="stall_heartbeat") == 2


def test_no_healthy_worker_is_its_own_error() -> None:
    with ThreadedServer(base_settings(weights="fail_load=1", restart_backoff_s=0.2)).start(wait_ready_s=None) as srv:
        url = srv.http_url
        assert httpx.get(url + "/healthz").status_code == 200, "liveness must not depend on the model"
        assert httpx.get(url + "/readyz").status_code == 503
        assert wait_for(lambda: counter(url, "rice_worker_restarts_total", reason="load_failed") >= 1, 10)
        with pytest.raises(RiceError) as ei:
            RestClient(url).refine(**kw())
        assert ei.value.status == 503 and ei.value.type.endswith("/no-healthy-worker")
        assert "no healthy worker" in ei.value.message
        with pytest.raises(RiceError) as ei2:
            GrpcClient(srv.grpc_target).refine(**kw())
        assert ei2.value.code == "UNAVAILABLE" and "no healthy worker" in ei2.value.message
        with grpc.insecure_channel(srv.grpc_target) as ch:
            st = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""), timeout=2).status
        assert st == health_pb2.HealthCheckResponse.NOT_SERVING


def _start_subprocess_server(extra: list[str]) -> tuple[subprocess.Popen, dict, list[str]]:
    cmd = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--http-port", "0", "--grpc-port",
           "0", "--devices", "cpu", "--workers-per-device", "1", "--engine", STUB, "--heartbeat-interval-s", "0.2",
           "--log-format", "json", *extra]
    proc = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    lines: list[str] = []
    ports: dict = {}
    got = threading.Event()

    def pump():
        for line in proc.stderr:
            lines.append(line)
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if d.get("msg") == "serving":
                ports.update(http=d["http_port"], grpc=d["grpc_port"])
                got.set()

    threading.Thread(target=pump, daemon=True).start()
    if not got.wait(30):
        proc.kill()
        raise AssertionError("server did not start:\n" + "".join(lines))
    return proc, ports, lines


def test_sigterm_flips_readiness_drains_and_exits() -> None:
    proc, ports, lines = _start_subprocess_server(["--drain-timeout-s", "2.5", "--queue-size", "4"])
    url = f"http://127.0.0.1:{ports['http']}"
    try:
        assert wait_for(lambda: ready(url), 20)
        with ThreadPoolExecutor(2) as ex:
            finishing = ex.submit(lambda: RestClient(url).refine(**kw(fault_seed("sleep", 800))))
            assert wait_for(lambda: httpx.get(url + "/readyz").json()["busy_workers"] == 1, 5)
            stuck = ex.submit(lambda: GrpcClient(f"127.0.0.1:{ports['grpc']}").refine(**kw(fault_seed("hang", 20000))))
            assert wait_for(lambda: httpx.get(url + "/readyz").json()["queue_depth"] == 1, 5)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            assert wait_for(lambda: httpx.get(url + "/readyz").status_code == 503, 2), "readiness did not flip first"
            r = httpx.post(url + "/v1/refine", files={"rgb": ("r.png", rio.encode_rgb(FRAME[0]), "image/png")})
            with pytest.raises(RiceError) as new:
                RestClient(url).refine(**kw())
            assert new.value.status == 503 and new.value.type.endswith("/draining")
            assert r.status_code in (400, 503)
            done = finishing.result(10)
            assert done.labels is not None and not done.partial, "in-flight work must finish during the drain"
            with pytest.raises(RiceError) as late:
                stuck.result(10)
            assert late.value.code == "UNAVAILABLE" and late.value.type == "draining" and late.value.retry_after_s
        rc = proc.wait(15)
        elapsed = time.monotonic() - t0
        assert rc == 0, "".join(lines[-20:])
        assert elapsed < 2.5 + 6, f"exit took {elapsed:.1f} s"
        msgs = [json.loads(x).get("msg") for x in lines if x.startswith("{")]
        assert msgs.index("shutdown requested") < msgs.index("drained") < msgs.index("stopped")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
