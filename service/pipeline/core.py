"""The request pipeline both front ends share once a request is parsed: decode off the loop,
the deadline, the pool; and the one API-key check. One path for every operation: a typed request
(``operations.DecodedRequest`` / ``DecodedScoreRequest``) makes its typed job (``jobs.RefineJob`` /
``ScoreJob``), the pool runs it and the typed result (``RefineResult`` / ``ScoreResult``) comes back."""

from __future__ import annotations

import asyncio
import hmac
import math
import time
from typing import Any, Callable, Optional, TypeVar, Union

from rice_engine.types import RefineResult, ScoreResult

from ..config import Settings
from ..metrics import ServiceMetrics
from ..runtime.pool import PoolResult, WorkerPool, deadline_from
from .operations import Blob, Decoded, DecodedRequest, decode_request, operation_of

T = TypeVar("T")


class ApiKeyCheck:
    """The API-key check of both front ends (the HTTP middleware and the gRPC interceptor): the key in
    ``x-api-key``, or in ``authorization: Bearer <key>``, compared in constant time. No key set: all pass.

    ``lookup(name)`` reads one header / metadata entry (lower-case name) or returns None.
    """

    def __init__(self, key: Optional[str]):
        self.key = key.encode() if key else None

    @property
    def required(self) -> bool:
        return self.key is not None

    def allows(self, lookup: Callable[[str], Any]) -> bool:
        if self.key is None:
            return True
        given = lookup("x-api-key")
        if given is None:
            auth = lookup("authorization")
            if isinstance(auth, str) and auth[:7].lower() == "bearer ":
                given = auth[7:].strip()
        return isinstance(given, str) and hmac.compare_digest(given.encode(), self.key)


class RefineCore:
    def __init__(self, settings: Settings, pool: WorkerPool, metrics: ServiceMetrics):
        self.settings = settings
        self.pool = pool
        self.metrics = metrics

    async def decode(self, blobs: dict[str, Blob], options: Any, *, prefix: str,
                     request_id: Optional[str] = None) -> Decoded:
        """Validate + decode in a worker thread (OpenCV releases the GIL); raises InvalidRequest.
        ``options``: the operation's validated options (``OptionsIn`` → refine, ``ScoreOptionsIn`` → score).

        A request the pool would refuse now (draining, no worker, queue full) is refused first.
        """
        self.pool.admit()
        return await asyncio.to_thread(decode_request, blobs, options, self.settings, prefix=prefix,
                                       request_id=request_id)

    async def run(self, req: Decoded, client_remaining_s: Optional[float] = None,
                  started: Optional[float] = None) -> tuple[Union[RefineResult, ScoreResult], dict[str, float]]:
        """Run the request's job on the pool; returns the result and the service's own timings (seconds).
        ``started``: the ``time.perf_counter()`` when the request arrived; the requested deadline
        counts from then (reading and decoding the request are part of it)."""
        t0 = time.perf_counter()
        field = operation_of(req).deadline_field
        budget_s, notes = deadline_from(self.settings, req.deadline_ms, None, field)
        # the requested deadline counts from the request's arrival (reading and decoding it are part of it);
        # a client's own deadline is read as the time it has left, so it is counted already
        timeout_s = left_s = budget_s
        if client_remaining_s is not None and math.isfinite(client_remaining_s):
            timeout_s = left_s = min(budget_s, max(0.0, client_remaining_s))
        if started is not None:
            left_s = min(left_s, budget_s - (t0 - started))
        req.notes.extend(notes)
        out = await self.pool.run(req.job(), timeout_s=timeout_s, request_id=req.request_id,
                                  left_s=max(0.0, left_s))
        return out.result, _timings(out, t0)

    async def reply(self, req: Decoded, timings: dict[str, float], encode: Callable[[], T]) -> T:
        """``encode()``, the front end's reply in its wire format (images, message, serialisation), run in a
        thread; then, for a refine (the one job whose engine is told the time left), teach the pool's reply
        budget what the tail after the engine cost (the way back from the worker + the encoding)."""
        t = time.perf_counter()
        out = await asyncio.to_thread(encode)
        if isinstance(req, DecodedRequest):
            self.pool.reply_budget.observe(req.frame.height * req.frame.width,
                                           timings.get("transfer_back", 0.0) + time.perf_counter() - t)
        return out


def _timings(out: PoolResult, t0: float) -> dict[str, float]:
    return {"queue_wait": out.queue_wait_s, "transfer_to_worker": out.to_worker_s, "worker": out.run_s,
            "transfer_back": out.back_s, "service": time.perf_counter() - t0, "attempts": float(out.attempts)}
