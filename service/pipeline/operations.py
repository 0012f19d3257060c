"""The operations (refine, score) as both front ends see them: each one's options (the request schema,
derived from ``RefineParams``), its typed request, the one decoder and validator of every request, and
the typed result's images and JSON reply. The ``Operation`` rows ``REFINE`` and ``SCORE`` hold what sets
one apart, as data. (The protobuf side of the same requests and results is ``proto``.)

Everything here runs before a request is queued, so a client error never
reaches a worker: sizes are checked from headers before decoding (a tiny PNG
claiming 100000×100000 pixels is refused unread), shapes and dtypes are
checked against the RGB image, label images with too many objects are
refused, and every error is an :class:`InvalidRequest` naming the field.

Input images arrive as :class:`Blob` s: PNG/JPEG bytes, ``.npy`` bytes
(REST multipart), or RAW little-endian bytes with a dtype and shape (protobuf).
"""

from __future__ import annotations

import base64
import io as _io
import math
import re
import time
import uuid
from dataclasses import dataclass, field
from typing import Annotated, Any, Callable, Literal, Optional, Union

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, create_model

from rice_engine import image_io as rio
from rice_engine.types import (ALL_OPS, Frame, InputError, Intrinsics, ParamSpec, RefineParams, RefineResult,
                               ScoreResult, param_spec, param_specs, validate_labels)

from ..config import Settings
from ..errors import InvalidRequest
from ..runtime.jobs import RefineJob, ScoreJob

OUTPUT_NAMES = ("labels", "uncertainty", "contour_mean")
DEFAULT_OUTPUTS = ("labels", "uncertainty")
IMAGE_FIELDS = ("rgb", "depth", "xyz", "initial", "foreground")
SCORE_IMAGE_FIELDS = ("rgb", "depth", "xyz", "labels", "foreground")
_RID_RE = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
_DTYPES = {"uint8": np.uint8, "uint16": np.uint16, "float32": np.float32}


# --------------------------------------------------------------------------- options (JSON `params` / proto fields)
def _number(v: Any) -> Any:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"expected a number, got {v!r}")
    if not math.isfinite(v):
        raise ValueError(f"expected a finite number, got {v!r}")
    return v


def _integer(v: Any) -> Any:
    if isinstance(v, bool) or not isinstance(v, int):
        if isinstance(v, float) and v.is_integer():
            return int(v)
        raise ValueError(f"expected an integer, got {v!r}")
    return v


def _boolean(v: Any) -> Any:
    if not isinstance(v, bool):
        raise ValueError(f"expected true or false, got {v!r}")
    return v


Num = Annotated[float, BeforeValidator(_number)]
Int = Annotated[int, BeforeValidator(_integer)]
Bool = Annotated[bool, BeforeValidator(_boolean)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class IntrinsicsIn(_Strict):
    fx: Num = Field(description="focal length x (pixels)", examples=[1066.778])
    fy: Num = Field(description="focal length y (pixels)", examples=[1067.487])
    cx: Num = Field(description="principal point x (pixels)", examples=[312.9869])
    cy: Num = Field(description="principal point y (pixels)", examples=[241.3109])


# TreeIn and BudgetIn are derived from RefineParams's schema (rice_engine.types.param_specs): a field declared
# there with wire="tree" / "budget" is a field here, with the same range, doc and default text
_KIND = {"int": Int, "float": Num, "bool": Bool, "ops": list[Literal[ALL_OPS]]}


def _param_field(spec: ParamSpec) -> tuple[Any, Any]:
    """(annotation, Field) of one RefineParams field in the REST model: optional (unset = the engine's default)."""
    kw: dict[str, Any] = {}
    if spec.lo is not None:
        kw["gt" if spec.lo_open else "ge"] = spec.lo
    if spec.hi is not None:
        kw["le"] = spec.hi
    if spec.kind == "ops":
        kw["min_length"] = 1
    return Optional[_KIND[spec.kind]], Field(None, description=spec.describe(), **kw)


def _params_model(name: str, wire: str, doc: str) -> type[_Strict]:
    fields = {s.name: _param_field(s) for s in param_specs() if s.wire == wire}
    return create_model(name, __base__=_Strict, __doc__=doc, __module__=__name__, **fields)


TreeIn = _params_model("TreeIn", "tree", "The sample tree's parameters and acceptance rules (``RefineParams``).")
BudgetIn = _params_model("BudgetIn", "budget", "The compute budget (``RefineParams``).")


class _FrameOptionsIn(_Strict):
    """The fields every operation's ``params`` share: the request id and how to read the frame."""

    request_id: Optional[str] = Field(None, description="echoed back; 1-128 of A-Z a-z 0-9 . _ : -")
    intrinsics: Optional[IntrinsicsIn] = Field(None, description="required with a depth image")
    depth_scale: Optional[Num] = Field(None, gt=0, description="metres per depth PNG unit (default 0.001)")


class OptionsIn(_FrameOptionsIn):
    """The JSON ``params`` part of a multipart request (the same fields as the protobuf request)."""

    tree: TreeIn = Field(default_factory=TreeIn)
    budget: BudgetIn = Field(default_factory=BudgetIn)
    seed: Optional[Int] = _param_field(param_spec("seed"))[1]
    outputs: Optional[list[Literal["labels", "uncertainty", "contour_mean"]]] = Field(
        None, description="arrays to return (default labels, uncertainty)")
    float_encoding: Literal["png", "raw"] = Field("png", description="uncertainty/contour_mean as PNG uint8 ×255 "
                                                                     "or raw float32")


PARAMS_EXAMPLE = {
    "intrinsics": {"fx": 1066.778, "fy": 1067.487, "cx": 312.9869, "cy": 241.3109},
    "depth_scale": 0.0001,
    "tree": {"iterations": 3, "branch": 3},
    "budget": {"max_nodes": 350, "max_edges": 1750, "deadline_ms": 10000},
    "seed": 0,
    "outputs": ["labels", "uncertainty"],
}

class ScoreOptionsIn(_FrameOptionsIn):
    """The JSON ``params`` part of a ``/v1/score`` request (the same fields as ``rice.v1.ScoreRequest``)."""

    min_size: Optional[Int] = Field(None, ge=1, description="pixels; smaller masks are not scored (default 250)")
    deadline_ms: Optional[Num] = Field(None, gt=0, description="wall-clock budget (default: the server's)")


SCORE_PARAMS_EXAMPLE = {
    "intrinsics": {"fx": 1066.778, "fy": 1067.487, "cx": 312.9869, "cy": 241.3109},
    "depth_scale": 0.0001,
}

def parse_options(d: Any, prefix: str = "params.", model: type[_Strict] = OptionsIn) -> Any:
    """``d`` validated as ``model`` (OptionsIn for refine, ScoreOptionsIn for score)."""
    if not isinstance(d, dict):
        raise InvalidRequest(prefix.rstrip(".") or "params", f"expected a JSON object, got {type(d).__name__}")
    try:
        return model.model_validate(d)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown field"
        raise InvalidRequest(prefix + loc if loc else prefix.rstrip("."), msg) from None


# --------------------------------------------------------------------------- blobs
@dataclass
class Blob:
    """One image/array as received: encoded bytes, or raw bytes with dtype and shape."""

    data: bytes
    encoding: Optional[str] = None  # png | jpeg | npy | raw | None (sniff)
    dtype: Optional[str] = None  # raw only
    shape: Optional[tuple[int, ...]] = None  # raw only

    def kind(self) -> str:
        if self.encoding and self.encoding != "raw":
            return self.encoding
        if self.encoding == "raw":
            return "raw"
        return rio.sniff(self.data)


def _npy_header(data: bytes, name: str) -> tuple[tuple[int, ...], np.dtype, int]:
    f = _io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(f)  # the header only, never the data; no pickle
    except Exception as e:  # noqa: BLE001 - any parse failure is the client's
        raise InvalidRequest(name, f"not a valid .npy array: {e}") from None
    if dtype.hasobject:
        raise InvalidRequest(name, "object arrays are not accepted")
    if fortran:
        raise InvalidRequest(name, "Fortran-order .npy arrays are not accepted; save C-order")
    return tuple(int(x) for x in shape), dtype, f.tell()


def _dims(blob: Blob, name: str) -> Optional[tuple[int, int]]:
    """(height, width) from the header, before decoding; None if the header does not say."""
    k = blob.kind()
    if k in ("png", "jpeg"):
        wh = rio.image_size(bytes(blob.data))
        if wh is None:  # the decoder might still read it, but then its size would go unchecked
            raise InvalidRequest(name, f"cannot read the image size from the {k.upper()} header")
        return wh[1], wh[0]
    if k == "npy":
        shape, _, _ = _npy_header(bytes(blob.data[:1 << 16]), name)
        return (shape[0], shape[1]) if len(shape) >= 2 else None
    if k == "raw" and blob.shape and len(blob.shape) >= 2:
        return int(blob.shape[0]), int(blob.shape[1])
    return None


def _raw_array(blob: Blob, name: str, max_pixels: int) -> np.ndarray:
    """RAW or .npy bytes → ndarray (no pickle, size checked against the data length)."""
    if blob.kind() == "npy":
        shape, dtype, offset = _npy_header(blob.data, name)
        if dtype.newbyteorder("=") not in [np.dtype(t) for t in _DTYPES.values()] + [np.dtype(bool)]:
            raise InvalidRequest(name, f"unsupported dtype {dtype}; use uint8, uint16, float32 or bool")
        body = memoryview(blob.data)[offset:]
    else:
        if not blob.dtype or blob.dtype not in _DTYPES:
            raise InvalidRequest(f"{name}.dtype", f"RAW data needs dtype uint8, uint16 or float32, got {blob.dtype!r}")
        dtype = np.dtype(_DTYPES[blob.dtype]).newbyteorder("<")
        shape = tuple(int(x) for x in (blob.shape or ()))
        body = memoryview(blob.data)
    if len(shape) not in (2, 3) or any(s <= 0 for s in shape):
        raise InvalidRequest(f"{name}.shape", f"expected [H, W] or [H, W, C] with positive sizes, got {list(shape)}")
    if shape[0] * shape[1] > max_pixels:
        raise InvalidRequest(name, f"{shape[1]}×{shape[0]} = {shape[0] * shape[1]} pixels exceeds the server limit "
                                   f"max_image_pixels={max_pixels}", http_status=413)
    need = math.prod(shape) * dtype.itemsize  # exact: np.prod wraps around int64 (8×8×2**58 "needs" 0 bytes)
    if len(body) != need:
        raise InvalidRequest(name, f"shape {list(shape)} of {dtype.name} needs {need} bytes, got {len(body)}")
    return np.frombuffer(body, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="), copy=True)


# --------------------------------------------------------------------------- the typed requests
@dataclass
class DecodedRequest:
    """A decoded, validated refine request."""

    request_id: str
    frame: Frame
    initial: Optional[np.ndarray]  # uint16 H×W; None: the worker's classical segmenter makes one
    foreground: Optional[np.ndarray]  # bool H×W
    params: RefineParams  # clamped to server limits; deadline_ms = what was requested (or None)
    outputs: tuple[str, ...] = DEFAULT_OUTPUTS
    float_encoding: str = "png"
    notes: list[str] = field(default_factory=list)

    @property
    def deadline_ms(self) -> Optional[float]:
        return self.params.deadline_ms

    def job(self) -> RefineJob:
        return RefineJob(frame=self.frame, initial=self.initial, foreground=self.foreground, params=self.params,
                         request_id=self.request_id)

    def arrays(self, result: RefineResult) -> dict[str, Encoded]:
        """The reply's images: the requested outputs. CPU-bound."""
        return encode_outputs(result, self.outputs, self.float_encoding)


@dataclass
class DecodedScoreRequest:
    """A decoded, validated score request."""

    request_id: str
    frame: Frame
    labels: np.ndarray  # uint16 H×W
    foreground: Optional[np.ndarray]  # bool H×W
    min_size: Optional[int]
    deadline_ms: Optional[float]
    notes: list[str] = field(default_factory=list)

    def job(self) -> ScoreJob:
        return ScoreJob(frame=self.frame, labels=self.labels, foreground=self.foreground, min_size=self.min_size,
                        request_id=self.request_id)

    def arrays(self, result: ScoreResult) -> dict[str, Encoded]:
        """The reply's images: ``missed_labels``. CPU-bound."""
        return {"missed_labels": encode_missed(result, self)}


Decoded = Union[DecodedRequest, DecodedScoreRequest]


# --------------------------------------------------------------------------- the operations
@dataclass(frozen=True)
class Operation:
    """What sets one operation apart, as data; decoding, the pool, the worker and the replies are shared.

    ``build(rid, frame, labels, foreground, options, settings)`` makes the typed request from the parts
    every operation decodes alike; ``param_path`` maps an engine field (``params.X``) to its request path.
    """

    name: str  # refine | score
    labels_field: str  # the image part with the labels: initial | labels
    labels_required: bool  # score: yes; refine: no (the server segments the frame itself)
    image_fields: tuple[str, ...]
    options_model: type
    deadline_field: str  # the request field of the deadline (for the clamping note)
    replies: tuple[str, ...]  # REST response types (json | protobuf | png)
    build: Callable[..., Any]
    param_path: dict[str, str]


def _refine_request(rid: str, frame: Frame, labels: np.ndarray, fg: Optional[np.ndarray], opt: OptionsIn,
                    s: Settings) -> DecodedRequest:
    params, notes = _params(opt, s)
    outputs = tuple(dict.fromkeys(opt.outputs)) if opt.outputs else DEFAULT_OUTPUTS
    return DecodedRequest(request_id=rid, frame=frame, initial=labels, foreground=fg, params=params,
                          outputs=outputs, float_encoding=opt.float_encoding, notes=notes)


def _score_request(rid: str, frame: Frame, labels: np.ndarray, fg: Optional[np.ndarray], opt: ScoreOptionsIn,
                   s: Settings) -> DecodedScoreRequest:
    if opt.min_size is not None:
        RefineParams(min_size=opt.min_size)  # the engine's own range check
    return DecodedScoreRequest(request_id=rid, frame=frame, labels=labels, foreground=fg, min_size=opt.min_size,
                               deadline_ms=opt.deadline_ms)


# RefineParams field → its path in a request (tree.margin, budget.max_nodes, seed): the engine names params.margin
_PARAM_PATH = {s.name: s.name if s.wire == "top" else f"{s.wire}.{s.name}" for s in param_specs() if s.wire}

REFINE = Operation("refine", "initial", False, IMAGE_FIELDS, OptionsIn, "budget.deadline_ms",
                   ("json", "protobuf", "png"),
                   _refine_request, _PARAM_PATH)
SCORE = Operation("score", "labels", True, SCORE_IMAGE_FIELDS, ScoreOptionsIn, "deadline_ms",
                  ("json", "protobuf"),
                  _score_request, {})


def operation_of(x: Any) -> Operation:
    """The operation of validated options or of a typed request."""
    if isinstance(x, (DecodedScoreRequest, ScoreOptionsIn)):
        return SCORE
    if isinstance(x, (DecodedRequest, OptionsIn)):
        return REFINE
    raise TypeError(f"not an operation's options or request: {type(x).__name__}")


def new_request_id(given: Optional[str] = None, name: str = "request_id") -> str:
    if not given:
        return uuid.uuid4().hex
    if not _RID_RE.match(given):
        raise InvalidRequest(name, "expected 1-128 characters of A-Z a-z 0-9 . _ : -")
    return given


def decode_request(blobs: dict[str, Blob], options: Any, settings: Settings, *, prefix: str = "params.",
                   request_id: Optional[str] = None) -> Decoded:
    """Validate and decode a request of the operation ``options`` belong to (``OptionsIn`` → refine,
    ``ScoreOptionsIn`` → score); raises :class:`InvalidRequest` naming the field. CPU-bound: run in a thread."""
    op = operation_of(options)
    try:
        rid = new_request_id(request_id or options.request_id, "request_id" if request_id else prefix + "request_id")
        frame, labels, fg = _decode_frame(blobs, options, settings, op.labels_field, op.labels_required)
        return op.build(rid, frame, labels, fg, options, settings)
    except InputError as e:
        field = e.field
        if field.startswith("params."):
            name = field[len("params."):]
            field = prefix + op.param_path.get(name, name)
        raise InvalidRequest(field, e.message) from None


def _decode_frame(blobs: dict[str, Blob], opt: Any, s: Settings, labels_name: str, labels_required: bool = True
                  ) -> tuple[Frame, Optional[np.ndarray], Optional[np.ndarray]]:
    """(frame, labels uint16 H×W, foreground bool H×W or None) from the image blobs; ``labels_name``
    is the labels part (``initial`` for refine, ``labels`` for score); labels None when they are not
    required and not sent (a part without bytes is refused either way)."""
    required = ("rgb", labels_name) if labels_required or labels_name in blobs else ("rgb",)
    for name in required:
        if name not in blobs or not len(blobs[name].data):
            raise InvalidRequest(name, "required")
    if "depth" not in blobs and "xyz" not in blobs:
        raise InvalidRequest("depth", "a frame needs depth (with intrinsics) or xyz")
    # sizes from headers first: refuse bombs and mismatches unread
    dims = _dims(blobs["rgb"], "rgb")
    if dims is not None:
        _check_pixels("rgb", dims, s.max_image_pixels)
    for name in ("depth", "xyz", labels_name, "foreground"):
        if name in blobs:
            d = _dims(blobs[name], name)
            if d is not None:
                _check_pixels(name, d, s.max_image_pixels)
                if dims is not None and d != dims:
                    raise InvalidRequest(name, f"size {d[1]}×{d[0]} does not match rgb {dims[1]}×{dims[0]}")
    rgb = _decode_rgb(blobs["rgb"], s.max_image_pixels)
    hw = rgb.shape[:2]
    scale = opt.depth_scale if opt.depth_scale is not None else rio.DEFAULT_DEPTH_SCALE
    depth = _decode_depth(blobs["depth"], scale, s.max_image_pixels) if "depth" in blobs else None
    xyz = _decode_xyz(blobs["xyz"], s.max_image_pixels) if "xyz" in blobs else None
    intr = Intrinsics(**opt.intrinsics.model_dump()) if opt.intrinsics is not None else None
    frame = Frame(rgb=rgb, depth=depth, xyz=xyz, intrinsics=intr)
    fg = None
    if "foreground" in blobs:
        fg = _decode_labels(blobs["foreground"], "foreground", hw, s.max_image_pixels) > 0
    if labels_name not in blobs:
        return frame, None, fg
    labels = _decode_labels(blobs[labels_name], labels_name, hw, s.max_image_pixels)
    n_obj = int(np.count_nonzero(np.bincount(labels.ravel())[1:]))
    if n_obj > s.max_objects:
        raise InvalidRequest(labels_name, f"{n_obj} objects exceed the server limit max_objects={s.max_objects}",
                             http_status=422)
    return frame, labels, fg


def _check_pixels(name: str, hw: tuple[int, int], limit: int) -> None:
    h, w = hw
    if h * w > limit:
        raise InvalidRequest(name, f"{w}×{h} = {w * h} pixels exceeds the server limit max_image_pixels={limit}",
                             http_status=413)


def _decode_rgb(blob: Blob, max_pixels: int) -> np.ndarray:
    k = blob.kind()
    if k in ("png", "jpeg"):
        return rio.decode_rgb(bytes(blob.data), "rgb")
    if k in ("raw", "npy"):
        a = _raw_array(blob, "rgb", max_pixels)
        if a.dtype != np.uint8:
            raise InvalidRequest("rgb", f"expected uint8, got {a.dtype}")
        return a
    raise InvalidRequest("rgb", "not a PNG, JPEG or .npy image")


def _decode_depth(blob: Blob, scale: float, max_pixels: int) -> np.ndarray:
    k = blob.kind()
    if k == "png":
        return rio.decode_depth(bytes(blob.data), scale, "depth")
    if k in ("raw", "npy"):
        a = _raw_array(blob, "depth", max_pixels)
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[..., 0]
        if a.dtype == np.uint16:
            return rio.depth_from_png_array(a, scale, "depth")
        if a.dtype != np.float32:
            raise InvalidRequest("depth", f"expected float32 metres or uint16 units, got {a.dtype}")
        bad = np.isinf(a) | (a < 0)
        if bad.any():
            raise InvalidRequest("depth", f"{int(bad.sum())} pixels are infinite or negative "
                                          "(use 0 or NaN for invalid depth)")
        return a
    if k == "jpeg":
        raise InvalidRequest("depth", "JPEG is lossy and 8-bit; send depth as a uint16 PNG or float32")
    raise InvalidRequest("depth", "not a PNG or .npy image")


def _decode_xyz(blob: Blob, max_pixels: int) -> np.ndarray:
    if blob.kind() not in ("raw", "npy"):
        raise InvalidRequest("xyz", "expected RAW or .npy float32 H×W×3 metres")
    a = _raw_array(blob, "xyz", max_pixels)
    if a.dtype != np.float32:
        raise InvalidRequest("xyz", f"expected float32, got {a.dtype}")
    if np.isinf(a).any():
        raise InvalidRequest("xyz", "contains infinite values (use NaN or 0 for invalid points)")
    return a


def _decode_labels(blob: Blob, name: str, hw: tuple[int, int], max_pixels: int) -> np.ndarray:
    k = blob.kind()
    if k == "png":
        a = rio.decode_labels(bytes(blob.data), name)
    elif k in ("raw", "npy"):
        a = _raw_array(blob, name, max_pixels)
        if a.dtype == np.float32:
            raise InvalidRequest(name, "expected integer labels (uint8 or uint16), got float32")
        if a.dtype == bool:
            a = a.astype(np.uint8)
    elif k == "jpeg":
        raise InvalidRequest(name, "JPEG is lossy; send labels as PNG")
    else:
        raise InvalidRequest(name, "not a PNG or .npy image")
    return validate_labels(a, hw, name)


def _params(opt: OptionsIn, s: Settings) -> tuple[RefineParams, list[str]]:
    kw: dict[str, Any] = {}
    for k, v in opt.tree.model_dump(exclude_none=True).items():
        kw[k] = tuple(v) if k == "ops" else v
    for k, v in opt.budget.model_dump(exclude_none=True).items():
        kw[k] = v
    if opt.seed is not None:
        kw["seed"] = opt.seed
    params = RefineParams(**kw)
    params, notes = params.clamped(max_nodes=s.max_nodes, max_edges=s.max_edges, max_deadline_ms=None,
                                   max_iterations=s.max_iterations, max_branch=s.max_branch,
                                   max_perturbations=s.max_perturbations)
    for name, path in _PARAM_PATH.items():
        notes = [n.replace(f"params.{name} ", f"{path} ") for n in notes]
    return params, notes


# --------------------------------------------------------------------------- responses
@dataclass
class Encoded:
    data: bytes
    encoding: str  # png | raw
    dtype: Optional[str] = None
    shape: Optional[list[int]] = None

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"encoding": self.encoding, "data": base64.b64encode(self.data).decode("ascii")}
        if self.encoding == "raw":
            d["dtype"], d["shape"] = self.dtype, self.shape
        return d


def encode_outputs(result: RefineResult, outputs: tuple[str, ...], float_encoding: str) -> dict[str, Encoded]:
    """The requested arrays as PNG (labels uint16; float maps uint8 ×255) or raw float32. CPU-bound."""
    out: dict[str, Encoded] = {}
    for name in outputs:
        arr = getattr(result, name)
        if name == "labels":
            out[name] = Encoded(rio.encode_labels(arr), "png")
        elif float_encoding == "raw":
            a = np.ascontiguousarray(arr, dtype="<f4")
            out[name] = Encoded(a.tobytes(), "raw", "float32", list(a.shape))
        else:
            out[name] = Encoded(rio.encode_uncertainty(arr), "png")
    return out


def plain(x: Any) -> Any:
    """numpy scalars (and containers of them) → Python numbers, for JSON and protobuf."""
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


# The stages of a request in the server, in the order it passes them (seconds); they add up to the reply's
# ``total`` (``front_end`` is what is left: the event loop, the hops to and from threads, admission).
# ``engine`` = ``search`` + ``post_search`` (the doubts, the uncertainty map and the confidences: work of
# the method); ``worker_other`` is the worker's own time around the engine. The clients add
# ``client_encode``, ``wire`` and ``client_decode``, which with ``total`` make the round trip.
SERVER_STAGES = ("read", "decode", "queue_wait", "transfer_to_worker", "search", "post_search", "worker_other",
                 "transfer_back", "encode", "front_end")
POST_SEARCH = ("doubts", "uncertainty")  # the engine's stages after its search


def timings(result: Union[RefineResult, ScoreResult], extra_timings: dict[str, float]) -> dict[str, float]:
    """The reply's timings: the engine's stages (its own total survives as ``engine``), the service's
    (``total`` is the service's end-to-end time) and :data:`SERVER_STAGES`."""
    engine = {k: float(v) for k, v in result.timings.items()}
    out = {**engine, "engine": engine.get("total", 0.0), **extra_timings}
    post = sum(engine.get(k, 0.0) for k in POST_SEARCH)
    out["search"], out["post_search"] = max(0.0, out["engine"] - post), post
    if "worker" in out:
        out["worker_other"] = max(0.0, out["worker"] - out["engine"])
    if "total" in out:
        out["front_end"] = max(0.0, out["total"] - sum(out.get(k, 0.0) for k in SERVER_STAGES if k != "front_end"))
    return out


def encode_arrays(result: Union[RefineResult, ScoreResult], req: Decoded, extra_timings: dict[str, float],
                  started: Optional[float] = None) -> dict[str, Encoded]:
    """The reply's images (``req.arrays``), timed into ``extra_timings["encode"]``; with ``started`` (the
    request's arrival, ``time.perf_counter()``) ``total`` is set when they are done. CPU-bound."""
    t = time.perf_counter()
    arrays = req.arrays(result)
    now = time.perf_counter()
    extra_timings["encode"] = now - t
    if started is not None:
        extra_timings["total"] = now - started
    return arrays


def summary(result: Union[RefineResult, ScoreResult], req: Decoded, extra_timings: dict[str, float]) -> dict[str, Any]:
    """The non-array part of a response (refine or score), JSON-ready."""
    s = plain(result.summary())
    s["timings"] = timings(result, extra_timings)
    s["notes"] = list(req.notes) + list(result.notes)
    s["request_id"] = req.request_id
    s["height"], s["width"] = req.frame.height, req.frame.width
    return s


def reply_json(result: Union[RefineResult, ScoreResult], req: Decoded, extra_timings: dict[str, float],
               started: Optional[float] = None) -> dict[str, Any]:
    """A whole JSON response: :func:`summary` and the request's images (base64). CPU-bound.
    ``started``: see :func:`encode_arrays`."""
    arrays = encode_arrays(result, req, extra_timings, started)
    s = summary(result, req, extra_timings)
    s.update({k: v.to_json() for k, v in arrays.items()})
    return s


def encode_missed(result: ScoreResult, req: DecodedScoreRequest) -> Encoded:
    """``missed_labels`` as a uint16 PNG (all 0 when the engine found none). CPU-bound."""
    missed = result.missed_labels
    if missed is None:
        missed = np.zeros((req.frame.height, req.frame.width), np.uint16)
    return Encoded(rio.encode_labels(missed), "png")


def decode_output(d: dict[str, Any]) -> np.ndarray:
    """A JSON output image (``{"encoding", "data", ...}``) → ndarray (labels uint16, float maps float32 [0,1])."""
    raw = base64.b64decode(d["data"])
    if d["encoding"] == "raw":
        return np.frombuffer(raw, dtype="<f4").reshape(d["shape"]).astype(np.float32)
    img = rio.decode_labels(raw, "output")
    return img


def float_map(png_or_raw: np.ndarray) -> np.ndarray:
    """A decoded uint8 ×255 map back to float32 [0, 1] (raw float maps pass through)."""
    if png_or_raw.dtype == np.float32:
        return png_or_raw
    return png_or_raw.astype(np.float32) / 255.0
