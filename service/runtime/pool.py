"""WorkerPool: engine worker processes behind a bounded queue, on the API's event loop.

One process per device slot (``spawn``), each loading the engine once and
refining one request at a time. The pool promises:

- **admission control** — at most ``queue_size`` requests wait; one more is
  refused at once with :class:`Overloaded` and a retry hint (never a hang,
  never an unbounded queue). No worker ready → :class:`NoHealthyWorker`;
  shutting down → :class:`Draining`. Three distinct errors.
- **deadlines** — each request carries one (client deadline, requested
  budget, or the default, capped by the server). The engine is handed the
  time left when the request starts, less what the reply will need
  (:class:`ReplyBudget`, learnt from recent replies), so it can return its
  best graph as a *partial* result in time; a request whose deadline passes
  while it waits, or whose engine is late, is answered :class:`DeadlineExceeded`.
- **cancellation** — when the awaiting task is cancelled (the client went
  away) a queued request is dropped and a running one is told to stop (the
  engine is asked through ``should_stop`` when it accepts one).
- **faults** — a worker that dies is replaced with exponential back-off and
  its request retried once on another worker; a worker whose heartbeats stop,
  or that stays busy ``stall_timeout_s`` past its request's deadline, is
  marked not ready, killed and replaced. Restarts are counted by reason.
- **exactly one answer** per accepted request: every path resolves the
  request's future only if it is not already resolved.
- **drain** — :meth:`begin_drain` refuses new work; :meth:`drain` lets queued
  and running work finish until a timeout, then answers the rest
  :class:`Draining` (retryable elsewhere).

Pool state lives on the event loop thread; per worker, a reader thread turns
pipe messages into loop callbacks and a writer thread sends (so a frozen
worker can never block the loop).
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import itertools
import logging
import math
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Union

import numpy as np

from rice_engine.types import RefineResult, ScoreResult

from ..config import Settings
from ..errors import (DeadlineExceeded, Draining, EngineFailed, EngineOutOfMemory, InvalidRequest, NoHealthyWorker,
                      Overloaded, ServiceError, WorkerFailed)
from ..metrics import PoolCollector, ServiceMetrics
from .jobs import Job, RefineJob, as_job, recv_msg, send_msg
from .worker import worker_main

log = logging.getLogger("rice.pool")

DEADLINE_GRACE_S = 0.5  # how late an engine may be before its request is answered DeadlineExceeded
MONITOR_TICK_S = 0.1
BACKOFF_RESET_S = 60.0  # a worker healthy this long resets its slot's back-off


@dataclass
class PoolResult:
    result: Union[RefineResult, ScoreResult]  # by the job's kind: refine or score
    queue_wait_s: float
    run_s: float
    slot: int
    attempts: int
    back_s: float = 0.0  # the engine's return in the worker → the result in this process (pickle, pipe)
    to_worker_s: float = 0.0  # the dispatch here → the job's start in the worker (sender thread, pickle, pipe)


@dataclass(eq=False)
class _Job:
    id: int
    request_id: str
    work: Job  # what the worker runs (RefineJob | ScoreJob)
    deadline: float  # loop time
    timeout_s: float
    future: asyncio.Future
    enqueued: float
    failures: int = 0
    attempts: int = 0
    dispatched: Optional[float] = None
    avoid: set[int] = field(default_factory=set)
    cancelled: bool = False


@dataclass(eq=False)
class _Worker:
    slot: int
    device: str
    proc: Any
    conn: Any
    started: float
    state: str = "starting"  # starting | ready | busy | stalled | stopping | dead
    job: Optional[_Job] = None
    last_hb: float = 0.0
    pid: Optional[int] = None
    info: dict[str, Any] = field(default_factory=dict)
    rss: int = 0
    exit_reason: str = "exit"
    out_q: "queue.Queue[Any]" = field(default_factory=queue.Queue)
    last_used: float = 0.0
    ready_since: Optional[float] = None


class WorkerPool:
    def __init__(self, settings: Settings, metrics: Optional[ServiceMetrics] = None,
                 on_change: Optional[Callable[[], None]] = None, slots: Optional[list[str]] = None):
        self.settings = settings
        self.metrics = metrics or ServiceMetrics()
        self.metrics.registry.register(PoolCollector(self.snapshot))  # the gauges, read at scrape time
        self.on_change = on_change
        self._slots = slots if slots is not None else settings.slots()
        self._ctx = mp.get_context("spawn")
        self._workers: dict[int, _Worker] = {}
        self._restarting: dict[int, float] = {}  # slot -> loop time of the planned restart
        self._failures: dict[int, int] = {i: 0 for i in range(len(self._slots))}
        self._restarts: dict[int, int] = {i: 0 for i in range(len(self._slots))}
        self._queue: collections.deque[_Job] = collections.deque()
        self._ids = itertools.count(1)
        self._draining = False
        self._closing = False
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._monitor_task: Optional[asyncio.Task] = None
        self._run_ewma = 0.0
        self.reply_budget = ReplyBudget()  # the front ends observe each reply; _dispatch reserves it
        self._last_ready: tuple = (False, 0, False)
        self.counters = collections.Counter()  # accepted, answered, ok, partial, errors by kind, ...

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Spawn every worker; returns at once (see :meth:`wait_ready`)."""
        self._loop = asyncio.get_running_loop()
        for slot in range(len(self._slots)):
            self._spawn(slot)
        self._monitor_task = asyncio.create_task(self._monitor(), name="rice-pool-monitor")

    async def wait_ready(self, timeout_s: float = 60.0) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.ready:
                return True
            await asyncio.sleep(0.05)
        return self.ready

    def begin_drain(self) -> None:
        """Refuse new requests from now on (readiness flips to false)."""
        if not self._draining:
            self._draining = True
            log.info("draining: new requests are refused", extra={"queued": len(self._queue),
                                                                  "busy": self.busy_count})
            self._notify()

    async def drain(self, timeout_s: float) -> int:
        """Wait for queued and running work to finish; answer what is left ``Draining``. Returns that count."""
        self.begin_drain()
        end = time.monotonic() + timeout_s
        while (self._queue or self.busy_count) and time.monotonic() < end:
            await asyncio.sleep(0.02)
        left = 0
        err = Draining("the server shut down before this request finished; retry on another replica",
                       retry_after_s=self.settings.retry_after_s)
        while self._queue:
            left += self._fail(self._queue.popleft(), err, "draining")
        for w in self._workers.values():
            if w.job is not None:
                job, w.job = w.job, None
                left += self._fail(job, err, "draining")
        return left

    async def close(self, timeout_s: float = 5.0) -> None:
        """Stop every worker (ask, then kill). Answers anything still pending ``Draining``."""
        if self._closing:
            return
        self._draining = self._closing = True
        if self._monitor_task:
            self._monitor_task.cancel()
        await self.drain(0)
        for w in self._workers.values():
            if w.state == "dead":
                continue
            if w.state != "ready":  # busy with abandoned work, stalled, or still loading: no point waiting
                w.proc.kill()
            w.state = "stopping"
            w.out_q.put(("stop",))
        end = time.monotonic() + timeout_s
        while any(w.proc.is_alive() for w in self._workers.values()) and time.monotonic() < end:
            await asyncio.sleep(0.05)
        for w in self._workers.values():
            if w.proc.is_alive():
                w.proc.kill()
            w.out_q.put(None)
        for w in self._workers.values():
            await asyncio.to_thread(w.proc.join, 2.0)
            try:
                w.conn.close()
            except OSError:
                pass
        self._notify()

    # ------------------------------------------------------------------ state
    @property
    def size(self) -> int:
        return len(self._slots)

    @property
    def ready_count(self) -> int:
        return sum(1 for w in self._workers.values() if w.state in ("ready", "busy"))

    @property
    def busy_count(self) -> int:
        return sum(1 for w in self._workers.values() if w.job is not None)

    @property
    def queue_depth(self) -> int:
        return len(self._queue)

    @property
    def draining(self) -> bool:
        return self._draining

    @property
    def ready(self) -> bool:
        """Loaded (``ready_min_workers``, default all), not draining, queue not saturated."""
        return (not self._draining and self.ready_count >= max(1, self.settings.min_ready(self.size))
                and not self._saturated())

    @property
    def model_version(self) -> str:
        return self._first_info("version", "")

    def _first_info(self, key: str, empty: Any = None) -> Any:
        """``key`` of the first worker that reported it at start-up (every worker loads the same weights)."""
        for w in self._workers.values():
            if w.info.get(key):
                return w.info[key]
        return empty

    def worker_pids(self) -> dict[int, Optional[int]]:
        return {s: w.pid for s, w in self._workers.items() if w.state != "dead"}

    def snapshot(self) -> dict[str, Any]:
        now = self._now()
        workers = []
        for slot in range(len(self._slots)):
            w = self._workers.get(slot)
            state = "restarting" if slot in self._restarting else (w.state if w else "starting")
            workers.append({
                "slot": slot, "device": self._slots[slot], "state": state, "pid": w.pid if w else None,
                "restarts": self._restarts[slot], "rss_bytes": w.rss if w else 0,
                "busy_s": round(now - w.job.dispatched, 3) if w and w.job and w.job.dispatched else 0.0,
                "request_id": w.job.request_id if w and w.job else None,
                "heartbeat_age_s": round(now - w.last_hb, 3) if w and w.last_hb else None,
                "version": w.info.get("version") if w else None,
                "engine_device": w.info.get("device") if w else None,
            })
        return {"ready": self.ready, "draining": self._draining, "slots": len(self._slots),
                "ready_workers": self.ready_count, "busy_workers": self.busy_count,
                "queue_depth": len(self._queue), "queue_size": self.settings.queue_size, "workers": workers,
                "model_version": self.model_version, "model_licence": self._first_info("licence"),
                "shipped_weights": self._first_info("shipped", [])}

    def _saturated(self) -> bool:
        return len(self._queue) >= self.settings.queue_size and not self._idle_workers()

    def _idle_workers(self) -> list[_Worker]:
        return [w for w in self._workers.values() if w.state == "ready" and w.job is None]

    def _now(self) -> float:
        return self._loop.time() if self._loop else time.monotonic()

    def _notify(self) -> None:
        key = (self.ready, self.ready_count, self._draining)
        if key != self._last_ready:
            # worker or drain changes are news; flips caused by a momentarily full queue are not
            level = logging.INFO if key[1:] != self._last_ready[1:] else logging.DEBUG
            self._last_ready = key
            log.log(level, "readiness changed", extra={"ready": key[0], "ready_workers": key[1],
                                                       "draining": key[2], "queue_depth": len(self._queue)})
        if self.on_change:
            try:
                self.on_change()
            except Exception:  # noqa: BLE001 - a listener must not break the pool
                log.exception("pool listener failed")

    def retry_hint(self) -> float:
        """Seconds after which a retry is likely to be admitted."""
        n = max(1, self.ready_count)
        est = self._run_ewma * (len(self._queue) + 1) / n
        return round(max(self.settings.retry_after_s, min(est, 60.0)), 1)

    # ------------------------------------------------------------------ requests
    async def run(self, job: Job, *, timeout_s: float, request_id: str = "",
                  left_s: Optional[float] = None) -> PoolResult:
        """Run one typed job (:class:`~service.runtime.jobs.RefineJob` or :class:`~service.runtime.jobs.ScoreJob`) within
        ``timeout_s`` (``left_s``: what is left of it now, when the front end already spent some; default
        all). Every kind shares the queue, admission control, deadline and retries; a refine job's engine
        is told the time left.

        Raises a :class:`ServiceError` subclass; cancelling the awaiting task cancels the request.
        """
        self.admit()
        now = self._now()
        left = timeout_s if left_s is None else min(timeout_s, left_s)
        job = _Job(id=next(self._ids), request_id=request_id, work=as_job(job), deadline=now + left,
                   timeout_s=timeout_s, future=self._loop.create_future(), enqueued=now)
        self.counters["accepted"] += 1
        self._queue.append(job)
        self._dispatch()
        self._notify()
        try:
            return await job.future
        except asyncio.CancelledError:
            self._cancel(job)
            raise

    # the plain-dict form of :meth:`run` (``payload``: frame, initial, foreground, params)
    refine = run

    def admit(self) -> None:
        """Raise Draining / NoHealthyWorker / Overloaded if a request arriving now would be refused.

        Cheap; the API calls it before decoding too, so an overloaded server spends no CPU on
        requests it will refuse.
        """
        if self._draining:
            self.metrics.rejected.labels("draining").inc()
            raise Draining("the server is shutting down and takes no new requests; retry on another replica",
                           retry_after_s=self.settings.retry_after_s)
        if self.ready_count == 0:
            self.metrics.rejected.labels("no_worker").inc()
            states = collections.Counter(w["state"] for w in self.snapshot()["workers"])
            raise NoHealthyWorker(
                f"no healthy worker: 0 of {self.size} ready ({', '.join(f'{v} {k}' for k, v in states.items())})",
                retry_after_s=self.settings.retry_after_s)
        if self._saturated():
            self.metrics.rejected.labels("overloaded").inc()
            hint = self.retry_hint()
            raise Overloaded(f"queue full: {len(self._queue)} requests waiting (queue_size="
                             f"{self.settings.queue_size}), {self.busy_count} of {self.size} workers busy; "
                             f"retry after {hint:g} s", retry_after_s=hint)

    def _cancel(self, job: _Job) -> None:
        if job.cancelled:
            return
        job.cancelled = True
        if job.future.done() and not job.future.cancelled():
            return  # answered just before the cancellation arrived: already counted
        self.counters["cancelled"] += 1
        self.counters["answered"] += 1
        self.metrics.cancelled.inc()
        try:
            self._queue.remove(job)
        except ValueError:
            pass
        for w in self._workers.values():
            if w.job is job:
                w.out_q.put(("cancel", job.id))
        log.info("request cancelled by the client", extra={"request_id": job.request_id})
        self._notify()

    def _fail(self, job: _Job, err: ServiceError, reason: str) -> int:
        if job.future.done():
            return 0
        job.future.set_exception(err)
        self.counters["answered"] += 1
        self.counters[f"error_{reason}"] += 1
        self.metrics.rejected.labels(reason).inc()
        return 1

    def _dispatch(self) -> None:
        while self._queue:
            idle = self._idle_workers()
            if not idle:
                return
            job = self._queue.popleft()
            if job.future.done():
                continue
            now = self._now()
            remaining = job.deadline - now
            if remaining <= 0:
                self._fail(job, self._queued_too_long(job, now), "deadline")
                continue
            preferred = [w for w in idle if w.slot not in job.avoid] or idle
            w = min(preferred, key=lambda x: x.last_used)
            work = dataclasses.replace(job.work, request_id=job.request_id)
            if isinstance(work, RefineJob):  # the engine is told the time left (score runs one fixed pass)
                # keep what the reply will need (transfer back, encoding, sending: learned from recent
                # requests) out of the search; the worker turns the absolute time into the engine's
                # deadline when the engine starts, so the transfer to the worker is counted too
                reserve = self.reply_budget.reserve(work.pixels(), remaining)
                work = work.with_deadline(remaining - reserve, job.deadline - reserve)
            job.dispatched = now
            job.attempts += 1
            w.job, w.state, w.last_used = job, "busy", now
            if job.attempts == 1:
                self.metrics.queue_wait.observe(now - job.enqueued)
            w.out_q.put(("job", job.id, work))

    def _queued_too_long(self, job: _Job, now: float) -> DeadlineExceeded:
        return DeadlineExceeded(f"deadline of {job.timeout_s * 1000:.0f} ms passed after {(now - job.enqueued) * 1000:.0f}"
                                f" ms waiting for a worker ({len(self._queue)} queued, {self.busy_count} of "
                                f"{self.size} workers busy)")

    # ------------------------------------------------------------------ workers
    def _worker_cfg(self, device: str) -> dict[str, Any]:
        s = self.settings
        return {"engine": s.engine, "weights": s.weights, "threads": s.threads_for(device, len(self._slots)),
                "heartbeat_interval_s": s.heartbeat_interval_s, "log_level": s.log_level, "log_format": s.log_format,
                "thread_governor": s.thread_governor and device == "cpu"}

    def _spawn(self, slot: int) -> None:
        self._restarting.pop(slot, None)
        if self._closing:
            return
        device = self._slots[slot]
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=worker_main, args=(child, slot, device, self._worker_cfg(device)),
                                 name=f"rice-worker-{slot}", daemon=True)
        proc.start()
        child.close()
        now = self._now()
        w = _Worker(slot=slot, device=device, proc=proc, conn=parent, started=now, last_hb=now, pid=proc.pid)
        self._workers[slot] = w
        threading.Thread(target=self._reader, args=(w,), name=f"rice-pool-read-{slot}", daemon=True).start()
        threading.Thread(target=self._writer, args=(w,), name=f"rice-pool-write-{slot}", daemon=True).start()
        log.info("worker started", extra={"slot": slot, "device": device, "pid": proc.pid})
        self._notify()

    def _post(self, fn: Callable, *args: Any) -> None:
        try:
            self._loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # loop closed: the server is gone
            pass

    def _reader(self, w: _Worker) -> None:
        while True:
            try:
                msg = recv_msg(w.conn)
            except (EOFError, OSError):
                break
            except Exception:  # noqa: BLE001 - a garbled message ends this worker
                log.exception("bad message from worker", extra={"slot": w.slot})
                w.proc.kill()
                break
            self._post(self._on_message, w, msg)
        w.proc.join(5.0)
        self._post(self._on_exit, w)

    @staticmethod
    def _writer(w: _Worker) -> None:
        while (msg := w.out_q.get()) is not None:
            try:
                send_msg(w.conn, msg)
            except (OSError, EOFError, ValueError):
                return

    def _on_message(self, w: _Worker, msg: tuple) -> None:
        kind = msg[0]
        now = self._now()
        w.last_hb = now
        if kind == "hb":
            w.rss = int(msg[1].get("rss", 0))
        elif kind == "ready":
            w.info = msg[1]
            if w.state == "starting":
                w.state = "ready"
                w.ready_since = now
            log.info("worker ready", extra={"slot": w.slot, "pid": w.pid, "load_s": round(msg[1]["load_s"], 3),
                                            "engine_device": msg[1].get("device"), "version": msg[1].get("version"),
                                            "warm_up_s": round(float(msg[1].get("warm_up_s") or 0.0), 3)})
            self._dispatch()
            self._notify()
        elif kind == "load_failed":
            w.exit_reason = "load_failed"
            log.error("worker failed to load the engine", extra={"slot": w.slot, "error": msg[1].get("error")})
        elif kind in ("result", "error"):
            self._on_reply(w, msg[1], kind, msg[2])

    def _on_reply(self, w: _Worker, job_id: int, kind: str, info: dict[str, Any]) -> None:
        job = w.job
        if job is None or job.id != job_id:  # a late reply to a request already answered (drain)
            if w.job is None and w.state == "busy":
                w.state = "ready"
                self._dispatch()
                self._notify()
            return
        w.job = None
        if w.state == "busy":
            w.state = "ready"
        if kind == "result":
            run_s = float(info["run_s"])
            self._failures[w.slot] = 0
            self._run_ewma = run_s if self._run_ewma == 0 else 0.8 * self._run_ewma + 0.2 * run_s
            self.metrics.inference.observe(run_s)
            if not job.future.done():
                res = info["result"]
                if isinstance(res, RefineResult):
                    self.metrics.observe_result(res)
                partial = bool(getattr(res, "partial", False))
                self.counters["answered"] += 1
                self.counters["partial" if partial else "ok"] += 1
                sent = info.get("sent_at")  # the worker's time.monotonic(), the same clock as the loop's
                back_s = max(0.0, time.monotonic() - float(sent)) if sent is not None else 0.0
                started = info.get("started_at")  # the worker's time.monotonic() when the job began
                to_worker_s = max(0.0, float(started) - job.dispatched) if started is not None else 0.0
                job.future.set_result(PoolResult(result=res, queue_wait_s=job.dispatched - job.enqueued,
                                                 run_s=run_s, slot=w.slot, attempts=job.attempts, back_s=back_s,
                                                 to_worker_s=to_worker_s))
        else:
            k = info.get("kind")
            if k == "input":
                self._fail(job, InvalidRequest(info.get("field") or "input", info["message"]), "invalid")
            elif k == "oom":
                self._fail(job, EngineOutOfMemory(f"the engine on {w.device} ran out of memory ({info['message']}); "
                                                  "retry later or with a smaller image or budget",
                                                  retry_after_s=self.retry_hint()), "oom")
            elif k == "cancelled":
                pass
            elif k == "fatal":
                # a sticky CUDA error (illegal address, device-side assert): this worker's context is
                # corrupt and would fail every later request. Not retried (the input may be what
                # trips it); the worker is taken out of rotation now and replaced (it exits itself too).
                log.error("sticky accelerator error: replacing the worker",
                          extra={"request_id": job.request_id, "slot": w.slot, "device": w.device,
                                 "error": info.get("message"), "traceback": info.get("traceback")})
                self._fail(job, EngineFailed(f"the engine on {w.device} hit an unrecoverable device error "
                                             f"({info.get('message')}); its worker is being replaced"), "engine")
                self._replace(w, "cuda_error")
            else:
                log.error("engine failed", extra={"request_id": job.request_id, "slot": w.slot,
                                                  "error": info.get("message"), "traceback": info.get("traceback")})
                self._fail(job, EngineFailed(f"the engine failed on this request: {info.get('message')}"), "engine")
        self._dispatch()
        self._notify()

    def _on_exit(self, w: _Worker) -> None:
        if w.state == "dead":
            return
        was_stopping = w.state == "stopping"
        w.state = "dead"
        w.out_q.put(None)
        try:
            w.conn.close()
        except OSError:
            pass
        code = w.proc.exitcode
        job, w.job = w.job, None
        if was_stopping or self._closing or self._draining:
            if job is not None:
                self._fail(job, Draining("the server shut down before this request finished; retry on another "
                                         "replica", retry_after_s=self.settings.retry_after_s), "draining")
            self._notify()
            return
        reason = w.exit_reason
        log.warning("worker exited", extra={"slot": w.slot, "pid": w.pid, "exitcode": code, "reason": reason,
                                            "had_request": job is not None})
        if job is not None:
            self._retry_or_fail(job, w, f"exit code {code}")
        self._failures[w.slot] += 1
        n = self._failures[w.slot]
        delay = 0.0 if n <= 1 and reason == "exit" else min(self.settings.restart_backoff_max_s,
                                                             self.settings.restart_backoff_s * 2 ** (n - 1))
        self._restarting[w.slot] = self._now() + delay
        self._restarts[w.slot] += 1
        self.metrics.worker_restarts.labels(reason).inc()
        log.info("worker restart planned", extra={"slot": w.slot, "delay_s": delay, "consecutive_failures": n})
        self._loop.call_later(delay, self._spawn, w.slot)
        self._dispatch()
        self._notify()

    def _retry_or_fail(self, job: _Job, w: _Worker, why: str) -> None:
        if job.future.done():
            return
        job.failures += 1
        job.avoid.add(w.slot)
        if job.failures <= 1 and self._now() < job.deadline and not self._draining:
            self.counters["retried"] += 1
            self.metrics.retries.inc()
            log.warning("retrying a request whose worker died", extra={"request_id": job.request_id,
                                                                        "slot": w.slot, "why": why})
            self._queue.appendleft(job)
        elif job.failures <= 1 and self._now() >= job.deadline:  # no time left for a retry
            self._fail(job, DeadlineExceeded(f"the worker refining this request died ({why}) after its deadline of "
                                             f"{job.timeout_s * 1000:.0f} ms had passed; no time left to retry"),
                       "deadline")
        else:
            self._fail(job, WorkerFailed(f"the worker refining this request died ({why}) and so did the retry; "
                                         "the request was not completed", retry_after_s=self.retry_hint()),
                       "worker_failed")

    def _replace(self, w: _Worker, reason: str) -> None:
        """Take ``w`` out of rotation at once and kill it; ``_on_exit`` plans its restart (``reason``
        labels ``rice_worker_restarts_total``)."""
        w.state = "stalled"
        w.exit_reason = reason
        self._notify()
        try:
            os.kill(w.pid, signal.SIGKILL)
        except (ProcessLookupError, TypeError):
            pass

    def _stall(self, w: _Worker, reason: str, detail: str) -> None:
        log.error("worker stalled: marking it not ready and replacing it",
                  extra={"slot": w.slot, "pid": w.pid, "reason": reason, "detail": detail})
        w.state = "stalled"
        w.exit_reason = f"stall_{reason}"
        self.metrics.worker_stalls.labels(reason).inc()
        job = w.job
        if job is not None and self._now() >= job.deadline:
            w.job = None
            self._fail(job, DeadlineExceeded(f"the engine did not finish within the deadline of "
                                             f"{job.timeout_s * 1000:.0f} ms and its worker stalled ({detail}); "
                                             "the worker was replaced"), "deadline")
        self._notify()
        try:
            os.kill(w.pid, signal.SIGKILL)
        except (ProcessLookupError, TypeError):
            pass

    async def _monitor(self) -> None:
        s = self.settings
        while True:
            await asyncio.sleep(MONITOR_TICK_S)
            try:
                now = self._now()
                for w in list(self._workers.values()):
                    if w.ready_since is not None and now - w.ready_since > BACKOFF_RESET_S:
                        self._failures[w.slot] = 0  # healthy for a while: the next failure restarts at once
                    if w.state in ("ready", "busy") and now - w.last_hb > s.stall_timeout_s:
                        self._stall(w, "heartbeat", f"no heartbeat for {now - w.last_hb:.1f} s")
                    elif w.state == "starting" and now - w.last_hb > s.stall_timeout_s:
                        self._stall(w, "heartbeat", f"no heartbeat while loading for {now - w.last_hb:.1f} s")
                    elif w.state == "starting" and now - w.started > s.load_timeout_s:
                        self._stall(w, "load_timeout", f"not loaded after {now - w.started:.0f} s")
                    elif w.state == "busy" and w.job is not None:
                        late = now - w.job.deadline
                        if late > s.stall_timeout_s:
                            self._stall(w, "deadline", f"busy {late:.1f} s past the request's deadline")
                        elif late > DEADLINE_GRACE_S:
                            self._fail(w.job, DeadlineExceeded(
                                f"the engine did not return within the deadline of {w.job.timeout_s * 1000:.0f} ms"),
                                "deadline")
                expired = [j for j in self._queue if now >= j.deadline]
                for j in expired:
                    self._queue.remove(j)
                    self._fail(j, self._queued_too_long(j, now), "deadline")
                if expired:
                    self._notify()
            except Exception:  # noqa: BLE001 - the monitor must survive anything
                log.exception("pool monitor failed")


# --------------------------------------------------------------------------- deadlines
def deadline_from(settings: Settings, requested_ms: Optional[float], client_remaining_s: Optional[float],
                  name: str = "budget.deadline_ms") -> tuple[float, list[str]]:
    """Seconds the request may take, and a note if the request asked for more than the server allows
    (``name``: the request field, for the note)."""
    notes = []
    req = settings.default_deadline_ms if requested_ms is None else requested_ms
    if req > settings.max_deadline_ms:
        notes.append(f"{name} clamped from {req:g} to the server maximum {settings.max_deadline_ms:g}")
        req = settings.max_deadline_ms
    t = req / 1000.0
    if client_remaining_s is not None and math.isfinite(client_remaining_s):
        t = min(t, max(0.0, client_remaining_s))
    return t, notes


class ReplyBudget:
    """Seconds to reserve, of a request's deadline, for the reply of a frame of ``pixels`` pixels.

    A search that runs until the deadline leaves no time to bring the result back from the worker,
    encode it (PNGs, JSON or protobuf) and send it, so the caller would get its answer after its
    deadline, or DEADLINE_EXCEEDED and nothing. The pool learns what that tail costs on this server
    from its recent requests (the front ends report each reply through ``pipeline.core``) and stops
    the engine that much before the deadline (``_dispatch``).

    Each of the last ``window`` replies gives an estimate for the new frame: its own tail time,
    scaled up by the pixel ratio when the new frame is larger (never down: a reply's fixed costs,
    pickling, the pipe, the event loop, do not shrink with the frame). The budget is ``safety`` ×
    the ``quantile`` of those estimates + ``floor_s`` for what no timer sees (the front end's
    send, the client's receive), capped at ``max_share`` of the time left so that a short deadline
    still leaves the search most of it. Before the first reply: ``prior_s`` + ``prior_s_per_mpx``.
    """

    def __init__(self, *, window: int = 64, quantile: float = 0.9, safety: float = 2.0, floor_s: float = 0.03,
                 prior_s: float = 0.02, prior_s_per_mpx: float = 0.1, max_share: float = 0.4):
        if not 0 < quantile <= 1 or safety < 1 or min(floor_s, prior_s, prior_s_per_mpx) < 0 or not 0 < max_share < 1:
            raise ValueError("ReplyBudget: quantile in (0, 1], safety >= 1, floor and priors >= 0, "
                             "max_share in (0, 1)")
        self._seen: collections.deque[tuple[int, float]] = collections.deque(maxlen=window)  # (pixels, seconds)
        self._lock = threading.Lock()
        self.quantile, self.safety, self.floor_s = quantile, safety, floor_s
        self.prior_s, self.prior_s_per_mpx, self.max_share = prior_s, prior_s_per_mpx, max_share

    def observe(self, pixels: int, seconds: float) -> None:
        """One reply of a ``pixels``-pixel frame took ``seconds`` from the engine's return to sent."""
        if pixels <= 0 or not seconds >= 0:
            return
        with self._lock:
            self._seen.append((int(pixels), float(seconds)))

    def tail_s(self, pixels: int) -> float:
        """The expected tail (no safety factor, no floor) for a ``pixels``-pixel frame."""
        with self._lock:
            seen = list(self._seen)
        if not seen:
            return self.prior_s + self.prior_s_per_mpx * max(0, pixels) / 1e6
        est = [s * max(1.0, pixels / p) for p, s in seen]
        return float(np.quantile(est, self.quantile))

    def estimate(self, pixels: int) -> float:
        """Seconds the reply of a ``pixels``-pixel frame is budgeted (safety factor and floor included)."""
        return self.floor_s + self.safety * self.tail_s(pixels)

    def reserve(self, pixels: int, remaining_s: float) -> float:
        """Seconds of the ``remaining_s`` left to keep for the reply (the engine gets the rest)."""
        return max(0.0, min(self.estimate(pixels), self.max_share * max(0.0, remaining_s)))

    @property
    def observations(self) -> int:
        with self._lock:
            return len(self._seen)
