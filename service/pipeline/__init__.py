"""What both front ends (``service.api``, ``service.grpc``) share, between their wire formats and the
worker runtime:

- ``operations`` — the operations (``REFINE``, ``SCORE``): options schema, typed requests, decoding and
  validation, the typed result's images and JSON reply;
- ``proto``      — ``rice.v1`` protobuf messages ↔ the typed request / result;
- ``core``       — :class:`RefineCore` (admit, decode off the loop, deadline, pool, reply bookkeeping)
                   and :class:`ApiKeyCheck` (the one API-key check).

Dependencies run one way: front ends → pipeline → ``service.runtime``.
"""
