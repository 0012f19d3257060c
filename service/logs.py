"""Structured logs: one JSON object per line, with the request id of the task logging.

``request_id_var`` is a context variable set by the REST and gRPC handlers, so
every line logged while serving a request carries its id. Anything passed as
``extra={...}`` becomes a key of the object. Secrets are never logged: the API
key is not a log field anywhere, and headers are not logged.
"""

from __future__ import annotations

import contextvars
import json
import logging
import sys
import time
from typing import Any, Optional

request_id_var: contextvars.ContextVar[Optional[str]] = contextvars.ContextVar("request_id", default=None)

_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime", "taskName",
                                                                        "color_message"}


class JsonFormatter(logging.Formatter):
    def __init__(self, static: Optional[dict[str, Any]] = None):
        super().__init__()
        self.static = static or {}

    def format(self, record: logging.LogRecord) -> str:
        d: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        rid = getattr(record, "request_id", None) or request_id_var.get()
        if rid:
            d["request_id"] = rid
        d.update(self.static)
        for k, v in vars(record).items():
            if k not in _STANDARD and k not in d:
                d[k] = v
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


def setup_logging(level: str = "info", fmt: str = "json", extra: Optional[dict[str, Any]] = None) -> None:
    """Configure the ``rice`` logger (and uvicorn's error logger) to write to stderr."""
    handler = logging.StreamHandler(sys.stderr)
    if fmt == "json":
        handler.setFormatter(JsonFormatter(extra))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
    for name in ("rice", "uvicorn.error"):
        lg = logging.getLogger(name)
        lg.handlers[:] = [handler]
        lg.setLevel(level.upper())
        lg.propagate = False
