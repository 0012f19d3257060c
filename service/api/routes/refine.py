"""``POST /v1/refine``: refine an instance segmentation."""

from __future__ import annotations

from fastapi import APIRouter, Request

from ...codecs import REFINE
from ..deps import PROTOBUF, CoreDep, SettingsDep, handle
from ..problems import ERR
from ..schemas import REFINE_OPENAPI, RefineResponseJSON

router = APIRouter(tags=["refine"])


@router.post("/v1/refine", summary="Refine an instance segmentation",
             response_model=None, openapi_extra=REFINE_OPENAPI,
             responses={200: {"model": RefineResponseJSON, "description": "the refined segmentation",
                              "content": {PROTOBUF: {"schema": {"type": "string", "format": "binary"}},
                                          "image/png": {"schema": {"type": "string", "format": "binary"}}}},
                        400: {**ERR, "description": "bad input; `field` names it"},
                        401: {**ERR, "description": "missing or wrong API key"},
                        406: {**ERR, "description": "cannot produce the Accept type"},
                        413: {**ERR, "description": "payload or image over the server limits"},
                        415: {**ERR, "description": "not multipart/form-data or application/x-protobuf"},
                        422: {**ERR, "description": "valid but refused (e.g. more objects than allowed)"},
                        429: {**ERR, "description": "queue full; retry after Retry-After seconds"},
                        503: {**ERR, "description": "no healthy worker, or shutting down; retry (elsewhere)"},
                        504: {**ERR, "description": "the deadline passed before any result existed"}})
async def refine(request: Request, settings: SettingsDep, core: CoreDep):
    """Multipart: parts `rgb`, `depth` (or `xyz`), `initial` (optional: without it the server's classical
    segmenter makes the initial segmentation, see `notes` and `timings.initial_segmentation`), optional
    `foreground`, and a JSON `params`
    part (intrinsics, depth_scale, tree, budget, seed, outputs). Protobuf: a `rice.v1.RefineRequest`.
    Budgets above the server limits are clamped (see `notes`); images over `max_image_pixels`, bodies over
    `max_payload_bytes` and labels with more than `max_objects` objects are refused. An all-zero `initial`
    is valid: only the Add operation can then find objects (`notes` say what happened)."""
    return await handle(request, settings, core, REFINE)
