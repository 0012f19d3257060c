"""Reading and writing images, depth, labels and intrinsics (files or bytes).

``rice_engine.image_io``; ``from rice_engine import io`` still gives this module (the old name,
kept as an attribute of the package only: no module is named like the standard library's ``io``).

OpenCV is the codec (PNG/JPEG, 8- and 16-bit); every function returns arrays in
the project's conventions (see ``rice_engine.types``) and raises
``InputError`` naming the field when the data cannot be what it claims to be.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Optional, Union

import cv2
import numpy as np

from .types import InputError, Intrinsics

PathLike = Union[str, Path]
DEFAULT_DEPTH_SCALE = 0.001  # metres per PNG unit (millimetres)


# --------------------------------------------------------------------------- headers
def sniff(data: Union[bytes, bytearray, memoryview]) -> str:
    """png | jpeg | npy | unknown, from the first bytes."""
    head = bytes(data[:8])
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if head.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    return "unknown"


def image_size(data: bytes) -> Optional[tuple[int, int]]:
    """(width, height) read from a PNG or JPEG header without decoding; None if unknown.

    Lets a server refuse a decompression bomb before allocating its pixels.
    """
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data[:2] == b"\xff\xd8":
        i = 2
        n = len(data)
        while i + 9 < n:
            if data[i] != 0xFF:
                i += 1
                continue
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte before a marker
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            seg_len = struct.unpack(">H", data[i + 2:i + 4])[0]
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return int(w), int(h)
            i += 2 + seg_len
    return None


def _decode(data: bytes, field: str, flags: int) -> np.ndarray:
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) == 0:
        raise InputError(field, "empty image data")
    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, flags)
    if img is None:
        raise InputError(field, "not a decodable PNG or JPEG image")
    return img


def _read_bytes(path: PathLike, field: str) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise InputError(field, f"no such file: {p}")
    return p.read_bytes()


# --------------------------------------------------------------------------- RGB
def decode_rgb(data: bytes, field: str = "rgb") -> np.ndarray:
    """PNG/JPEG bytes → uint8 H×W×3 RGB (grey is replicated, alpha dropped, 16-bit scaled)."""
    img = _decode(data, field, cv2.IMREAD_UNCHANGED)
    if img.dtype == np.uint16:
        img = (img // 257).astype(np.uint8)
    if img.dtype != np.uint8:
        raise InputError(field, f"unsupported pixel type {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise InputError(field, f"unsupported channel count {img.shape[2]}")
    return np.ascontiguousarray(img)


def read_rgb(path: PathLike) -> np.ndarray:
    return decode_rgb(_read_bytes(path, "rgb"), "rgb")


def encode_rgb(rgb: np.ndarray, fmt: str = ".png", quality: int = 95) -> bytes:
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(fmt, bgr, params)
    if not ok:
        raise ValueError("could not encode image")
    return buf.tobytes()


def write_rgb(path: PathLike, rgb: np.ndarray) -> None:
    p = Path(path)
    p.write_bytes(encode_rgb(rgb, p.suffix.lower() or ".png"))


# --------------------------------------------------------------------------- depth
def depth_from_png_array(raw: np.ndarray, depth_scale: float = DEFAULT_DEPTH_SCALE, field: str = "depth") -> np.ndarray:
    if raw.ndim == 3:
        raise InputError(field, f"expected a single-channel depth PNG, got {raw.shape[2]} channels")
    if raw.dtype not in (np.uint16, np.uint8):
        raise InputError(field, f"expected a uint16 depth PNG, got {raw.dtype}")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError("depth_scale", f"must be a positive number of metres per unit, got {depth_scale}")
    return raw.astype(np.float32) * np.float32(depth_scale)


def decode_depth(data: bytes, depth_scale: float = DEFAULT_DEPTH_SCALE, field: str = "depth") -> np.ndarray:
    """uint16 PNG bytes (units of ``depth_scale`` metres) → float32 metres H×W; 0 stays invalid."""
    return depth_from_png_array(_decode(data, field, cv2.IMREAD_UNCHANGED), depth_scale, field)


def read_depth(path: PathLike, depth_scale: float = DEFAULT_DEPTH_SCALE) -> np.ndarray:
    """Depth from a uint16 PNG (× ``depth_scale``) or a float32 ``.npy`` in metres."""
    p = Path(path)
    if p.suffix.lower() == ".npy":
        if not p.is_file():
            raise InputError("depth", f"no such file: {p}")
        try:
            arr = np.load(p, allow_pickle=False)
        except ValueError as e:
            raise InputError("depth", f"not a plain numpy array file: {e}") from None
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.floating):
            raise InputError("depth", f"expected a float H×W array in metres, got {arr.shape} {arr.dtype}")
        return arr.astype(np.float32)
    return decode_depth(_read_bytes(p, "depth"), depth_scale)


def encode_depth(depth: np.ndarray, depth_scale: float = DEFAULT_DEPTH_SCALE) -> bytes:
    """float32 metres → uint16 PNG bytes; invalid (≤0, NaN, inf, over range) → 0."""
    d = np.asarray(depth, dtype=np.float64) / depth_scale
    ok = np.isfinite(d) & (d > 0) & (d < 65535.5)
    out = np.zeros(d.shape, dtype=np.uint16)
    out[ok] = np.round(d[ok]).astype(np.uint16)
    return encode_png(out)


def write_depth(path: PathLike, depth: np.ndarray, depth_scale: float = DEFAULT_DEPTH_SCALE) -> None:
    p = Path(path)
    if p.suffix.lower() == ".npy":
        np.save(p, np.asarray(depth, dtype=np.float32), allow_pickle=False)
    else:
        p.write_bytes(encode_depth(depth, depth_scale))


# --------------------------------------------------------------------------- labels
def decode_labels(data: bytes, field: str = "labels") -> np.ndarray:
    """uint8/uint16 single-channel PNG bytes → uint16 H×W label image."""
    img = _decode(data, field, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        # A colour PNG whose three channels agree is a grey label image saved as RGB.
        if img.shape[2] >= 3 and np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 0], img[..., 2]):
            img = img[..., 0]
        else:
            raise InputError(field, f"expected a single-channel label PNG, got {img.shape[2]} channels")
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(field, f"expected uint8 or uint16 labels, got {img.dtype}")
    return img.astype(np.uint16)


def read_labels(path: PathLike) -> np.ndarray:
    return decode_labels(_read_bytes(path, "labels"), "labels")


def encode_png(arr: np.ndarray, compression: Optional[int] = None) -> bytes:
    """Encode uint8/uint16 H×W (or H×W×3 *BGR*) as PNG bytes.

    ``compression`` None (default): OpenCV's default parameters, measured about 3× faster than an
    explicit level 1 or 3 on a 640×480 label map or uncertainty map (0.8 vs 2.7 ms, 0.4 vs 1.5 ms;
    docs/performance.md) and no larger, though slower to decode (1.6 vs 0.6 ms for the labels);
    0–9 sets the zlib level. Lossless either way."""
    params = [] if compression is None else [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr), params)
    if not ok:
        raise ValueError("could not encode PNG")
    return buf.tobytes()


def encode_labels(labels: np.ndarray) -> bytes:
    return encode_png(np.asarray(labels).astype(np.uint16))


def write_labels(path: PathLike, labels: np.ndarray) -> None:
    Path(path).write_bytes(encode_labels(labels))


def encode_uncertainty(u: np.ndarray) -> bytes:
    """float [0,1] H×W → uint8 PNG (×255)."""
    return encode_png(np.clip(np.round(np.asarray(u, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8))


def decode_mask(data: bytes, field: str = "foreground") -> np.ndarray:
    """Any single-channel PNG → bool H×W (non-zero = True)."""
    return decode_labels(data, field) > 0


# --------------------------------------------------------------------------- intrinsics
def read_intrinsics(path: PathLike) -> Intrinsics:
    """JSON ``{"fx", "fy", "cx", "cy"}``, or an object with an ``"intrinsics"`` member."""
    p = Path(path)
    if not p.is_file():
        raise InputError("intrinsics", f"no such file: {p}")
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise InputError("intrinsics", f"not valid JSON: {e}") from None
    if isinstance(d, dict) and "intrinsics" in d:
        d = d["intrinsics"]
    return Intrinsics.from_dict(d)


def write_intrinsics(path: PathLike, intrinsics: Intrinsics) -> None:
    Path(path).write_text(json.dumps(intrinsics.to_dict(), indent=2) + "\n")
