"""gRPC API against a real server on loopback (grpc.aio on the same loop and pool as REST)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from rice_client._proto.rice.v1 import refiner_pb2 as pb
from rice_client._proto.rice.v1 import refiner_pb2_grpc as pb_grpc
from rice_engine import io as rio
from service.client import GrpcClient, RiceError
from service.config import Settings
from service.server import ThreadedServer
from service.testing import fault_seed, synthetic_frame

MAX_PAYLOAD = 1_000_000


@pytest.fixture(scope="module")
def server():
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=2,
                 engine="service.testing:StubRefiner", queue_size=1, max_payload_bytes=MAX_PAYLOAD,
                 heartbeat_interval_s=0.2, stall_timeout_s=1.5, restart_backoff_s=0.1, log_level="warning",
                 stream_window=3)  # = workers + queue: a lone stream never overloads the server
    srv = ThreadedServer(s).start(wait_ready_s=30)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def channel(server):
    ch = grpc.insecure_channel(server.grpc_target, options=[("grpc.max_send_message_length", 8 << 20)])
    yield ch
    ch.close()


@pytest.fixture(scope="module")
def stub(channel):
    return pb_grpc.RefinerStub(channel)


@pytest.fixture(scope="module")
def frame():
    return synthetic_frame(120, 160, 4)


def request(frame, **kw) -> pb.RefineRequest:
    rgb, depth, initial, intr = frame
    return GrpcClient.request(rgb, initial, depth, intrinsics=intr, **kw)


def wait_idle(server, timeout=10.0) -> bool:
    pool = server.server.pool
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pool.busy_count == 0 and pool.queue_depth == 0 and pool.ready_count == pool.size:
            return True
        time.sleep(0.02)
    return False


def test_unary(stub, frame) -> None:
    resp = stub.Refine(request(frame, seed=2, request_id="u-1"), timeout=10)
    assert resp.request_id == "u-1" and not resp.HasField("error")
    labels = rio.decode_labels(resp.labels.data)
    assert labels.shape == (120, 160) and resp.num_objects == 5 == len(resp.objects)
    assert resp.uncertainty.encoding == pb.Image.PNG and resp.model_version == "stub-1"
    assert resp.width == 160 and resp.height == 120
    assert {"queue_wait", "worker", "total"} <= set(resp.timings)
    anon = stub.Refine(request(frame, seed=2), timeout=10)
    assert len(anon.request_id) == 32, "a request without id gets one"


def test_raw_float_outputs(stub, frame) -> None:
    resp = stub.Refine(request(frame, outputs=["uncertainty", "contour_mean"], float_encoding="raw"), timeout=10)
    assert not resp.labels.data
    assert resp.uncertainty.encoding == pb.Image.RAW and list(resp.uncertainty.shape) == [120, 160]
    assert np.frombuffer(resp.contour_mean.data, "<f4").size == 120 * 160


def test_stream_in_order_with_per_frame_errors(stub, frame) -> None:
    reqs = [request(frame, seed=i, request_id=f"s{i}") for i in range(6)]
    reqs[3].tree.threshold = 7.0  # one bad frame in the middle
    t = time.monotonic()
    out = list(stub.RefineStream(iter(reqs), timeout=20))
    assert [r.request_id for r in out] == [f"s{i}" for i in range(6)]
    assert out[3].HasField("error") and out[3].error.code == "INVALID_ARGUMENT"
    assert out[3].error.field == "tree.threshold"
    for i in (0, 1, 2, 4, 5):
        assert not out[i].HasField("error") and out[i].num_objects == 5
    assert time.monotonic() - t < 10


@pytest.mark.parametrize("mutate,field", [
    (lambda r: setattr(r.rgb, "data", b"\x89PNG\r\n\x1a\nbroken"), "rgb"),
    (lambda r: r.initial.CopyFrom(pb.Image(encoding=pb.Image.PNG, data=b"")), "initial"),  # unset: segmented
    (lambda r: r.ClearField("intrinsics"), "intrinsics"),
    (lambda r: r.depth.CopyFrom(pb.Image(encoding=pb.Image.RAW, dtype=pb.Image.FLOAT32, shape=[120, 160],
                                         data=b"\0" * 100)), "depth"),
    (lambda r: r.depth.CopyFrom(pb.Image(encoding=pb.Image.RAW, shape=[120, 160], data=b"\0" * 100)),
     "depth.dtype"),
    (lambda r: setattr(r.budget, "deadline_ms", -5), "budget.deadline_ms"),
    (lambda r: r.tree.ops.append("explode"), "tree.ops.0"),
    (lambda r: setattr(r.tree, "margin", -1.5), "tree.margin"),
    (lambda r: setattr(r.tree, "add_margin", float("nan")), "tree.add_margin"),
    (lambda r: setattr(r.tree, "delete_margin", 1.5), "tree.delete_margin"),
    (lambda r: setattr(r.tree, "min_cut_step", 2.0), "tree.min_cut_step"),
    (lambda r: setattr(r, "request_id", "bad id with spaces"), "request_id"),
    (lambda r: r.foreground.CopyFrom(pb.Image(encoding=pb.Image.PNG, data=b"\0" * (MAX_PAYLOAD + 10))), "payload"),
], ids=["corrupt_rgb", "empty_initial", "no_intrinsics", "raw_size", "raw_dtype", "deadline", "ops", "margin",
        "add_margin", "delete_margin", "min_cut_step", "request_id", "oversize"])
def test_invalid_argument_names_the_field(stub, server, frame, mutate, field) -> None:
    pool = server.server.pool
    accepted = pool.counters["accepted"]
    req = request(frame)
    mutate(req)
    with pytest.raises(grpc.RpcError) as ei:
        stub.Refine(req, timeout=10)
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT, ei.value.details()
    md = dict(ei.value.trailing_metadata())
    assert md["rice-error-field"] == field, ei.value.details()
    assert field in ei.value.details()
    assert pool.counters["accepted"] == accepted


def test_full_queue_is_resource_exhausted(server, frame) -> None:
    assert wait_idle(server)
    pool = server.server.pool
    client = GrpcClient(server.grpc_target)
    try:
        with ThreadPoolExecutor(3) as ex:
            slow = [ex.submit(client.refine, *_args(frame), intrinsics=frame[3], seed=fault_seed("sleep", 1000))
                    for _ in range(3)]
            end = time.monotonic() + 5
            while not (pool.busy_count == 2 and pool.queue_depth == 1) and time.monotonic() < end:
                time.sleep(0.01)
            with pytest.raises(RiceError) as ei:
                client.refine(*_args(frame), intrinsics=frame[3])
            assert ei.value.code == "RESOURCE_EXHAUSTED" and ei.value.type == "overloaded"
            assert ei.value.retry_after_s and ei.value.retry_after_s >= 0.5
            assert all(not f.result().partial for f in slow)
    finally:
        client.close()


def _args(frame):
    rgb, depth, initial, _ = frame
    return rgb, initial, depth


def test_client_deadline_gives_partial_result(server, frame) -> None:
    assert wait_idle(server)
    with GrpcClient(server.grpc_target) as c:
        t = time.monotonic()
        out = c.refine(*_args(frame), intrinsics=frame[3], seed=fault_seed("sleep", 5000), timeout_s=0.6)
    assert out.partial and out.labels is not None
    assert time.monotonic() - t < 0.6


def test_deadline_exceeded_when_nothing_could_be_computed(server, stub, frame) -> None:
    assert wait_idle(server)
    req = request(frame, seed=fault_seed("hang", 4000))
    req.budget.deadline_ms = 300
    t = time.monotonic()
    with pytest.raises(grpc.RpcError) as ei:
        stub.Refine(req, timeout=10)
    assert ei.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "deadline of 300 ms" in ei.value.details()
    assert time.monotonic() - t < 2.5
    assert wait_idle(server), "the stalled worker was not replaced"


def test_client_cancel_frees_the_worker(server, stub, frame) -> None:
    assert wait_idle(server)
    pool = server.server.pool
    before = pool.counters["cancelled"]
    fut = stub.Refine.future(request(frame, seed=fault_seed("sleep", 5000)), timeout=20)
    end = time.monotonic() + 5
    while pool.busy_count == 0 and time.monotonic() < end:
        time.sleep(0.01)
    fut.cancel()
    end = time.monotonic() + 2
    while pool.busy_count and time.monotonic() < end:
        time.sleep(0.01)
    assert pool.busy_count == 0 and pool.counters["cancelled"] == before + 1


def test_health_and_reflection(channel) -> None:
    h = health_pb2_grpc.HealthStub(channel)
    for service in ("", "rice.v1.Refiner"):
        assert h.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status == \
               health_pb2.HealthCheckResponse.SERVING
    r = reflection_pb2_grpc.ServerReflectionStub(channel)
    resp = next(r.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5))
    names = {s.name for s in resp.list_services_response.service}
    assert {"rice.v1.Refiner", "grpc.health.v1.Health"} <= names


def test_grpc_metrics(server) -> None:
    import httpx
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(server.http_url + "/metrics").text
    seen = {(s.labels.get("route"), s.labels.get("status")) for f in text_string_to_metric_families(text)
            for s in f.samples if s.name == "rice_requests_total" and s.labels.get("api") == "grpc"}
    assert ("/rice.v1.Refiner/Refine", "OK") in seen
    assert ("/rice.v1.Refiner/Refine", "INVALID_ARGUMENT") in seen
    assert ("/rice.v1.Refiner/RefineStream", "OK") in seen


def test_stream_window_bounds_in_flight_frames(server, stub, frame) -> None:
    """A fast robot cannot flood the pool through one stream: at most stream_window frames are in flight."""
    import threading

    assert wait_idle(server)
    pool = server.server.pool
    peak = [0]
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            peak[0] = max(peak[0], pool.busy_count + pool.queue_depth)
            time.sleep(0.005)

    t = threading.Thread(target=watch)
    t.start()
    try:
        reqs = [request(frame, seed=fault_seed("sleep", 300), request_id=f"w{i}") for i in range(7)]
        out = list(stub.RefineStream(iter(reqs), timeout=30))
    finally:
        stop.set()
        t.join()
    assert [r.request_id for r in out] == [f"w{i}" for i in range(7)]
    assert not any(r.HasField("error") for r in out), [r.error for r in out if r.HasField("error")]
    assert 2 <= peak[0] <= 3


# --------------------------------------------------------------------------- Score
def test_score_unary(stub, server, frame) -> None:
    rgb, depth, initial, intr = frame
    req = GrpcClient.request(rgb, initial, depth, intrinsics=intr)  # reuse its encoded images
    msg = pb.ScoreRequest(request_id="sc-1", rgb=req.rgb, depth=req.depth, labels=req.initial,
                          intrinsics=req.intrinsics, min_size=1200)
    resp = stub.Score(msg, timeout=10)
    assert resp.request_id == "sc-1" and resp.model_version == "stub-1" and 0.0 <= resp.score <= 1.0
    ids = [int(i) for i in np.unique(initial) if i]
    assert [o.id for o in resp.objects] == ids and resp.width == 160 and resp.height == 120
    for o in resp.objects:  # keep is unset exactly for the masks under min_size
        assert o.HasField("keep") == (o.area >= 1200) and o.area == int((initial == o.id).sum())
    assert resp.missed_labels.encoding == pb.Image.PNG and not rio.decode_labels(resp.missed_labels.data).any()
    with GrpcClient(server.grpc_target) as c:
        out = c.score(rgb, initial, depth, foreground=np.ones(initial.shape, bool), intrinsics=intr, min_size=1200)
    assert [o["keep"] is None for o in out.objects] == [not o.HasField("keep") for o in resp.objects]
    assert out.missed and out.missed_labels.shape == (120, 160) and out.missed_labels.max() == len(out.missed)


@pytest.mark.parametrize("mutate,field", [
    (lambda r: r.labels.CopyFrom(pb.Image(encoding=pb.Image.PNG, data=rio.encode_labels(np.ones((60, 80), np.uint16)))),
     "labels"),
    (lambda r: r.ClearField("labels"), "labels"),
    (lambda r: setattr(r, "min_size", 0), "min_size"),
    (lambda r: setattr(r, "deadline_ms", -1), "deadline_ms"),
], ids=["wrong_size", "no_labels", "min_size", "deadline"])
def test_score_invalid_argument_names_the_field(stub, server, frame, mutate, field) -> None:
    pool = server.server.pool
    accepted = pool.counters["accepted"]
    rgb, depth, initial, intr = frame
    req = GrpcClient.request(rgb, initial, depth, intrinsics=intr)
    msg = pb.ScoreRequest(rgb=req.rgb, depth=req.depth, labels=req.initial, intrinsics=req.intrinsics)
    mutate(msg)
    with pytest.raises(grpc.RpcError) as ei:
        stub.Score(msg, timeout=10)
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT, ei.value.details()
    assert dict(ei.value.trailing_metadata())["rice-error-field"] == field
    assert pool.counters["accepted"] == accepted


def test_score_metrics_and_corrupt_message(channel, server) -> None:
    import httpx
    from prometheus_client.parser import text_string_to_metric_families

    call = channel.unary_unary("/rice.v1.Refiner/Score")
    with pytest.raises(grpc.RpcError) as ei:
        call(b"\xff\xff\xff garbage", timeout=5)
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "ScoreRequest" in ei.value.details()
    text = httpx.get(server.http_url + "/metrics").text
    seen = {(s.labels.get("route"), s.labels.get("status")) for f in text_string_to_metric_families(text)
            for s in f.samples if s.name == "rice_requests_total" and s.labels.get("api") == "grpc"}
    assert ("/rice.v1.Refiner/Score", "INVALID_ARGUMENT") in seen


def test_empty_initial_is_not_refused(stub, frame) -> None:
    req = request(frame)
    req.initial.CopyFrom(pb.Image(encoding=pb.Image.PNG, data=rio.encode_labels(np.zeros((120, 160), np.uint16))))
    resp = stub.Refine(req, timeout=10)
    assert resp.num_objects == 0 and any("initial segmentation was empty" in n for n in resp.notes)
