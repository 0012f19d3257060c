"""Hostile and malformed input: property-based fuzzing of the decoders and params, schemathesis against the
OpenAPI spec, and hand-made attacks (decompression bombs, absurd dimensions, NaN/inf depth, 65,535 label ids,
mismatched sizes, truncated protobufs, huge multipart parts) against a real `rice serve` process.

Every case must be a clear 4xx / INVALID_ARGUMENT naming the field (or a valid answer), the server must stay
healthy, and the API process's peak RSS (VmHWM) must stay bounded. The last test prints the tally (inputs
tried / refused, peak RSS); set RICE_FUZZ_REPORT=path.json to keep it, RICE_FUZZ_EXAMPLES=N to multiply the
number of generated examples.
"""

from __future__ import annotations

import base64
import collections
import io
import json
import math
import os
import resource
import struct
import zlib
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rice_engine import io as rio
from rice_engine.types import InputError, RefineParams
from service.pipeline.operations import Blob, DecodedRequest, decode_request, parse_options
from service.config import Settings
from service.errors import InvalidRequest
from service.grpc.server import Undecodable, parse_request
from service.pipeline.proto import parse_request_bytes, request_parts
from service.testing import synthetic_frame
from helpers import ServeProcess

REPO = Path(__file__).resolve().parents[1]
N = max(1, int(os.environ.get("RICE_FUZZ_EXAMPLES", "1")))
FUZZ = settings(max_examples=60 * N, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])
MAX_PIXELS = 1_000_000
MAX_PAYLOAD = 4_000_000
MAX_OBJECTS = 64
S = Settings(max_image_pixels=MAX_PIXELS, max_objects=MAX_OBJECTS, max_payload_bytes=MAX_PAYLOAD)
RGB, DEPTH, INITIAL, INTR = synthetic_frame(48, 64, 4)
INTR_D = dict(zip(("fx", "fy", "cx", "cy"), INTR))
TALLY: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)


def tally(family: str, outcome: str) -> None:
    TALLY[family]["tried"] += 1
    TALLY[family][outcome] += 1


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bomb(width: int, height: int, bit_depth: int = 8) -> bytes:
    """A real, valid grey PNG of zeros: a few KB that decode to width × height × bit_depth/8 bytes."""
    row = b"\0" * (1 + width * bit_depth // 8)
    z = zlib.compressobj(9)
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def jpeg_with_size(width: int, height: int) -> bytes:
    """A valid small JPEG whose SOF header is patched to claim width × height."""
    j = bytearray(rio.encode_rgb(RGB, ".jpg"))
    i = 2
    while i < len(j):
        marker, seg = j[i + 1], struct.unpack(">H", j[i + 2:i + 4])[0]
        if marker in (0xC0, 0xC2):
            j[i + 5:i + 9] = struct.pack(">HH", height, width)
            return bytes(j)
        i += 2 + seg
    raise AssertionError("no SOF marker")


def blobs(**over) -> dict[str, Blob]:
    b = {"rgb": Blob(rio.encode_rgb(RGB)), "depth": Blob(npy(DEPTH)), "initial": Blob(rio.encode_labels(INITIAL))}
    for k, v in over.items():
        if v is None:
            b.pop(k, None)
        else:
            b[k] = v
    return b


def decode_or_refuse(b: dict[str, Blob], opts: object, family: str, prefix: str = "params.") -> object:
    """decode_request must return a DecodedRequest or raise InvalidRequest naming a field; nothing else."""
    try:
        out = decode_request(b, parse_options(opts, prefix), S, prefix=prefix)
    except InvalidRequest as e:
        assert e.field and e.reason and e.http_status in (400, 406, 413, 415, 422), (e.field, e.message)
        tally(family, "refused")
        return e
    assert isinstance(out, DecodedRequest)
    assert out.frame.rgb.shape[0] * out.frame.rgb.shape[1] <= MAX_PIXELS
    assert out.initial.shape == out.frame.rgb.shape[:2] and out.initial.dtype == np.uint16
    tally(family, "accepted")
    return out


# --------------------------------------------------------------------------- strategies
BASES = {
    "rgb_png": rio.encode_rgb(RGB),
    "rgb_jpeg": rio.encode_rgb(RGB, ".jpg"),
    "labels16": rio.encode_labels(INITIAL.astype(np.uint16) * 1000),
    "depth16": rio.encode_depth(DEPTH, 0.001),
    "mask8": rio.encode_png((INITIAL > 0).astype(np.uint8)),
}


@st.composite
def mutated_image(draw) -> bytes:
    """A valid PNG/JPEG with bytes flipped, cut, inserted or spliced."""
    data = bytearray(BASES[draw(st.sampled_from(sorted(BASES)))])
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "insert", "header"]))
        if op == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= draw(st.integers(1, 255))
        elif op == "truncate":
            data = data[:draw(st.integers(0, len(data)))]
        elif op == "insert":
            i = draw(st.integers(0, len(data)))
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "header" and len(data) > 40:  # hit the first bytes, where the sizes live
            i = draw(st.integers(0, 40))
            data[i] = draw(st.integers(0, 255))
    return bytes(data)


def small_header(data: bytes) -> bool:
    wh = rio.image_size(data)
    return wh is not None and wh[0] * wh[1] <= MAX_PIXELS


RAW_DTYPES = st.sampled_from(["uint8", "uint16", "float32", "float64", "int8", None, "", "complex64"])
SHAPES = st.lists(st.one_of(st.integers(-2, 70), st.sampled_from([0, 2**31, 2**32 - 1, 10**6])), max_size=5)


@st.composite
def raw_blob(draw) -> Blob:
    """RAW bytes with a (possibly lying) dtype and shape, as a protobuf Image carries them."""
    shape = tuple(draw(SHAPES))
    dtype = draw(RAW_DTYPES)
    good = math.prod([max(0, s) for s in shape] or [0]) * {"uint8": 1, "uint16": 2}.get(dtype or "", 4)
    n = draw(st.one_of(st.just(good), st.integers(0, 4096))) if good < 2_000_000 else draw(st.integers(0, 4096))
    fill = draw(st.sampled_from([b"\0", b"\xff", b"\x7f\xc0\x00\x00", b"\x00\x00\x80\x7f"]))  # 0, -1/NaN, NaN, inf
    data = (fill * (n // len(fill) + 1))[:n]
    return Blob(data=data, encoding="raw", dtype=dtype, shape=shape)


@st.composite
def npy_blob(draw) -> Blob:
    """.npy bytes with a fuzzed header (shape, dtype, order) and body length."""
    shape = tuple(draw(st.lists(st.sampled_from([0, 1, 3, 48, 64, 10**5, 2**40]), max_size=4)))
    descr = draw(st.sampled_from(["<f4", "<u2", "|u1", "|b1", ">f4", "<f8", "|O", "<U3", "V8"]))
    fortran = draw(st.booleans())
    header = "{'descr': %r, 'fortran_order': %s, 'shape': %r, }" % (descr, fortran, shape)
    header = draw(st.one_of(st.just(header), st.text(max_size=60)))
    h = header.encode("latin-1", "replace")
    h += b" " * ((64 - (10 + len(h) + 1) % 64) % 64) + b"\n"
    body = draw(st.binary(max_size=64)) if draw(st.booleans()) else b"\0" * (48 * 64 * 4)
    return Blob(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h + body)


json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True, allow_infinity=True),
              st.text(max_size=12)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=10), inner, max_size=4)),
    max_leaves=12)
KEYS = ["request_id", "intrinsics", "depth_scale", "tree", "budget", "seed", "outputs", "float_encoding"]
SUBKEYS = ["iterations", "branch", "perturbations", "threshold", "ops", "min_size", "use_sgs", "max_nodes",
           "max_edges", "deadline_ms", "fx", "fy", "cx", "cy"]


@st.composite
def options(draw) -> dict:
    """Params JSON mixing known keys (with hostile values) and junk keys."""
    d: dict = {"intrinsics": dict(INTR_D)} if draw(st.booleans()) else {}
    for _ in range(draw(st.integers(0, 5))):
        k = draw(st.one_of(st.sampled_from(KEYS), st.text(max_size=8)))
        if k in ("tree", "budget", "intrinsics") and draw(st.booleans()):
            d[k] = draw(st.dictionaries(st.one_of(st.sampled_from(SUBKEYS), st.text(max_size=6)), json_values,
                                        max_size=4))
        else:
            d[k] = draw(json_values)
    return d


# --------------------------------------------------------------------------- decoders, without a server
@FUZZ
@given(st.one_of(st.binary(max_size=300), st.builds(lambda b: b"\x89PNG\r\n\x1a\n" + b, st.binary(max_size=64)),
                 st.builds(lambda b: b"\xff\xd8" + b, st.binary(max_size=300)), mutated_image()))
def test_image_size_never_raises(data: bytes) -> None:
    wh = rio.image_size(data)
    assert wh is None or (isinstance(wh[0], int) and isinstance(wh[1], int) and min(wh) >= 0)
    tally("image_size", "answered")


@FUZZ
@given(data=st.one_of(mutated_image(), st.binary(max_size=200)),
       decoder=st.sampled_from(["rgb", "labels", "depth", "mask"]))
def test_rice_engine_decoders_raise_only_input_error(data: bytes, decoder: str) -> None:
    assume(small_header(data) or not data.startswith((b"\x89PNG", b"\xff\xd8")))  # the service refuses big ones first
    fn = {"rgb": rio.decode_rgb, "labels": rio.decode_labels, "depth": rio.decode_depth,
          "mask": rio.decode_mask}[decoder]
    try:
        out = fn(data)
    except InputError as e:
        assert e.field and e.message
        tally("rice_engine.io", "refused")
        return
    want = {"rgb": np.uint8, "labels": np.uint16, "depth": np.float32, "mask": np.bool_}[decoder]
    assert out.dtype == want and out.ndim == (3 if decoder == "rgb" else 2)
    tally("rice_engine.io", "accepted")


@FUZZ
@given(field=st.sampled_from(["rgb", "depth", "xyz", "initial", "foreground"]),
       blob=st.one_of(st.builds(Blob, mutated_image()), raw_blob(), npy_blob(), st.builds(Blob, st.binary(max_size=80))))
def test_decode_request_refuses_hostile_images(field: str, blob: Blob) -> None:
    b = blobs(**{field: blob})
    if field == "xyz":
        b.pop("depth")
    decode_or_refuse(b, {"intrinsics": INTR_D}, "decode_request.images")


@FUZZ
@given(opts=st.one_of(options(), json_values))
def test_decode_request_refuses_hostile_params(opts) -> None:
    out = decode_or_refuse(blobs(), opts, "decode_request.params")
    if isinstance(out, InvalidRequest):
        assert out.field.startswith(("params", "intrinsics", "depth")), out.field
    else:
        p = out.params
        assert 0 <= p.iterations <= S.max_iterations and 1 <= p.branch <= S.max_branch
        assert p.max_nodes <= S.max_nodes and (p.deadline_ms is None or p.deadline_ms > 0)


@FUZZ
@given(kw=st.dictionaries(st.sampled_from(["iterations", "branch", "perturbations", "threshold", "max_nodes",
                                           "max_edges", "deadline_ms", "seed", "ops", "min_size", "use_sgs"]),
                          st.one_of(json_values, st.integers(-2**64, 2**64), st.sampled_from([np.int64(3), np.nan])),
                          max_size=5))
def test_refine_params_validate_or_raise_input_error(kw: dict) -> None:
    try:
        p = RefineParams(**kw)
    except InputError as e:
        assert e.field.startswith("params."), e.field
        tally("RefineParams", "refused")
        return
    q, notes = p.clamped(max_nodes=100, max_edges=100, max_deadline_ms=1000.0)
    assert q.max_nodes <= 100 and q.deadline_ms <= 1000.0 and isinstance(q.seed, int)
    tally("RefineParams", "accepted")


@pytest.mark.parametrize("ops", [None, 5])
def test_refine_params_non_iterable_ops_is_an_input_error(ops) -> None:
    with pytest.raises(InputError):
        RefineParams(ops=ops)


def _valid_request_bytes() -> bytes:
    from service.client import GrpcClient

    return GrpcClient.request(RGB, INITIAL, DEPTH, intrinsics=INTR, seed=1).SerializeToString()


VALID_PB = _valid_request_bytes()


@FUZZ
@given(data=st.one_of(
    st.builds(lambda n: VALID_PB[:n], st.integers(0, len(VALID_PB))),
    st.builds(lambda i, x: VALID_PB[:i] + bytes([VALID_PB[i] ^ x]) + VALID_PB[i + 1:],
              st.integers(0, len(VALID_PB) - 1), st.integers(1, 255)),
    st.binary(max_size=200)))
def test_protobuf_bytes_parse_or_invalid_argument(data: bytes) -> None:
    g = parse_request(data)  # the gRPC server's deserializer never raises
    try:
        msg = parse_request_bytes(data)
        assert not isinstance(g, Undecodable)
        b, opts = request_parts(msg)
        decode_request(b, opts, S, prefix="")
        tally("protobuf", "accepted")
    except InvalidRequest as e:
        assert e.field and e.http_status < 500
        tally("protobuf", "refused")


def test_decoder_fuzz_memory_stayed_bounded() -> None:
    """ru_maxrss is this process's lifetime peak: the fuzzing above must not have blown it up."""
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    TALLY["_memory"]["test_process_peak_rss_mib"] = int(peak_mib)
    assert peak_mib < 1500, f"peak RSS {peak_mib:.0f} MiB while decoding fuzzed input"


# --------------------------------------------------------------------------- a real server
class Served(ServeProcess):
    """The stub-engine server the hostile inputs go to, with its limits and an HTTP client."""

    def __init__(self) -> None:
        super().__init__(["--workers-per-device", "1", "--max-payload-bytes", str(MAX_PAYLOAD),
                          "--max-image-pixels", str(MAX_PIXELS), "--max-objects", str(MAX_OBJECTS)])
        self.http = httpx.Client(base_url=self.url, timeout=30)
        self.rss0_kib = self.status("VmRSS")

    def close(self) -> None:
        self.http.close()
        super().close(graceful=True)


@pytest.fixture(scope="module")
def served():
    s = Served()
    yield s
    s.close()


def parts(**over) -> dict:
    files = {"rgb": ("rgb.png", rio.encode_rgb(RGB), "image/png"),
             "depth": ("depth.png", rio.encode_depth(DEPTH, 0.001), "image/png"),
             "initial": ("initial.png", rio.encode_labels(INITIAL), "image/png"),
             "params": (None, json.dumps({"intrinsics": INTR_D, "depth_scale": 0.001}), "application/json")}
    for k, v in over.items():
        if v is None:
            files.pop(k, None)
        else:
            files[k] = v
    return files


def npy_header(shape: tuple, descr: str = "|u1") -> bytes:
    """A .npy header for ``shape`` (any ints) with no data after it."""
    h = ("{'descr': %r, 'fortran_order': False, 'shape': %r, }" % (descr, shape)).encode()
    h += b" " * ((64 - (10 + len(h) + 1) % 64) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h


def raw_npy(name: str, a: np.ndarray) -> tuple:
    return (f"{name}.npy", npy(a), "application/octet-stream")


def _labels_65535_ids() -> np.ndarray:
    lab = np.arange(65536, dtype=np.uint32).reshape(256, 256).astype(np.uint16)  # 65,535 objects + background
    return lab


def _two_objects_with_extreme_ids() -> np.ndarray:
    lab = np.zeros((48, 64), np.uint16)
    lab[5:20, 5:30] = 65535
    lab[25:45, 30:60] = 1
    return lab


BIG_RGB = np.zeros((256, 256, 3), np.uint8)
HOSTILE = [
    # name, multipart overrides, expected status, expected field
    ("png_bomb_rgb_4000x4000", dict(rgb=("rgb.png", png_bomb(4000, 4000), "image/png")), 413, "rgb"),
    ("png_bomb_labels_16bit_3000x3000", dict(initial=("i.png", png_bomb(3000, 3000, 16), "image/png")), 413,
     "initial"),
    ("png_claims_2e9_pixels", dict(depth=("d.png", png_bomb(1, 1)[:16] + struct.pack(">II", 50000, 50000)
                                          + png_bomb(1, 1)[24:], "image/png")), 413, "depth"),
    ("jpeg_sof_claims_60000x60000", dict(rgb=("rgb.jpg", jpeg_with_size(60000, 60000), "image/jpeg")), 413, "rgb"),
    ("jpeg_header_unreadable", dict(rgb=("rgb.jpg", b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + b"\x00" * 64,
                                         "image/jpeg")), 400, "rgb"),
    ("npy_claims_1e10_pixels", dict(depth=("d.npy", npy(np.zeros((1, 1), np.float32)).replace(b"(1, 1)",
                                                                                                b"(100000, 100000)"),
                                           "application/octet-stream")), 413, "depth"),
    ("npy_shape_overflows_int64", dict(rgb=("r.npy", npy_header((48, 64, 2**58)), "application/octet-stream")), 400,
     "rgb"),
    ("npy_zero_dims", dict(depth=raw_npy("d", np.zeros((0, 64), np.float32))), 400, "depth"),
    ("npy_4d", dict(depth=raw_npy("d", np.zeros((48, 64, 1, 1), np.float32))), 400, "depth.shape"),
    ("inf_depth", dict(depth=raw_npy("d", np.where(DEPTH > 1, np.inf, DEPTH).astype(np.float32))), 400, "depth"),
    ("negative_depth", dict(depth=raw_npy("d", -DEPTH)), 400, "depth"),
    ("float64_depth", dict(depth=raw_npy("d", DEPTH.astype(np.float64))), 400, "depth"),
    ("labels_65535_ids", dict(rgb=("rgb.png", rio.encode_rgb(BIG_RGB), "image/png"),
                              depth=raw_npy("d", np.ones((256, 256), np.float32)),
                              initial=("i.png", rio.encode_labels(_labels_65535_ids()), "image/png")), 422, "initial"),
    ("labels_float", dict(initial=raw_npy("i", INITIAL.astype(np.float32))), 400, "initial"),
    ("labels_int64", dict(initial=raw_npy("i", INITIAL.astype(np.int64))), 400, "initial"),
    ("labels_rgb_colour", dict(initial=("i.png", rio.encode_rgb(RGB), "image/png")), 400, "initial"),
    ("depth_size_mismatch", dict(depth=raw_npy("d", DEPTH[:40])), 400, "depth"),
    ("labels_size_mismatch", dict(initial=("i.png", rio.encode_labels(INITIAL[:, :60]), "image/png")), 400,
     "initial"),
    ("foreground_size_mismatch", dict(foreground=("f.png", rio.encode_png(np.ones((64, 48), np.uint8)), "image/png")),
     400, "foreground"),
    ("xyz_inf", dict(depth=None, xyz=raw_npy("x", np.full((48, 64, 3), np.inf, np.float32))), 400, "xyz"),
    ("huge_part", dict(foreground=("f.png", b"\x89PNG" + b"\0" * (MAX_PAYLOAD + 10), "image/png")), 413, "payload"),
    ("params_nested_100000_deep", dict(params=(None, "[" * 100000, "application/json")), 400, "params"),
    ("params_not_an_object", dict(params=(None, "[1, 2]", "application/json")), 400, "params"),
    ("params_nan", dict(params=(None, '{"intrinsics": {"fx": NaN, "fy": 1, "cx": 1, "cy": 1}}', "application/json")),
     400, "params.intrinsics.fx"),
    ("params_huge_int", dict(params=(None, json.dumps({"intrinsics": INTR_D, "seed": 2**80}), "application/json")),
     400, "params.seed"),
    ("params_unicode_key", dict(params=(None, json.dumps({"intrinsics": INTR_D, "\U000ce11c\r\n": 1}),
                                        "application/json")), 400, "params.\U000ce11c\r\n"),
    ("unknown_part_unicode", {"\u00e9t\u00e9\U0001f600": ("x.png", b"x", "image/png")}, 400, "\u00e9t\u00e9\U0001f600"),
]


@pytest.mark.parametrize("name,over,status,field", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_multipart_is_a_clear_4xx(served, name, over, status, field) -> None:
    r = served.http.post("/v1/refine", files=parts(**over))
    tally("rest.hostile", "refused" if 400 <= r.status_code < 500 else f"status_{r.status_code}")
    assert r.status_code == status, (name, r.status_code, r.text[:300])
    assert r.headers["content-type"].startswith("application/problem+json")
    prob = r.json()
    assert prob["field"] == field and prob["detail"] and prob["grpc_code"] == "INVALID_ARGUMENT", prob
    r.headers["x-rice-error-field"].encode("ascii")  # a valid header even for a hostile field name


def test_nan_depth_and_extreme_label_ids_are_valid(served) -> None:
    """NaN depth means 'no depth here' (DESIGN); ids need not be contiguous: 1 and 65535 come back as 1..2."""
    nan_depth = np.where(DEPTH > 1.0, np.nan, DEPTH).astype(np.float32)
    r = served.http.post("/v1/refine", files=parts(depth=raw_npy("d", nan_depth),
                                                   initial=("i.png", rio.encode_labels(_two_objects_with_extreme_ids()),
                                                            "image/png")))
    assert r.status_code == 200, r.text
    labels = rio.decode_labels(base64.b64decode(r.json()["labels"]["data"]))
    assert set(np.unique(labels)) == {0, 1, 2}
    all_nan = served.http.post("/v1/refine", files=parts(depth=raw_npy("d", np.full((48, 64), np.nan, np.float32))))
    assert all_nan.status_code == 200, all_nan.text
    tally("rest.hostile", "accepted")


def test_hostile_multipart_framing(served) -> None:
    """Broken multipart bodies, not just broken parts."""
    cases = [
        (b"--x\r\nContent-Disposition: form-data; name=\"rgb\"\r\n\r\nabc", "multipart/form-data"),  # no boundary
        (b"garbage", "multipart/form-data; boundary=abc"),
        (b"--abc\r\n" + b"X-Long: " + b"a" * 200_000 + b"\r\n\r\nx\r\n--abc--\r\n", "multipart/form-data; boundary=abc"),
        (b"".join(b"--abc\r\nContent-Disposition: form-data; name=\"f%d\"; filename=\"f\"\r\n\r\nx\r\n" % i
                  for i in range(40)) + b"--abc--\r\n", "multipart/form-data; boundary=abc"),
        (b"--abc\r\nContent-Disposition: form-data; name=\"rgb\"; filename=\"r\"\r\n\r\n" + b"\0" * 1000,
         "multipart/form-data; boundary=abc"),  # never closed
    ]
    for body, ctype in cases:
        r = served.http.post("/v1/refine", content=body, headers={"Content-Type": ctype})
        tally("rest.framing", "refused" if 400 <= r.status_code < 500 else f"status_{r.status_code}")
        assert 400 <= r.status_code < 500, (body[:60], r.status_code, r.text[:200])
        assert r.json()["detail"]
    # lies about the body length, which httpx will not send: a raw socket
    for cl, body in (("banana", b"\0" * 10), ("-5", b"\0" * 10), ("10", b"\0" * 10000)):
        status = raw_post(served.ports["http"], b"POST /v1/refine HTTP/1.1\r\nHost: x\r\nConnection: close\r\n"
                          b"Content-Type: application/x-protobuf\r\nContent-Length: " + cl.encode() + b"\r\n\r\n" + body)
        tally("rest.framing", "refused" if 400 <= status < 500 else f"status_{status}")
        assert 400 <= status < 500, (cl, status)


def raw_post(port: int, request: bytes) -> int:
    """Send raw bytes, return the HTTP status of the first response."""
    import socket

    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(request)
        data = b""
        while b"\r\n" not in data:
            chunk = sock.recv(4096)
            if not chunk:
                break
            data += chunk
    return int(data.split(b" ", 2)[1])


def test_truncated_protobufs_rest_and_grpc(served) -> None:
    """Every cut of a valid RefineRequest: REST 400 naming the field, gRPC INVALID_ARGUMENT; never 5xx/UNKNOWN."""
    cuts = sorted(set(np.linspace(0, len(VALID_PB) - 1, 24).astype(int).tolist()) | {1, 2, 3, len(VALID_PB) - 1})
    ch = grpc.insecure_channel(served.grpc)
    call = ch.unary_unary("/rice.v1.Refiner/Refine", request_serializer=None, response_deserializer=None)
    stream = ch.stream_stream("/rice.v1.Refiner/RefineStream", request_serializer=None, response_deserializer=None)
    try:
        for n in cuts:
            data = VALID_PB[:n]
            r = served.http.post("/v1/refine", content=data, headers={"Content-Type": "application/x-protobuf"})
            tally("protobuf.truncated", "refused" if r.status_code == 400 else f"status_{r.status_code}")
            assert r.status_code == 400 and r.json()["field"], (n, r.status_code, r.text[:200])
            with pytest.raises(grpc.RpcError) as ei:
                call(data, timeout=10)
            tally("protobuf.truncated", "refused" if ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT else "bad")
            assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (n, ei.value.code(), ei.value.details())
            assert dict(ei.value.trailing_metadata())["rice-error-field"]
        # in a stream, a corrupt frame is one error answer; the frames around it are refined
        from rice_client._proto.rice.v1 import refiner_pb2 as pb

        out = [pb.RefineResponse.FromString(m) for m in stream(iter([VALID_PB, VALID_PB[:-7], VALID_PB]), timeout=20)]
        assert [o.HasField("error") for o in out] == [False, True, False]
        assert out[1].error.code == "INVALID_ARGUMENT"
        tally("protobuf.truncated", "refused")
    finally:
        ch.close()


def test_absurd_raw_dimensions_over_grpc(served) -> None:
    from rice_client._proto.rice.v1 import refiner_pb2 as pb

    ch = grpc.insecure_channel(served.grpc)
    call = ch.unary_unary("/rice.v1.Refiner/Refine", request_serializer=None, response_deserializer=None)
    # (shape, bytes sent, field named): sizes first (413), then the other images must match rgb, then the
    # byte count must match the shape
    bad = [([2**31, 2**31], 16, "rgb"), ([0, 64, 3], 1, "depth"), ([48, 64, 2**30], 64, "rgb"),
           ([48], 48, "rgb.shape"), ([48, 64, 1, 1, 1], 1, "rgb.shape"), ([2**32 - 1, 1], 8, "rgb"),
           ([48, 64, 3], 48 * 64 * 3 - 1, "rgb"), ([48, 64, 4], 48 * 64 * 4, "rgb")]
    try:
        for shape, n, field in bad:
            req = pb.RefineRequest.FromString(VALID_PB)
            req.rgb.CopyFrom(pb.Image(encoding=pb.Image.RAW, dtype=pb.Image.UINT8, shape=shape, data=b"\0" * n))
            with pytest.raises(grpc.RpcError) as ei:
                call(req.SerializeToString(), timeout=10)
            tally("grpc.dimensions", "refused")
            assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (shape, ei.value.details())
            assert dict(ei.value.trailing_metadata())["rice-error-field"] == field, (shape, ei.value.details())
    finally:
        ch.close()


@settings(max_examples=40 * N, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                 HealthCheck.data_too_large])
@given(rgb=st.one_of(mutated_image(), st.binary(max_size=64)),
       initial=st.one_of(st.just(BASES["labels16"]), mutated_image()),
       params=st.one_of(options(), st.text(max_size=40), st.just({"intrinsics": INTR_D, "depth_scale": 0.001})))
def test_fuzzed_multipart_never_a_server_error(served, rgb, initial, params) -> None:
    assume(small_header(rgb) or not rgb.startswith((b"\x89PNG", b"\xff\xd8")))
    body = params if isinstance(params, str) else json.dumps(params)
    r = served.http.post("/v1/refine", files=parts(rgb=("rgb", rgb, "image/png"), initial=("i", initial, "image/png"),
                                                   params=(None, body, "application/json")))
    assert r.status_code in (200, 400, 413, 422), (r.status_code, r.text[:300])
    tally("rest.fuzzed", "accepted" if r.status_code == 200 else "refused")


def test_schemathesis_against_the_openapi_spec(served) -> None:
    """Positive and negative cases generated from /openapi.json; checks: no 5xx, documented status codes,
    content types and response schemas. ("Positive data accepted" is off: the spec cannot say which images are
    decodable or that depth-or-xyz is required.)"""
    import hypothesis.errors

    schemathesis = pytest.importorskip("schemathesis")  # the dev extra
    from schemathesis import GenerationMode
    from schemathesis.specs.openapi.checks import positive_data_acceptance

    schema = schemathesis.openapi.from_url(served.url + "/openapi.json")
    ran = 0
    for mode in GenerationMode:
        for result in schema.get_all_operations():
            op = result.ok()

            @settings(max_examples=(25 if op.path == "/v1/refine" else 3) * N, deadline=None, derandomize=True,
                      database=None, suppress_health_check=list(HealthCheck))
            @given(case=op.as_strategy(generation_mode=mode))
            def check(case) -> None:
                r = case.call(base_url=served.url)
                tally("schemathesis", "accepted" if r.status_code < 300 else
                      "refused" if 400 <= r.status_code < 500 else f"status_{r.status_code}")
                case.validate_response(r, excluded_checks=[positive_data_acceptance])

            try:
                check()
                ran += 1
            except hypothesis.errors.Unsatisfiable:  # no parameters to make negative (GET /healthz …)
                assert mode == GenerationMode.NEGATIVE and op.method.lower() == "get"
    assert ran >= 6 and TALLY["schemathesis"]["tried"] >= 50


def test_server_stayed_healthy_and_memory_bounded(served) -> None:
    """After everything above: still alive and ready, the worker never saw a bad request, peak RSS bounded."""
    assert served.http.get("/healthz").status_code == 200
    snap = served.http.get("/readyz").json()
    assert snap["ready"] and snap["workers"][0]["restarts"] == 0, snap
    text = served.http.get("/metrics").text
    assert 'rice_requests_total{api="rest",route="/v1/refine",status="500"}' not in text
    hwm, rss = served.status("VmHWM"), served.status("VmRSS")
    mem = TALLY["_memory"]
    mem["api_rss_start_mib"] = served.rss0_kib // 1024
    mem["api_rss_end_mib"] = rss // 1024
    mem["api_peak_rss_mib"] = hwm // 1024
    summary = {k: dict(v) for k, v in sorted(TALLY.items())}
    tried = sum(v["tried"] for k, v in TALLY.items() if not k.startswith("_"))
    refused = sum(v["refused"] for k, v in TALLY.items() if not k.startswith("_"))
    summary["_total"] = {"tried": tried, "refused": refused,
                         "other": tried - refused - sum(v["accepted"] + v["answered"] for v in TALLY.values())}
    print("\nfuzz tally:", json.dumps(summary, indent=1))
    if os.environ.get("RICE_FUZZ_REPORT"):
        Path(os.environ["RICE_FUZZ_REPORT"]).write_text(json.dumps(summary, indent=2) + "\n")
    assert summary["_total"]["other"] == 0, summary
    # 4 MB payload limit, 1 Mpx image limit: a request may hold a few copies; the bombs were refused unread
    # (decoding the 4000×4000 one as RGB alone would take 64 MiB)
    assert hwm - served.rss0_kib < 64 * 1024, f"API peak RSS grew {(hwm - served.rss0_kib) / 1024:.0f} MiB"


def test_jpeg_fill_bytes_before_a_marker_are_skipped_by_the_size_reader() -> None:
    data = rio.encode_rgb(RGB, ".jpg")
    padded = b"\xff\xd8\xff\xff\xff" + data[2:]  # legal fill bytes before the first marker
    assert rio.image_size(padded) == rio.image_size(data) == (RGB.shape[1], RGB.shape[0])
