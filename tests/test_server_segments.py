"""A refine request without an ``initial`` (#29): the worker runs the classical segmenter
(``rice_engine.initial.segment``, the request's seed) and refines its segmentation, over REST
(multipart and protobuf bodies) and gRPC; the reply says so in ``notes`` and times it. The answer
equals the one for a request that sends that segmentation itself. A real server on loopback."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from rice_client import BadInput, GrpcClient, RestClient
from rice_client.client import build_score_options, prepare_images
from rice_client.images import npy_bytes
from rice_engine.initial import segment
from rice_engine.types import Frame, Intrinsics

APIS = ["rest-multipart", "rest-protobuf", "grpc"]


@pytest.fixture(scope="module")
def scene():
    from rice_engine.commands.bench import bench_scene

    frame, _ = bench_scene(6, 2, 240, 320)
    i = frame.intrinsics
    return {"rgb": frame.rgb, "depth": frame.depth, "intrinsics": (i.fx, i.fy, i.cx, i.cy), "seed": 4}


def _refine(srv, api: str, **kw):
    if api.startswith("rest"):
        body = api.split("-")[1]
        with RestClient(srv.http_url, timeout_s=60) as c:
            return c.refine(**kw, body=body, accept="protobuf" if body == "protobuf" else "json")
    with GrpcClient(srv.grpc_target) as c:
        return c.refine(**kw, timeout_s=60)


@pytest.mark.parametrize("api", APIS)
def test_without_initial_the_server_segments_the_frame(stub_server, scene, api):
    out = _refine(stub_server, api, **scene)
    assert any("classical segmenter" in n for n in out.notes), out.notes
    assert out.timings["initial_segmentation"] > 0.0
    assert out.timings["engine"] >= out.timings["initial_segmentation"]  # the method's work: in the engine's time
    # the same answer as sending the segmenter's labels (same frame, same seed) as the initial
    mine = segment(Frame(rgb=scene["rgb"], depth=scene["depth"], intrinsics=Intrinsics(*scene["intrinsics"])),
                   seed=scene["seed"])
    assert mine.max() >= 3, "the scene should give the segmenter objects to find"
    sent = _refine(stub_server, api, initial=mine, **scene)
    assert not any("classical segmenter" in n for n in sent.notes)
    assert np.array_equal(out.labels, sent.labels) and out.num_objects == sent.num_objects


def test_an_initial_part_without_bytes_is_still_refused(stub_server, scene):
    with RestClient(stub_server.http_url, timeout_s=30) as c, pytest.raises(BadInput) as e:
        c.refine(initial=b"", **scene)
    assert e.value.field == "initial"


def test_score_still_requires_its_labels(stub_server, scene):
    imgs = prepare_images(rgb=scene["rgb"], depth=scene["depth"], image_encoding="raw")
    files = [(k, (f"{k}.npy", npy_bytes(v), "application/octet-stream")) for k, v in imgs.items()]
    files.append(("params", ("p.json", json.dumps(build_score_options(intrinsics=scene["intrinsics"])).encode(),
                             "application/json")))
    r = httpx.post(stub_server.http_url + "/v1/score", files=files, timeout=30)
    assert r.status_code == 400 and r.json()["field"] == "labels"
