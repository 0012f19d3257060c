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


class ServeProcess:
    """A real ``rice serve`` subprocess on ephemeral loopback ports (stub engine by default).

    ``extra`` are more ``rice serve`` flags; ``ready_s`` is how long its workers may take to load.
    The ports are read from the server's JSON "serving" log line; every stderr line is kept in ``lines``.
    """

    def __init__(self, extra: list[str], engine: str = "service.testing:StubRefiner", ready_s: float = 30.0):
        import json
        import subprocess
        import sys
        import threading
        from pathlib import Path

        repo = Path(__file__).resolve().parents[1]
        cmd = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--http-port", "0",
               "--grpc-port", "0", "--devices", "cpu", "--engine", engine, "--heartbeat-interval-s", "0.2",
               "--log-format", "json", "--log-level", "info", *extra]
        self.proc = subprocess.Popen(cmd, cwd=repo, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        self.lines: list[str] = []
        self.ports: dict = {}
        got = threading.Event()

        def pump():
            for line in self.proc.stderr:
                self.lines.append(line)
                if '"serving"' in line:
                    d = json.loads(line)
                    self.ports.update(http=d["http_port"], grpc=d["grpc_port"])
                    got.set()

        threading.Thread(target=pump, daemon=True).start()
        if not got.wait(60):
            self.proc.kill()
            raise AssertionError("server did not start:\n" + "".join(self.lines))
        self.url = f"http://127.0.0.1:{self.ports['http']}"
        self.grpc = f"127.0.0.1:{self.ports['grpc']}"
        if not wait_for(lambda: httpx.get(self.url + "/readyz").status_code == 200, ready_s, 0.1):
            self.close()
            raise AssertionError("never ready:\n" + "".join(self.lines[-20:]))

    def logged(self) -> list[dict]:
        import json

        out = []
        for line in list(self.lines):
            try:
                out.append(json.loads(line))
            except ValueError:
                pass
        return out

    def status(self, key: str) -> int:
        """A /proc/<pid>/status field of the server process, e.g. VmRSS (KiB)."""
        with open(f"/proc/{self.proc.pid}/status") as f:
            return next(int(ln.split()[1]) for ln in f if ln.startswith(key + ":"))

    def close(self, graceful: bool = False) -> None:
        import subprocess

        if self.proc.poll() is None:
            (self.proc.terminate if graceful else self.proc.kill)()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
