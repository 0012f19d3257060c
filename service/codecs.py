"""Request decoding and validation (shared by REST and gRPC) and response encoding.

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
import uuid
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, Optional

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError

from rice_client.images import sniff
from rice_engine import io as rio
from rice_engine.types import (Frame, InputError, Intrinsics, RefineParams, RefineResult, ScoreResult,
                               validate_labels)

from .config import Settings
from .errors import InvalidRequest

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


class TreeIn(_Strict):
    iterations: Optional[Int] = Field(None, ge=0, description="K, expansion iterations (default 3; clamped)")
    branch: Optional[Int] = Field(None, ge=1, description="B, children per leaf (default 3; clamped)")
    perturbations: Optional[Int] = Field(None, ge=1, description="operations per child (default 3; clamped)")
    threshold: Optional[Num] = Field(None, ge=0, le=1, description="SO-Net score threshold (default: the checkpoint's calibrated value, see its model card; 0.7 for a checkpoint without one)")
    ops: Optional[list[Literal["split", "merge", "delete", "add"]]] = Field(None, min_length=1)
    min_size: Optional[Int] = Field(None, ge=1, description="pixels; smaller pieces are dropped (default 250)")
    use_sgs: Optional[Bool] = Field(None, description="false: SO-Nets only ablation")
    # the acceptance rules, calibrated per checkpoint (its model card); unset: the checkpoint's value
    margin: Optional[Num] = Field(None, ge=-1, le=1, description="a child is kept only if SGS-Net scores it this much "
                                  "above its parent (default: the checkpoint's calibrated value, 0.05 shipped; "
                                  "0 = the paper's rule)")
    add_margin: Optional[Num] = Field(None, ge=-1, le=1, description="the same for children made by the Add op "
                                      "(default: the checkpoint's: 0.1 shipped with a foreground, 1.0 = no adds "
                                      "when the engine estimates the foreground; else margin)")
    merge_margin: Optional[Num] = Field(None, ge=-1, le=1, description="the same for children made by the Merge "
                                        "op (default: the checkpoint's; else margin)")
    delete_margin: Optional[Num] = Field(None, ge=-1, le=1, description="the same for children made by the "
                                         "Delete op (default: the checkpoint's; else margin)")
    min_cut_step: Optional[Num] = Field(None, ge=0, le=1, description="metres: a split is proposed only where the "
                                        "surfaces on the two sides of its cut lie this far apart (default: the "
                                        "checkpoint's, 0 = no check shipped)")
    split_pool: Optional[Int] = Field(None, ge=1, le=5, description="alternative cuts kept per mask (default 1: "
                                      "SplitNet's best cut only); more lets the tree's leaves disagree about a cut")
    foreground_gate: Optional[Num] = Field(None, ge=0, le=1, description="with a foreground in the request: initial "
                                           "masks with less than this share of their pixels in it are dropped as "
                                           "background before the search (default 0.5; 0 = off)")


class BudgetIn(_Strict):
    max_nodes: Optional[Int] = Field(None, ge=1, description="tree node budget (default 350; clamped)")
    max_edges: Optional[Int] = Field(None, ge=0, description="tree edge budget (default 1750; clamped)")
    deadline_ms: Optional[Num] = Field(None, gt=0, description="wall-clock budget; a partial result when it ends")


class OptionsIn(_Strict):
    """The JSON ``params`` part of a multipart request (the same fields as the protobuf request)."""

    request_id: Optional[str] = Field(None, description="echoed back; 1-128 of A-Z a-z 0-9 . _ : -")
    intrinsics: Optional[IntrinsicsIn] = Field(None, description="required with a depth image")
    depth_scale: Optional[Num] = Field(None, gt=0, description="metres per depth PNG unit (default 0.001)")
    tree: TreeIn = Field(default_factory=TreeIn)
    budget: BudgetIn = Field(default_factory=BudgetIn)
    seed: Optional[Int] = Field(None, ge=0, le=2**63 - 1, description="same seed, same result (default 0)")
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

class ScoreOptionsIn(_Strict):
    """The JSON ``params`` part of a ``/v1/score`` request (the same fields as ``rice.v1.ScoreRequest``)."""

    request_id: Optional[str] = Field(None, description="echoed back; 1-128 of A-Z a-z 0-9 . _ : -")
    intrinsics: Optional[IntrinsicsIn] = Field(None, description="required with a depth image")
    depth_scale: Optional[Num] = Field(None, gt=0, description="metres per depth PNG unit (default 0.001)")
    min_size: Optional[Int] = Field(None, ge=1, description="pixels; smaller masks are not scored (default 250)")
    deadline_ms: Optional[Num] = Field(None, gt=0, description="wall-clock budget (default: the server's)")


SCORE_PARAMS_EXAMPLE = {
    "intrinsics": {"fx": 1066.778, "fy": 1067.487, "cx": 312.9869, "cy": 241.3109},
    "depth_scale": 0.0001,
}

_PARAM_PATH = {"iterations": "tree.iterations", "branch": "tree.branch", "perturbations": "tree.perturbations",
               "threshold": "tree.threshold", "ops": "tree.ops", "min_size": "tree.min_size",
               "use_sgs": "tree.use_sgs", "margin": "tree.margin", "add_margin": "tree.add_margin",
               "merge_margin": "tree.merge_margin", "delete_margin": "tree.delete_margin",
               "min_cut_step": "tree.min_cut_step", "split_pool": "tree.split_pool",
               "foreground_gate": "tree.foreground_gate", "max_nodes": "budget.max_nodes", "max_edges": "budget.max_edges",
               "deadline_ms": "budget.deadline_ms", "seed": "seed"}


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
        return sniff(self.data)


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


# --------------------------------------------------------------------------- the decoded request
@dataclass
class DecodedRequest:
    request_id: str
    frame: Frame
    initial: np.ndarray  # uint16 H×W
    foreground: Optional[np.ndarray]  # bool H×W
    params: RefineParams  # clamped to server limits; deadline_ms = what was requested (or None)
    outputs: tuple[str, ...] = DEFAULT_OUTPUTS
    float_encoding: str = "png"
    notes: list[str] = field(default_factory=list)

    def payload(self) -> dict[str, Any]:
        return {"frame": self.frame, "initial": self.initial, "foreground": self.foreground, "params": self.params}


@dataclass
class DecodedScoreRequest:
    request_id: str
    frame: Frame
    labels: np.ndarray  # uint16 H×W
    foreground: Optional[np.ndarray]  # bool H×W
    min_size: Optional[int]
    deadline_ms: Optional[float]
    notes: list[str] = field(default_factory=list)

    def payload(self) -> dict[str, Any]:
        return {"kind": "score", "frame": self.frame, "labels": self.labels, "foreground": self.foreground,
                "min_size": self.min_size}


def new_request_id(given: Optional[str] = None, name: str = "request_id") -> str:
    if not given:
        return uuid.uuid4().hex
    if not _RID_RE.match(given):
        raise InvalidRequest(name, "expected 1-128 characters of A-Z a-z 0-9 . _ : -")
    return given


def decode_request(blobs: dict[str, Blob], options: OptionsIn, settings: Settings, *, prefix: str = "params.",
                   request_id: Optional[str] = None) -> DecodedRequest:
    """Validate and decode a request; raises :class:`InvalidRequest` naming the field. CPU-bound: run in a thread."""
    try:
        return _decode(blobs, options, settings, prefix, request_id)
    except InputError as e:
        field = e.field
        if field.startswith("params."):
            field = prefix + _PARAM_PATH.get(field[len("params."):], field[len("params."):])
        raise InvalidRequest(field, e.message) from None


def decode_score_request(blobs: dict[str, Blob], options: ScoreOptionsIn, settings: Settings, *,
                         prefix: str = "params.", request_id: Optional[str] = None) -> DecodedScoreRequest:
    """Validate and decode a score request (``labels`` instead of ``initial``); raises :class:`InvalidRequest`."""
    try:
        rid = new_request_id(request_id or options.request_id,
                             "request_id" if request_id else prefix + "request_id")
        frame, labels, fg = _decode_frame(blobs, options, settings, "labels")
        if options.min_size is not None:
            RefineParams(min_size=options.min_size)  # the engine's own range check
        return DecodedScoreRequest(request_id=rid, frame=frame, labels=labels, foreground=fg,
                                   min_size=options.min_size, deadline_ms=options.deadline_ms)
    except InputError as e:
        field = e.field
        if field.startswith("params."):
            field = prefix + field[len("params."):]
        raise InvalidRequest(field, e.message) from None


def _decode(blobs: dict[str, Blob], opt: OptionsIn, s: Settings, prefix: str, request_id: Optional[str]
            ) -> DecodedRequest:
    rid = new_request_id(request_id or opt.request_id, "request_id" if request_id else prefix + "request_id")
    frame, initial, fg = _decode_frame(blobs, opt, s, "initial")
    params, notes = _params(opt, s)
    outputs = tuple(dict.fromkeys(opt.outputs)) if opt.outputs else DEFAULT_OUTPUTS
    return DecodedRequest(request_id=rid, frame=frame, initial=initial, foreground=fg, params=params,
                          outputs=outputs, float_encoding=opt.float_encoding, notes=notes)


def _decode_frame(blobs: dict[str, Blob], opt: Any, s: Settings, labels_name: str
                  ) -> tuple[Frame, np.ndarray, Optional[np.ndarray]]:
    """(frame, labels uint16 H×W, foreground bool H×W or None) from the image blobs; ``labels_name``
    is the labels part (``initial`` for refine, ``labels`` for score)."""
    for name in ("rgb", labels_name):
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
    labels = _decode_labels(blobs[labels_name], labels_name, hw, s.max_image_pixels)
    n_obj = int(np.count_nonzero(np.bincount(labels.ravel())[1:]))
    if n_obj > s.max_objects:
        raise InvalidRequest(labels_name, f"{n_obj} objects exceed the server limit max_objects={s.max_objects}",
                             http_status=422)
    fg = None
    if "foreground" in blobs:
        fg = _decode_labels(blobs["foreground"], "foreground", hw, s.max_image_pixels) > 0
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


def _plain(x: Any) -> Any:
    """numpy scalars (and containers of them) → Python numbers, for JSON and protobuf."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def summary(result: RefineResult, req: DecodedRequest, extra_timings: dict[str, float]) -> dict[str, Any]:
    """The non-array part of a response, JSON-ready."""
    s = _plain(result.summary())
    engine = {k: float(v) for k, v in result.timings.items()}
    # the engine's own total survives as "engine"; "total" is the service's end-to-end time
    s["timings"] = {**engine, "engine": engine.get("total", 0.0), **extra_timings}
    s["notes"] = list(req.notes) + list(result.notes)
    s["request_id"] = req.request_id
    s["height"], s["width"] = int(result.labels.shape[0]), int(result.labels.shape[1])
    return s


def score_summary(result: ScoreResult, req: DecodedScoreRequest, extra_timings: dict[str, float]) -> dict[str, Any]:
    """The non-array part of a score response, JSON-ready."""
    s = _plain(result.summary())
    engine = {k: float(v) for k, v in result.timings.items()}
    s["timings"] = {**engine, "engine": engine.get("total", 0.0), **extra_timings}
    s["notes"] = list(req.notes) + list(result.notes)
    s["request_id"] = req.request_id
    s["height"], s["width"] = req.frame.height, req.frame.width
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
