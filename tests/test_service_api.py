"""REST API against a real server on loopback (uvicorn + grpc.aio + spawned stub workers)."""

from __future__ import annotations

import base64
import io
import json
import struct
import time
import zlib
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from rice_engine import io as rio
from service.client import RestClient, RiceError
from service.config import Settings
from service.server import ThreadedServer
from service.testing import fault_seed, synthetic_frame

MAX_PAYLOAD = 2_000_000
MAX_OBJECTS = 20


@pytest.fixture(scope="module")
def server():
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1,
                 engine="service.testing:StubRefiner", queue_size=1, max_payload_bytes=MAX_PAYLOAD,
                 max_objects=MAX_OBJECTS, max_nodes=1000, max_image_pixels=1_000_000, heartbeat_interval_s=0.2,
                 stall_timeout_s=2.0, log_level="warning")
    srv = ThreadedServer(s).start(wait_ready_s=30)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.http_url, timeout=30) as c:
        yield c


@pytest.fixture(scope="module")
def frame():
    return synthetic_frame(120, 160, 4)


def idle(server, timeout=10.0) -> bool:
    end = time.monotonic() + timeout
    pool = server.server.pool
    while time.monotonic() < end:
        if pool.busy_count == 0 and pool.queue_depth == 0:
            return True
        time.sleep(0.02)
    return False


def parts(frame, opts=None, **override):
    """Multipart files for ``frame``; ``opts`` update the JSON params (a None value removes the key)."""
    rgb, depth, initial, intr = frame
    files = {"rgb": ("rgb.png", rio.encode_rgb(rgb), "image/png"),
             "depth": ("depth.png", rio.encode_depth(depth, 0.001), "image/png"),
             "initial": ("initial.png", rio.encode_labels(initial), "image/png")}
    p = {"intrinsics": dict(zip(("fx", "fy", "cx", "cy"), intr)), "depth_scale": 0.001, "seed": 1}
    for k, v in (opts or {}).items():
        if v is None:
            p.pop(k, None)
        else:
            p[k] = v
    files["params"] = (None, json.dumps(p), "application/json")
    for k, v in override.items():
        if v is None:
            files.pop(k, None)
        else:
            files[k] = v
    return files


def metric(text: str, name: str, **labels) -> float:
    total = 0.0
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()):
                total += s.value
    return total


# --------------------------------------------------------------------------- probes
def test_health_ready_models(http, server) -> None:
    assert http.get("/healthz").json() == {"status": "alive"}
    r = http.get("/readyz")
    assert r.status_code == 200 and r.json()["ready"] and r.json()["ready_workers"] == 1
    m = http.get("/v1/models").json()
    assert m["model_version"] == "stub-1" and m["devices"][0]["device"] == "cpu"
    assert m["limits"]["max_objects"] == MAX_OBJECTS and "clamped" in m["limits_policy"]


def test_openapi_documents_refine_with_examples(http) -> None:
    spec = http.get("/openapi.json").json()
    op = spec["paths"]["/v1/refine"]["post"]
    content = op["requestBody"]["content"]
    assert {"multipart/form-data", "application/x-protobuf"} <= set(content)
    example = json.loads(content["multipart/form-data"]["schema"]["properties"]["params"]["example"])
    assert "intrinsics" in example
    assert {"200", "400", "413", "429", "503", "504"} <= set(op["responses"])
    assert http.get("/docs").status_code == 200


# --------------------------------------------------------------------------- happy paths
def test_multipart_json(http, frame) -> None:
    r = http.post("/v1/refine", files=parts(frame, {"budget": {"max_nodes": 10**6}, "request_id": "abc-1"}))
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["request_id"] == "abc-1" and r.headers["x-request-id"] == "abc-1"
    labels = rio.decode_labels(base64.b64decode(d["labels"]["data"]))
    assert labels.shape == (120, 160) and d["num_objects"] == len(np.unique(labels)) - 1 == 5
    unc = rio.decode_labels(base64.b64decode(d["uncertainty"]["data"]))
    assert unc.shape == (120, 160) and unc.max() > 0
    assert "contour_mean" not in d
    assert any("budget.max_nodes clamped from 1000000 to the server maximum 1000" in n for n in d["notes"])
    assert {"queue_wait", "worker", "total"} <= set(d["timings"]) and d["partial"] is False
    assert d["model_version"] == "stub-1" and len(d["objects"]) == 5


def test_output_selection_and_raw_floats(http, frame) -> None:
    r = http.post("/v1/refine", files=parts(frame, {"outputs": ["contour_mean"], "float_encoding": "raw"}))
    d = r.json()
    assert "labels" not in d and "uncertainty" not in d
    cm = d["contour_mean"]
    assert cm["encoding"] == "raw" and cm["dtype"] == "float32" and cm["shape"] == [120, 160]
    arr = np.frombuffer(base64.b64decode(cm["data"]), "<f4").reshape(120, 160)
    assert set(np.unique(arr)) <= {0.0, 0.5}


def test_protobuf_body_and_accept_types(server, frame) -> None:
    rgb, depth, initial, intr = frame
    with RestClient(server.http_url) as c:
        outs = {(body, acc): c.refine(rgb, initial, depth, intrinsics=intr, seed=5, body=body, accept=acc)
                for body in ("multipart", "protobuf") for acc in ("json", "protobuf", "png")}
    ref = outs[("multipart", "json")].labels
    for key, o in outs.items():
        assert np.array_equal(o.labels, ref), key
        assert o.num_objects == 5, key
    assert outs[("protobuf", "protobuf")].uncertainty.dtype == np.float32
    assert outs[("multipart", "png")].uncertainty is None  # a bare labels PNG


def test_png_accept_headers(http, frame) -> None:
    r = http.post("/v1/refine", files=parts(frame), headers={"Accept": "image/png"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.headers["x-rice-num-objects"] == "5" and r.headers["x-rice-partial"] == "false"
    assert rio.decode_labels(r.content).shape == (120, 160)


# --------------------------------------------------------------------------- bad input
def _png_bomb() -> bytes:
    """A 67-byte PNG whose header claims 100000 × 100000 pixels."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", 100000, 100000, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 100)) + chunk(b"IEND", b"")


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _too_many_objects() -> bytes:
    lab = np.zeros((120, 160), np.uint16)
    for i in range(MAX_OBJECTS + 1):
        lab[(i // 10) * 10:(i // 10) * 10 + 8, (i % 10) * 16:(i % 10) * 16 + 12] = i + 1
    return rio.encode_labels(lab)


BAD = [
    ("corrupt_png", dict(rgb=("rgb.png", b"\x89PNG\r\n\x1a\n" + b"garbage" * 20, "image/png")), None, 400, "rgb"),
    ("not_an_image", dict(initial=("i.png", b"hello", "image/png")), None, 400, "initial"),
    ("wrong_shape", dict(initial=("i.png", rio.encode_labels(np.ones((60, 80), np.uint16)), "image/png")), None,
     400, "initial"),
    ("too_many_objects", dict(initial=("i.png", _too_many_objects(), "image/png")), None, 422, "initial"),
    ("missing_intrinsics", {}, {"intrinsics": None}, 400, "intrinsics"),
    ("non_numeric_param", {}, {"tree": {"iterations": "three"}}, 400, "params.tree.iterations"),
    ("bool_param", {}, {"budget": {"max_nodes": True}}, 400, "params.budget.max_nodes"),
    ("out_of_range_param", {}, {"tree": {"threshold": 2.0}}, 400, "params.tree.threshold"),
    ("out_of_range_margin", {}, {"tree": {"margin": 1.5}}, 400, "params.tree.margin"),
    ("non_numeric_add_margin", {}, {"tree": {"add_margin": "high"}}, 400, "params.tree.add_margin"),
    ("out_of_range_merge_margin", {}, {"tree": {"merge_margin": -1.5}}, 400, "params.tree.merge_margin"),
    ("negative_min_cut_step", {}, {"tree": {"min_cut_step": -0.01}}, 400, "params.tree.min_cut_step"),
    ("unknown_param", {}, {"colour": "blue"}, 400, "params.colour"),
    ("params_not_json", dict(params=(None, "{nope", "application/json")), None, 400, "params"),
    ("empty_initial", dict(initial=("i.png", b"", "image/png")), None, 400, "initial"),  # none at all: segmented
    ("missing_depth", dict(depth=None), None, 400, "depth"),
    ("unknown_part", dict(extra=("x.png", b"x", "image/png")), None, 400, "extra"),
    ("png_bomb", dict(rgb=("rgb.png", _png_bomb(), "image/png")), None, 413, "rgb"),
    ("inf_depth", dict(depth=("d.npy", _npy(np.full((120, 160), np.inf, np.float32)), "application/octet-stream")),
     None, 400, "depth"),
    ("object_npy", dict(depth=("d.npy", b"\x93NUMPY\x01\x00v\x00{'descr': '|O', 'fortran_order': False, "
                                        b"'shape': (120, 160), }" + b" " * 40 + b"\n", "application/octet-stream")),
     None, 400, "depth"),
    ("oversize_payload", dict(foreground=("f.png", b"\0" * (MAX_PAYLOAD + 1000), "image/png")), None, 413,
     "payload"),
]


@pytest.mark.parametrize("case,files,params,status,field", BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_refused_before_a_worker(http, server, frame, case, files, params, status, field) -> None:
    pool = server.server.pool
    accepted = pool.counters["accepted"]
    r = http.post("/v1/refine", files=parts(frame, params, **files))
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    prob = r.json()
    assert prob["field"] == field and prob["status"] == status and prob["detail"]
    assert prob["type"].startswith("https://") and prob["title"]
    assert pool.counters["accepted"] == accepted, "a bad request reached the pool"


def test_bad_protobuf_body_and_content_types(http, server) -> None:
    pool = server.server.pool
    accepted = pool.counters["accepted"]
    r = http.post("/v1/refine", content=b"\xff\xff\xff\xff garbage", headers={"Content-Type": "application/x-protobuf"})
    assert r.status_code == 400 and r.json()["field"] == "body"
    r = http.post("/v1/refine", content=b"{}", headers={"Content-Type": "application/json"})
    assert r.status_code == 415 and r.json()["field"] == "Content-Type"
    r = http.post("/v1/refine", content=b"", headers={"Content-Type": "application/x-protobuf",
                                                       "Accept": "text/html"})
    assert r.status_code == 406
    r = http.post("/v1/refine", content=b"", headers={"Content-Type": "application/x-protobuf"})
    assert r.status_code == 400 and r.json()["field"] == "rgb"
    assert http.get("/nope").status_code == 404
    assert pool.counters["accepted"] == accepted


# --------------------------------------------------------------------------- overload, deadline, disconnect
def test_full_queue_gets_429_with_retry_after(server, frame) -> None:
    pool = server.server.pool
    slow = parts(frame, {"seed": fault_seed("sleep", 1000)})

    def post(files):
        with httpx.Client(base_url=server.http_url, timeout=30) as c:
            return c.post("/v1/refine", files=files)

    with ThreadPoolExecutor(2) as ex:
        first = [ex.submit(post, slow) for _ in range(2)]
        end = time.monotonic() + 5
        while not (pool.busy_count == 1 and pool.queue_depth == 1) and time.monotonic() < end:
            time.sleep(0.01)
        assert pool.busy_count == 1 and pool.queue_depth == 1
        r = post(parts(frame))
        assert r.status_code == 429, r.text
        assert int(r.headers["retry-after"]) >= 1
        prob = r.json()
        assert prob["type"].endswith("/overloaded") and prob["grpc_code"] == "RESOURCE_EXHAUSTED"
        assert "queue full" in prob["detail"]
        assert [f.result().status_code for f in first] == [200, 200]


def test_deadline_gives_partial_result(http, frame) -> None:
    t = time.monotonic()
    r = http.post("/v1/refine", files=parts(frame, {"seed": fault_seed("sleep", 5000), "budget": {"deadline_ms": 300}}))
    assert r.status_code == 200, r.text
    assert r.json()["partial"] is True
    assert time.monotonic() - t < 3.0


def test_client_disconnect_cancels_the_work(server, frame) -> None:
    pool = server.server.pool
    assert idle(server)
    before = pool.counters["cancelled"]
    with httpx.Client(base_url=server.http_url, timeout=0.4) as c:
        with pytest.raises(httpx.TimeoutException):
            c.post("/v1/refine", files=parts(frame, {"seed": fault_seed("sleep", 5000)}))
    t = time.monotonic()
    assert idle(server, 3.0), "the worker kept refining for a client that left"
    assert time.monotonic() - t < 3.0
    assert pool.counters["cancelled"] == before + 1


# --------------------------------------------------------------------------- metrics
def test_metrics_count_what_happened(http, frame, server) -> None:
    assert idle(server)
    before = http.get("/metrics").text
    assert http.post("/v1/refine", files=parts(frame)).status_code == 200
    assert http.post("/v1/refine", files=parts(frame, {"seed": fault_seed("sleep", 3000),
                                                       "budget": {"deadline_ms": 200}})).json()["partial"]
    assert http.post("/v1/refine", files=parts(frame, {"tree": {"iterations": "x"}})).status_code == 400
    after = http.get("/metrics").text

    def delta(name, **labels):
        return metric(after, name, **labels) - metric(before, name, **labels)

    assert delta("rice_requests_total", api="rest", route="/v1/refine", status="200") == 2
    assert delta("rice_requests_total", api="rest", route="/v1/refine", status="400") == 1
    assert delta("rice_request_latency_seconds_count", api="rest", route="/v1/refine") == 3
    assert delta("rice_queue_wait_seconds_count") == 2
    assert delta("rice_inference_seconds_count") == 2
    assert delta("rice_tree_nodes_count") == 2 and delta("rice_tree_nodes_sum") == 2 * 6
    assert delta("rice_partial_results_total") == 1
    assert metric(after, "rice_workers_ready") == 1 and metric(after, "rice_queue_depth") == 0
    assert metric(after, "rice_queue_capacity") == 1
    for name in ("rice_workers_busy", "rice_worker_restarts_total", "rice_worker_rss_bytes", "rice_rejected_total"):
        assert name in after.replace("# TYPE ", "") or any(
            f.name == name.removesuffix("_total") for f in text_string_to_metric_families(after)), name


def test_errors_from_the_client_are_typed(server, frame) -> None:
    rgb, depth, initial, intr = frame
    with RestClient(server.http_url) as c:
        with pytest.raises(RiceError) as ei:
            c.refine(rgb, initial, depth)  # no intrinsics
    assert ei.value.status == 400 and ei.value.field == "intrinsics" and ei.value.code == "INVALID_ARGUMENT"


def test_rest_connections_disable_nagle() -> None:
    """Accepted REST connections must have TCP_NODELAY: without it the end of every response
    waited for the client's delayed ACK (~40 ms per request)."""
    import socket

    from service.server import listen_socket

    lsock = listen_socket("127.0.0.1", 0)
    try:
        client = socket.create_connection(lsock.getsockname(), timeout=5)
        lsock.setblocking(True)
        conn, _ = lsock.accept()
        try:
            assert conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
            assert conn.proto == socket.IPPROTO_TCP  # what asyncio checks before setting it itself
        finally:
            conn.close()
            client.close()
    finally:
        lsock.close()


# --------------------------------------------------------------------------- POST /v1/score
def score_parts(frame, opts=None, **override):
    """Multipart files for a score request: ``parts`` with ``labels`` instead of ``initial``."""
    files = parts(frame, None, initial=None)
    files["labels"] = ("labels.png", rio.encode_labels(frame[2]), "image/png")
    p = json.loads(files["params"][1])
    p.pop("seed")
    for k, v in (opts or {}).items():
        if v is None:
            p.pop(k, None)
        else:
            p[k] = v
    files["params"] = (None, json.dumps(p), "application/json")
    for k, v in override.items():
        if v is None:
            files.pop(k, None)
        else:
            files[k] = v
    return files


def test_score_json_and_protobuf(http, server, frame) -> None:
    rgb, depth, initial, intr = frame
    r = http.post("/v1/score", files=score_parts(frame, {"request_id": "score-1", "min_size": 1200}))
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["request_id"] == "score-1" == r.headers["x-request-id"] and d["model_version"] == "stub-1"
    ids = [int(i) for i in np.unique(initial) if i]
    assert [o["id"] for o in d["objects"]] == ids and d["num_objects"] == len(ids)
    for o in d["objects"]:
        m = initial == o["id"]
        assert o["area"] == int(m.sum()) and (o["keep"] is None) == (o["area"] < 1200)
    assert 0.0 <= d["score"] <= 1.0 and d["missed"] == []
    assert not rio.decode_labels(base64.b64decode(d["missed_labels"]["data"])).any()
    assert {"queue_wait", "worker", "total"} <= set(d["timings"]) and d["width"] == 160 and d["height"] == 120
    fg = np.ones(initial.shape, bool)
    with RestClient(server.http_url) as c:
        outs = [c.score(rgb, initial, depth, foreground=fg, intrinsics=intr, body=b, accept=a)
                for b in ("multipart", "protobuf") for a in ("json", "protobuf")]
    for o in outs[1:]:
        assert o.score == pytest.approx(outs[0].score, abs=1e-6) and o.missed == outs[0].missed
        assert [x["id"] for x in o.objects] == ids and np.array_equal(o.missed_labels, outs[0].missed_labels)
    assert outs[0].missed and outs[0].missed_labels.max() == len(outs[0].missed)  # the uncovered strip


def test_score_routes_are_documented_counted_and_negotiated(http, frame) -> None:
    op = http.get("/openapi.json").json()["paths"]["/v1/score"]["post"]
    assert {"multipart/form-data", "application/x-protobuf"} <= set(op["requestBody"]["content"])
    assert "labels" in op["requestBody"]["content"]["multipart/form-data"]["schema"]["required"]
    before = http.get("/metrics").text
    assert http.post("/v1/score", files=score_parts(frame)).status_code == 200
    r = http.post("/v1/score", files=score_parts(frame), headers={"Accept": "image/png"})
    assert r.status_code == 406 and r.json()["field"] == "Accept"
    after = http.get("/metrics").text
    assert metric(after, "rice_requests_total", api="rest", route="/v1/score", status="200") - \
        metric(before, "rice_requests_total", api="rest", route="/v1/score", status="200") == 1
    assert metric(after, "rice_requests_total", api="rest", route="/v1/score", status="406") >= 1


BAD_SCORE = [
    ("wrong_size", dict(labels=("l.png", rio.encode_labels(np.ones((60, 80), np.uint16)), "image/png")), None, 400,
     "labels"),
    ("missing_labels", dict(labels=None), None, 400, "labels"),
    ("initial_part", dict(initial=("i.png", rio.encode_labels(np.ones((120, 160), np.uint16)), "image/png")), None,
     400, "initial"),
    ("too_many_objects", dict(labels=("l.png", _too_many_objects(), "image/png")), None, 422, "labels"),
    ("refine_param", {}, {"tree": {"iterations": 3}}, 400, "params.tree"),
    ("min_size", {}, {"min_size": 0}, 400, "params.min_size"),
    ("no_intrinsics", {}, {"intrinsics": None}, 400, "intrinsics"),
    ("jpeg_labels", dict(labels=("l.jpg", b"\xff\xd8\xff" + b"\0" * 64, "image/jpeg")), None, 400, "labels"),
]


@pytest.mark.parametrize("case,files,params,status,field", BAD_SCORE, ids=[b[0] for b in BAD_SCORE])
def test_bad_score_input_is_refused_before_a_worker(http, server, frame, case, files, params, status, field) -> None:
    pool = server.server.pool
    accepted = pool.counters["accepted"]
    r = http.post("/v1/score", files=score_parts(frame, params, **files))
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["field"] == field and r.json()["detail"]
    assert pool.counters["accepted"] == accepted, "a bad request reached the pool"
    r = http.post("/v1/score", content=b"\xff\xff garbage", headers={"Content-Type": "application/x-protobuf"})
    assert r.status_code == 400 and r.json()["field"] == "body" and "ScoreRequest" in r.json()["detail"]


def test_empty_initial_is_not_refused(http, frame) -> None:
    empty = ("initial.png", rio.encode_labels(np.zeros((120, 160), np.uint16)), "image/png")
    r = http.post("/v1/refine", files=parts(frame, initial=empty))
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["num_objects"] == 0 and any("initial segmentation was empty" in n for n in d["notes"])
