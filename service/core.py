"""What REST and gRPC share once a request is parsed: decode off the loop, deadline, pool."""

from __future__ import annotations

import asyncio
import time
from typing import Optional

from rice_engine.types import RefineResult, ScoreResult

from .codecs import (Blob, DecodedRequest, DecodedScoreRequest, OptionsIn, ScoreOptionsIn, decode_request,
                     decode_score_request)
from .config import Settings
from .metrics import ServiceMetrics
from .pool import PoolResult, WorkerPool, deadline_from


class RefineCore:
    def __init__(self, settings: Settings, pool: WorkerPool, metrics: ServiceMetrics):
        self.settings = settings
        self.pool = pool
        self.metrics = metrics

    async def decode(self, blobs: dict[str, Blob], options: OptionsIn, *, prefix: str,
                     request_id: Optional[str] = None) -> DecodedRequest:
        """Validate + decode in a worker thread (OpenCV releases the GIL); raises InvalidRequest.

        A request the pool would refuse now (draining, no worker, queue full) is refused first.
        """
        self.pool.admit()
        return await asyncio.to_thread(decode_request, blobs, options, self.settings, prefix=prefix,
                                       request_id=request_id)

    async def decode_score(self, blobs: dict[str, Blob], options: ScoreOptionsIn, *, prefix: str,
                           request_id: Optional[str] = None) -> DecodedScoreRequest:
        """:meth:`decode` for a score request (``labels`` instead of ``initial``)."""
        self.pool.admit()
        return await asyncio.to_thread(decode_score_request, blobs, options, self.settings, prefix=prefix,
                                       request_id=request_id)

    async def run(self, req: DecodedRequest, client_remaining_s: Optional[float] = None
                  ) -> tuple[RefineResult, dict[str, float]]:
        """Refine on the pool; returns the result and the service's own timings (seconds)."""
        t0 = time.perf_counter()
        timeout_s, notes = deadline_from(self.settings, req.params.deadline_ms, client_remaining_s)
        req.notes.extend(notes)
        out = await self.pool.refine(req.payload(), timeout_s=timeout_s, request_id=req.request_id)
        return out.result, _timings(out, t0)

    async def run_score(self, req: DecodedScoreRequest, client_remaining_s: Optional[float] = None
                        ) -> tuple[ScoreResult, dict[str, float]]:
        """Score on the pool (the worker calls ``engine.assess``); the result and the service's timings."""
        t0 = time.perf_counter()
        timeout_s, notes = deadline_from(self.settings, req.deadline_ms, client_remaining_s, "deadline_ms")
        req.notes.extend(notes)
        out = await self.pool.score(req.payload(), timeout_s=timeout_s, request_id=req.request_id)
        return out.result, _timings(out, t0)


def _timings(out: PoolResult, t0: float) -> dict[str, float]:
    return {"queue_wait": out.queue_wait_s, "worker": out.run_s, "service": time.perf_counter() - t0,
            "attempts": float(out.attempts)}
