"""The FastAPI app: state, middleware, error handlers and the routers."""

from __future__ import annotations

from fastapi import FastAPI

import rice_engine

from typing import Optional

from ..config import Settings
from ..metrics import ServiceMetrics
from ..pipeline.core import RefineCore
from ..runtime.pool import WorkerPool
from .deps import ObserveMiddleware
from .problems import install_handlers
from .routes import MOUNTS, ROUTERS


def create_app(settings: Settings, pool: WorkerPool, metrics: ServiceMetrics,
               core: Optional[RefineCore] = None) -> FastAPI:
    """The REST front end over ``core`` (the pipeline both front ends share; built here when not given)."""
    app = FastAPI(
        title="RICE refinement service",
        version=rice_engine.__version__,
        description=("Refines instance masks of unseen objects in cluttered RGB-D scenes (RICE, CoRL 2021). "
                     "Send an RGB-D frame and an initial segmentation; get a refined segmentation, per-pixel "
                     "contour uncertainty and per-object confidence. `POST /v1/score` estimates the quality of "
                     "any segmentation without refining it. The same API exists over gRPC (rice.v1.Refiner). "
                     "A viewer for this API is at `/ui`."),
        docs_url=None, redoc_url=None,  # routes/docs.py serves /docs from installed files (FastAPI's use a CDN)
    )
    app.state.settings = settings
    app.state.pool = pool
    app.state.metrics = metrics
    app.state.core = core or RefineCore(settings, pool, metrics)
    app.add_middleware(ObserveMiddleware, settings=settings, metrics=metrics)
    install_handlers(app)
    for router in ROUTERS:
        app.include_router(router)
    for mount in MOUNTS:
        mount(app)
    return app
