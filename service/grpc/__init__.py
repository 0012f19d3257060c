"""gRPC front end (grpc.aio), the peer of ``service.api``: ``server`` holds the servicer (``rice.v1.Refiner``:
Refine, RefineStream, Score), the API-key interceptor, health checking and reflection, and
:class:`GrpcServer`, which ``service.server`` starts beside uvicorn. It translates protobuf messages
through ``service.pipeline.proto`` and runs them through ``service.pipeline.core``, like REST does.

(Inside this package ``import grpc`` still names the grpc library: imports are absolute.)
"""

from .server import GrpcServer

__all__ = ["GrpcServer"]
