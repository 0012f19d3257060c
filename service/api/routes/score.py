"""``POST /v1/score``: SGS-Net's estimate of the quality of a segmentation (no refinement)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from ...pipeline.operations import SCORE
from ..deps import PROTOBUF, CoreDep, SettingsDep, handle
from ..problems import operation_errors
from ..schemas import SCORE_OPENAPI, ScoreResponseJSON

router = APIRouter(tags=["score"])


@router.post("/v1/score", summary="Estimate the quality of a segmentation",
             response_model=None, openapi_extra=SCORE_OPENAPI,
             responses={200: {"model": ScoreResponseJSON, "description": "the quality estimate",
                              "content": {PROTOBUF: {"schema": {"type": "string", "format": "binary"}}}},
                        **operation_errors({406: "cannot produce the Accept type (JSON or protobuf)",
                                           422: "more objects than allowed",
                                           504: "the deadline passed before the score was computed"})})
async def score(request: Request, settings: SettingsDep, core: CoreDep):
    """SGS-Net's estimate, in [0, 1], of the quality of `labels` against the (unknown) ground truth (its
    training target: 0.5·Fn + 0.5·Fn@.75 for the shipped weights, the paper's 0.8·F + 0.2·F@.75 otherwise)
    (less the checkpoint's seam and outline terms: the score the search compares),
    DeleteNet's keep probability per mask, and the foreground regions no mask covers: a robot can look
    again before it grasps. Multipart: parts `rgb`, `depth` (or `xyz`), `labels`, optional `foreground`,
    and a JSON `params` part (intrinsics, depth_scale, min_size, deadline_ms, request_id). Protobuf: a
    `rice.v1.ScoreRequest`. Masks under `min_size` are listed with `keep: null` and not scored."""
    return await handle(request, settings, core, SCORE)
