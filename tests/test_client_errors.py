"""rice_client's status → error table, against canned answers from real servers on loopback.

A small HTTP server answers each REST case with a fixed status, body and headers (a problem+json
from the service, or the plain text a proxy or load balancer sends); a small gRPC server aborts
each call with a fixed code and trailing metadata. The client must pick the class, the field and
the retry hint: the problem's ``retry_after_s`` first, else the ``Retry-After`` header (seconds);
over gRPC ``retry-after-ms`` in milliseconds.
"""

from __future__ import annotations

import json
import threading
from concurrent import futures
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from rice_client import GrpcClient, RestClient
from rice_client import errors as E

P = "https://rice.example/problems/"
# name → (status, body: dict (problem+json) or str (text/plain), extra headers)
REST_CASES = {
    "500-problem": (500, {"type": P + "engine-failed", "title": "Engine failed", "detail": "boom"}, {}),
    "500-text": (500, "Internal Server Error", {}),
    "502-text": (502, "<html>502 Bad Gateway</html>", {}),  # a proxy in front of the service
    "502-untyped": (502, {"title": "Bad Gateway"}, {}),
    "502-worker-failed": (502, {"type": P + "worker-failed", "detail": "worker died twice"}, {}),
    "400-problem": (400, {"type": P + "invalid-request", "detail": "margin too large", "field": "params.tree.margin"},
                    {}),
    "400-text": (400, "Bad Request", {}),
    "415-problem": (415, {"title": "Unsupported Media Type", "detail": "send multipart/form-data"}, {}),
    "415-text": (415, "Unsupported Media Type", {}),
    "413-text": (413, "Request Entity Too Large", {}),
    "401-problem": (401, {"type": P + "unauthenticated"}, {}),
    "429-body-hint": (429, {"type": P + "overloaded", "retry_after_s": 2.5}, {"Retry-After": "9"}),
    "429-header-hint": (429, {"type": P + "overloaded"}, {"Retry-After": "3"}),
    "429-text-header": (429, "Too Many Requests", {"Retry-After": "4"}),
    "429-date-header": (429, "Too Many Requests", {"Retry-After": "Wed, 21 Oct 2026 07:28:00 GMT"}),
    "503-header-hint": (503, "Service Unavailable", {"Retry-After": "7"}),
    "503-no-hint": (503, "Service Unavailable", {}),
    "503-no-healthy-worker": (503, {"type": P + "no-healthy-worker", "retry_after_s": 1.5}, {"Retry-After": "2"}),
    "503-oom": (503, {"type": P + "engine-out-of-memory", "retry_after_s": 0.5}, {"Retry-After": "1"}),
    "503-draining": (503, {"type": P + "draining"}, {}),
    "504-text": (504, "Gateway Timeout", {}),
}
# name → (exact class, retry_after_s, field)
REST_EXPECT = {
    "500-problem": (E.ServerError, None, None),
    "500-text": (E.ServerError, None, None),
    "502-text": (E.Unavailable, None, None),
    "502-untyped": (E.Unavailable, None, None),
    "502-worker-failed": (E.WorkerFailed, None, None),
    "400-problem": (E.BadInput, None, "params.tree.margin"),
    "400-text": (E.BadInput, None, None),
    "415-problem": (E.BadInput, None, None),
    "415-text": (E.BadInput, None, None),
    "413-text": (E.BadInput, None, None),
    "401-problem": (E.Unauthenticated, None, None),
    "429-body-hint": (E.Overloaded, 2.5, None),
    "429-header-hint": (E.Overloaded, 3.0, None),
    "429-text-header": (E.Overloaded, 4.0, None),
    "429-date-header": (E.Overloaded, None, None),
    "503-header-hint": (E.Unavailable, 7.0, None),
    "503-no-hint": (E.Unavailable, None, None),
    "503-no-healthy-worker": (E.NoHealthyWorker, 1.5, None),
    "503-oom": (E.EngineOutOfMemory, 0.5, None),
    "503-draining": (E.Draining, None, None),
    "504-text": (E.DeadlineExceeded, None, None),
}
RETRYABLE = (E.Overloaded, E.Unavailable)


class _Canned(BaseHTTPRequestHandler):
    def _answer(self) -> None:
        n = int(self.headers.get("content-length") or 0)
        if n:
            self.rfile.read(n)
        parts = self.path.strip("/").split("/")  # /case/<name>/v1/...
        status, body, headers = REST_CASES[parts[1]]
        if isinstance(body, dict):
            data, ctype = json.dumps(body).encode(), "application/problem+json"
        else:
            data, ctype = body.encode(), "text/html" if body.startswith("<") else "text/plain"
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        for k, v in headers.items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(data)

    do_POST = do_GET = _answer

    def log_message(self, *args) -> None:  # quiet
        pass


@pytest.fixture(scope="module")
def canned_http():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Canned)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _frame():
    rgb = np.zeros((16, 16, 3), np.uint8)
    depth = np.full((16, 16), 0.8, np.float32)
    initial = np.zeros((16, 16), np.uint16)
    initial[4:12, 4:12] = 1
    return dict(rgb=rgb, depth=depth, initial=initial, intrinsics=(20.0, 20.0, 7.5, 7.5))


def _check(err: E.RiceError, expect, status=None, code=None) -> None:
    cls, retry, field = expect
    assert type(err) is cls, (type(err).__name__, err)
    assert isinstance(err, E.RiceError)
    assert err.retryable == issubclass(cls, RETRYABLE), err
    if retry is None:
        assert err.retry_after_s is None, err
    else:
        assert err.retry_after_s == pytest.approx(retry), err
    assert err.field == field, err
    if status is not None:
        assert err.status == status
    if code is not None:
        assert err.code == code


@pytest.mark.parametrize("name", sorted(REST_CASES))
def test_rest_status_to_error(canned_http, name) -> None:
    kw = _frame()
    with RestClient(f"{canned_http}/case/{name}", timeout_s=10) as rest:
        with pytest.raises(E.RiceError) as ei:
            rest.refine(**kw)
        _check(ei.value, REST_EXPECT[name], status=REST_CASES[name][0])
        with pytest.raises(E.RiceError) as es:  # /v1/score reads the same table
            rest.score(rgb=kw["rgb"], labels=kw["initial"], depth=kw["depth"], intrinsics=kw["intrinsics"])
        _check(es.value, REST_EXPECT[name], status=REST_CASES[name][0])
    body = REST_CASES[name][1]
    if isinstance(body, dict) and body.get("detail"):
        assert ei.value.message == body["detail"]
    elif isinstance(body, str):
        assert ei.value.message == body  # a proxy's text is the message


@pytest.mark.parametrize("status, cls", [(400, E.BadInput), (413, E.BadInput), (415, E.BadInput), (422, E.BadInput),
                                         (401, E.Unauthenticated), (429, E.Overloaded), (500, E.ServerError),
                                         (502, E.Unavailable), (503, E.Unavailable), (504, E.DeadlineExceeded),
                                         (501, E.ServerError)])
def test_status_alone_picks_the_class(status, cls) -> None:
    assert E.error_class(status=status) is cls
    err = E.from_problem(status, {})
    assert type(err) is cls and err.status == status and err.message == f"HTTP {status}"


# --------------------------------------------------------------------------- gRPC
# name (sent as the request_id) → (code, trailing metadata); expectations as for REST
GRPC_CASES = {
    "unavailable-no-healthy-worker": ("UNAVAILABLE", {"rice-error-type": "no-healthy-worker", "retry-after-ms": "1500"}),
    "unavailable-draining": ("UNAVAILABLE", {"rice-error-type": "draining"}),
    "unavailable-worker-failed": ("UNAVAILABLE", {"rice-error-type": "worker-failed", "retry-after-ms": "250"}),
    "unavailable-transport": ("UNAVAILABLE", {}),
    "exhausted-overloaded": ("RESOURCE_EXHAUSTED", {"rice-error-type": "overloaded", "retry-after-ms": "2000"}),
    "exhausted-untyped-hint": ("RESOURCE_EXHAUSTED", {"retry-after-ms": "750"}),
    "exhausted-message-size": ("RESOURCE_EXHAUSTED", {}),
    "exhausted-oom": ("RESOURCE_EXHAUSTED", {"rice-error-type": "engine-out-of-memory", "retry-after-ms": "1000"}),
    "invalid": ("INVALID_ARGUMENT", {"rice-error-type": "invalid-request", "rice-error-field": "tree.margin"}),
    "internal": ("INTERNAL", {"rice-error-type": "engine-failed"}),
    "deadline": ("DEADLINE_EXCEEDED", {"rice-error-type": "deadline-exceeded"}),
    "unauthenticated": ("UNAUTHENTICATED", {"rice-error-type": "unauthenticated"}),
}
GRPC_EXPECT = {
    "unavailable-no-healthy-worker": (E.NoHealthyWorker, 1.5, None),
    "unavailable-draining": (E.Draining, None, None),
    "unavailable-worker-failed": (E.WorkerFailed, 0.25, None),
    "unavailable-transport": (E.ConnectionFailed, None, None),
    "exhausted-overloaded": (E.Overloaded, 2.0, None),
    "exhausted-untyped-hint": (E.Overloaded, 0.75, None),
    "exhausted-message-size": (E.RiceError, None, None),
    "exhausted-oom": (E.EngineOutOfMemory, 1.0, None),
    "invalid": (E.BadInput, None, "tree.margin"),
    "internal": (E.ServerError, None, None),
    "deadline": (E.DeadlineExceeded, None, None),
    "unauthenticated": (E.Unauthenticated, None, None),
}


@pytest.fixture(scope="module")
def canned_grpc():
    grpc = pytest.importorskip("grpc")
    from rice_client._proto.rice.v1 import refiner_pb2 as pb

    def refine(request, context):
        code, md = GRPC_CASES[request.request_id]
        context.set_trailing_metadata(tuple(md.items()))
        context.abort(getattr(grpc.StatusCode, code), f"canned {request.request_id}")

    handler = grpc.method_handlers_generic_handler("rice.v1.Refiner", {
        "Refine": grpc.unary_unary_rpc_method_handler(refine, request_deserializer=pb.RefineRequest.FromString,
                                                      response_serializer=pb.RefineResponse.SerializeToString)})
    server = grpc.server(futures.ThreadPoolExecutor(2), handlers=(handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield f"127.0.0.1:{port}"
    server.stop(0)


@pytest.mark.parametrize("name", sorted(GRPC_CASES))
def test_grpc_code_and_metadata_to_error(canned_grpc, name) -> None:
    with GrpcClient(canned_grpc) as g, pytest.raises(E.RiceError) as ei:
        g.refine(**_frame(), request_id=name, timeout_s=10)
    _check(ei.value, GRPC_EXPECT[name], code=GRPC_CASES[name][0])
    assert ei.value.message == f"canned {name}"
    if GRPC_CASES[name][1].get("rice-error-type"):
        assert ei.value.slug == GRPC_CASES[name][1]["rice-error-type"]
