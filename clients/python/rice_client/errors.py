"""Typed errors: every refused or failed request raises a subclass of :class:`RiceError`.

| class             | REST (problem ``type``)         | gRPC code          | retry? |
| ----------------- | ------------------------------- | ------------------ | ------ |
| BadInput          | 400/413/415/422 invalid-request | INVALID_ARGUMENT   | no: fix ``field`` |
| Unauthenticated   | 401 unauthenticated             | UNAUTHENTICATED    | no: fix the API key |
| Overloaded        | 429 overloaded                  | RESOURCE_EXHAUSTED | after ``retry_after_s`` |
| EngineOutOfMemory | 503 engine-out-of-memory        | RESOURCE_EXHAUSTED | after ``retry_after_s`` |
| NoHealthyWorker   | 503 no-healthy-worker           | UNAVAILABLE        | after ``retry_after_s`` |
| Draining          | 503 draining                    | UNAVAILABLE        | on another replica |
| WorkerFailed      | 502 worker-failed               | UNAVAILABLE        | yes |
| ConnectionFailed  | (no answer: refused, reset)     | UNAVAILABLE        | yes |
| DeadlineExceeded  | 504 deadline-exceeded, or the client's own timeout | DEADLINE_EXCEEDED | with a longer deadline |
| ServerError       | 500 engine-failed               | INTERNAL           | no |

``Overloaded`` / ``EngineOutOfMemory`` share the base :class:`Overloaded`; the four
"unavailable" ones share :class:`Unavailable`. The server names the problem in the
REST ``type`` URI and in the gRPC ``rice-error-type`` trailing metadata; the class is
chosen from that name first, and from the status / code when the server sent none.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional


class RiceError(Exception):
    """A refused or failed request.

    ``status``: the HTTP status (REST); ``code``: the gRPC status name (gRPC, and the REST
    problem's ``grpc_code``); ``field``: the offending input, when there is one;
    ``retry_after_s``: how long to wait before retrying, when retrying can help;
    ``type``: the problem type as the server sent it (a URI over REST, its last part over gRPC).
    """

    retryable = False

    def __init__(self, message: str, *, status: Optional[int] = None, code: Optional[str] = None,
                 field: Optional[str] = None, retry_after_s: Optional[float] = None, type: Optional[str] = None):
        super().__init__(message)
        self.message, self.status, self.code, self.field = message, status, code, field
        self.retry_after_s, self.type = retry_after_s, type

    @property
    def slug(self) -> Optional[str]:
        """The problem name without the URI prefix (``overloaded``, ``draining``, …)."""
        return self.type.rsplit("/", 1)[-1] if self.type else None

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(status={self.status}, code={self.code}, field={self.field!r}, "
                f"retry_after_s={self.retry_after_s}, message={self.message!r})")


class BadInput(RiceError):
    """The request itself is wrong (corrupt image, wrong shape, out-of-range parameter, too large);
    ``field`` names the input. Retrying the same request cannot succeed."""


class Unauthenticated(RiceError):
    """Missing or wrong API key."""


class Overloaded(RiceError):
    """The server's queue is full: retry after ``retry_after_s`` seconds (or on another replica)."""

    retryable = True


class EngineOutOfMemory(Overloaded):
    """The engine ran out of (GPU) memory on this request; a retry later, or with a smaller budget, can succeed."""


class Unavailable(RiceError):
    """No answer could be had from this server now; a retry (after ``retry_after_s``) can succeed."""

    retryable = True


class NoHealthyWorker(Unavailable):
    """The server is up but no worker can take the request (loading, restarting)."""


class Draining(Unavailable):
    """The server is shutting down; retry on another replica."""


class WorkerFailed(Unavailable):
    """The worker died twice on this request."""


class ConnectionFailed(Unavailable):
    """The server could not be reached (connection refused or reset, name not resolved, TLS failure)."""


class DeadlineExceeded(RiceError):
    """The deadline passed before any result existed (a refinement cut short by its deadline is
    not an error: it comes back with ``partial`` set)."""


class ServerError(RiceError):
    """The engine or the server failed on this request."""


_BY_SLUG: dict[str, type[RiceError]] = {
    "invalid-request": BadInput, "unauthenticated": Unauthenticated, "overloaded": Overloaded,
    "engine-out-of-memory": EngineOutOfMemory, "no-healthy-worker": NoHealthyWorker, "draining": Draining,
    "worker-failed": WorkerFailed, "deadline-exceeded": DeadlineExceeded, "engine-failed": ServerError,
    "internal": ServerError,
}
_BY_CODE: dict[str, type[RiceError]] = {
    "INVALID_ARGUMENT": BadInput, "UNAUTHENTICATED": Unauthenticated, "RESOURCE_EXHAUSTED": Overloaded,
    "UNAVAILABLE": Unavailable, "DEADLINE_EXCEEDED": DeadlineExceeded, "INTERNAL": ServerError,
}


def _by_status(status: int) -> type[RiceError]:
    if status == 401:
        return Unauthenticated
    if status == 429:
        return Overloaded
    if status == 504:
        return DeadlineExceeded
    if status in (502, 503):
        return Unavailable
    if 400 <= status < 500:
        return BadInput
    if status >= 500:
        return ServerError
    return RiceError


def error_class(*, type: Optional[str] = None, status: Optional[int] = None,
                code: Optional[str] = None) -> type[RiceError]:
    """The class for a problem name (``type``, URI or bare), else an HTTP status, else a gRPC code."""
    slug = type.rsplit("/", 1)[-1] if type else None
    if slug in _BY_SLUG:
        return _BY_SLUG[slug]
    if status is not None:
        return _by_status(int(status))
    if code is not None:
        return _BY_CODE.get(code, RiceError)
    return RiceError


def make_error(message: str, *, status: Optional[int] = None, code: Optional[str] = None,
               field: Optional[str] = None, retry_after_s: Optional[float] = None,
               type: Optional[str] = None) -> RiceError:
    """An instance of the right :class:`RiceError` subclass."""
    cls = error_class(type=type, status=status, code=code)
    return cls(message, status=status, code=code, field=field, retry_after_s=retry_after_s, type=type)


def from_problem(status: int, problem: Mapping[str, Any], reason: str = "") -> RiceError:
    """A REST ``application/problem+json`` answer (``retry_after_s`` falls back to ``Retry-After``)."""
    return make_error(str(problem.get("detail") or problem.get("title") or reason or f"HTTP {status}"),
                      status=status, code=problem.get("grpc_code"), field=problem.get("field"),
                      retry_after_s=problem.get("retry_after_s"), type=problem.get("type"))


def from_grpc(e: Any) -> RiceError:
    """A ``grpc.RpcError`` (its code, details and ``rice-error-*`` / ``retry-after-ms`` trailing metadata)."""
    try:
        md = dict(e.trailing_metadata() or ())
    except Exception:  # noqa: BLE001 - an error raised before any metadata arrived
        md = {}
    code = e.code().name if e.code() is not None else None
    retry = md.get("retry-after-ms")
    typ = md.get("rice-error-type")
    message = e.details() or str(code)
    if typ is None and code == "UNAVAILABLE":  # the transport's, not the service's: nobody answered
        return ConnectionFailed(message, code=code)
    if typ is None and code == "RESOURCE_EXHAUSTED" and not retry:  # gRPC's own (a message over a size limit)
        return RiceError(message, code=code)
    return make_error(message, code=code, field=md.get("rice-error-field"),
                      retry_after_s=int(retry) / 1000.0 if retry else None, type=typ)
