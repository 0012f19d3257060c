"""gRPC API (grpc.aio) on the API's event loop, in front of the same pool.

``rice.v1.Refiner/Refine``, ``/RefineStream`` and ``/Score``, plus ``grpc.health.v1``
(SERVING only while the pool is ready; NOT_SERVING while loading, degraded
or draining) and server reflection. Status codes mean what they say (see
``service.errors``); errors carry trailing metadata ``retry-after-ms``,
``rice-error-field`` and ``rice-error-type``. The client's gRPC deadline
bounds the request: the engine is told the time left and returns its best
graph so far, flagged ``partial``, rather than failing.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any, AsyncIterator, Callable, Optional

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from rice_client.proto import refiner_pb2 as pb
from rice_client.proto import refiner_pb2_grpc as pb_grpc

from ..config import Settings
from ..errors import InvalidRequest, ServiceError
from ..logs import request_id_var
from ..metrics import ServiceMetrics
from ..pipeline.core import ApiKeyCheck, RefineCore
from ..pipeline.operations import REFINE, SCORE, Operation, new_request_id
from ..pipeline.proto import RESPONSE, error_message, parse_request_bytes, request_parts, response_message
from ..runtime.pool import WorkerPool

log = logging.getLogger("rice.grpc")

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Refiner"].full_name  # rice.v1.Refiner
REFINE_METHOD = f"/{SERVICE_NAME}/Refine"
REFINE_STREAM = f"/{SERVICE_NAME}/RefineStream"
SCORE_METHOD = f"/{SERVICE_NAME}/Score"


def _trailers(err: ServiceError) -> tuple[tuple[str, str], ...]:
    md = [("rice-error-type", err.slug)]
    if err.retry_after_s is not None:
        md.append(("retry-after-ms", str(int(err.retry_after_s * 1000))))
    if err.field:
        md.append(("rice-error-field", err.field))
    return tuple(md)


class Undecodable:
    """Stands in for a request message that did not parse, so the handler answers INVALID_ARGUMENT.

    (With the generated deserializer grpc answers a truncated or corrupt message UNKNOWN, unlogged.)
    """

    request_id = ""

    def __init__(self, error: InvalidRequest):
        self.error = error


def _parser(op: Operation) -> Callable[[bytes], Any]:
    """The deserializer of ``op``'s method: ``pipeline.proto.parse_request_bytes`` (the one parser of a
    request body, REST's too), never raising (see :class:`Undecodable`)."""
    def parse(data: bytes):
        try:
            return parse_request_bytes(data, op)
        except InvalidRequest as e:
            return Undecodable(e)
    return parse


parse_request = _parser(REFINE)  # RefineRequest.FromString that never raises


def add_servicer(servicer: "RefinerServicer", server: grpc.aio.Server) -> None:
    """Like the generated ``add_RefinerServicer_to_server``, with :func:`_parser` deserializers."""
    def kw(op: Operation) -> dict[str, Any]:
        return {"request_deserializer": _parser(op),
                "response_serializer": RESPONSE[op.name].SerializeToString}

    handlers = {"Refine": grpc.unary_unary_rpc_method_handler(servicer.Refine, **kw(REFINE)),
                "RefineStream": grpc.stream_stream_rpc_method_handler(servicer.RefineStream, **kw(REFINE)),
                "Score": grpc.unary_unary_rpc_method_handler(servicer.Score, **kw(SCORE))}
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)


class RefinerServicer(pb_grpc.RefinerServicer):
    def __init__(self, core: RefineCore, settings: Settings, metrics: ServiceMetrics):
        self.core = core
        self.settings = settings
        self.metrics = metrics

    async def _handle(self, request, context: grpc.aio.ServicerContext, t0: float):
        """One RefineRequest or ScoreRequest → its response; raises ServiceError."""
        rid = self._check(request)
        blobs, options = request_parts(request)
        t_read = time.perf_counter()
        req = await self.core.decode(blobs, options, prefix="", request_id=rid)
        t_dec = time.perf_counter()
        result, timings = await self.core.run(req, context.time_remaining(), started=t0)
        # the message itself is parsed before t0 (by the deserializer): its time is in the client's ``wire``
        timings["read"], timings["decode"] = t_read - t0, t_dec - t_read
        return await self.core.reply(req, timings, lambda: response_message(result, req, timings, t0))

    def _check(self, request) -> str:
        """Refuse an undecodable or oversized message; the request id (set as the log context's)."""
        if isinstance(request, Undecodable):
            raise request.error
        size = request.ByteSize()
        if size > self.settings.max_payload_bytes:
            raise InvalidRequest("payload", f"message of {size} bytes over the server limit max_payload_bytes="
                                            f"{self.settings.max_payload_bytes}", http_status=413)
        rid = new_request_id(request.request_id or None)
        request_id_var.set(rid)
        return rid

    def _observe(self, route: str, status: str, t0: float, rid: Optional[str]) -> None:
        dt = time.perf_counter() - t0
        self.metrics.observe_request("grpc", route, status, dt)
        log.info("grpc request", extra={"method": route, "status": status, "latency_ms": round(dt * 1000, 2),
                                        "request_id": rid})

    async def Refine(self, request: pb.RefineRequest, context: grpc.aio.ServicerContext) -> pb.RefineResponse:
        return await self._unary(REFINE_METHOD, request, context)

    async def Score(self, request: pb.ScoreRequest, context: grpc.aio.ServicerContext) -> pb.ScoreResponse:
        """SGS-Net's quality estimate of ``request.labels`` (see ``Refiner.assess``)."""
        return await self._unary(SCORE_METHOD, request, context)

    async def _unary(self, route: str, request, context: grpc.aio.ServicerContext):
        resp, err = await self._answer(route, request, context)
        if err is None:
            return resp
        context.set_trailing_metadata(_trailers(err))
        await context.abort(err.grpc_code, err.message)

    async def _answer(self, route: str, request,
                      context: grpc.aio.ServicerContext) -> tuple[Any, Optional[ServiceError]]:
        """(the response, None) or (None, the error) for one message of any method, with one log line and
        the metrics either way: a unary call aborts with the error, a stream sends it as that frame's answer."""
        t0 = time.perf_counter()
        token = request_id_var.set(request.request_id or None)
        status = "CANCELLED"
        try:
            resp = await self._handle(request, context, t0)
            status = "OK"
            return resp, None
        except ServiceError as e:
            status = e.grpc_code.name
            return None, e
        except asyncio.CancelledError:
            raise
        except Exception:  # noqa: BLE001
            log.exception("unhandled error")
            status = "INTERNAL"
            return None, ServiceError("internal error; see the server log for the request id")
        finally:
            self._observe(route, status, t0, request_id_var.get())
            request_id_var.reset(token)

    async def _one(self, request: pb.RefineRequest, context: grpc.aio.ServicerContext) -> pb.RefineResponse:
        resp, err = await self._answer(REFINE_STREAM, request, context)
        return resp if err is None else error_message(err, request.request_id or None)

    async def RefineStream(self, request_iterator: AsyncIterator[pb.RefineRequest],
                           context: grpc.aio.ServicerContext) -> AsyncIterator[pb.RefineResponse]:
        """Up to ``stream_window`` frames in flight or awaiting their turn; responses leave in arrival order.

        The window bounds what one stream holds (running, queued, or finished but waiting behind an
        earlier frame); when it is full, no more frames are read and gRPC flow control holds the client.
        """
        window = asyncio.Semaphore(self.settings.stream_window)
        pending: asyncio.Queue = asyncio.Queue()

        async def read() -> None:
            try:
                async for req in request_iterator:
                    await window.acquire()
                    pending.put_nowait(asyncio.ensure_future(self._one(req, context)))
            finally:
                pending.put_nowait(None)

        reader = asyncio.ensure_future(read())
        try:
            while (task := await pending.get()) is not None:
                resp = await task
                window.release()
                yield resp
            await reader
        finally:
            reader.cancel()
            while not pending.empty():
                t = pending.get_nowait()
                if t is not None:
                    t.cancel()


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """Requires ``x-api-key`` (or ``authorization: Bearer``) metadata on rice.v1 calls; constant-time compare."""

    def __init__(self, key: str, public_health: bool):
        self.auth = ApiKeyCheck(key)
        self.public_health = public_health

    def _ok(self, details: grpc.HandlerCallDetails) -> bool:
        method = details.method or ""
        if self.public_health and (method.startswith("/grpc.health.") or method.startswith("/grpc.reflection.")):
            return True
        return self.auth.allows(dict(details.invocation_metadata or ()).get)

    async def intercept_service(self, continuation, handler_call_details):
        handler = await continuation(handler_call_details)
        if handler is None or self._ok(handler_call_details):
            return handler
        msg = "missing or wrong API key (x-api-key metadata)"

        async def deny_unary(request, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, msg)

        async def deny_stream(request_iterator, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, msg)
            yield  # pragma: no cover - makes this an async generator

        kw = {"request_deserializer": handler.request_deserializer,
              "response_serializer": handler.response_serializer}
        if handler.request_streaming and handler.response_streaming:
            return grpc.stream_stream_rpc_method_handler(deny_stream, **kw)
        if handler.request_streaming:
            return grpc.stream_unary_rpc_method_handler(deny_unary, **kw)
        if handler.response_streaming:
            return grpc.unary_stream_rpc_method_handler(deny_stream, **kw)
        return grpc.unary_unary_rpc_method_handler(deny_unary, **kw)


class GrpcServer:
    """The grpc.aio server, its health servicer, and readiness updates from the pool."""

    def __init__(self, settings: Settings, pool: WorkerPool, metrics: ServiceMetrics,
                 core: Optional[RefineCore] = None):
        self.settings = settings
        self.pool = pool
        limit = 2 * settings.max_payload_bytes + (1 << 20)
        options = [("grpc.max_receive_message_length", limit),
                   ("grpc.max_send_message_length", max(limit, 4 * settings.max_payload_bytes)),
                   ("grpc.so_reuseport", 0)]
        if settings.grpc_max_connection_age_s:
            options += [("grpc.max_connection_age_ms", int(settings.grpc_max_connection_age_s * 1000)),
                        ("grpc.max_connection_age_grace_ms", int(settings.grpc_max_connection_age_grace_s * 1000))]
        interceptors = [ApiKeyInterceptor(settings.api_key, settings.public_probes)] if settings.api_key else []
        self.server = grpc.aio.server(options=options, interceptors=interceptors)
        add_servicer(RefinerServicer(core or RefineCore(settings, pool, metrics), settings, metrics), self.server)
        self.health = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), self.server)
        self.port: Optional[int] = None
        self._serving: Optional[bool] = None

    def bind(self, host: str, port: int) -> int:
        addr = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        if self.settings.tls_cert_file and self.settings.tls_key_file:
            with open(self.settings.tls_key_file, "rb") as k, open(self.settings.tls_cert_file, "rb") as c:
                creds = grpc.ssl_server_credentials([(k.read(), c.read())])
            self.port = self.server.add_secure_port(addr, creds)
        else:
            self.port = self.server.add_insecure_port(addr)
        if not self.port:
            raise OSError(f"gRPC could not bind {addr}")
        return self.port

    async def start(self) -> None:
        await self.server.start()
        await self.update_health()

    async def update_health(self) -> None:
        serving = self.pool.ready
        if serving == self._serving:
            return
        self._serving = serving
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)

    async def stop(self, grace_s: float) -> None:
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace_s)
