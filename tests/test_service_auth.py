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
from service.server import ThreadedServer
from service.testing import synthetic_frame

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
