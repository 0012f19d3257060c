"""RFC 7807 ``application/problem+json`` errors, and the app's exception handlers."""

from __future__ import annotations

import logging
import math
from typing import Optional
from urllib.parse import quote

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from ..errors import InvalidRequest, ServiceError
from ..logs import request_id_var

log = logging.getLogger("rice.api")

PROBLEM = "application/problem+json"


class Problem(BaseModel):
    type: str
    title: str
    status: int
    detail: str
    field: Optional[str] = None
    retry_after_s: Optional[float] = None
    request_id: Optional[str] = None
    grpc_code: Optional[str] = None


ERR = {"model": Problem, "content": {PROBLEM: {}}}
# the errors every operation's route (refine, score) may answer, as OpenAPI ``responses`` entries
OPERATION_ERRORS = {400: "bad input; `field` names it", 401: "missing or wrong API key",
                    413: "payload or image over the server limits",
                    415: "not multipart/form-data or application/x-protobuf",
                    429: "queue full; retry after Retry-After seconds",
                    503: "no healthy worker, or shutting down; retry (elsewhere)"}


def operation_errors(own: dict[int, str]) -> dict[int, dict]:
    """The ``responses`` entries of an operation's route: :data:`OPERATION_ERRORS` and its ``own``
    (status → description), in status order."""
    described = {**OPERATION_ERRORS, **own}
    return {status: {**ERR, "description": described[status]} for status in sorted(described)}


def problem_response(err: ServiceError, request: Optional[Request] = None) -> JSONResponse:
    rid = request_id_var.get()
    headers = {}
    if err.retry_after_s is not None:
        headers["Retry-After"] = str(max(1, math.ceil(err.retry_after_s)))
    if err.field:  # a client-chosen name (an unknown part or key): percent-encoded to stay a valid header value
        headers["X-Rice-Error-Field"] = quote(err.field, safe="._:-[]")
    return JSONResponse(err.problem(instance=request.url.path if request else None, request_id=rid),
                        status_code=err.http_status, media_type=PROBLEM, headers=headers)


def install_handlers(app: FastAPI) -> None:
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
