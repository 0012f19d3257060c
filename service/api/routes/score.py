"""``POST /v1/score``: SGS-Net's estimate of the quality of a segmentation (no refinement)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from ...codecs import SCORE
from ..deps import PROTOBUF, CoreDep, SettingsDep, handle
from ..problems import ERR
from ..schemas import SCORE_OPENAPI, ScoreResponseJSON

router = APIRouter(tags=["score"])


@router.post("/v1/score", summary="Estimate the quality of a segmentation",
             response_model=None, openapi_extra=SCORE_OPENAPI,
             responses={200: {"model": ScoreResponseJSON, "description": "the quality estimate",
                              "content": {PROTOBUF: {"schema": {"type": "string", "format": "binary"}}}},
                        400: {**ERR, "description": "bad input; `field` names it"},
                        401: {**ERR, "description": "missing or wrong API key"},
                        406: {**ERR, "description": "cannot produce the Accept type (JSON or protobuf)"},
                        413: {**ERR, "description": "payload or image over the server limits"},
                        415: {**ERR, "description": "not multipart/form-data or application/x-protobuf"},
                        422: {**ERR, "description": "more objects than allowed"},
                        429: {**ERR, "description": "queue full; retry after Retry-After seconds"},
                        503: {**ERR, "description": "no healthy worker, or shutting down; retry (elsewhere)"},
                        504: {**ERR, "description": "the deadline passed before the score was computed"}})
async def score(request: Request, settings: SettingsDep, core: CoreDep):
    """SGS-Net's estimate, in [0, 1], of 0.8·F + 0.2·F@.75 of `labels` against the (unknown) ground truth,
    DeleteNet's keep probability per mask, and the foreground regions no mask covers: a robot can look
    again before it grasps. Multipart: parts `rgb`, `depth` (or `xyz`), `labels`, optional `foreground`,
    and a JSON `params` part (intrinsics, depth_scale, min_size, deadline_ms, request_id). Protobuf: a
    `rice.v1.ScoreRequest`. Masks under `min_size` are listed with `keep: null` and not scored."""
    return await handle(request, settings, core, SCORE)
