"""What every REST request passes outside its route module (``routes/``), in the order it passes it:

- :class:`ObserveMiddleware` (pure ASGI, around every request: keeps disconnects visible): the request
  id, the API-key check (``pipeline.core.ApiKeyCheck``), then, on the way out, one log line and the
  metrics;
- the app's settings / pool / core / metrics as dependencies;
- :func:`handle`, the one REST handler of every operation (refine, score): content negotiation,
  body reading (multipart parts + a JSON ``params`` part, or a protobuf body), the shared pipeline
  (``pipeline.core``), disconnect watching, the reply in the negotiated type.

A route module declares its route (path, OpenAPI text) and calls :func:`handle` with its operation.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from typing import Annotated, Any, Optional

from fastapi import Depends, Request
from fastapi.responses import JSONResponse, Response
from starlette.datastructures import Headers, UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser

from ..config import Settings
from ..errors import InvalidRequest, Unauthenticated
from ..logs import request_id_var
from ..metrics import ServiceMetrics
from ..pipeline import operations
from ..pipeline.core import ApiKeyCheck, RefineCore
from ..pipeline.operations import Blob, Decoded, Operation, new_request_id
from ..pipeline.proto import parse_request_bytes, request_parts, response_message
from ..runtime.pool import WorkerPool
from .problems import problem_response

log = logging.getLogger("rice.api")

PROTOBUF = "application/x-protobuf"
BODY_TYPES = ("multipart/form-data", PROTOBUF, "application/protobuf")


# --------------------------------------------------------------------------- around every request
PUBLIC_PATHS = {"/healthz", "/readyz", "/metrics"}
DOC_PATHS = {"/docs", "/docs/oauth2-redirect", "/openapi.json", "/ui", "/ui/"}
# the docs' and the viewer's static files and the bundled demo frame: public like the docs (the viewer then
# sends the key the user types with every API call)
DOC_PREFIXES = ("/docs/assets/", "/ui/assets/", "/ui/demo/")
KNOWN_ROUTES = {"/v1/refine", "/v1/score", "/v1/models", "/healthz", "/readyz", "/metrics", "/docs", "/openapi.json",
                "/ui"}


class ObserveMiddleware:
    def __init__(self, app, settings: Settings, metrics: ServiceMetrics):
        self.app = app
        self.settings = settings
        self.metrics = metrics
        self.auth = ApiKeyCheck(settings.api_key)

    def _authorized(self, headers: Headers, path: str) -> bool:
        if self.settings.public_probes and (path in PUBLIC_PATHS or path in DOC_PATHS
                                            or path.startswith(DOC_PREFIXES)):
            return True
        return self.auth.allows(headers.get)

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
            label = getattr(route, "path", None) or (path if path in KNOWN_ROUTES else "other")
            dt = time.perf_counter() - t0
            self.metrics.observe_request("rest", label, str(status[0]), dt)
            if label not in PUBLIC_PATHS:
                log.info("http request", extra={"method": scope.get("method"), "path": path, "status": status[0],
                                                "latency_ms": round(dt * 1000, 2),
                                                "request_id": scope["state"].get("request_id", rid)})
            request_id_var.reset(token)


# --------------------------------------------------------------------------- dependencies

def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_pool(request: Request) -> WorkerPool:
    return request.app.state.pool


def get_core(request: Request) -> RefineCore:
    return request.app.state.core


def get_metrics(request: Request) -> ServiceMetrics:
    return request.app.state.metrics


SettingsDep = Annotated[Settings, Depends(get_settings)]
PoolDep = Annotated[WorkerPool, Depends(get_pool)]
CoreDep = Annotated[RefineCore, Depends(get_core)]
MetricsDep = Annotated[ServiceMetrics, Depends(get_metrics)]


# --------------------------------------------------------------------------- one handler of every operation
def negotiate(accept: Optional[str], allowed: tuple[str, ...] = ("json", "protobuf", "png")) -> str:
    """The response type for an Accept header, among ``allowed`` (json | protobuf | png); raises 406."""
    if not accept:
        return "json"
    offers = {"application/json": "json", PROTOBUF: "protobuf", "application/protobuf": "protobuf",
              "image/png": "png", "application/*": "json", "image/*": "png", "*/*": "json"}
    best, best_q = None, 0.0
    for item in accept.split(","):
        parts = [p.strip() for p in item.split(";")]
        q = 1.0
        for p in parts[1:]:
            if p.startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        kind = offers.get(parts[0].lower())
        if kind in allowed and q > best_q:
            best, best_q = kind, q
    if best is None:
        names = {"json": "application/json", "protobuf": PROTOBUF, "png": "image/png"}
        raise InvalidRequest("Accept", f"cannot produce {accept!r}; offer {', '.join(names[k] for k in allowed)}",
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


async def parse_multipart(headers: Headers, body: bytes, max_part: int,
                          image_fields: tuple[str, ...] = operations.IMAGE_FIELDS) -> tuple[dict[str, Blob], Any]:
    """(image blobs by part name, the decoded JSON ``params`` part or {})."""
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
            elif key in image_fields:
                blobs[key] = Blob(data=data)
            else:
                raise InvalidRequest(key, f"unknown part; expected {', '.join(image_fields)}, params")
    finally:
        await form.close()
    return blobs, params


async def read_request(request: Request, settings: Settings, op: Operation) -> tuple[dict[str, Blob], Any, str]:
    """(image blobs, validated options, field prefix) of a multipart or protobuf request body of ``op``.

    Multipart: the image parts and a JSON ``params`` part validated as the operation's options (field
    names ``params.…``); protobuf: the operation's request message (field names are proto paths).
    """
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype not in BODY_TYPES:
        raise InvalidRequest("Content-Type", f"expected multipart/form-data or {PROTOBUF}, got {ctype or 'none'!r}",
                             http_status=415)
    body = await read_body(request, settings.max_payload_bytes)
    if ctype == "multipart/form-data":
        blobs, params = await parse_multipart(request.headers, body, settings.max_payload_bytes, op.image_fields)
        return blobs, operations.parse_options(params, prefix="params.", model=op.options_model), "params."
    blobs, options = request_parts(parse_request_bytes(body, op))
    return blobs, options, ""


async def handle(request: Request, settings: Settings, core: RefineCore, op: Operation) -> Response:
    """One REST request of ``op``: read and decode it, run it on the pool, answer in the negotiated type
    (JSON, protobuf, or for refine a bare labels PNG)."""
    t0 = time.perf_counter()
    want = negotiate(request.headers.get("accept"), allowed=op.replies)
    blobs, options, prefix = await read_request(request, settings, op)
    t_read = time.perf_counter()
    req = await core.decode(blobs, options, prefix=prefix, request_id=request.headers.get("x-request-id"))
    t_dec = time.perf_counter()
    request.scope["state"]["request_id"] = req.request_id
    request_id_var.set(req.request_id)
    try:
        result, timings = await until_disconnect(request, core.run(req, started=t0))
    except ClientGone:
        log.info("client went away; request cancelled")
        return Response(status_code=499)
    timings["read"], timings["decode"] = t_read - t0, t_dec - t_read
    return await core.reply(req, timings, lambda: _reply(want, result, req, timings, t0))


def _reply(want: str, result: Any, req: Decoded, timings: dict[str, float], started: float) -> Response:
    """The reply in the negotiated type: JSON, protobuf, or for refine a bare labels PNG. CPU-bound."""
    if want == "png":  # refine only (op.replies)
        data = operations.encode_outputs(result, ("labels",), "png")
        return Response(data["labels"].data, media_type="image/png", headers={
            "X-Rice-Partial": str(result.partial).lower(), "X-Rice-Num-Objects": str(len(result.objects)),
            "X-Rice-Score": f"{result.score:.6g}", "X-Rice-Model-Version": result.model_version,
            "X-Rice-Notes": json.dumps(req.notes + list(result.notes))})
    if want == "protobuf":
        return Response(response_message(result, req, timings, started).SerializeToString(), media_type=PROTOBUF)
    return JSONResponse(operations.reply_json(result, req, timings, started))


class ClientGone(Exception):
    pass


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
