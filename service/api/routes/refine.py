"""``POST /v1/refine``: refine an instance segmentation."""

from __future__ import annotations

from fastapi import APIRouter, Request

from ...pipeline.operations import REFINE
from ..deps import PROTOBUF, CoreDep, SettingsDep, handle
from ..problems import operation_errors
from ..schemas import REFINE_OPENAPI, RefineResponseJSON

router = APIRouter(tags=["refine"])


@router.post("/v1/refine", summary="Refine an instance segmentation",
             response_model=None, openapi_extra=REFINE_OPENAPI,
             responses={200: {"model": RefineResponseJSON, "description": "the refined segmentation",
                              "content": {PROTOBUF: {"schema": {"type": "string", "format": "binary"}},
                                          "image/png": {"schema": {"type": "string", "format": "binary"}}}},
                        **operation_errors({406: "cannot produce the Accept type",
                                           422: "valid but refused (e.g. more objects than allowed)",
                                           504: "the deadline passed before any result existed"})})
async def refine(request: Request, settings: SettingsDep, core: CoreDep):
    """Multipart: parts `rgb`, `depth` (or `xyz`), `initial` (optional: without it the server's classical
    segmenter makes the initial segmentation, see `notes` and `timings.initial_segmentation`), optional
    `foreground`, and a JSON `params`
    part (intrinsics, depth_scale, tree, budget, seed, outputs). Protobuf: a `rice.v1.RefineRequest`.
    Budgets above the server limits are clamped (see `notes`); images over `max_image_pixels`, bodies over
    `max_payload_bytes` and labels with more than `max_objects` objects are refused. An all-zero `initial`
    is valid: only the Add operation can then find objects (`notes` say what happened)."""
    return await handle(request, settings, core, REFINE)
