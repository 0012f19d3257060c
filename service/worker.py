"""The worker process: loads the engine once, then refines one job at a time.

Threads inside a worker:
- main: load the engine, then take jobs and run ``engine.refine`` (or ``engine.assess`` for
  a job of kind ``score``);
- reader: receive messages from the API process (jobs, cancels, stop); an
  end-of-file (the API process is gone) ends the worker;
- heartbeat: every ``heartbeat_interval_s`` report liveness, the job in hand
  and the resident memory, so the pool notices a frozen process.

Messages to the API process: ``("hb", info)``, ``("ready", info)``,
``("load_failed", info)``, ``("result", job_id, info)``,
``("error", job_id, info)`` with ``info["kind"]`` in input | oom | engine.
This module must stay light: no FastAPI or gRPC imports.
"""

from __future__ import annotations

import importlib
import inspect
import logging
import os
import queue
import signal
import threading
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any, Optional

from .transport import recv_msg, send_msg

log = logging.getLogger("rice.worker")


def load_engine(spec: str, weights: Optional[str], device: str) -> Any:
    """``module:attr`` → ``attr.load(weights=..., device=...)``."""
    mod_name, _, attr = spec.partition(":")
    factory = getattr(importlib.import_module(mod_name), attr)
    return factory.load(weights=weights, device=device)


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _is_oom(e: BaseException) -> bool:
    return isinstance(e, MemoryError) or "OutOfMemoryError" in type(e).__name__ or "out of memory" in str(e).lower()


def _set_threads(n: int) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(n)


def _torch_after_load(n: int) -> None:
    import sys

    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)


def _free_accelerator_memory() -> None:
    import sys

    torch = sys.modules.get("torch")
    if torch is not None and torch.cuda.is_available():
        torch.cuda.empty_cache()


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
    from .logs import setup_logging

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
        engine = load_engine(cfg["engine"], cfg.get("weights"), device)
        _torch_after_load(int(cfg.get("threads", 1)))
    except BaseException as e:  # noqa: BLE001 - reported to the pool, which backs off
        log.error("engine failed to load", extra={"error": repr(e)})
        try:
            chan.send(("load_failed", {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}))
        finally:
            os._exit(3)
    accepts_stop = "should_stop" in inspect.signature(engine.refine).parameters
    chan.send(("ready", {"pid": os.getpid(), "device": str(getattr(engine, "device", device)),
                         "version": str(getattr(engine, "version", "")), "load_s": time.perf_counter() - t0,
                         "threads": int(cfg.get("threads", 1)), "cancellable": accepts_stop}))
    log.info("worker ready", extra={"load_s": round(time.perf_counter() - t0, 3)})

    jobs: "queue.Queue[Optional[tuple[int, dict]]]" = queue.Queue()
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
        job_id, payload = item
        with lock:
            if job_id in cancelled:
                cancelled.discard(job_id)
                chan.send(("error", job_id, {"kind": "cancelled", "message": "cancelled before start"}))
                continue
        state["job"] = job_id
        kwargs = {}
        if accepts_stop:
            kwargs["should_stop"] = lambda jid=job_id: jid in cancelled
        t = time.perf_counter()
        try:
            if payload.get("kind") == "score":
                res = engine.assess(payload["frame"], payload["labels"], payload.get("foreground"),
                                    min_size=payload.get("min_size"))
            else:
                res = engine.refine(payload["frame"], payload["initial"], payload.get("foreground"),
                                    payload["params"], **kwargs)
            reply = ("result", job_id, {"result": res, "run_s": time.perf_counter() - t})
        except BaseException as e:  # noqa: BLE001 - every job gets an answer
            reply = ("error", job_id, _describe_error(e))
            if reply[2]["kind"] == "oom":
                _free_accelerator_memory()
            log.warning(f"{payload.get('kind', 'refine')} failed",
                        extra={"job": job_id, "request_id": payload.get("request_id"), "error": repr(e)})
        state["job"] = None
        with lock:
            cancelled.discard(job_id)
        chan.send(reply)
    stop.set()


def _describe_error(e: BaseException) -> dict[str, Any]:
    from rice_engine.types import InputError

    if isinstance(e, InputError):
        return {"kind": "input", "field": e.field, "message": e.message}
    if _is_oom(e):
        return {"kind": "oom", "message": f"{type(e).__name__}: {e}"}
    return {"kind": "engine", "message": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=20)}
