"""Where a request's time goes (#28): every reply's ``timings`` carry the server's stages
(``codecs.SERVER_STAGES``) and the clients add theirs; together they make the round trip. The
clients send arrays raw to a server on this machine and as PNG to any other, with the same answer.
A real server on loopback with the stub engine; ``rice bench-service``'s summary and ``--compare``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from rice_client import GrpcClient, RestClient
from rice_client.client import is_local_target, prepare_images, resolve_image_encoding
from rice_engine.types import RefineResult
from service.tools import bench
from service.pipeline.operations import SERVER_STAGES, timings

APIS = ["rest-json", "rest-protobuf", "grpc"]


@pytest.fixture(scope="module")
def frame():
    from service.testing import synthetic_frame

    rgb, depth, initial, intr = synthetic_frame(240, 320, 5, seed=3)
    return {"rgb": rgb, "depth": depth, "initial": initial, "intrinsics": intr, "seed": 0}


def _refine(srv, api: str, image_encoding: str = "auto", **kw):
    if api.startswith("rest"):
        with RestClient(srv.http_url, timeout_s=30, image_encoding=image_encoding) as c:
            return c.refine(**kw, accept=api.split("-")[1])
    with GrpcClient(srv.grpc_target, image_encoding=image_encoding) as c:
        return c.refine(**kw, timeout_s=30)


@pytest.mark.parametrize("api", APIS)
def test_every_reply_carries_the_stages_and_they_make_the_round_trip(stub_server, frame, api):
    out = _refine(stub_server, api, **frame)
    t = out.timings
    for k in SERVER_STAGES + ("total", "engine", "client_encode", "wire", "client_decode", "round_trip"):
        assert k in t, f"{k} missing from {sorted(t)}"
        assert t[k] >= 0.0, (k, t[k])
    # the measured stages (all but the remainder) never exceed the server's total: nothing is counted twice
    measured = sum(t[k] for k in SERVER_STAGES if k != "front_end")
    assert measured <= t["total"] + 1e-4, {k: t[k] for k in SERVER_STAGES}
    assert abs(measured + t["front_end"] - t["total"]) <= 1e-4
    # the engine's number is its search plus the work after it, and both sit inside the worker's time
    assert t["search"] + t["post_search"] == pytest.approx(t["engine"], abs=1e-6)
    assert t["engine"] <= t["worker"] + 1e-6
    # the way to the worker and back are measured across processes, each well under a request
    assert 0.0 < t["transfer_to_worker"] < t["total"] and 0.0 < t["transfer_back"] < t["total"]
    assert t["encode"] > 0.0 and t["decode"] > 0.0
    # client + server + client = the round trip (5 %)
    whole = t["client_encode"] + t["total"] + t["wire"] + t["client_decode"]
    assert whole == pytest.approx(t["round_trip"], rel=0.05)


def test_the_engine_stages_split_into_search_and_post_search():
    res = RefineResult(labels=np.zeros((2, 2), np.uint16), uncertainty=np.zeros((2, 2), np.float32),
                       contour_mean=np.zeros((2, 2), np.float32),
                       timings={"backbone": 0.2, "tree": 0.5, "doubts": 0.03, "uncertainty": 0.02, "total": 0.8})
    t = timings(res, {"worker": 0.81, "read": 0.001, "decode": 0.002, "queue_wait": 0.0, "transfer_to_worker": 0.003,
                      "transfer_back": 0.004, "encode": 0.005, "total": 0.83})
    assert t["engine"] == 0.8 and t["post_search"] == pytest.approx(0.05) and t["search"] == pytest.approx(0.75)
    assert t["worker_other"] == pytest.approx(0.01)
    assert t["front_end"] == pytest.approx(0.83 - (0.001 + 0.002 + 0.003 + 0.75 + 0.05 + 0.01 + 0.004 + 0.005))


@pytest.mark.parametrize("target,local", [
    ("http://127.0.0.1:8080", True), ("http://localhost:8080/", True), ("https://[::1]:8443", True),
    ("127.0.0.1:50051", True), ("localhost:50051", True), ("dns:///localhost:50051", True),
    ("ipv4:127.0.0.2:50051", True), ("[::1]:50051", True), ("unix:/run/rice.sock", True),
    ("http://10.0.0.5:8080", False), ("robot-gpu.lan:50051", False), ("dns:///rice.example.com:443", False),
    ("https://rice.example.com", False), ("192.168.1.20:50051", False),
])
def test_which_targets_are_this_machine(target, local):
    assert is_local_target(target) is local
    assert resolve_image_encoding("auto", target) == ("raw" if local else "png")
    assert resolve_image_encoding("png", target) == "png" and resolve_image_encoding("raw", target) == "raw"


def test_an_unknown_image_encoding_is_refused():
    with pytest.raises(ValueError, match="image_encoding"):
        resolve_image_encoding("jpeg", "127.0.0.1:1")
    with pytest.raises(ValueError, match="image_encoding"):
        RestClient("http://127.0.0.1:1", image_encoding="jpg")


def test_raw_sends_arrays_as_they_are_and_png_encodes_them(frame):
    raw = prepare_images(rgb=frame["rgb"], initial=frame["initial"], depth=frame["depth"], image_encoding="raw")
    png = prepare_images(rgb=frame["rgb"], initial=frame["initial"], depth=frame["depth"], image_encoding="png")
    assert isinstance(raw["rgb"], np.ndarray) and isinstance(raw["initial"], np.ndarray)
    assert isinstance(png["rgb"], bytes) and png["rgb"][:4] == b"\x89PNG" and png["initial"][:4] == b"\x89PNG"
    assert raw["depth"].dtype == np.float32 and png["depth"].dtype == np.float32  # float depth is always raw


@pytest.mark.parametrize("api", APIS)
def test_raw_and_png_requests_get_the_same_answer(stub_server, frame, api):
    a = _refine(stub_server, api, "raw", **frame)
    b = _refine(stub_server, api, "png", **frame)
    assert np.array_equal(a.labels, b.labels)
    assert np.array_equal(a.uncertainty, b.uncertainty)
    assert a.objects == b.objects and a.score == b.score


def test_the_opencv_and_pillow_png_encoders_agree(frame, monkeypatch):
    from rice_client import images

    arrays = [frame["rgb"], frame["initial"].astype(np.uint16), (frame["initial"] > 0).astype(np.uint8),
              np.dstack([frame["rgb"], frame["rgb"][..., :1]])]
    fast = [images.encode_png(a) for a in arrays]
    monkeypatch.setattr(images, "_cv2", lambda: None)  # as on a machine without OpenCV
    slow = [images.encode_png(a) for a in arrays]
    for a, f, s in zip(arrays, fast, slow):
        assert np.array_equal(images.decode_png(f), a) and np.array_equal(images.decode_png(s), a)


# --------------------------------------------------------------------------- rice bench-service
def _rows(n, base):
    return [{**{k: 0.001 for k in bench.STAGES}, "search": base, "post_search": 0.01, "engine": base + 0.01,
             "round_trip": base + 0.01 + 0.001 * (len(bench.STAGES) - 2)} for _ in range(n)]


def test_the_summary_gives_overhead_and_stages():
    s = bench.summarise(_rows(5, 0.2))
    assert s["overhead_p50"] == pytest.approx(0.001 * (len(bench.STAGES) - 2))
    assert s["overhead_fraction"] == pytest.approx(s["overhead_p50"] / 0.21)
    assert s["stages_sum_error"] < 1e-9 and set(s["stages_p50"]) == set(bench.STAGES)


def test_compare_alternates_the_revisions_and_reports_both(monkeypatch, tmp_path):
    ref = tmp_path / "checkout"
    (ref / ".venv" / "bin").mkdir(parents=True)
    (ref / ".venv" / "bin" / "python").symlink_to(sys.executable)
    order = []

    def fake(python, requests, workers, threads, weights):
        who = "ref" if str(python).startswith(str(ref)) else "this"
        order.append(who)
        o = 0.03 if who == "ref" else 0.015
        return {api: {"round_trip_p50": 0.3 + o, "engine_p50": 0.3, "overhead_p50": o, "overhead_fraction": o / 0.3}
                for api in ("rest", "grpc")}

    monkeypatch.setattr(bench, "bench_subprocess", fake)
    c = bench.compare(str(ref), rounds=3, log=lambda *_: None)
    assert order == ["this", "ref"] * 3
    assert c["ref"]["rest"]["overhead_p50"] == 0.03 and c["this"]["grpc"]["overhead_p50"] == 0.015
    bench.print_compare(c)


def test_compare_refuses_a_ref_it_cannot_use(tmp_path):
    with pytest.raises(SystemExit, match="make install"):
        bench.ref_python(str(tmp_path))
    with pytest.raises(SystemExit, match="neither a directory nor a git revision"):
        bench.ref_python("no-such-revision-xyz")


def test_bench_service_compares_itself_end_to_end(tmp_path):
    """The whole command with real weights (tiny frame, ~15 s), this checkout as its own REF."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    out = tmp_path / "b.json"
    subprocess.run([sys.executable, "-m", "service.cli", "bench-service", "--requests", "2", "--concurrency", "1",
                    "--objects", "3", "--size", "160x120", "--threads", "1", "--compare", str(root), "--rounds", "1",
                    "--json", str(out)], check=True, cwd=tmp_path, timeout=600)
    r = json.loads(out.read_text())
    assert r["rest"]["stages_sum_error"] < 0.05 and r["grpc"]["stages_sum_error"] < 0.05
    assert set(r["compare"]) >= {"this", "ref", "ref_label"}
