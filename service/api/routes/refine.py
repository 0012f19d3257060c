"""``POST /v1/refine``: refine an instance segmentation."""

from __future__ import annotations

import asyncio
import json
import logging
import time

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from ... import codecs
from ...logs import request_id_var
from ...proto_codec import parse_request_bytes, request_parts, response_message
from ..deps import PROTOBUF, ClientGone, CoreDep, SettingsDep, negotiate, read_request, until_disconnect
from ..problems import ERR
from ..schemas import REFINE_OPENAPI, RefineResponseJSON

log = logging.getLogger("rice.api")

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
    """Multipart: parts `rgb`, `depth` (or `xyz`), `initial`, optional `foreground`, and a JSON `params`
    part (intrinsics, depth_scale, tree, budget, seed, outputs). Protobuf: a `rice.v1.RefineRequest`.
    Budgets above the server limits are clamped (see `notes`); images over `max_image_pixels`, bodies over
    `max_payload_bytes` and labels with more than `max_objects` objects are refused. An all-zero `initial`
    is valid: only the Add operation can then find objects (`notes` say what happened)."""
    t0 = time.perf_counter()
    want = negotiate(request.headers.get("accept"))
    blobs, options, prefix = await read_request(
        request, settings, image_fields=codecs.IMAGE_FIELDS, options_model=codecs.OptionsIn,
        from_protobuf=lambda body: request_parts(parse_request_bytes(body)))
    req = await core.decode(blobs, options, prefix=prefix, request_id=request.headers.get("x-request-id"))
    request.scope["state"]["request_id"] = req.request_id
    request_id_var.set(req.request_id)
    try:
        result, timings = await until_disconnect(request, core.run(req))
    except ClientGone:
        log.info("client went away; request cancelled")
        return Response(status_code=499)
    timings["total"] = time.perf_counter() - t0
    if want == "png":
        data = await asyncio.to_thread(codecs.encode_outputs, result, ("labels",), "png")
        return Response(data["labels"].data, media_type="image/png", headers={
            "X-Rice-Partial": str(result.partial).lower(), "X-Rice-Num-Objects": str(len(result.objects)),
            "X-Rice-Score": f"{result.score:.6g}", "X-Rice-Model-Version": result.model_version,
            "X-Rice-Notes": json.dumps(req.notes + list(result.notes))})
    if want == "protobuf":
        msg = await asyncio.to_thread(response_message, result, req, timings)
        return Response(msg.SerializeToString(), media_type=PROTOBUF)
    enc = await asyncio.to_thread(codecs.encode_outputs, result, req.outputs, req.float_encoding)
    s = codecs.summary(result, req, timings)
    s.update({k: v.to_json() for k, v in enc.items()})
    return JSONResponse(s)
