"""The generated protobuf / gRPC code of ``protos/rice/v1/refiner.proto``: the public face of it.

``refiner_pb2`` (the messages) and ``refiner_pb2_grpc`` (the stub and servicer). The one
generated copy lives in ``rice_client._proto.rice.v1`` (written there by ``make protos``,
importable there as before); the server and any other user import it from here::

    from rice_client.proto import refiner_pb2 as pb, refiner_pb2_grpc as pb_grpc
"""

from ._proto.rice.v1 import refiner_pb2, refiner_pb2_grpc

__all__ = ["refiner_pb2", "refiner_pb2_grpc"]
