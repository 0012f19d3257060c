"""Request ids, the API-key check, one log line and metrics per request (pure ASGI: keeps disconnects visible)."""

from __future__ import annotations

import logging
import time

from starlette.datastructures import Headers

from ..codecs import new_request_id
from ..config import Settings
from ..core import ApiKeyCheck
from ..errors import InvalidRequest, Unauthenticated
from ..logs import request_id_var
from ..metrics import ServiceMetrics
from .problems import problem_response

log = logging.getLogger("rice.api")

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
            self.metrics.requests.labels("rest", label, str(status[0])).inc()
            self.metrics.latency.labels("rest", label).observe(dt)
            if label not in PUBLIC_PATHS:
                log.info("http request", extra={"method": scope.get("method"), "path": path, "status": status[0],
                                                "latency_ms": round(dt * 1000, 2),
                                                "request_id": scope["state"].get("request_id", rid)})
            request_id_var.reset(token)
