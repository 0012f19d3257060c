"""The worker process: loads the engine once, then refines one job at a time.

Threads inside a worker:
- main: load the engine, then take typed jobs (:mod:`service.runtime.jobs`) and run each: ``job.run(engine)``
  is ``engine.refine`` for a :class:`RefineJob`, ``engine.assess`` for a :class:`ScoreJob`;
- reader: receive messages from the API process (jobs, cancels, stop); an
  end-of-file (the API process is gone) ends the worker;
- heartbeat: every ``heartbeat_interval_s`` report liveness, the job in hand
  and the resident memory, so the pool notices a frozen process.

Messages to the API process: ``("hb", info)``, ``("ready", info)``,
``("load_failed", info)``, ``("result", job_id, info)``,
``("error", job_id, info)`` with ``info["kind"]`` in input | oom | engine | fatal.

Start-up, in this order: import the engine's module, bind the process to its device
(``factory.bind_device(device)`` when the engine has one: the real engine calls
``torch.cuda.set_device``, so every implicit-device call of this worker lands on its own GPU),
``factory.load``, then one real inference (``engine.warm_up()`` when the engine has one: the
cuDNN / cuBLAS set-up is paid here, not by the first request), and only then ``ready``.

After an out-of-memory error the failed request's frames (and the tensors they hold) are
released first and only then is the accelerator's cache emptied (``engine.release_memory()``).
A *fatal* error is a sticky CUDA error (illegal memory access, device-side assert, ...): the
CUDA context is unusable from then on, so the worker answers the request and exits, and the
pool replaces it instead of keeping a worker that fails every later request.
A CPU worker with more than one torch thread watches its own requests (:class:`ThreadGovernor`)
and drops to one thread while another process keeps its cores busy.

This module must stay light: no FastAPI or gRPC imports (nor torch: the engine brings it).
"""

from __future__ import annotations

import gc
import importlib
import inspect
import logging
import os
import queue
import resource
import signal
import threading
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any, Callable, Optional

from .jobs import Job, recv_msg, send_msg

log = logging.getLogger("rice.worker")


FATAL_EXIT_CODE = 4  # a worker that hit a sticky accelerator error exits with this

# Messages of CUDA errors after which the process's CUDA context is corrupt ("sticky": every
# later call fails too). Out of memory is not one of them: it is recoverable.
STICKY_CUDA_ERRORS = ("illegal memory access", "device-side assert", "unspecified launch failure",
                      "illegal instruction", "misaligned address", "uncorrectable ecc error",
                      "an illegal instruction", "hardware stack error", "cuda error: unknown error",
                      "launch timed out", "cudaerrorillegaladdress", "cudaerrorassert")


def engine_factory(spec: str) -> Any:
    """``module:attr`` → the attribute (a class with ``load``)."""
    mod_name, _, attr = spec.partition(":")
    return getattr(importlib.import_module(mod_name), attr)


def load_engine(spec: str, weights: Optional[str], device: str) -> Any:
    """``module:attr`` → ``attr.load(weights=..., device=...)``, after ``attr.bind_device(device)``
    if the engine has one."""
    factory = engine_factory(spec)
    bind_device(factory, device)
    return factory.load(weights=weights, device=device)


def bind_device(factory: Any, device: str) -> Optional[str]:
    """Bind this process to ``device`` through the engine (``factory.bind_device``); returns what the
    engine reports (None when it has no such hook)."""
    bind = getattr(factory, "bind_device", None)
    if bind is None:
        return None
    got = bind(device)
    return None if got is None else str(got)


def warm_up(engine: Any) -> float:
    """One real inference before ``ready`` (``engine.warm_up()``); seconds spent (0 without a hook)."""
    fn = getattr(engine, "warm_up", None)
    if fn is None:
        return 0.0
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _is_oom(e: BaseException) -> bool:
    return isinstance(e, MemoryError) or "OutOfMemoryError" in type(e).__name__ or "out of memory" in str(e).lower()


def is_sticky_cuda_error(e: BaseException) -> bool:
    """A CUDA error that leaves the context unusable (torch raises ``torch.AcceleratorError`` or a
    ``RuntimeError`` whose message starts "CUDA error: ..."); out of memory is not one."""
    if _is_oom(e):
        return False
    msg = str(e).lower()
    cuda = "cuda" in msg or "AcceleratorError" in type(e).__name__
    return cuda and any(k in msg for k in STICKY_CUDA_ERRORS)


def _set_threads(n: int) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(n)


def _cpu_s() -> float:
    """This process's CPU seconds so far (all its threads)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _torch_after_load(n: int) -> None:
    import sys

    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)


def _free_accelerator_memory(engine: Any = None) -> None:
    """Call after the failed request's exception (and its traceback's frames) is gone: collect what
    only reference cycles still hold, then let the engine return its cached blocks."""
    gc.collect()
    release = getattr(engine, "release_memory", None)
    if release is not None:
        release()
        return
    import sys

    torch = sys.modules.get("torch")
    if torch is not None and torch.cuda.is_available():
        torch.cuda.empty_cache()


def _glibc() -> Any:
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


_LIBC = _glibc()


def tidy_heap() -> None:
    """After each request: collect the reference cycles it left (the frame encoder's closures hold
    their encoder; CPython's oldest generation is collected rarely, so they piled up, ~1.6 kB of
    Python objects a request) and hand the freed heap pages back to the OS (glibc ``malloc_trim``),
    so the worker's resident size stays flat instead of creeping up request by request. Cheap once
    the start-up objects are frozen (``gc.freeze`` before ready)."""
    gc.collect()
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


class ThreadGovernor:
    """Fewer torch threads while other processes compete for a CPU worker's cores.

    torch's CPU kernels run on an OpenMP team whose threads spin at every barrier. When the team has a
    thread for every core and another CPU-heavy process runs beside it, a descheduled team member stalls
    the others: measured on the project's 2-core AMD EPYC (docs/performance.md), the reference frame's
    refinement took 0.28 s p50 alone with 2 threads, and 0.56 s p50 / 1.6 s max (single backbone calls of
    1.2–1.4 s instead of 0.1 s) with one busy process beside it; with 1 thread beside that process it took
    0.35 s p50 / 0.38 s max. A 10× slower network call is more than any deadline estimate can absorb.

    So the worker watches its own requests: a request that used much less CPU than its threads could
    have (``cpu_s / (wall_s × threads)`` under ``low``: 0.91–0.93 alone, 0.53–0.70 beside one busy process,
    same machine) ran on shared cores, and the next ones run with one
    thread; after ``probe_after_s`` the full team is tried again (one request: if the cores are still
    shared, back to one thread). Own processes only: it reads the worker's CPU time, never the machine's
    load, so it behaves the same in a container.

    ``set_threads(n)`` applies a thread count (``torch.set_num_threads``); ``observe`` each request.
    """

    def __init__(self, max_threads: int, set_threads: Callable[[int], None], *, low: float = 0.8,
                 probe_after_s: float = 30.0, min_wall_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic):
        if max_threads < 1:
            raise ValueError(f"max_threads must be at least 1, got {max_threads}")
        self.max_threads = max_threads
        self.threads = max_threads
        self.low = low
        self.probe_after_s = probe_after_s
        self.min_wall_s = min_wall_s
        self._set = set_threads
        self._clock = clock
        self._reduced_at: Optional[float] = None
        self.reductions = 0  # how often it went down to one thread

    @property
    def active(self) -> bool:
        return self.max_threads > 1

    def observe(self, wall_s: float, cpu_s: float) -> Optional[int]:
        """One request took ``wall_s`` and the process used ``cpu_s`` of CPU meanwhile; returns the new
        thread count when it changes (None otherwise)."""
        if not self.active or wall_s < self.min_wall_s:
            return None
        now = self._clock()
        if self.threads > 1:
            if cpu_s / (wall_s * self.threads) < self.low:
                self._reduced_at = now
                self.reductions += 1
                return self._apply(1)
            return None
        if self._reduced_at is not None and now - self._reduced_at >= self.probe_after_s:
            return self._apply(self.max_threads)  # probe: the next request shows whether the cores are free
        return None

    def _apply(self, n: int) -> int:
        self.threads = n
        self._set(n)
        return n


class _Channel:
    """Thread-safe sending end."""

    def __init__(self, conn: Connection):
        self.conn = conn
        self.lock = threading.Lock()

    def send(self, msg: Any) -> None:
        with self.lock:
            send_msg(self.conn, msg)


def worker_main(conn: Connection, slot: int, device: str, cfg: dict[str, Any]) -> None:
    """Entry point of a spawned worker process (``cfg``: engine, weights, threads, heartbeat_interval_s, log_level)."""
    # Ctrl+C, systemd and `timeout` signal the whole process group; the API process drains and then stops
    # its workers itself. A worker whose API process is gone exits on the pipe's end-of-file.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _set_threads(int(cfg.get("threads", 1)))
    from ..logs import setup_logging

    setup_logging(cfg.get("log_level", "info"), cfg.get("log_format", "json"), extra={"slot": slot, "device": device})
    chan = _Channel(conn)
    state: dict[str, Any] = {"job": None, "started": None}
    stop = threading.Event()

    def heartbeat() -> None:
        interval = float(cfg.get("heartbeat_interval_s", 1.0))
        while not stop.is_set():
            try:
                chan.send(("hb", {"t": time.time(), "job": state["job"], "rss": _rss_bytes()}))
            except (OSError, EOFError, ValueError):
                os._exit(0)
            stop.wait(interval)

    threading.Thread(target=heartbeat, name="heartbeat", daemon=True).start()

    t0 = time.perf_counter()
    try:
        factory = engine_factory(cfg["engine"])
        bound = bind_device(factory, device)
        engine = factory.load(weights=cfg.get("weights"), device=device)
        _torch_after_load(int(cfg.get("threads", 1)))
        load_s = time.perf_counter() - t0
        warm_s = warm_up(engine)  # one real inference: the first request pays no kernel set-up
    except BaseException as e:  # noqa: BLE001 - reported to the pool, which backs off
        log.error("engine failed to load", extra={"error": repr(e)})
        try:
            chan.send(("load_failed", {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}))
        finally:
            os._exit(3)
    # what loading and the warm-up made lives as long as the process: out of the collector's way, so
    # that the collection after each request (tidy_heap) scans only what requests make (~0.1 ms)
    gc.collect()
    gc.freeze()
    accepts_stop = "should_stop" in inspect.signature(engine.refine).parameters
    shipped = getattr(engine, "shipped_weights", None)
    chan.send(("ready", {"pid": os.getpid(), "device": str(getattr(engine, "device", device)),
                         "version": str(getattr(engine, "version", "")), "load_s": time.perf_counter() - t0,
                         "warm_up_s": warm_s, "bound_device": bound,
                         "threads": int(cfg.get("threads", 1)), "cancellable": accepts_stop,
                         "licence": getattr(engine, "licence", None), "shipped": shipped() if shipped else []}))
    log.info("worker ready", extra={"load_s": round(load_s, 3), "warm_up_s": round(warm_s, 3), "bound_device": bound})

    governor = None
    if cfg.get("thread_governor") and int(cfg.get("threads", 1)) > 1:
        governor = ThreadGovernor(int(cfg.get("threads", 1)), _torch_after_load)
    jobs: "queue.Queue[Optional[tuple[int, Job]]]" = queue.Queue()
    cancelled: set[int] = set()
    lock = threading.Lock()

    def reader() -> None:
        while True:
            try:
                msg = recv_msg(conn)
            except (EOFError, OSError):
                os._exit(0)  # the API process is gone: nothing to answer to
            if msg[0] == "job":
                jobs.put((msg[1], msg[2]))
            elif msg[0] == "cancel":
                with lock:
                    cancelled.add(msg[1])
            elif msg[0] == "stop":
                jobs.put(None)
                return

    threading.Thread(target=reader, name="reader", daemon=True).start()

    while (item := jobs.get()) is not None:
        job_id, job = item
        with lock:
            if job_id in cancelled:
                cancelled.discard(job_id)
                chan.send(("error", job_id, {"kind": "cancelled", "message": "cancelled before start"}))
                continue
        state["job"] = job_id
        should_stop = (lambda jid=job_id: jid in cancelled) if accepts_stop else None
        started_at = time.monotonic()  # the pool measures the way here from its dispatch
        cpu0 = _cpu_s()
        t = time.perf_counter()
        reply = None
        try:
            res = job.run(engine, should_stop)  # dispatch by type: RefineJob → refine, ScoreJob → assess
            reply = ("result", job_id, {"result": res, "run_s": time.perf_counter() - t, "started_at": started_at})
        except BaseException as e:  # noqa: BLE001 - every job gets an answer
            reply = ("error", job_id, _describe_error(e))
            log.warning(f"{job.kind} failed", extra={"job": job_id, "request_id": job.request_id, "error": repr(e)})
        # Out of the except block: the exception, its traceback and the engine frames it kept alive
        # (with the failed request's tensors) are gone now, so the cache can really be emptied.
        res = job = None
        kind = reply[2]["kind"] if reply[0] == "error" else None
        if kind == "oom":
            _free_accelerator_memory(engine)
        state["job"] = None
        with lock:
            cancelled.discard(job_id)
        if reply[0] == "result":
            reply[2]["sent_at"] = time.monotonic()  # the pool measures the way back from here
        run_s, cpu_s = time.perf_counter() - t, _cpu_s() - cpu0
        chan.send(reply)
        reply = None
        if governor is not None and kind is None:
            changed = governor.observe(run_s, cpu_s)
            if changed is not None:
                log.info("torch threads changed: the cores are shared" if changed == 1 else
                         "torch threads restored: trying the full team again", extra={"threads": changed})
        if kind != "fatal":
            tidy_heap()  # after the answer, so the request does not wait for it
        if kind == "fatal":
            # the CUDA context is corrupt: every later request would fail too. Answered; now go,
            # and let the pool start a fresh process (a fresh context) in this slot.
            log.error("sticky accelerator error: the worker exits to be replaced", extra={"job": job_id})
            stop.set()
            os._exit(FATAL_EXIT_CODE)
    stop.set()


def _describe_error(e: BaseException) -> dict[str, Any]:
    from rice_engine.types import InputError

    if isinstance(e, InputError):
        return {"kind": "input", "field": e.field, "message": e.message}
    if _is_oom(e):
        return {"kind": "oom", "message": f"{type(e).__name__}: {e}"}
    if is_sticky_cuda_error(e):
        return {"kind": "fatal", "message": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=20)}
    return {"kind": "engine", "message": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=20)}
