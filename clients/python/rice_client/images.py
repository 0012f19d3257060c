"""Arrays ↔ bytes on the wire: PNG (OpenCV when installed, else Pillow) and ``.npy`` (numpy, never pickled).

Only what the client needs: encoding the arrays it sends (uint8 RGB, uint8/uint16 labels
and depth) and decoding the PNGs the service returns (uint16 labels, uint8 float maps).
Files named by path are sent as their bytes, untouched; the server decodes them.
"""

from __future__ import annotations

import functools
import io
from typing import Any, Union

import numpy as np

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
NPY_MAGIC = b"\x93NUMPY"
# zlib level 1: a 640×480 RGB frame encodes in a fraction of the time of the default (6),
# about 20 % larger; the server decodes any level
COMPRESS_LEVEL = 1


@functools.cache
def _cv2() -> Any:
    """OpenCV when it is installed (it is not a requirement), else None."""
    try:
        import cv2
    except ImportError:
        return None
    return cv2


def encode_png(a: np.ndarray) -> bytes:
    """uint8 H×W, uint8 H×W×3 (RGB) or uint16 H×W → PNG bytes (lossless).

    With OpenCV installed its encoder is used (a 640×480 RGB frame: about 5 ms against Pillow's
    23 ms on the project's machine, docs/performance.md); Pillow otherwise."""
    a = np.ascontiguousarray(a)
    ok = (a.dtype == np.uint8 and (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4)))) or \
         (a.dtype == np.uint16 and a.ndim == 2)
    if not ok or a.size == 0:
        raise ValueError(f"cannot encode a {a.dtype} array of shape {a.shape} as PNG "
                         "(uint8 H×W, uint8 H×W×3 or uint16 H×W)")
    cv2 = _cv2()
    if cv2 is not None:
        bgr = a if a.ndim == 2 else a[..., [2, 1, 0, 3][:a.shape[2]]]  # OpenCV writes BGR(A)
        done, buf = cv2.imencode(".png", np.ascontiguousarray(bgr))
        if done:
            return buf.tobytes()
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG", compress_level=COMPRESS_LEVEL)
    return buf.getvalue()


def decode_png(data: bytes, name: str = "image") -> np.ndarray:
    """PNG bytes → uint8 or uint16 array (H×W, or H×W×C for colour images)."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            if im.mode in ("I", "I;16", "I;16B", "I;16L"):  # 16-bit grey (older Pillow opens it as int32 "I")
                return np.asarray(im).astype(np.uint16)
            if im.mode == "P":
                im = im.convert("RGBA" if "transparency" in im.info else "RGB")
            a = np.asarray(im)
    except (OSError, ValueError, SyntaxError) as e:
        raise ValueError(f"{name}: not a decodable PNG ({e})") from None
    return a.astype(np.uint8) if a.dtype == bool else a


def decode_labels(data: bytes, name: str = "labels") -> np.ndarray:
    """A single-channel label PNG → uint16 H×W."""
    a = decode_png(data, name)
    if a.ndim == 3:
        if a.shape[2] >= 3 and (a[..., 0] == a[..., 1]).all() and (a[..., 0] == a[..., 2]).all():
            a = a[..., 0]
        else:
            raise ValueError(f"{name}: expected a single-channel PNG, got {a.shape[2]} channels")
    return a.astype(np.uint16)


def npy_bytes(a: np.ndarray) -> bytes:
    """``.npy`` bytes of a C-order array (no pickle)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def sniff(data: Union[bytes, bytearray, memoryview]) -> str:
    """png | jpeg | npy | unknown, from the first bytes."""
    head = bytes(data[:8])
    if head.startswith(PNG_MAGIC):
        return "png"
    if head.startswith(JPEG_MAGIC):
        return "jpeg"
    if head.startswith(NPY_MAGIC):
        return "npy"
    return "unknown"
