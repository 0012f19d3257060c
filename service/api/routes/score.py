"""``POST /v1/score``: SGS-Net's estimate of the quality of a segmentation (no refinement)."""

from __future__ import annotations

import asyncio
import logging
import time

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from ... import codecs
from ...logs import request_id_var
from ...proto_codec import parse_score_request_bytes, score_request_parts, score_response_message
from ..deps import PROTOBUF, ClientGone, CoreDep, SettingsDep, negotiate, read_request, until_disconnect
from ..problems import ERR
from ..schemas import SCORE_OPENAPI, ScoreResponseJSON

log = logging.getLogger("rice.api")

router = APIRouter(tags=["score"])


def _json(result, req, timings) -> dict:
    s = codecs.score_summary(result, req, timings)
    s["missed_labels"] = codecs.encode_missed(result, req).to_json()
    return s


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
    t0 = time.perf_counter()
    want = negotiate(request.headers.get("accept"), allowed=("json", "protobuf"))
    blobs, options, prefix = await read_request(
        request, settings, image_fields=codecs.SCORE_IMAGE_FIELDS, options_model=codecs.ScoreOptionsIn,
        from_protobuf=lambda body: score_request_parts(parse_score_request_bytes(body)))
    req = await core.decode_score(blobs, options, prefix=prefix, request_id=request.headers.get("x-request-id"))
    request.scope["state"]["request_id"] = req.request_id
    request_id_var.set(req.request_id)
    try:
        result, timings = await until_disconnect(request, core.run_score(req))
    except ClientGone:
        log.info("client went away; request cancelled")
        return Response(status_code=499)
    timings["total"] = time.perf_counter() - t0
    if want == "protobuf":
        msg = await asyncio.to_thread(score_response_message, result, req, timings)
        return Response(msg.SerializeToString(), media_type=PROTOBUF)
    return JSONResponse(await asyncio.to_thread(_json, result, req, timings))
