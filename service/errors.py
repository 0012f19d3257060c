"""The errors a request can end in, each with one HTTP status and one gRPC code.

Overload, no healthy worker, draining and deadline are distinct classes with
distinct messages and codes (TorchServe answers all of them with the same 503):

| error            | HTTP | gRPC               | retry hint |
| ---------------- | ---- | ------------------ | ---------- |
| InvalidRequest   | 400/413/415/422 | INVALID_ARGUMENT | no |
| Unauthenticated  | 401  | UNAUTHENTICATED    | no         |
| Overloaded       | 429  | RESOURCE_EXHAUSTED | yes        |
| EngineOutOfMemory| 503  | RESOURCE_EXHAUSTED | yes        |
| NoHealthyWorker  | 503  | UNAVAILABLE        | yes        |
| Draining         | 503  | UNAVAILABLE        | yes        |
| DeadlineExceeded | 504  | DEADLINE_EXCEEDED  | no         |
| WorkerFailed     | 502  | UNAVAILABLE        | yes        |
| EngineFailed     | 500  | INTERNAL           | no         |
"""

from __future__ import annotations

from typing import Optional

import grpc

PROBLEM_BASE = "https://rice.example/problems/"


class ServiceError(Exception):
    http_status: int = 500
    grpc_code: grpc.StatusCode = grpc.StatusCode.INTERNAL
    slug: str = "internal"
    title: str = "Internal error"

    def __init__(self, message: str, *, field: Optional[str] = None, retry_after_s: Optional[float] = None,
                 http_status: Optional[int] = None):
        super().__init__(message)
        self.message = message
        self.field = field
        self.retry_after_s = retry_after_s
        if http_status is not None:
            self.http_status = http_status

    @property
    def type_uri(self) -> str:
        return PROBLEM_BASE + self.slug

    def problem(self, instance: Optional[str] = None, request_id: Optional[str] = None) -> dict:
        """RFC 7807 problem details."""
        d: dict = {"type": self.type_uri, "title": self.title, "status": self.http_status, "detail": self.message}
        if self.field:
            d["field"] = self.field
        if self.retry_after_s is not None:
            d["retry_after_s"] = self.retry_after_s
        if instance:
            d["instance"] = instance
        if request_id:
            d["request_id"] = request_id
        d["grpc_code"] = self.grpc_code.name
        return d


class InvalidRequest(ServiceError):
    http_status = 400
    grpc_code = grpc.StatusCode.INVALID_ARGUMENT
    slug = "invalid-request"
    title = "Invalid request"

    def __init__(self, field: str, message: str, *, http_status: int = 400):
        super().__init__(f"{field}: {message}", field=field, http_status=http_status)
        self.reason = message


class Unauthenticated(ServiceError):
    http_status = 401
    grpc_code = grpc.StatusCode.UNAUTHENTICATED
    slug = "unauthenticated"
    title = "Missing or wrong API key"


class Overloaded(ServiceError):
    http_status = 429
    grpc_code = grpc.StatusCode.RESOURCE_EXHAUSTED
    slug = "overloaded"
    title = "Queue full"


class EngineOutOfMemory(ServiceError):
    http_status = 503
    grpc_code = grpc.StatusCode.RESOURCE_EXHAUSTED
    slug = "engine-out-of-memory"
    title = "The engine ran out of memory"


class NoHealthyWorker(ServiceError):
    http_status = 503
    grpc_code = grpc.StatusCode.UNAVAILABLE
    slug = "no-healthy-worker"
    title = "No healthy worker"


class Draining(ServiceError):
    http_status = 503
    grpc_code = grpc.StatusCode.UNAVAILABLE
    slug = "draining"
    title = "Server shutting down"


class DeadlineExceeded(ServiceError):
    http_status = 504
    grpc_code = grpc.StatusCode.DEADLINE_EXCEEDED
    slug = "deadline-exceeded"
    title = "Deadline exceeded"


class WorkerFailed(ServiceError):
    http_status = 502
    grpc_code = grpc.StatusCode.UNAVAILABLE
    slug = "worker-failed"
    title = "Worker died"


class EngineFailed(ServiceError):
    http_status = 500
    grpc_code = grpc.StatusCode.INTERNAL
    slug = "engine-failed"
    title = "The engine failed"


ALL_ERRORS = (InvalidRequest, Unauthenticated, Overloaded, EngineOutOfMemory, NoHealthyWorker, Draining,
              DeadlineExceeded, WorkerFailed, EngineFailed)
