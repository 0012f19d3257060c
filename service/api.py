"""REST API (FastAPI): ``POST /v1/refine``, health, readiness, metrics, model info.

``POST /v1/refine`` takes multipart (``rgb``, ``depth`` or ``xyz``, ``initial``,
optional ``foreground``, a JSON ``params`` part) or a protobuf
``rice.v1.RefineRequest`` body (``Content-Type: application/x-protobuf``) and
answers by ``Accept``: JSON (base64 PNGs; the default), protobuf
(``application/x-protobuf``) or the bare labels PNG (``image/png``, with the
summary in ``X-Rice-*`` headers). Errors are RFC 7807 ``application/problem+json``
naming the field.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
import time
from typing import Any, Optional
from urllib.parse import quote

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, Field
from starlette.datastructures import Headers, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect

import rice_engine
from rice_engine.types import RefineParams

from . import codecs
from .codecs import Blob, new_request_id
from .config import Settings
from .core import RefineCore
from .errors import InvalidRequest, ServiceError, Unauthenticated
from .logs import request_id_var
from .metrics import ServiceMetrics
from .pool import WorkerPool
from .proto_codec import parse_request_bytes, request_parts, response_message

log = logging.getLogger("rice.api")

PROTOBUF = "application/x-protobuf"
PROBLEM = "application/problem+json"
PUBLIC_PATHS = {"/healthz", "/readyz", "/metrics"}
DOC_PATHS = {"/docs", "/docs/oauth2-redirect", "/openapi.json", "/redoc"}
_KNOWN_ROUTES = {"/v1/refine", "/v1/models", "/healthz", "/readyz", "/metrics", "/docs", "/openapi.json"}


# --------------------------------------------------------------------------- response models (docs only)
class ImageOut(BaseModel):
    encoding: str = Field(description="png, or raw (little-endian float32)", examples=["png"])
    data: str = Field(description="base64 of the PNG / raw bytes")
    dtype: Optional[str] = Field(None, description="raw only", examples=["float32"])
    shape: Optional[list[int]] = Field(None, description="raw only: [H, W]")


class ObjectOut(BaseModel):
    id: int
    area: int
    bbox: list[int] = Field(description="x0, y0, x1, y1 (exclusive)")
    confidence: float = Field(description="fraction of tree leaves holding this mask")
    op: str = Field(description="initial, split, merge or add")


class RefineResponseJSON(BaseModel):
    request_id: str
    model_version: str
    width: int
    height: int
    num_objects: int
    labels: Optional[ImageOut] = Field(None, description="uint16 PNG, ids 1..N")
    uncertainty: Optional[ImageOut] = Field(None, description="uint8 PNG (× 255) or raw float32")
    contour_mean: Optional[ImageOut] = None
    objects: list[ObjectOut]
    score: float
    stats: dict[str, Any]
    timings: dict[str, float] = Field(description="seconds per engine stage, plus queue_wait, worker, service, total")
    partial: bool = Field(description="the deadline ended the search; the best graph so far")
    notes: list[str] = Field(description="e.g. budgets clamped to server limits")


class Problem(BaseModel):
    type: str
    title: str
    status: int
    detail: str
    field: Optional[str] = None
    retry_after_s: Optional[float] = None
    request_id: Optional[str] = None
    grpc_code: Optional[str] = None


_ERR = {"model": Problem, "content": {PROBLEM: {}}}
REFINE_OPENAPI = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["rgb", "initial"],
                    "properties": {
                        "rgb": {"type": "string", "format": "binary", "description": "PNG/JPEG, or .npy uint8 H×W×3"},
                        "depth": {"type": "string", "format": "binary",
                                  "description": "uint16 PNG (× params.depth_scale metres) or .npy float32 metres"},
                        "xyz": {"type": "string", "format": "binary", "description": ".npy float32 H×W×3 metres"},
                        "initial": {"type": "string", "format": "binary", "description": "uint8/uint16 label PNG"},
                        "foreground": {"type": "string", "format": "binary", "description": "mask PNG (non-zero)"},
                        "params": {"type": "string", "description": "JSON object, see RefineOptions",
                                   "example": json.dumps(codecs.PARAMS_EXAMPLE)},
                    },
                },
                "encoding": {"params": {"contentType": "application/json"}},
            },
            PROTOBUF: {"schema": {"type": "string", "format": "binary",
                                  "description": "a serialized rice.v1.RefineRequest"}},
        },
    },
}


# --------------------------------------------------------------------------- helpers
def problem_response(err: ServiceError, request: Optional[Request] = None) -> JSONResponse:
    rid = request_id_var.get()
    headers = {}
    if err.retry_after_s is not None:
        headers["Retry-After"] = str(max(1, math.ceil(err.retry_after_s)))
    if err.field:  # a client-chosen name (an unknown part or key): percent-encoded to stay a valid header value
        headers["X-Rice-Error-Field"] = quote(err.field, safe="._:-[]")
    return JSONResponse(err.problem(instance=request.url.path if request else None, request_id=rid),
                        status_code=err.http_status, media_type=PROBLEM, headers=headers)


def negotiate(accept: Optional[str]) -> str:
    """The response type for an Accept header: json | protobuf | png; raises 406."""
    if not accept:
        return "json"
    offers = {"application/json": "json", PROTOBUF: "protobuf", "application/protobuf": "protobuf",
              "image/png": "png", "application/*": "json", "image/*": "png", "*/*": "json"}
    best, best_q = None, 0.0
    for i, item in enumerate(accept.split(",")):
        parts = [p.strip() for p in item.split(";")]
        q = 1.0
        for p in parts[1:]:
            if p.startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        kind = offers.get(parts[0].lower())
        if kind and q > best_q:
            best, best_q = kind, q
    if best is None:
        raise InvalidRequest("Accept", f"cannot produce {accept!r}; offer application/json, {PROTOBUF}, image/png",
                             http_status=406)
    return best


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, refusing more than ``limit`` bytes (413) whatever Content-Length says.

    A refused body is still read (and dropped) up to 4 × ``limit`` so that the
    client, still sending, can read the 413 instead of a reset connection.
    """
    cl = request.headers.get("content-length")
    over = False
    if cl is not None:
        try:
            over = int(cl) > limit
        except ValueError:
            raise InvalidRequest("Content-Length", f"not a number: {cl!r}") from None
    chunks, n = [], 0
    try:
        async for chunk in request.stream():
            n += len(chunk)
            if n > limit:
                over = True
                chunks.clear()
            if over:
                if n > 4 * limit:
                    break
                continue
            chunks.append(chunk)
    except Exception:  # noqa: BLE001 - a client that vanishes mid-body
        if not over:
            raise
    if over:
        raise InvalidRequest("payload", f"request body over the server limit max_payload_bytes={limit}",
                             http_status=413)
    return b"".join(chunks)


async def parse_multipart(headers: Headers, body: bytes, max_part: int) -> tuple[dict[str, Blob], codecs.OptionsIn]:
    async def stream():
        yield body

    try:
        form = await MultiPartParser(headers, stream(), max_files=8, max_fields=8, max_part_size=max_part).parse()
    except MultiPartException as e:
        raise InvalidRequest("body", f"malformed multipart body: {e.message}") from None
    blobs: dict[str, Blob] = {}
    params: Any = {}
    try:
        seen = set()
        for key, value in form.multi_items():
            if key in seen:
                raise InvalidRequest(key, "given more than once")
            seen.add(key)
            data = await value.read() if isinstance(value, UploadFile) else value.encode("utf-8")
            if key == "params":
                try:
                    params = json.loads(data.decode("utf-8")) if data.strip() else {}
                except (UnicodeDecodeError, json.JSONDecodeError) as e:
                    raise InvalidRequest("params", f"not valid JSON: {e}") from None
                except RecursionError:  # e.g. 100000 × "[": json.loads recurses once per level
                    raise InvalidRequest("params", "JSON nested too deeply") from None
            elif key in codecs.IMAGE_FIELDS:
                blobs[key] = Blob(data=data)
            else:
                raise InvalidRequest(key, f"unknown part; expected {', '.join(codecs.IMAGE_FIELDS)}, params")
    finally:
        await form.close()
    return blobs, codecs.parse_options(params, prefix="params.")


async def until_disconnect(request: Request, coro) -> Any:
    """Await ``coro``; cancel it if the client disconnects first (the pool then cancels the work)."""
    task = asyncio.ensure_future(coro)

    async def watch() -> None:
        while True:
            msg = await request.receive()
            if msg["type"] == "http.disconnect":
                return

    watcher = asyncio.ensure_future(watch())
    try:
        done, _ = await asyncio.wait({task, watcher}, return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        task.cancel()
        watcher.cancel()
        raise
    if task in done:
        watcher.cancel()
        return task.result()
    task.cancel()
    try:
        await task
    except (asyncio.CancelledError, Exception):  # noqa: BLE001
        pass
    raise ClientGone()


class ClientGone(Exception):
    pass


# --------------------------------------------------------------------------- middleware
class ObserveMiddleware:
    """Request ids, API-key check, one log line and metrics per request (pure ASGI: keeps disconnects visible)."""

    def __init__(self, app, settings: Settings, metrics: ServiceMetrics):
        self.app = app
        self.settings = settings
        self.metrics = metrics
        self.key = settings.api_key.encode() if settings.api_key else None

    def _authorized(self, headers: Headers, path: str) -> bool:
        if self.key is None or (self.settings.public_probes and (path in PUBLIC_PATHS or path in DOC_PATHS)):
            return True
        given = headers.get("x-api-key")
        if given is None:
            auth = headers.get("authorization", "")
            if auth[:7].lower() == "bearer ":
                given = auth[7:].strip()
        return given is not None and hmac.compare_digest(given.encode(), self.key)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        headers = Headers(scope=scope)
        try:
            rid = new_request_id(headers.get("x-request-id"), "X-Request-Id")
            bad_rid = None
        except InvalidRequest as e:
            rid, bad_rid = new_request_id(), e
        scope.setdefault("state", {})["request_id"] = rid
        token = request_id_var.set(rid)
        status = [500]

        async def send_wrapper(msg):
            if msg["type"] == "http.response.start":
                status[0] = msg["status"]
                msg = dict(msg)
                msg["headers"] = list(msg.get("headers", [])) + [
                    (b"x-request-id", str(scope["state"].get("request_id", rid)).encode())]
            await send(msg)

        path = scope.get("path", "")
        try:
            if bad_rid is not None:
                await problem_response(bad_rid)(scope, receive, send_wrapper)
            elif not self._authorized(headers, path):
                await problem_response(Unauthenticated("missing or wrong API key (X-API-Key or "
                                                       "Authorization: Bearer)"))(scope, receive, send_wrapper)
            else:
                await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", None) or (path if path in _KNOWN_ROUTES else "other")
            dt = time.perf_counter() - t0
            self.metrics.requests.labels("rest", label, str(status[0])).inc()
            self.metrics.latency.labels("rest", label).observe(dt)
            if label not in PUBLIC_PATHS:
                log.info("http request", extra={"method": scope.get("method"), "path": path, "status": status[0],
                                                "latency_ms": round(dt * 1000, 2),
                                                "request_id": scope["state"].get("request_id", rid)})
            request_id_var.reset(token)


# --------------------------------------------------------------------------- the app
def create_app(settings: Settings, pool: WorkerPool, metrics: ServiceMetrics) -> FastAPI:
    core = RefineCore(settings, pool, metrics)
    app = FastAPI(
        title="RICE refinement service",
        version=rice_engine.__version__,
        description=("Refines instance masks of unseen objects in cluttered RGB-D scenes (RICE, CoRL 2021). "
                     "Send an RGB-D frame and an initial segmentation; get a refined segmentation, per-pixel "
                     "contour uncertainty and per-object confidence. The same API exists over gRPC "
                     "(rice.v1.Refiner)."),
    )
    app.add_middleware(ObserveMiddleware, settings=settings, metrics=metrics)

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        return problem_response(exc, request)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        err = ServiceError(str(exc.detail), http_status=exc.status_code)
        err.title, err.slug = ("Not found", "not-found") if exc.status_code == 404 else ("HTTP error", "http")
        return problem_response(err, request)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        e = exc.errors()[0] if exc.errors() else {"loc": ("request",), "msg": "invalid"}
        return problem_response(InvalidRequest(".".join(str(x) for x in e["loc"]), e["msg"]), request)

    @app.exception_handler(ClientDisconnect)
    async def _gone(request: Request, exc: ClientDisconnect):
        log.info("client went away while sending its request")
        return Response(status_code=499)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.exception("unhandled error")
        return problem_response(ServiceError("internal error; see the server log for the request id"), request)

    @app.post("/v1/refine", summary="Refine an instance segmentation",
              response_model=None, openapi_extra=REFINE_OPENAPI,
              responses={200: {"model": RefineResponseJSON, "description": "the refined segmentation",
                               "content": {PROTOBUF: {"schema": {"type": "string", "format": "binary"}},
                                           "image/png": {"schema": {"type": "string", "format": "binary"}}}},
                         400: {**_ERR, "description": "bad input; `field` names it"},
                         401: {**_ERR, "description": "missing or wrong API key"},
                         406: {**_ERR, "description": "cannot produce the Accept type"},
                         413: {**_ERR, "description": "payload or image over the server limits"},
                         415: {**_ERR, "description": "not multipart/form-data or application/x-protobuf"},
                         422: {**_ERR, "description": "valid but refused (e.g. more objects than allowed)"},
                         429: {**_ERR, "description": "queue full; retry after Retry-After seconds"},
                         503: {**_ERR, "description": "no healthy worker, or shutting down; retry (elsewhere)"},
                         504: {**_ERR, "description": "the deadline passed before any result existed"}})
    async def refine(request: Request):
        """Multipart: parts `rgb`, `depth` (or `xyz`), `initial`, optional `foreground`, and a JSON `params`
        part (intrinsics, depth_scale, tree, budget, seed, outputs). Protobuf: a `rice.v1.RefineRequest`.
        Budgets above the server limits are clamped (see `notes`); images over `max_image_pixels`, bodies over
        `max_payload_bytes` and labels with more than `max_objects` objects are refused."""
        t0 = time.perf_counter()
        want = negotiate(request.headers.get("accept"))
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype not in ("multipart/form-data", PROTOBUF, "application/protobuf"):
            raise InvalidRequest("Content-Type", f"expected multipart/form-data or {PROTOBUF}, got {ctype or 'none'!r}",
                                 http_status=415)
        body = await read_body(request, settings.max_payload_bytes)
        header_rid = request.headers.get("x-request-id")
        if ctype == "multipart/form-data":
            blobs, options = await parse_multipart(request.headers, body, settings.max_payload_bytes)
            prefix = "params."
        else:
            blobs, options = request_parts(parse_request_bytes(body))
            prefix = ""
        del body
        req = await core.decode(blobs, options, prefix=prefix, request_id=header_rid)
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

    @app.get("/healthz", summary="Liveness: the process answers (independent of model loading)")
    async def healthz():
        return {"status": "alive"}

    @app.get("/readyz", summary="Readiness: workers loaded and healthy, queue not saturated, not draining",
             responses={503: {"description": "not ready (same body)"}})
    async def readyz():
        snap = pool.snapshot()
        return JSONResponse(snap, status_code=200 if snap["ready"] else 503)

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def metrics_route():
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/models", summary="Model version, devices and limits")
    async def models():
        snap = pool.snapshot()
        return {
            "model_version": snap["model_version"],
            "engine": settings.engine,
            "weights": settings.weights or "shipped",
            "devices": [{"slot": w["slot"], "device": w["device"], "state": w["state"]} for w in snap["workers"]],
            "limits": {k: getattr(settings, k) for k in (
                "max_payload_bytes", "max_image_pixels", "max_objects", "max_nodes", "max_edges", "max_iterations",
                "max_branch", "max_perturbations", "max_deadline_ms", "default_deadline_ms", "queue_size")},
            "limits_policy": {"clamped": ["budget.max_nodes", "budget.max_edges", "budget.deadline_ms",
                                          "tree.iterations", "tree.branch", "tree.perturbations"],
                              "rejected": ["max_payload_bytes (413)", "max_image_pixels (413)",
                                           "max_objects (422)"]},
            "defaults": RefineParams().to_dict(),
        }

    return app
