"""What the routes share: the app's settings / pool / core / metrics as dependencies, content
negotiation, body reading, multipart parsing, disconnect watching, and :func:`handle`, the one
REST handler of every operation (refine, score): wire format → typed request → the shared
pipeline (``core``) → typed result → wire format."""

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

from .. import codecs
from ..codecs import Blob, Operation
from ..config import Settings
from ..core import RefineCore
from ..errors import InvalidRequest
from ..logs import request_id_var
from ..metrics import ServiceMetrics
from ..runtime.pool import WorkerPool
from ..proto_codec import parse_request_bytes, request_parts, response_message

log = logging.getLogger("rice.api")

PROTOBUF = "application/x-protobuf"
BODY_TYPES = ("multipart/form-data", PROTOBUF, "application/protobuf")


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
                          image_fields: tuple[str, ...] = codecs.IMAGE_FIELDS) -> tuple[dict[str, Blob], Any]:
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
        return blobs, codecs.parse_options(params, prefix="params.", model=op.options_model), "params."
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
    t_enc = time.perf_counter()
    if want == "png":  # refine only (op.replies)
        data = await asyncio.to_thread(codecs.encode_outputs, result, ("labels",), "png")
        reply = Response(data["labels"].data, media_type="image/png", headers={
            "X-Rice-Partial": str(result.partial).lower(), "X-Rice-Num-Objects": str(len(result.objects)),
            "X-Rice-Score": f"{result.score:.6g}", "X-Rice-Model-Version": result.model_version,
            "X-Rice-Notes": json.dumps(req.notes + list(result.notes))})
    elif want == "protobuf":
        msg = await asyncio.to_thread(response_message, result, req, timings, t0)
        reply = Response(msg.SerializeToString(), media_type=PROTOBUF)
    else:
        reply = JSONResponse(await asyncio.to_thread(codecs.reply_json, result, req, timings, t0))  # renders here
    core.reply_sent(req, timings, time.perf_counter() - t_enc)
    return reply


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
