"""``rice loadtest``: a bounded REST + gRPC load against a server on loopback, with a ledger.

```
rice loadtest --start --requests 200 --concurrency 8 --mix rest,grpc --objects 5-40 --json load.json
rice loadtest --url http://127.0.0.1:8080 --grpc 127.0.0.1:50051 --requests 500 --concurrency 16
rice loadtest --start --requests 200 --faults raise:0.05,oom:0.05,exit:0.02,hang:0.02,kill:0.03
rice loadtest --start --soak --requests 2000 --concurrency 2        # RSS every 100 requests, trend check
```

Every request carries a unique id (``X-Request-Id`` / ``request_id``); the
ledger records what each one got back: a result (``ok`` / ``partial``), or a
typed error (the problem ``type`` / ``rice-error-type`` slug: ``overloaded``,
``no-healthy-worker``, ``draining``, ``deadline-exceeded``, ``worker-failed``,
``engine-failed``, ``engine-out-of-memory``, ``invalid-request``). A request
with no answer (transport error, client timeout) is *lost*; an answer naming
another request's id is *mismatched*; a request the server counted twice (its
``rice_requests_total`` moved by more than was sent) is *duplicated*. Requests
with injected faults (``service.testing.fault_seed``; stub engine only) must get
the error their fault implies; ``kill`` requests have their worker SIGKILLed
mid-request by this command (loopback only, the worker's pid from ``/readyz``)
and must still succeed, on their second attempt. Refusals (``overloaded``,
``no-healthy-worker``, ``draining``) are clear answers but must carry a retry
hint. The run is bounded by ``--requests`` and ``--max-duration-s``, every
request by ``--timeout-s``.

``--soak`` samples the resident memory (``VmRSS`` in ``/proc/<pid>/status``)
of the API process and of every worker each ``--sample-every`` requests and
fits a line to the samples after the warm-up: memory that keeps growing
(slope and growth over tolerance) fails the run. With ``--start`` the API
process is this process (so its RSS includes the load generator); against a
separate server pass ``--api-pid`` or let it be read from ``/metrics``.
After a refusal a client thread waits out the retry hint (at most
``--refusal-pause-max-s``) before its next request, as a polite client would.
Exit code 0 when the ledger is clean (and the soak flat), 1 otherwise.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Optional

import numpy as np

OK = ("ok", "partial")
REFUSALS = ("overloaded", "no-healthy-worker", "draining")  # clear "come back later" answers, with a retry hint
# what a request with an injected fault must get (besides a refusal at the door)
EXPECTED = {
    None: {"ok", "partial"},
    "raise": {"engine-failed"},
    "oom": {"engine-out-of-memory"},
    "input": {"invalid-request"},
    "illegal": {"engine-failed"},  # a sticky CUDA error: answered, then its worker is replaced
    "exit": {"worker-failed"},
    "sleep": {"partial"},  # sleeps past its deadline: the best graph so far, flagged partial
    "hang": {"deadline-exceeded"},  # ignores its deadline: answered at the deadline, worker replaced
    "kill": {"ok"},  # its worker is SIGKILLed mid-request: retried on another worker
}
FAULT_MS = {"sleep": 5000, "hang": 4000, "kill": 800}
STUB_ENGINE = "service.testing:StubRefiner"
REAL_ENGINE = "rice_engine.refiner:Refiner"


# --------------------------------------------------------------------------- spec and ledger
@dataclass
class LoadSpec:
    requests: int = 200
    concurrency: int = 8
    mix: tuple[str, ...] = ("rest", "grpc")
    objects: tuple[int, int] = (5, 40)
    size: tuple[int, int] = (120, 160)  # H, W
    frames: int = 8  # distinct frames, encoded once
    faults: dict[str, float] = field(default_factory=dict)  # kind -> fraction of requests
    fault_deadline_ms: float = 300.0  # deadline of sleep / hang fault requests
    deadline_ms: Optional[float] = None  # deadline of the other requests (None: server default)
    sleep_ms: Optional[int] = None  # stub engine: plain requests work this long (fault_seed("sleep", ms))
    timeout_s: float = 60.0
    max_duration_s: float = 300.0
    seed: int = 0
    soak: bool = False
    sample_every: int = 100
    warmup_frac: float = 0.25
    rss_slope_tol_mib: float = 2.0  # per 1000 requests
    rss_growth_tol_mib: float = 4.0
    api_key: Optional[str] = None
    check_objects: Optional[bool] = None  # stub: the answer must keep the initial's object count (None: auto)
    stop_on: frozenset = frozenset()  # a client thread stops after an answer in one of these categories
    refusal_pause_max_s: float = 0.5  # after a refusal a client waits its retry hint, at most this long
    id_prefix: str = "lt"


@dataclass
class Outcome:
    rid: str
    api: str
    fault: Optional[str]
    category: str  # ok | partial | an error slug | transport
    status: str  # HTTP status or gRPC code
    latency_s: float
    t_sent: float  # seconds since the run started
    t_done: float
    answered_rid: Optional[str] = None
    queue_wait_s: Optional[float] = None
    attempts: Optional[float] = None
    retry_after_s: Optional[float] = None
    connect_refused: bool = False  # transport error before the request reached the server
    wrong_result: bool = False
    detail: str = ""


@dataclass
class Target:
    url: str
    grpc: str
    api_pid: Optional[int] = None  # for --soak; None: process_resident_memory_bytes from /metrics
    pool: Any = None  # the in-process WorkerPool (--start), for its counters


def percentiles(xs: list[float]) -> dict[str, Optional[float]]:
    """p50 / p90 / p99 / max / mean in milliseconds (None for no data)."""
    if not xs:
        return {"n": 0, "p50": None, "p90": None, "p99": None, "max": None, "mean": None}
    a = np.asarray(xs, dtype=np.float64) * 1000.0
    return {"n": len(xs), "p50": round(float(np.percentile(a, 50)), 2), "p90": round(float(np.percentile(a, 90)), 2),
            "p99": round(float(np.percentile(a, 99)), 2), "max": round(float(a.max()), 2),
            "mean": round(float(a.mean()), 2)}


def ledger(outcomes: list[Outcome], sent: list[str], server_counted: Optional[dict[str, float]] = None,
           sent_by_api: Optional[dict[str, int]] = None) -> dict[str, Any]:
    """Every sent id answered exactly once, with the id it was sent with and the category its fault implies."""
    by_id: dict[str, list[Outcome]] = {}
    for o in outcomes:
        by_id.setdefault(o.rid, []).append(o)
    answered = [o for o in outcomes if o.category != "transport"]
    lost = [o.rid for o in outcomes if o.category == "transport" and not o.connect_refused]
    refused_connect = [o.rid for o in outcomes if o.category == "transport" and o.connect_refused]
    missing = [r for r in sent if r not in by_id]
    dup_client = [r for r, v in by_id.items() if len(v) > 1]
    mismatched = [o.rid for o in answered if o.answered_rid is not None and o.answered_rid != o.rid]
    unexpected = [o for o in answered if o.category not in EXPECTED[o.fault] and o.category not in REFUSALS
                  and not _queued_out(o)]
    no_hint = [o.rid for o in answered if o.category in REFUSALS and not o.retry_after_s]
    wrong = [o.rid for o in answered if o.wrong_result]
    by_cat: dict[str, int] = {}
    by_fault: dict[str, dict[str, int]] = {}
    for o in outcomes:
        by_cat[o.category] = by_cat.get(o.category, 0) + 1
        f = by_fault.setdefault(o.fault or "none", {})
        f[o.category] = f.get(o.category, 0) + 1
    dup_server = {}
    if server_counted is not None and sent_by_api is not None:
        for api, n in sent_by_api.items():
            reached = n - sum(1 for o in outcomes if o.api == api and o.connect_refused)
            got = server_counted.get(api)
            if got is not None and got != reached:
                dup_server[api] = {"sent": reached, "server_counted": got}
    d = {
        "sent": len(sent), "answered": len(answered), "lost": len(lost) + len(missing),
        "refused_connect": len(refused_connect), "duplicated": len(dup_client) + sum(
            max(0, v["server_counted"] - v["sent"]) for v in dup_server.values()),
        "mismatched_id": len(mismatched), "unexpected": len(unexpected), "refusal_without_retry_hint": len(no_hint),
        "wrong_result": len(wrong), "by_category": dict(sorted(by_cat.items())),
        "by_fault": {k: dict(sorted(v.items())) for k, v in sorted(by_fault.items())},
        "server_count_mismatch": dup_server,
        "examples": {"lost": (lost + missing)[:5], "mismatched_id": mismatched[:5], "wrong_result": wrong[:5],
                     "unexpected": [f"{o.rid} fault={o.fault} got {o.category} ({o.status}): {o.detail[:120]}"
                                    for o in unexpected[:5]]},
    }
    d["clean"] = not (d["lost"] or d["duplicated"] or d["mismatched_id"] or d["unexpected"] or d["wrong_result"]
                      or d["refusal_without_retry_hint"] or dup_server)
    return d


def _queued_out(o: Outcome) -> bool:
    """A deadline that passed while the request waited for a worker: a clear answer whatever its fault."""
    return o.category == "deadline-exceeded" and "waiting for a worker" in o.detail


# --------------------------------------------------------------------------- memory
def proc_status_kib(pid: int, key: str = "VmRSS") -> Optional[int]:
    """``key`` (VmRSS, VmHWM, …) of /proc/<pid>/status in KiB; None if the process is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def memory_trend(points: list[tuple[int, float]], warmup_frac: float, slope_tol_mib: float,
                 growth_tol_mib: float) -> dict[str, Any]:
    """Least-squares slope (MiB per 1000 requests) over the samples after the warm-up, and the growth.

    ``points``: (requests done, RSS MiB). Growing = the slope is over ``slope_tol_mib`` *and* the last
    samples sit more than ``growth_tol_mib`` above the first ones after the warm-up (noise in one of the
    two alone does not fail a run).
    """
    pts = sorted(points)
    if len(pts) < 3:
        return {"samples": len(pts), "verdict": "too few samples", "growing": False}
    skip = min(len(pts) - 3, int(round(len(pts) * warmup_frac)))
    tail = pts[skip:]
    x = np.array([p[0] for p in tail], dtype=np.float64)
    y = np.array([p[1] for p in tail], dtype=np.float64)
    slope = float(np.polyfit(x, y, 1)[0]) * 1000.0 if np.ptp(x) > 0 else 0.0
    k = max(1, len(tail) // 4)
    growth = float(np.median(y[-k:]) - np.median(y[:k]))
    growing = slope > slope_tol_mib and growth > growth_tol_mib
    return {"samples": len(pts), "after_warmup": len(tail), "first_mib": round(pts[0][1], 1),
            "warm_mib": round(float(y[0]), 1), "last_mib": round(pts[-1][1], 1),
            "peak_mib": round(max(p[1] for p in pts), 1), "slope_mib_per_1k": round(slope, 3),
            "growth_mib": round(growth, 2), "slope_tol_mib_per_1k": slope_tol_mib,
            "growth_tol_mib": growth_tol_mib, "growing": growing, "verdict": "GROWING" if growing else "flat"}


# --------------------------------------------------------------------------- frames and requests
@dataclass
class _Frame:
    n_objects: int  # objects in the initial labels
    parts: dict[str, bytes]  # rgb, depth, initial: encoded once
    intr: tuple[float, float, float, float]
    proto: Any  # RefineRequest without id / seed / budget


def make_frames(spec: LoadSpec) -> list[_Frame]:
    """``spec.frames`` synthetic frames with object counts spread over ``spec.objects``, encoded once."""
    from rice_engine import image_io as rio

    from ..client import build_options, build_request, prepare_images
    from ..testing import synthetic_frame

    lo, hi = spec.objects
    counts = np.linspace(lo, hi, num=max(1, spec.frames)).round().astype(int)
    frames = []
    for i, n in enumerate(counts):
        rgb, depth, initial, intr = synthetic_frame(spec.size[0], spec.size[1], int(n), seed=spec.seed + i)
        parts = {"rgb": rio.encode_rgb(rgb), "depth": rio.encode_depth(depth, 0.001),
                 "initial": rio.encode_labels(initial)}
        proto = build_request(prepare_images(0.001, rgb=parts["rgb"], depth=parts["depth"], initial=parts["initial"]),
                              build_options(intrinsics=intr, depth_scale=0.001))
        frames.append(_Frame(int(len(np.unique(initial)) - (1 if (initial == 0).any() else 0)), parts, intr, proto))
    return frames


def fault_plan(spec: LoadSpec) -> list[Optional[str]]:
    """The fault of each request: exact counts (round(rate × N)) at seeded random positions."""
    plan: list[Optional[str]] = [None] * spec.requests
    rng = np.random.default_rng(spec.seed)
    free = list(rng.permutation(spec.requests))
    for kind, rate in sorted(spec.faults.items()):
        if kind not in EXPECTED or kind is None:
            raise ValueError(f"unknown fault {kind!r}; choose from {sorted(k for k in EXPECTED if k)}")
        for _ in range(int(round(rate * spec.requests))):
            if free:
                plan[int(free.pop())] = kind
    return plan


def _seed_and_deadline(spec: LoadSpec, i: int, fault: Optional[str]) -> tuple[int, Optional[float]]:
    from ..testing import fault_seed

    if fault is None:
        return (fault_seed("sleep", spec.sleep_ms) if spec.sleep_ms else i), spec.deadline_ms
    seed = fault_seed("sleep" if fault == "kill" else fault, FAULT_MS.get(fault, 0))
    return seed, spec.fault_deadline_ms if fault in ("sleep", "hang") else spec.deadline_ms


class _RestCaller:
    def __init__(self, url: str, api_key: Optional[str], timeout_s: float):
        import httpx

        self.httpx = httpx
        headers = {"X-API-Key": api_key} if api_key else {}
        self.http = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout_s)

    def close(self) -> None:
        self.http.close()

    def __call__(self, fr: _Frame, rid: str, seed: int, deadline_ms: Optional[float], o: Outcome) -> None:
        params: dict[str, Any] = {"request_id": rid, "seed": seed, "depth_scale": 0.001,
                                  "intrinsics": dict(zip(("fx", "fy", "cx", "cy"), fr.intr))}
        if deadline_ms is not None:
            params["budget"] = {"deadline_ms": deadline_ms}
        files = [(k, (f"{k}.png", v, "image/png")) for k, v in fr.parts.items()]
        files.append(("params", ("params.json", json.dumps(params).encode(), "application/json")))
        try:
            r = self.http.post("/v1/refine", files=files, headers={"X-Request-Id": rid, "Accept": "application/json"})
        except self.httpx.ConnectError as e:
            o.category, o.status, o.connect_refused, o.detail = "transport", "connect", True, repr(e)
            return
        except self.httpx.HTTPError as e:
            o.category, o.status, o.detail = "transport", type(e).__name__, repr(e)
            return
        o.status = str(r.status_code)
        try:
            d = r.json()
        except ValueError:
            o.category, o.detail = "transport", f"not JSON: {r.text[:200]!r}"
            return
        if r.status_code == 200:
            o.category = "partial" if d.get("partial") else "ok"
            o.answered_rid = d.get("request_id")
            o.queue_wait_s = d.get("timings", {}).get("queue_wait")
            o.attempts = d.get("timings", {}).get("attempts")
            o.wrong_result = d.get("num_objects") != fr.n_objects
        else:
            o.category = str(d.get("type", "")).rsplit("/", 1)[-1] or f"http-{r.status_code}"
            o.answered_rid = d.get("request_id") or r.headers.get("x-request-id")
            ra = r.headers.get("retry-after")
            o.retry_after_s = float(ra) if ra else d.get("retry_after_s")
            o.detail = str(d.get("detail", ""))


class _GrpcCaller:
    def __init__(self, target: str, api_key: Optional[str], timeout_s: float):
        import grpc

        from rice_client.proto import refiner_pb2_grpc as pb_grpc

        self.grpc = grpc
        self.channel = grpc.insecure_channel(target, options=[("grpc.max_receive_message_length", 256 << 20),
                                                              ("grpc.max_send_message_length", 256 << 20)])
        self.stub = pb_grpc.RefinerStub(self.channel)
        self.metadata = (("x-api-key", api_key),) if api_key else ()
        self.timeout_s = timeout_s

    def close(self) -> None:
        self.channel.close()

    def __call__(self, fr: _Frame, rid: str, seed: int, deadline_ms: Optional[float], o: Outcome) -> None:
        from rice_client.proto import refiner_pb2 as pb

        req = pb.RefineRequest()
        req.CopyFrom(fr.proto)
        req.request_id, req.seed = rid, seed
        if deadline_ms is not None:
            req.budget.deadline_ms = deadline_ms
        try:
            resp = self.stub.Refine(req, timeout=self.timeout_s, metadata=self.metadata)
        except self.grpc.RpcError as e:
            md = dict(e.trailing_metadata() or ())
            o.status, o.detail = e.code().name, e.details() or ""
            if "rice-error-type" in md:
                o.category = md["rice-error-type"]
                o.answered_rid = rid  # gRPC answers on the call itself
                ms = md.get("retry-after-ms")
                o.retry_after_s = int(ms) / 1000.0 if ms else None
            else:  # not answered by our handler: the channel could not deliver it
                o.category = "transport"
                o.connect_refused = e.code() == self.grpc.StatusCode.UNAVAILABLE and _not_connected(o.detail)
            return
        o.status = "OK"
        o.category = "partial" if resp.partial else "ok"
        o.answered_rid = resp.request_id
        o.queue_wait_s = resp.timings.get("queue_wait")
        o.attempts = resp.timings.get("attempts")
        o.wrong_result = resp.num_objects != fr.n_objects


def _not_connected(details: str) -> bool:
    d = details.lower()
    return any(s in d for s in ("failed to connect", "connection refused", "connect failed", "no connection",
                                "unavailable: ipv4", "dns resolution"))


# --------------------------------------------------------------------------- server-side numbers
def scrape(url: str, api_key: Optional[str] = None) -> dict[str, float]:
    """Request counts by API, restarts, stalls and API RSS from ``/metrics`` (empty dict if unreachable)."""
    import httpx
    from prometheus_client.parser import text_string_to_metric_families

    try:
        text = httpx.get(url.rstrip("/") + "/metrics", timeout=5,
                         headers={"X-API-Key": api_key} if api_key else {}).text
        fams = list(text_string_to_metric_families(text))
    except Exception:  # noqa: BLE001 - the server may be gone (SIGTERM runs)
        return {}
    out = {"rest": 0.0, "grpc": 0.0, "restarts": 0.0, "stalls": 0.0, "api_rss": 0.0, "retries": 0.0}
    for f in fams:
        for s in f.samples:
            if s.name == "rice_requests_total":
                if s.labels.get("api") == "rest" and s.labels.get("route") == "/v1/refine":
                    out["rest"] += s.value
                elif s.labels.get("api") == "grpc" and s.labels.get("route", "").endswith("/Refine"):
                    out["grpc"] += s.value
            elif s.name == "rice_worker_restarts_total":
                out["restarts"] += s.value
            elif s.name == "rice_worker_stalls_total":
                out["stalls"] += s.value
            elif s.name == "rice_retries_total":
                out["retries"] += s.value
            elif s.name == "process_resident_memory_bytes":
                out["api_rss"] = s.value
    return out


def readyz(url: str, api_key: Optional[str] = None) -> tuple[int, dict]:
    import httpx

    try:
        r = httpx.get(url.rstrip("/") + "/readyz", timeout=5, headers={"X-API-Key": api_key} if api_key else {})
        return r.status_code, r.json()
    except Exception:  # noqa: BLE001
        return 0, {}


def machine() -> dict[str, Any]:
    cpu = ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "")
    except OSError:
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "load_avg_1m_at_start": load}


# --------------------------------------------------------------------------- the run
def run_load(spec: LoadSpec, target: Target, on_outcome: Optional[Callable[[Outcome], None]] = None
             ) -> dict[str, Any]:
    """Send ``spec.requests`` requests from ``spec.concurrency`` threads; return the report (see module doc)."""
    frames = make_frames(spec)
    plan = fault_plan(spec)
    mix = [m for m in spec.mix]
    for m in mix:
        if m not in ("rest", "grpc"):
            raise ValueError(f"unknown API {m!r} in mix; use rest, grpc")
    before = scrape(target.url, spec.api_key)
    code, snap = readyz(target.url, spec.api_key)
    check_objects = spec.check_objects
    if check_objects is None:
        check_objects = snap.get("model_version", "").startswith("stub")
    t0 = time.monotonic()
    end_by = t0 + spec.max_duration_s
    counter = itertools.count()
    lock = threading.Lock()
    outcomes: list[Outcome] = []
    sent: list[str] = []
    sent_by_api = {m: 0 for m in mix}
    samples: list[dict[str, Any]] = []
    kills: dict[str, int] = {}  # request id -> pid killed under it
    kill_pending: set[str] = set()
    stop = threading.Event()
    run_id = f"{spec.id_prefix}{os.getpid():x}{int(time.time() * 1000) % 100000:05d}"

    def sample(done: int) -> None:
        st, sn = readyz(target.url, spec.api_key)
        api_kib = proc_status_kib(target.api_pid) if target.api_pid else None
        api_mib = api_kib / 1024.0 if api_kib else scrape(target.url, spec.api_key).get("api_rss", 0) / 2**20
        workers = {}
        for w in sn.get("workers", []):
            kib = proc_status_kib(w["pid"]) if w.get("pid") else None
            workers[str(w["slot"])] = round(kib / 1024.0, 2) if kib else round(w.get("rss_bytes", 0) / 2**20, 2)
        samples.append({"requests": done, "t_s": round(time.monotonic() - t0, 2), "api_mib": round(api_mib, 2),
                        "worker_mib": workers,
                        "worker_pids": {str(w["slot"]): w.get("pid") for w in sn.get("workers", [])}})

    if spec.soak:
        sample(0)

    def client(k: int) -> None:
        callers = {"rest": _RestCaller(target.url, spec.api_key, spec.timeout_s),
                   "grpc": _GrpcCaller(target.grpc, spec.api_key, spec.timeout_s)}
        try:
            while not stop.is_set():
                i = next(counter)
                if i >= spec.requests or time.monotonic() > end_by:
                    return
                api = mix[i % len(mix)]
                fr = frames[i % len(frames)]
                fault = plan[i]
                seed, deadline = _seed_and_deadline(spec, i, fault)
                rid = f"{run_id}-{i:06d}"
                with lock:
                    sent.append(rid)
                    sent_by_api[api] += 1
                    if fault == "kill":
                        kill_pending.add(rid)
                ts = time.monotonic()
                o = Outcome(rid=rid, api=api, fault=fault, category="transport", status="", latency_s=0.0,
                            t_sent=ts - t0, t_done=0.0)
                callers[api](fr, rid, seed, deadline, o)
                te = time.monotonic()
                o.latency_s, o.t_done = te - ts, te - t0
                if not check_objects:
                    o.wrong_result = False
                with lock:
                    outcomes.append(o)
                    done = len(outcomes)
                    kill_pending.discard(rid)
                if on_outcome is not None:
                    on_outcome(o)
                if spec.soak and done % spec.sample_every == 0:
                    sample(done)
                if o.category in spec.stop_on:
                    return
                if o.category in REFUSALS and spec.refusal_pause_max_s > 0:  # as a polite client would
                    stop.wait(min(o.retry_after_s or 0.1, spec.refusal_pause_max_s))
        finally:
            for c in callers.values():
                c.close()

    def killer() -> None:
        """SIGKILL, once, the worker refining each ``kill`` request."""
        while not stop.wait(0.05):
            with lock:
                todo = kill_pending - set(kills)
            if not todo:
                continue
            st, sn = readyz(target.url, spec.api_key)
            for w in sn.get("workers", []):
                rid = w.get("request_id")
                if rid in todo and w.get("state") == "busy" and w.get("pid"):
                    try:
                        os.kill(w["pid"], signal.SIGKILL)
                        kills[rid] = w["pid"]
                    except (ProcessLookupError, PermissionError):
                        pass

    threads = [threading.Thread(target=client, args=(k,), name=f"loadtest-{k}", daemon=True)
               for k in range(spec.concurrency)]
    kt = threading.Thread(target=killer, name="loadtest-killer", daemon=True) if "kill" in spec.faults else None
    for t in threads:
        t.start()
    if kt:
        kt.start()
    for t in threads:
        t.join(spec.max_duration_s + spec.timeout_s + 30)
    stop.set()
    wall = time.monotonic() - t0
    if kt:
        kt.join(10)
    # the pool must come back to full strength after the faults: every slot ready and idle (a hung worker
    # is busy until declared stalled)
    t_rec = time.monotonic()
    recovered = False
    while time.monotonic() - t_rec < 60:
        code, snap = readyz(target.url, spec.api_key)
        if code == 200 and snap.get("ready_workers") == snap.get("slots") and not snap.get("busy_workers"):
            recovered = True
            break
        if code == 0 and spec.stop_on:  # the server is gone (a SIGTERM run)
            break
        time.sleep(0.1)
    recovery_s = time.monotonic() - t_rec
    if spec.soak and (not samples or samples[-1]["requests"] != len(outcomes)):
        sample(len(outcomes))
    after = scrape(target.url, spec.api_key)
    server_counted = {m: after[m] - before.get(m, 0.0) for m in mix} if after and before else None
    led = ledger(outcomes, sent, server_counted, sent_by_api)
    if target.pool is not None:
        c = target.pool.counters
        led["pool"] = {"accepted": c["accepted"], "answered": c["answered"], "retried": c["retried"],
                       "cancelled": c["cancelled"]}
        if c["accepted"] != c["answered"]:
            led["clean"] = False
    succ = [o for o in outcomes if o.category in OK]
    report: dict[str, Any] = {
        "spec": {k: (sorted(v) if isinstance(v, frozenset) else v) for k, v in asdict(spec).items()
                 if k != "api_key"},
        "machine": machine(),
        "wall_s": round(wall, 3),
        "answers_per_s": round(len(outcomes) / wall, 2) if wall else None,
        "results_per_s": round(len(succ) / wall, 2) if wall else None,
        "latency_ms": percentiles([o.latency_s for o in succ]),
        "latency_ms_by_api": {m: percentiles([o.latency_s for o in succ if o.api == m]) for m in mix},
        "queue_wait_ms": percentiles([o.queue_wait_s for o in succ if o.queue_wait_s is not None]),
        "retried_results": sum(1 for o in succ if (o.attempts or 1) > 1),
        "ledger": led,
        "faults": {
            "injected": {k: sum(1 for f in plan[:len(sent)] if f == k) for k in sorted(spec.faults)},
            "as_expected": {k: sum(1 for o in outcomes if o.fault == k and o.category in EXPECTED[k])
                            for k in sorted(spec.faults)},
            "worker_kills": len(kills),
            "killed_then_ok_on_retry": sum(1 for o in outcomes if o.rid in kills and o.category in OK
                                           and (o.attempts or 1) >= 2),
            "worker_restarts": (after.get("restarts", 0) - before.get("restarts", 0)) if after and before else None,
            "worker_stalls": (after.get("stalls", 0) - before.get("stalls", 0)) if after and before else None,
            "retries": (after.get("retries", 0) - before.get("retries", 0)) if after and before else None,
            "full_strength_after": recovered,
            "recovery_s": round(recovery_s, 2),
        },
    }
    ok = led["clean"] and (recovered or bool(spec.stop_on))
    if spec.soak:
        api_pts = [(s["requests"], s["api_mib"]) for s in samples if s["api_mib"]]
        api_trend = memory_trend(api_pts, spec.warmup_frac, spec.rss_slope_tol_mib, spec.rss_growth_tol_mib)
        worker_trends = {}
        for slot in sorted({k for s in samples for k in s["worker_mib"]}):
            # a restarted worker starts a new series: judge the longest run of one pid
            runs: dict[Any, list[tuple[int, float]]] = {}
            for s in samples:
                if s["worker_mib"].get(slot):
                    runs.setdefault(s["worker_pids"].get(slot), []).append((s["requests"], s["worker_mib"][slot]))
            longest = max(runs.values(), key=len) if runs else []
            worker_trends[slot] = memory_trend(longest, spec.warmup_frac, spec.rss_slope_tol_mib,
                                               spec.rss_growth_tol_mib)
            worker_trends[slot]["pids"] = len(runs)
        report["soak"] = {"api_pid": target.api_pid or "from /metrics", "api": api_trend, "workers": worker_trends,
                          "samples": samples}
        ok = ok and not api_trend["growing"] and not any(t["growing"] for t in worker_trends.values())
    report["ok"] = bool(ok)
    report["_outcomes"] = outcomes  # for callers; not part of the JSON report
    return report


# --------------------------------------------------------------------------- CLI
def _range(s: str) -> tuple[int, int]:
    a, _, b = s.partition("-")
    lo, hi = int(a), int(b or a)
    if not 1 <= lo <= hi:
        raise argparse.ArgumentTypeError(f"expected LO-HI with 1 ≤ LO ≤ HI, got {s!r}")
    return lo, hi


def _size(s: str) -> tuple[int, int]:
    h, _, w = s.lower().partition("x")
    try:
        hw = int(h), int(w)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, got {s!r}") from None
    if min(hw) < 16:
        raise argparse.ArgumentTypeError("frames must be at least 16x16")
    return hw


def _faults(s: str) -> dict[str, float]:
    out = {}
    for item in filter(None, (x.strip() for x in s.split(","))):
        k, _, v = item.partition(":")
        if k not in EXPECTED or not k:
            raise argparse.ArgumentTypeError(f"unknown fault {k!r}; choose from "
                                              f"{', '.join(sorted(x for x in EXPECTED if x))}")
        out[k] = float(v or 0.05)
    return out


def register(subparsers) -> None:
    p = subparsers.add_parser("loadtest", help="bounded REST+gRPC load with a ledger (and --soak memory check)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--requests", type=int, default=200, help="requests to send (default 200)")
    p.add_argument("--concurrency", type=int, default=8, help="client threads (default 8)")
    p.add_argument("--mix", default="rest,grpc", help="APIs, round-robin (default rest,grpc)")
    p.add_argument("--objects", type=_range, default=(5, 40), help="objects per frame, LO-HI (default 5-40)")
    p.add_argument("--size", type=_size, default=(120, 160), help="frame HxW (default 120x160)")
    p.add_argument("--frames", type=int, default=8, help="distinct frames (default 8)")
    p.add_argument("--deadline-ms", type=float, default=None, help="deadline of each request (default: server's)")
    p.add_argument("--sleep-ms", type=int, default=None, help="stub engine: each plain request works this long")
    p.add_argument("--timeout-s", type=float, default=60.0, help="client timeout per request (default 60)")
    p.add_argument("--max-duration-s", type=float, default=300.0, help="stop sending after this (default 300)")
    p.add_argument("--faults", type=_faults, default={}, metavar="KIND:RATE,…",
                   help="stub engine only: inject raise, oom, input, illegal (a sticky CUDA error: its worker is "
                        "replaced), exit, sleep (past its deadline), hang, kill (its worker SIGKILLed mid-request)")
    p.add_argument("--refusal-pause-max-s", type=float, default=0.5,
                   help="after a 429/503 a client waits its retry hint, at most this long (default 0.5; 0: no wait)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--url", default="http://127.0.0.1:8080", help="REST base URL")
    p.add_argument("--grpc", default="127.0.0.1:50051", help="gRPC target")
    p.add_argument("--api-key", default=os.environ.get("RICE_API_KEY"), help="(env RICE_API_KEY)")
    p.add_argument("--start", action="store_true", help="start an in-process server on loopback for the run")
    p.add_argument("--engine", default="stub", help="with --start: stub | real | module:Class (default stub)")
    p.add_argument("--workers", type=int, default=2, help="with --start: worker processes per device (default 2)")
    p.add_argument("--devices", default="cpu", help="with --start: the server's devices: cpu (default), cuda:0, "
                                                    "cuda:0,cuda:1, auto")
    p.add_argument("--queue-size", type=int, default=16, help="with --start: queue size (default 16)")
    p.add_argument("--stub-work-ms", type=float, default=20.0, help="with --start and the stub: ms per frame")
    p.add_argument("--soak", action="store_true", help="sample API and worker RSS; fail if memory keeps growing")
    p.add_argument("--sample-every", type=int, default=100, help="--soak: requests between samples (default 100)")
    p.add_argument("--api-pid", type=int, default=None, help="--soak: pid of the API process (default: /metrics)")
    p.add_argument("--rss-slope-tol-mib", type=float, default=2.0, help="--soak: MiB per 1000 requests allowed "
                                                                          "after the warm-up (default 2)")
    p.add_argument("--rss-growth-tol-mib", type=float, default=4.0, help="--soak: MiB growth allowed after the "
                                                                           "warm-up (default 4)")
    p.add_argument("--json", default=None, help="write the report here")
    p.set_defaults(func=main)


def start_server(engine: str, workers: int, queue_size: int, stub_work_ms: float, faults: bool,
                 devices: str = "cpu"):
    """An in-process ThreadedServer on loopback (ephemeral ports), ready."""
    from ..config import Settings
    from ..logs import setup_logging
    from ..server import ThreadedServer

    spec = {"stub": STUB_ENGINE, "real": REAL_ENGINE}.get(engine, engine)
    kw: dict[str, Any] = dict(host="127.0.0.1", http_port=0, grpc_port=0, devices=devices, workers_per_device=workers,
                              engine=spec, queue_size=queue_size, log_level="warning")
    if spec == STUB_ENGINE:
        kw["weights"] = f"work_ms={stub_work_ms:g}"
    if faults:  # notice hung and frozen workers quickly
        kw.update(heartbeat_interval_s=0.25, stall_timeout_s=2.0, restart_backoff_s=0.2)
    setup_logging("warning", "json")
    return ThreadedServer(Settings(**kw)).start(wait_ready_s=600)


def main(args: argparse.Namespace) -> int:
    spec = LoadSpec(requests=args.requests, concurrency=args.concurrency,
                    mix=tuple(m.strip() for m in args.mix.split(",") if m.strip()), objects=args.objects,
                    size=args.size, frames=args.frames, faults=args.faults, deadline_ms=args.deadline_ms,
                    sleep_ms=args.sleep_ms, refusal_pause_max_s=args.refusal_pause_max_s,
                    timeout_s=args.timeout_s, max_duration_s=args.max_duration_s,
                    seed=args.seed, soak=args.soak, sample_every=args.sample_every,
                    rss_slope_tol_mib=args.rss_slope_tol_mib, rss_growth_tol_mib=args.rss_growth_tol_mib,
                    api_key=args.api_key)
    srv = None
    if args.start:
        srv = start_server(args.engine, args.workers, args.queue_size, args.stub_work_ms,
                           bool(args.faults), args.devices)
        target = Target(srv.http_url, srv.grpc_target, api_pid=os.getpid(), pool=srv.server.pool)
        engine_devices = sorted({str(w.get("engine_device")) for w in srv.server.pool.snapshot()["workers"]})
    else:
        target = Target(args.url, args.grpc, api_pid=args.api_pid)
    try:
        report = run_load(spec, target)
    finally:
        if srv is not None:
            srv.stop()
    report.pop("_outcomes", None)
    report["command"] = "rice loadtest " + " ".join(sys.argv[2:] if sys.argv[1:2] == ["loadtest"] else sys.argv[1:])
    if args.start:
        report["server"] = {"started": "in-process", "engine": args.engine, "workers": args.workers,
                            "devices": args.devices, "engine_devices": engine_devices,
                            "queue_size": args.queue_size, "stub_work_ms": args.stub_work_ms}
    print(format_report(report))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2, default=str)
            f.write("\n")
    return 0 if report["ok"] else 1


def format_report(r: dict[str, Any]) -> str:
    led, lat, qw, fl = r["ledger"], r["latency_ms"], r["queue_wait_ms"], r["faults"]
    lines = [
        f"requests sent {led['sent']}, answered {led['answered']}, lost {led['lost']}, duplicated {led['duplicated']}, "
        f"mismatched ids {led['mismatched_id']}, unexpected {led['unexpected']}, wrong results {led['wrong_result']}"
        + (f", refused at connect {led['refused_connect']}" if led["refused_connect"] else ""),
        f"answers by kind: {json.dumps(led['by_category'])}",
        f"wall {r['wall_s']} s: {r['answers_per_s']} answers/s, {r['results_per_s']} results/s",
        f"latency of results (ms): p50 {lat['p50']}  p90 {lat['p90']}  p99 {lat['p99']}  max {lat['max']}",
        f"queue wait (ms): p50 {qw['p50']}  p99 {qw['p99']}  max {qw['max']}",
    ]
    if fl["injected"] or fl["worker_kills"]:
        lines.append(f"faults injected {json.dumps(fl['injected'])}, as expected {json.dumps(fl['as_expected'])}, "
                     f"worker kills {fl['worker_kills']} (then ok on retry {fl['killed_then_ok_on_retry']}), "
                     f"restarts {fl['worker_restarts']}, stalls {fl['worker_stalls']}, retries {fl['retries']}; "
                     f"full strength after: "
                     f"{fl['full_strength_after']} ({fl['recovery_s']} s)")
    if "soak" in r:
        s = r["soak"]
        lines.append(f"API RSS: {_trend_line(s['api'])}")
        for slot, t in s["workers"].items():
            lines.append(f"worker {slot} RSS: {_trend_line(t)}")
    if any(led["examples"].values()):
        lines.append(f"examples: {json.dumps(led['examples'])}")
    lines.append("OK" if r["ok"] else "FAILED")
    return "\n".join(lines)


def _trend_line(t: dict[str, Any]) -> str:
    if "slope_mib_per_1k" not in t:
        return t.get("verdict", "")
    return (f"{t['first_mib']} → {t['last_mib']} MiB (peak {t['peak_mib']}), after warm-up slope "
            f"{t['slope_mib_per_1k']} MiB/1000 req, growth {t['growth_mib']} MiB: {t['verdict']}")
