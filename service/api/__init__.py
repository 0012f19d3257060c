"""REST API (FastAPI), one module per resource under ``routes/``.

- ``app``        — :func:`create_app`: the FastAPI app from settings, pool and metrics (small);
- ``deps``       — what every request passes outside its route: the middleware (request id, API-key
                   check, one log line and metrics per request), the settings / pool / core / metrics
                   dependencies, and ``handle()``, the one handler of every operation (content
                   negotiation, body reading, multipart parsing, disconnect watching, the reply);
- ``problems``   — RFC 7807 ``application/problem+json`` errors and the exception handlers;
- ``schemas``    — response models (documentation only);
- ``routes/``    — ``refine`` (``POST /v1/refine``), ``score`` (``POST /v1/score``), ``health``
                   (``/healthz``, ``/readyz``), ``models`` (``/v1/models``), ``metrics`` (``/metrics``).
"""

from .app import create_app

__all__ = ["create_app"]
