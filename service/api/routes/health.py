"""``GET /healthz`` (liveness) and ``GET /readyz`` (readiness)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from ..deps import PoolDep

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness: the process answers (independent of model loading)")
async def healthz():
    return {"status": "alive"}


@router.get("/readyz", summary="Readiness: workers loaded and healthy, queue not saturated, not draining",
            responses={503: {"description": "not ready (same body)"}})
async def readyz(pool: PoolDep):
    snap = pool.snapshot()
    return JSONResponse(snap, status_code=200 if snap["ready"] else 503)
