"""Optional API key: REST header / gRPC metadata required when set; probes stay public; never logged."""

from __future__ import annotations

import logging

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.client import GrpcClient, RestClient, RiceError
from service.config import Settings
from service.logs import JsonFormatter
from service.server import ThreadedServer
from service.testing import synthetic_frame

from helpers import ServeProcess

KEY = "s3cret-key-for-tests"


@pytest.fixture(scope="module")
def server():
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1,
                 engine="service.testing:StubRefiner", api_key=KEY, log_level="info")
    srv = ThreadedServer(s).start(wait_ready_s=30)
    yield srv
    srv.stop()


RGB, DEPTH, INITIAL, INTR = synthetic_frame(48, 64, 2)
N = len(np.unique(INITIAL)) - 1


def frame_kw():
    return dict(rgb=RGB, initial=INITIAL, depth=DEPTH, intrinsics=INTR)


def test_rest_needs_the_key(server, caplog) -> None:
    caplog.set_level(logging.INFO)
    url = server.http_url
    for bad in ({}, {"X-API-Key": "wrong"}, {"Authorization": "Bearer wrong"}):
        r = httpx.post(url + "/v1/refine", headers=bad, content=b"")
        assert r.status_code == 401 and r.json()["type"].endswith("/unauthenticated"), bad
        assert httpx.get(url + "/v1/models", headers=bad).status_code == 401
    for probe in ("/healthz", "/readyz", "/metrics"):
        assert httpx.get(url + probe).status_code == 200, probe
    assert RestClient(url, api_key=KEY).refine(**frame_kw()).num_objects == N
    bearer = httpx.get(url + "/v1/models", headers={"Authorization": f"Bearer {KEY}"})
    assert bearer.status_code == 200
    with pytest.raises(RiceError) as ei:
        RestClient(url).refine(**frame_kw())
    assert ei.value.status == 401
    assert KEY not in caplog.text


def test_grpc_needs_the_key(server) -> None:
    with pytest.raises(RiceError) as ei:
        GrpcClient(server.grpc_target).refine(**frame_kw())
    assert ei.value.code == "UNAUTHENTICATED"
    with pytest.raises(RiceError) as ei2:
        list(GrpcClient(server.grpc_target, api_key="wrong").stream([frame_kw()]))
    assert ei2.value.code == "UNAUTHENTICATED"
    with GrpcClient(server.grpc_target, api_key=KEY) as c:
        assert c.refine(**frame_kw()).num_objects == N
        assert [o.num_objects for o in c.stream([frame_kw(), frame_kw()])] == [N, N]
    with grpc.insecure_channel(server.grpc_target) as ch:
        st = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=5).status
    assert st == health_pb2.HealthCheckResponse.SERVING


def test_tls_for_rest_and_grpc(tmp_path) -> None:
    import shutil
    import subprocess

    if not shutil.which("openssl"):
        pytest.skip("openssl not installed")
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
                   check=True, capture_output=True)
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1,
                 engine="service.testing:StubRefiner", tls_cert_file=str(cert), tls_key_file=str(key),
                 log_level="warning")
    with ThreadedServer(s) as srv:
        port = srv.server.http_port
        with RestClient(f"https://localhost:{port}", verify=str(cert)) as c:
            assert c.refine(**frame_kw()).num_objects == N
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=5)  # plain HTTP is not served
        with GrpcClient(f"localhost:{srv.server.grpc_port}", root_certificates=cert.read_bytes()) as g:
            assert g.refine(**frame_kw()).num_objects == N


# --------------------------------------------------------------------------- the key in structured logs
class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


CLIENT_LOGGERS = ("httpx", "httpcore", "hpack", "h11")  # this test's own HTTP client, not the server


def _leaks(records: list[logging.LogRecord], secret: str) -> list[str]:
    """Every place ``secret`` shows in the records: message, any attribute (extra fields included), JSON line."""
    fmt = JsonFormatter({"static": "x"})
    found = []
    for r in records:
        texts = {"message": r.getMessage(), "json": fmt.format(r)}
        texts.update({k: repr(v) for k, v in vars(r).items()})
        found += [f"{r.name}: {k}" for k, t in texts.items() if secret in t]
    return found


def _use_the_key(url: str, target: str) -> None:
    """Authenticated and refused calls on every route: REST header and Bearer, gRPC metadata."""
    with RestClient(url, api_key=KEY) as rest:
        assert rest.refine(**frame_kw()).num_objects == N
        assert len(rest.score(labels=INITIAL, rgb=RGB, depth=DEPTH, intrinsics=INTR).objects) == N
        assert rest.models()["model_version"]
    assert httpx.get(url + "/v1/models", headers={"Authorization": f"Bearer {KEY}"}).status_code == 200
    assert httpx.get(url + "/v1/models", headers={"X-API-Key": KEY + "-not-quite"}).status_code == 401
    with GrpcClient(target, api_key=KEY) as g:
        assert g.refine(**frame_kw()).num_objects == N
        assert len(g.score(labels=INITIAL, rgb=RGB, depth=DEPTH, intrinsics=INTR).objects) == N
    with pytest.raises(RiceError):
        GrpcClient(target, api_key=KEY + "-not-quite").score(labels=INITIAL, rgb=RGB, depth=DEPTH, intrinsics=INTR)


def test_the_key_is_in_no_log_record_nor_field(server) -> None:
    cap = _Capture()
    loggers = [logging.getLogger(), logging.getLogger("rice")]  # "rice" may not propagate (setup_logging)
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.addHandler(cap)
        lg.setLevel(logging.DEBUG)
    try:
        _use_the_key(server.http_url, server.grpc_target)
    finally:
        for lg, lv in zip(loggers, levels):
            lg.removeHandler(cap)
            lg.setLevel(lv)
    records = [r for r in cap.records if not r.name.startswith(CLIENT_LOGGERS)]
    structured = [r for r in records if hasattr(r, "latency_ms")]
    assert structured and any(getattr(r, "status", None) == 401 for r in structured), "no request log lines seen"
    assert any(getattr(r, "method", None) == "/rice.v1.Refiner/Score" for r in structured)
    assert _leaks(records, KEY) == []


def test_the_key_is_not_in_the_json_logs_of_rice_serve() -> None:
    """The real process (API and workers) at debug level, JSON logs on stderr, key given as a flag."""
    srv = ServeProcess(["--api-key", KEY, "--log-level", "debug", "--workers-per-device", "1"])
    try:
        _use_the_key(srv.url, srv.grpc)
    finally:
        srv.close(graceful=True)
    logged = srv.logged()
    assert any(d.get("latency_ms") is not None and d.get("status") == 401 for d in logged), srv.lines[-20:]
    assert any(d.get("method") == "/rice.v1.Refiner/Score" for d in logged)
    assert not [line for line in srv.lines if KEY in line]
