"""Reliability under load: the ledger (every request answered exactly once) across load, faults and SIGTERM;
restart back-off; a stalled worker turns readiness red and the pool recovers; bounded memory (soak);
access-control details (probes behind the key, constant-time comparison, no secrets in logs, max connection age).

Complements tests/test_service_faults.py and tests/test_pool.py, which test each fault on its own.
Everything runs the stub engine (service.testing.StubRefiner) on loopback.
"""

from __future__ import annotations

import hmac
import json
import logging
import os
import signal
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.client import GrpcClient, RestClient, RiceError
from service.config import Settings
from service.tools.loadtest import LoadSpec, Outcome, Target, memory_trend, run_load
from service.server import ThreadedServer
from service.testing import fault_seed, synthetic_frame
from helpers import ServeProcess, metric, wait_for

REPO = Path(__file__).resolve().parents[1]
STUB = "service.testing:StubRefiner"


def settings(**kw) -> Settings:
    d = dict(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=2, engine=STUB,
             queue_size=2, heartbeat_interval_s=0.2, stall_timeout_s=1.5, restart_backoff_s=0.2, log_level="warning")
    d.update(kw)
    return Settings(**d)






def snapshot(url: str) -> dict:
    return httpx.get(url + "/readyz", timeout=5).json()


# --------------------------------------------------------------------------- load + faults (in-process server)
@pytest.fixture(scope="module")
def pool_server():
    srv = ThreadedServer(settings(weights="work_ms=5")).start(wait_ready_s=60)
    yield srv
    srv.stop()


def test_mixed_load_every_request_answered_once(pool_server) -> None:
    """REST + gRPC, frames of 5–40 objects, more clients than queue: results or 429/RESOURCE_EXHAUSTED, none lost."""
    spec = LoadSpec(requests=120, concurrency=6, objects=(5, 40), size=(96, 128), frames=6, timeout_s=30,
                    max_duration_s=60, id_prefix="mix")
    rep = run_load(spec, Target(pool_server.http_url, pool_server.grpc_target, pool=pool_server.server.pool))
    led = rep["ledger"]
    assert led["clean"], json.dumps(led, indent=1)
    assert led["sent"] == led["answered"] == 120 and led["lost"] == led["duplicated"] == 0
    assert set(led["by_category"]) <= {"ok", "overloaded"}, led["by_category"]
    assert led["by_category"].get("ok", 0) >= 60
    assert led["by_category"].get("overloaded", 0) >= 1, "6 clients on 2 workers + queue 2 never overloaded"
    assert not led["server_count_mismatch"]  # the server counted exactly the requests sent, per API
    assert led["pool"]["accepted"] == led["pool"]["answered"]
    assert rep["latency_ms_by_api"]["rest"]["n"] > 0 and rep["latency_ms_by_api"]["grpc"]["n"] > 0
    assert rep["latency_ms"]["p50"] <= rep["latency_ms"]["p99"] and rep["queue_wait_ms"]["n"] > 0
    assert rep["faults"]["full_strength_after"]


def test_faults_under_load_lose_nothing(pool_server) -> None:
    """Raise, OOM, bad input, worker exit, deadline, hang and SIGKILL mid-request, all inside one load."""
    url = pool_server.http_url
    pool = pool_server.server.pool
    pids = set(pool.worker_pids().values())
    faults = {"raise": 0.05, "oom": 0.05, "input": 0.05, "exit": 0.025, "sleep": 0.05, "hang": 0.025, "kill": 0.05}
    spec = LoadSpec(requests=80, concurrency=3, objects=(5, 20), size=(64, 96), frames=4, faults=faults,
                    timeout_s=30, max_duration_s=90, id_prefix="flt", seed=3)
    rep = run_load(spec, Target(url, pool_server.grpc_target, pool=pool))
    led, fl = rep["ledger"], rep["faults"]
    assert led["clean"], json.dumps(led, indent=1)
    assert led["sent"] == led["answered"] == 80 and led["lost"] == 0 and led["duplicated"] == 0
    assert led["pool"]["accepted"] == led["pool"]["answered"]
    for kind, n in fl["injected"].items():
        assert n >= 2, (kind, n)
        assert fl["as_expected"][kind] >= 1, f"no {kind} request got its expected answer: {led['by_fault']}"
    assert fl["worker_kills"] >= 1 and fl["killed_then_ok_on_retry"] == fl["worker_kills"]
    # every exit fault kills two workers, every hang is a stall, every kill a death: all replaced
    assert fl["worker_restarts"] >= fl["worker_kills"] + 2 * fl["as_expected"]["exit"] + fl["worker_stalls"]
    ran_hangs = [o for o in rep["_outcomes"] if o.fault == "hang" and o.category == "deadline-exceeded"
                 and "waiting for a worker" not in o.detail]
    assert fl["worker_stalls"] >= len(ran_hangs) and fl["full_strength_after"]
    assert pool.ready_count == pool.size and not (set(pool.worker_pids().values()) & pids)


def test_worker_death_after_the_deadline_is_a_deadline_error(pool_server) -> None:
    """A worker that dies after its request's deadline passed: no retry, DeadlineExceeded (not 'the retry died')."""
    pool = pool_server.server.pool
    assert wait_for(lambda: pool.ready_count == pool.size and pool.busy_count == 0, 15)
    rgb, depth, initial, intr = synthetic_frame(48, 64, 3)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("service.runtime.pool.DEADLINE_GRACE_S", 5.0)  # hold the answer open past the deadline
        result = {}

        def call():
            try:
                RestClient(pool_server.http_url).refine(rgb, initial, depth, intrinsics=intr,
                                                        seed=fault_seed("hang", 4000), deadline_ms=200)
            except RiceError as e:
                result["err"] = e

        t = threading.Thread(target=call)
        t.start()
        assert wait_for(lambda: pool.busy_count == 1, 5)
        time.sleep(0.4)  # past the 200 ms deadline, inside the (patched) grace
        w = next(w for w in pool._workers.values() if w.job is not None)
        retries = pool.counters["retried"]
        os.kill(w.pid, signal.SIGKILL)
        t.join(10)
    err = result["err"]
    assert err.status == 504 and err.type.endswith("/deadline-exceeded"), err
    assert "no time left to retry" in err.message
    assert pool.counters["retried"] == retries
    assert wait_for(lambda: pool.ready_count == pool.size, 15)


# --------------------------------------------------------------------------- one worker: stall readiness, back-off
@pytest.fixture(scope="module")
def one_worker():
    srv = ThreadedServer(settings(workers_per_device=1, restart_backoff_s=0.5, queue_size=4)).start(wait_ready_s=60)
    yield srv
    srv.stop()


def test_hung_worker_turns_readiness_red_then_recovers(one_worker) -> None:
    """A hang past the deadline: the client gets 504 at once; the stalled worker makes /readyz and gRPC health
    NOT ready (the anchors' most reported failure is a green health check over a stalled worker), is killed,
    replaced, and readiness comes back."""
    url = one_worker.http_url
    assert wait_for(lambda: httpx.get(url + "/readyz").status_code == 200, 15)
    stalls = metric(url, "rice_worker_stalls_total", reason="deadline")
    restarts = metric(url, "rice_worker_restarts_total", reason="stall_deadline")
    rgb, depth, initial, intr = synthetic_frame(48, 64, 3)
    t0 = time.monotonic()
    with pytest.raises(RiceError) as ei:
        GrpcClient(one_worker.grpc_target).refine(rgb, initial, depth, intrinsics=intr,
                                                  seed=fault_seed("hang", 6000), deadline_ms=200)
    assert ei.value.code == "DEADLINE_EXCEEDED" and time.monotonic() - t0 < 2.0
    seen_red = {"http": False, "grpc": False}
    with grpc.insecure_channel(one_worker.grpc_target) as ch:
        health = health_pb2_grpc.HealthStub(ch)

        def red() -> bool:
            if httpx.get(url + "/readyz").status_code == 503:
                seen_red["http"] = True
                st = health.Check(health_pb2.HealthCheckRequest(service="rice.v1.Refiner"), timeout=2).status
                seen_red["grpc"] |= st == health_pb2.HealthCheckResponse.NOT_SERVING
            return seen_red["http"] and seen_red["grpc"]

        assert wait_for(red, 8, 0.02), f"readiness stayed green over a stalled worker: {seen_red}"
    assert wait_for(lambda: httpx.get(url + "/readyz").status_code == 200, 15), "did not recover"
    assert metric(url, "rice_worker_stalls_total", reason="deadline") == stalls + 1
    assert metric(url, "rice_worker_restarts_total", reason="stall_deadline") == restarts + 1
    out = RestClient(url).refine(rgb, initial, depth, intrinsics=intr, seed=1)
    assert out.num_objects == len(np.unique(initial)) - 1


def _restarting_for(url: str, pid: int) -> float:
    """SIGKILL ``pid`` (the only worker) and measure how long its slot stays 'restarting' (the back-off)."""
    os.kill(pid, signal.SIGKILL)
    assert wait_for(lambda: snapshot(url)["workers"][0]["pid"] != pid or
                    snapshot(url)["workers"][0]["state"] == "restarting", 10, 0.005)
    t = time.monotonic()
    assert wait_for(lambda: snapshot(url)["workers"][0]["state"] != "restarting", 15, 0.005)
    held = time.monotonic() - t
    assert wait_for(lambda: snapshot(url)["ready"], 20)
    return held


def test_restart_backoff_doubles_resets_and_is_counted(one_worker) -> None:
    url = one_worker.http_url
    assert wait_for(lambda: snapshot(url)["ready"], 15)
    rgb, depth, initial, intr = synthetic_frame(48, 64, 3)
    RestClient(url).refine(rgb, initial, depth, intrinsics=intr)  # a success resets the back-off
    before_metric = metric(url, "rice_worker_restarts_total", reason="exit")
    before_slot = snapshot(url)["workers"][0]["restarts"]
    # the delays the pool plans, from its own "worker restart planned" records: exact on any machine
    planned: list[float] = []
    pool_log = logging.getLogger("rice.pool")
    handler = logging.Handler()
    handler.emit = lambda r: planned.append(r.delay_s) if r.getMessage() == "worker restart planned" else None
    old_level = pool_log.level
    pool_log.addHandler(handler)
    pool_log.setLevel(logging.INFO)
    try:
        held = [_restarting_for(url, snapshot(url)["workers"][0]["pid"]) for _ in range(3)]
        print("\nrestart back-off (s):", [round(h, 2) for h in held], "planned", planned)
        # consecutive failures: at once, then restart_backoff_s × 2, × 4
        assert planned == [0.0, 1.0, 2.0], planned
        # ... and the slot really waits them out. The clock starts when the test sees the death, up to a
        # few /readyz polls after the pool did (0.77 s and 0.75 s seen for the 1.0 s on loaded 2-core machines),
        # so the wall-clock bounds leave 0.5 s below and more above each delay: a machine 3–5× slower
        # than an idle one polls slower, and the exact delays are checked above.
        assert held[0] < 0.75, held
        assert 0.5 <= held[1] < 3.0, held
        assert 1.5 <= held[2] < 5.0 and held[2] > held[1] + 0.3, held
        assert metric(url, "rice_worker_restarts_total", reason="exit") == before_metric + 3
        assert snapshot(url)["workers"][0]["restarts"] == before_slot + 3
        RestClient(url).refine(rgb, initial, depth, intrinsics=intr)
        again = _restarting_for(url, snapshot(url)["workers"][0]["pid"])
        assert planned[3:] == [0.0] and again < 0.75, ("a success did not reset the back-off", planned, again)
    finally:
        pool_log.removeHandler(handler)
        pool_log.setLevel(old_level)


# --------------------------------------------------------------------------- a `rice serve` process: soak, SIGTERM
@pytest.fixture(scope="module")
def served():
    s = ServeProcess(["--workers-per-device", "2", "--queue-size", "8", "--drain-timeout-s", "3"])
    yield s
    s.close()


def test_soak_memory_stays_flat(served) -> None:
    """300 requests (the full soak is `rice loadtest --soak --requests 2000`): API and worker RSS every 25."""
    spec = LoadSpec(requests=300, concurrency=2, size=(64, 80), objects=(5, 10), frames=4, soak=True,
                    sample_every=25, id_prefix="soak", timeout_s=30, max_duration_s=90)
    rep = run_load(spec, Target(served.url, served.grpc, api_pid=served.proc.pid))
    assert rep["ledger"]["clean"] and rep["ledger"]["answered"] == 300, rep["ledger"]
    soak = rep["soak"]
    assert len(soak["samples"]) == 13
    api = soak["api"]
    assert api["samples"] == 13 and api["first_mib"] > 20, api  # really the server's RSS (a Python + FastAPI)
    assert not api["growing"], api
    for slot, t in soak["workers"].items():
        assert t["pids"] == 1 and not t["growing"], (slot, t)
    assert rep["ok"]


def test_memory_trend_tells_a_leak_from_noise() -> None:
    rng = np.random.default_rng(0)
    x = np.arange(0, 2001, 100)
    noisy = [(int(i), 140 + 5 * (i < 100) + float(rng.normal(0, 0.4))) for i in x]
    leak = [(int(i), 140 + 0.01 * i + float(rng.normal(0, 0.4))) for i in x]  # 10 KiB per request
    small = [(int(i), 140 + 0.003 * i) for i in x[:4]]  # 3 KiB / request, few samples after warm-up
    assert not memory_trend(noisy, 0.25, 2.0, 4.0)["growing"]
    t = memory_trend(leak, 0.25, 2.0, 4.0)
    assert t["growing"] and 8 < t["slope_mib_per_1k"] < 12
    assert memory_trend(small, 0.25, 2.0, 4.0)["growing"] is False  # under the growth tolerance


def test_sigterm_under_load_drains_and_loses_nothing(served) -> None:
    """SIGTERM in the middle of a REST + gRPC load: readiness flips first; requests in flight finish; new ones
    get 503 / UNAVAILABLE 'draining' with a retry hint (or, once the ports close, cannot connect); the process
    exits within the grace period; the server's own log shows no request answered twice or answered to no one."""
    proc = served.proc
    sigterm_at: dict[str, float] = {}
    flips: list[tuple[float, int]] = []
    answers = [0]

    def on_outcome(o: Outcome) -> None:
        answers[0] += 1
        if answers[0] == 24 and not sigterm_at:
            sigterm_at["t"] = time.monotonic()
            proc.send_signal(signal.SIGTERM)

    probes: dict = {}
    rgb, depth, initial, intr = synthetic_frame(48, 64, 3)

    def probe() -> None:
        """One REST and one gRPC request while the drain runs: refused, with a retry hint."""
        try:
            RestClient(served.url).refine(rgb, initial, depth, intrinsics=intr, request_id="probe-rest")
        except RiceError as e:
            probes["rest"] = (e.status, e.type.rsplit("/", 1)[-1])
            probes["retry"] = bool(e.retry_after_s)
        try:
            GrpcClient(served.grpc).refine(rgb, initial, depth, intrinsics=intr, request_id="probe-grpc")
        except RiceError as e:
            probes["grpc"] = (e.code, e.type)
            probes["retry"] = probes.get("retry") and bool(e.retry_after_s)

    def watch_ready():
        while "t" not in sigterm_at and proc.poll() is None:
            time.sleep(0.005)
        while proc.poll() is None:
            try:
                flips.append((time.monotonic(), httpx.get(served.url + "/readyz", timeout=1).status_code))
            except httpx.HTTPError:
                return
            if len(flips) == 1 and flips[0][1] == 503:
                probe()
            time.sleep(0.01)

    watcher = threading.Thread(target=watch_ready)
    watcher.start()
    spec = LoadSpec(requests=400, concurrency=6, size=(64, 80), objects=(5, 15), frames=4, sleep_ms=150,
                    id_prefix="term", timeout_s=20, max_duration_s=30, stop_on=frozenset({"draining", "transport"}))
    t_run = time.monotonic()
    rep = run_load(spec, Target(served.url, served.grpc), on_outcome=on_outcome)
    rc = proc.wait(20)
    exit_s = time.monotonic() - sigterm_at["t"]
    watcher.join(5)
    assert rc == 0, "".join(served.lines[-20:])
    assert exit_s < 3 + 6 < 30, f"exit took {exit_s:.1f} s (drain_timeout 3 s; Kubernetes' default grace 30 s)"
    # readiness: the first probe after SIGTERM is already red, and it never turns green again
    assert flips and flips[0][1] == 503 and all(code == 503 for _, code in flips), flips[:5]

    t_sig = sigterm_at["t"] - t_run
    led = rep["ledger"]
    logged = [d for d in served.logged() if d.get("msg") in ("http request", "grpc request")
              and str(d.get("request_id", "")).startswith("term")]
    server_ids = [d["request_id"] for d in logged]
    assert len(server_ids) == len(set(server_ids)), "the server answered some request twice"
    by_id = {o.rid: o for o in rep_outcomes(rep)}
    transport = [o for o in by_id.values() if o.category == "transport"]
    lost = [o.rid for o in transport if o.rid in set(server_ids)]
    assert not lost, f"answered by the server but never reached the client: {lost}"
    for d in logged:  # what the server logged is what the client got
        o = by_id[d["request_id"]]
        assert str(d["status"]) == o.status, (d, o)
    print("\nSIGTERM under load:", json.dumps({"by_category": led["by_category"], "exit_s": round(exit_s, 2),
                                               "server_logged": len(server_ids), "probes": probes}))
    cats = {o.category for o in by_id.values()}
    assert cats <= {"ok", "overloaded", "draining", "transport"}, cats
    assert led["refusal_without_retry_hint"] == 0
    finished_in_drain = [o for o in by_id.values() if o.category == "ok" and o.t_sent < t_sig < o.t_done]
    assert finished_in_drain, "no request in flight at SIGTERM finished during the drain"
    # sent once the server has had a moment to handle the signal (it flips within milliseconds; how
    # long after SIGTERM the load generator next sends depends on when in-flight requests finish)
    late = [o for o in by_id.values() if o.t_sent > t_sig + 0.03]
    assert late and all(o.category in ("draining", "transport") for o in late), {o.category for o in late}
    assert probes.get("rest") == (503, "draining") and probes.get("grpc") == ("UNAVAILABLE", "draining"), probes
    assert probes.get("retry")
    msgs = [d.get("msg") for d in served.logged()]
    assert msgs.index("shutdown requested") < msgs.index("drained") < msgs.index("stopped")


def rep_outcomes(rep: dict) -> list[Outcome]:
    return rep["_outcomes"]


# --------------------------------------------------------------------------- access control
KEY = "k3y-for-reliability-tests"


@pytest.fixture(scope="module")
def locked(request):
    s = settings(workers_per_device=1, api_key=KEY, public_probes=False, grpc_max_connection_age_s=1.0,
                 grpc_max_connection_age_grace_s=0.5, log_level="debug")
    srv = ThreadedServer(s).start(wait_ready_s=60)
    yield srv
    srv.stop()


def test_probes_need_the_key_when_not_public(locked) -> None:
    url = locked.http_url
    for path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):
        assert httpx.get(url + path).status_code == 401, path
        assert httpx.get(url + path, headers={"X-API-Key": KEY}).status_code == 200, path
    with grpc.insecure_channel(locked.grpc_target) as ch:
        health = health_pb2_grpc.HealthStub(ch)
        with pytest.raises(grpc.RpcError) as ei:
            health.Check(health_pb2.HealthCheckRequest(), timeout=5)
        assert ei.value.code() == grpc.StatusCode.UNAUTHENTICATED
        st = health.Check(health_pb2.HealthCheckRequest(), timeout=5, metadata=(("x-api-key", KEY),)).status
        assert st == health_pb2.HealthCheckResponse.SERVING


def test_keys_are_compared_in_constant_time_and_never_logged(locked, monkeypatch, caplog) -> None:
    calls: list[tuple[bytes, bytes]] = []
    real = hmac.compare_digest

    def spy(a, b):
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(hmac, "compare_digest", spy)
    caplog.set_level(logging.DEBUG, logger="rice")
    wrong = "wrong-" + KEY[::-1]
    rgb, depth, initial, intr = synthetic_frame(48, 64, 2)
    with pytest.raises(RiceError):
        RestClient(locked.http_url, api_key=wrong).refine(rgb, initial, depth, intrinsics=intr)
    with pytest.raises(RiceError) as ei:
        GrpcClient(locked.grpc_target, api_key=wrong).refine(rgb, initial, depth, intrinsics=intr)
    assert ei.value.code == "UNAUTHENTICATED"
    assert RestClient(locked.http_url, api_key=KEY).refine(rgb, initial, depth, intrinsics=intr).labels is not None
    assert GrpcClient(locked.grpc_target, api_key=KEY).refine(rgb, initial, depth, intrinsics=intr).labels is not None
    assert (wrong.encode(), KEY.encode()) in calls and (KEY.encode(), KEY.encode()) in calls
    assert len(calls) >= 4, "a key check did not go through hmac.compare_digest"
    # the decision is compare_digest's: a spy that says no refuses the right key
    monkeypatch.setattr(hmac, "compare_digest", lambda a, b: False)
    assert httpx.get(locked.http_url + "/v1/models", headers={"X-API-Key": KEY}).status_code == 401
    monkeypatch.setattr(hmac, "compare_digest", real)
    text = caplog.text + "".join(str(r.__dict__) for r in caplog.records)
    assert "http request" in caplog.text  # the logs were captured
    assert KEY not in text and wrong not in text and KEY[::-1] not in text


def test_grpc_max_connection_age_recycles_connections(locked) -> None:
    """With grpc_max_connection_age_s=1 the server sends GOAWAY: the client reconnects (so an L4 balancer can
    move it), and calls keep working across the reconnect."""
    states: list[grpc.ChannelConnectivity] = []
    ch = grpc.insecure_channel(locked.grpc_target)
    ch.subscribe(states.append, try_to_connect=True)
    try:
        health = health_pb2_grpc.HealthStub(ch)
        md = (("x-api-key", KEY),)
        assert health.Check(health_pb2.HealthCheckRequest(), timeout=5, metadata=md).status == \
            health_pb2.HealthCheckResponse.SERVING
        assert wait_for(lambda: grpc.ChannelConnectivity.READY in states, 5)
        first = states.index(grpc.ChannelConnectivity.READY)
        assert wait_for(lambda: any(s != grpc.ChannelConnectivity.READY for s in states[first + 1:]), 5), states
        assert health.Check(health_pb2.HealthCheckRequest(), timeout=5, metadata=md).status == \
            health_pb2.HealthCheckResponse.SERVING
    finally:
        ch.unsubscribe(states.append)
        ch.close()
