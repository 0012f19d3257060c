"""Small helpers shared by the service tests."""

from __future__ import annotations

import time

import httpx
from prometheus_client.parser import text_string_to_metric_families


def wait_for(cond, timeout: float = 10.0, step: float = 0.02) -> bool:
    """Poll ``cond()`` until it is true or ``timeout`` seconds pass; returns its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return cond()


def metric(url: str, name: str, headers=None, **labels) -> float:
    """Sum of the samples of Prometheus metric ``name`` with these labels at ``url``/metrics."""
    text = httpx.get(url + "/metrics", headers=headers or {}).text
    return sum(s.value for f in text_string_to_metric_families(text) for s in f.samples
               if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()))
