"""Request decoding and validation (shared by REST and gRPC), without a server."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest

from rice_engine import io as rio
from service.pipeline import operations as codecs
from service.pipeline.operations import Blob, decode_request, parse_options
from service.config import Settings
from service.errors import InvalidRequest
from service.testing import synthetic_frame

S = Settings(max_image_pixels=200 * 200, max_objects=8, max_nodes=500, max_iterations=5)
RGB, DEPTH, INITIAL, INTR = synthetic_frame(48, 64, 3)
OPTS = {"intrinsics": dict(zip(("fx", "fy", "cx", "cy"), INTR))}


def npy(a: np.ndarray, fortran: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asfortranarray(a) if fortran else a, allow_pickle=False)
    return buf.getvalue()


def blobs(**over) -> dict[str, Blob]:
    b = {"rgb": Blob(rio.encode_rgb(RGB)), "depth": Blob(npy(DEPTH)), "initial": Blob(rio.encode_labels(INITIAL))}
    for k, v in over.items():
        if v is None:
            b.pop(k)
        else:
            b[k] = v
    return b


def decode(b=None, opts=None, prefix="params."):
    return decode_request(b or blobs(), parse_options({**OPTS, **(opts or {})}, prefix), S, prefix=prefix)


def refused(field, b=None, opts=None, status=400, prefix="params.") -> InvalidRequest:
    with pytest.raises(InvalidRequest) as ei:
        decode(b, opts, prefix)
    assert ei.value.field == field, ei.value.message
    assert ei.value.http_status == status
    return ei.value


def test_decodes_every_encoding_the_same() -> None:
    ref = decode()
    assert ref.frame.rgb.shape == (48, 64, 3) and np.array_equal(ref.frame.depth, DEPTH)
    assert np.array_equal(ref.initial, INITIAL) and ref.foreground is None
    raw = decode(blobs(rgb=Blob(RGB.tobytes(), "raw", "uint8", (48, 64, 3)),
                       depth=Blob(DEPTH.astype("<f4").tobytes(), "raw", "float32", (48, 64)),
                       initial=Blob(INITIAL.astype("<u2").tobytes(), "raw", "uint16", (48, 64)),
                       foreground=Blob(rio.encode_png((INITIAL > 0).astype(np.uint8)))))
    assert np.array_equal(raw.frame.rgb, ref.frame.rgb) and np.array_equal(raw.frame.depth, ref.frame.depth)
    assert np.array_equal(raw.initial, ref.initial) and np.array_equal(raw.foreground, INITIAL > 0)
    xyz = np.dstack([DEPTH, DEPTH, DEPTH]).astype(np.float32)
    only_xyz = decode_request(blobs(depth=None, xyz=Blob(npy(xyz))), parse_options({}), S)
    assert only_xyz.frame.intrinsics is None and np.array_equal(only_xyz.frame.xyz, xyz)
    png_depth = decode(blobs(depth=Blob(rio.encode_depth(DEPTH, 0.0001))), {"depth_scale": 0.0001})
    assert np.abs(png_depth.frame.depth - DEPTH).max() < 1e-4


def test_params_map_to_refine_params_and_clamp_with_notes() -> None:
    d = decode(opts={"tree": {"iterations": 50, "branch": 2, "ops": ["split", "merge"]},
                     "budget": {"max_nodes": 10**6, "max_edges": 100, "deadline_ms": 250}, "seed": 9,
                     "outputs": ["labels", "contour_mean", "labels"]})
    p = d.params
    assert (p.iterations, p.branch, p.ops, p.max_nodes, p.max_edges, p.deadline_ms, p.seed) == \
           (5, 2, ("split", "merge"), 500, 100, 250.0, 9)
    assert any(n.startswith("tree.iterations clamped from 50 to the server maximum 5") for n in d.notes)
    assert any(n.startswith("budget.max_nodes clamped") for n in d.notes)
    assert d.outputs == ("labels", "contour_mean")


def test_header_limits_refuse_before_decoding(monkeypatch) -> None:
    def boom(*a, **k):
        raise AssertionError("decoded an image that the header already ruled out")

    monkeypatch.setattr(rio, "decode_rgb", boom)
    monkeypatch.setattr(rio, "decode_labels", boom)
    big = np.zeros((300, 300, 3), np.uint8)
    e = refused("rgb", blobs(rgb=Blob(rio.encode_rgb(big))), status=413)
    assert "max_image_pixels=40000" in e.message
    bomb_hdr = struct.pack(">IIBBBBB", 60000, 60000, 16, 0, 0, 0, 0)
    bomb = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + bomb_hdr + struct.pack(">I", zlib.crc32(b"IHDR" + bomb_hdr))
    refused("initial", blobs(initial=Blob(bomb)), status=413)
    refused("depth", blobs(depth=Blob(npy(np.zeros((300, 300), np.float32)))), status=413)
    refused("initial", blobs(initial=Blob(rio.encode_labels(np.zeros((40, 64), np.uint16)))))  # size mismatch


@pytest.mark.parametrize("field,b,opts", [
    ("rgb", {"rgb": Blob(b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR")}, None),
    ("rgb", {"rgb": Blob(b"GIF89a....")}, None),
    ("rgb", {"rgb": Blob(RGB.tobytes()[:-1], "raw", "uint8", (48, 64, 3))}, None),
    ("rgb.shape", {"rgb": Blob(b"\0" * 48, "raw", "uint8", (48,))}, None),
    ("depth", {"depth": Blob(npy(np.full((48, 64), np.inf, np.float32)))}, None),
    ("depth", {"depth": Blob(npy(-DEPTH))}, None),
    ("depth", {"depth": Blob(npy(DEPTH, fortran=True))}, None),
    ("depth", {"depth": Blob(npy(DEPTH.astype(np.float64)))}, None),
    ("depth", {"depth": Blob(rio.encode_rgb(RGB, ".jpg"))}, None),
    ("depth", {"depth": None}, None),
    ("depth.dtype", {"depth": Blob(b"\0" * 10, "raw", None, (48, 64))}, None),
    ("xyz", {"depth": None, "xyz": Blob(npy(np.full((48, 64, 3), np.inf, np.float32)))}, None),
    ("initial", {"initial": Blob(npy(INITIAL.astype(np.float32)))}, None),
    ("initial", {"initial": Blob(rio.encode_rgb(RGB))}, None),
    ("initial", {"initial": Blob(b"")}, None),  # a part without bytes (no part at all: the server segments)
    ("intrinsics", None, {"intrinsics": None}),
    ("intrinsics", None, {"intrinsics": {"fx": 0, "fy": 1, "cx": 0, "cy": 0}}),
    ("params.intrinsics.fx", None, {"intrinsics": {"fx": "big", "fy": 1, "cx": 0, "cy": 0}}),
    ("params.intrinsics.cy", None, {"intrinsics": {"fx": 1, "fy": 1, "cx": 0}}),
    ("params.depth_scale", None, {"depth_scale": 0}),
    ("params.seed", None, {"seed": -1}),
    ("params.seed", None, {"seed": 1.5}),
    ("params.tree.branch", None, {"tree": {"branch": 0}}),
    ("params.tree.use_sgs", None, {"tree": {"use_sgs": "yes"}}),
    ("params.tree", None, {"tree": [1, 2]}),
    ("params.budget.deadline_ms", None, {"budget": {"deadline_ms": float("nan")}}),
    ("params.outputs.0", None, {"outputs": ["everything"]}),
    ("params.request_id", None, {"request_id": "has space"}),
])
def test_bad_input_names_the_field(field, b, opts) -> None:
    refused(field, blobs(**(b or {})), opts)


def test_a_refine_without_initial_decodes_to_a_job_the_worker_segments() -> None:
    req = decode(blobs(initial=None))
    assert req.initial is None and req.job().initial is None
    assert req.frame.rgb.shape == RGB.shape


def test_acceptance_rules_reach_refine_params_from_json_and_protobuf() -> None:
    """tree.margin / add_margin / merge_margin / delete_margin / min_cut_step: unset stays None (the checkpoint's value), a value (0 too) arrives;
    split_pool, foreground_gate and add_min_seen: unset is the engine's default."""
    from rice_client import build_request
    from service.pipeline.proto import request_parts

    rules = {"margin": -0.25, "add_margin": 0.5, "merge_margin": 0.0, "delete_margin": 0.75, "min_cut_step": 0.0,
             "split_pool": 3, "foreground_gate": 0.0, "add_min_seen": 0.0}
    unset = {"split_pool": 1, "foreground_gate": 0.5, "add_min_seen": 0.1}
    for opts in ({"tree": rules}, {"tree": {"margin": 0.1}}, {}):
        rest = decode(opts=opts).params
        msg = build_request({k: bytes(v.data) for k, v in blobs().items()}, {**OPTS, **opts})
        grpc_blobs, grpc_opts = request_parts(msg)
        grpc = decode_request(grpc_blobs, grpc_opts, S, prefix="").params
        for p in (rest, grpc):
            got = tuple(getattr(p, k) for k in rules)
            assert got == tuple(opts.get("tree", {}).get(k, unset.get(k)) for k in rules), opts
    for field, value in (("margin", 1.01), ("margin", -2), ("add_margin", 3), ("merge_margin", -1.5),
                         ("delete_margin", "high"), ("min_cut_step", -0.001),
                         ("min_cut_step", 1.5), ("margin", "high"), ("add_margin", True), ("min_cut_step", float("inf")),
                         ("split_pool", 0), ("split_pool", 6), ("split_pool", 1.5), ("foreground_gate", -0.1),
                         ("foreground_gate", 1.5), ("add_min_seen", -0.5), ("add_min_seen", 2)):
        e = refused(f"params.tree.{field}", opts={"tree": {field: value}})
        assert e.reason and e.message.startswith(f"params.tree.{field}: "), e.message
    refused("tree.margin", opts={"tree": {"margin": 9}}, prefix="")


def test_too_many_objects_is_422() -> None:
    lab = np.zeros((48, 64), np.uint16)
    for i in range(9):
        lab[(i // 3) * 16:(i // 3) * 16 + 10, (i % 3) * 20:(i % 3) * 20 + 10] = 1000 + i  # ids need not be contiguous
    e = refused("initial", blobs(initial=Blob(rio.encode_labels(lab))), status=422)
    assert "9 objects exceed the server limit max_objects=8" in e.message


def test_grpc_field_names_have_no_prefix() -> None:
    refused("tree.iterations", opts={"tree": {"iterations": "x"}}, prefix="")
    refused("budget.max_nodes", opts={"budget": {"max_nodes": 0}}, prefix="")


def test_outputs_encode_and_decode() -> None:
    from service.testing import StubRefiner
    from rice_engine.types import Frame, Intrinsics, RefineParams

    res = StubRefiner.load().refine(Frame(rgb=RGB, depth=DEPTH, intrinsics=Intrinsics(*INTR)), INITIAL,
                                    params=RefineParams())
    png = codecs.encode_outputs(res, ("labels", "uncertainty"), "png")
    assert np.array_equal(rio.decode_labels(png["labels"].data), res.labels)
    raw = codecs.encode_outputs(res, ("contour_mean",), "raw")["contour_mean"]
    assert raw.shape == [48, 64] and np.array_equal(codecs.decode_output(raw.to_json()), res.contour_mean)
