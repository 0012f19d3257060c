"""``sensor_msgs`` ↔ numpy, the objects JSON and the overlay picture: the ROS-free half of the bridge.

Nothing here imports ROS. A message is any object with the fields of its ROS type (a rospy
message, a ROS 2 ``rclpy`` message, a ``rosbags`` message, a ``types.SimpleNamespace``), and the
functions that build messages return the *fields* as a dict, which the caller passes to its own
message class (``Image(**fields)``). So the ROS 1 node (:mod:`rice_ros.node`), ``rice bag``
(through ``rosbags``) and a ROS 2 node share this module; a ROS 2 adapter is one small file
of subscriptions and publishers around it (docs/ros.md).

Encodings (``sensor_msgs/image_encodings``):

| topic | accepted | in memory |
| --- | --- | --- |
| RGB | ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8`` | uint8 H×W×3, RGB order |
| depth | ``16UC1`` / ``mono16`` (mm, or ``depth_scale``), ``32FC1`` (metres) | float32 metres H×W, 0 = invalid |
| labels | ``16UC1`` / ``mono16`` / ``8UC1`` / ``mono8`` / ``32SC1`` | uint16 H×W, 0 = background |
| out: labels | ``16UC1`` | |
| out: uncertainty | ``32FC1`` in [0, 1] | |
| out: overlay | ``rgb8`` | |

Rows may be padded (``step`` > width × pixel size) and big-endian (``is_bigendian``); both are read.
"""

from __future__ import annotations

import json
import math
from typing import Any, Iterable, Mapping, Optional, Sequence

import numpy as np

# encoding -> (numpy dtype, channels)
ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4), "mono8": ("u1", 1),
    "8UC1": ("u1", 1), "8UC3": ("u1", 3), "mono16": ("u2", 1), "16UC1": ("u2", 1), "16SC1": ("i2", 1),
    "32SC1": ("i4", 1), "32FC1": ("f4", 1), "64FC1": ("f8", 1),
}
DEPTH_MM = 0.001  # metres per unit of a 16UC1 depth image (REP 118: millimetres)


class ConversionError(ValueError):
    """A message that cannot be read as the image it should be (wrong encoding, size, data length)."""


# --------------------------------------------------------------------------- messages -> numpy
def image_to_array(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/Image`` as an array in its own encoding: H×W (one channel) or H×W×C, native byte order."""
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise ConversionError(f"unsupported image encoding {enc!r} (supported: {', '.join(ENCODINGS)})")
    code, ch = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dt = np.dtype(code).newbyteorder(">" if msg.is_bigendian else "<")
    row = w * ch * dt.itemsize
    if h <= 0 or w <= 0:
        raise ConversionError(f"empty image ({w}×{h})")
    if step < row:
        raise ConversionError(f"step {step} is shorter than a row ({w} px × {ch} × {dt.itemsize} B = {row} B)")
    data = msg.data
    buf = np.frombuffer(data if isinstance(data, (bytes, bytearray, memoryview)) else bytes(np.asarray(data,
                                                                                                      np.uint8)),
                        dtype=np.uint8)
    if buf.size < step * (h - 1) + row:
        raise ConversionError(f"{buf.size} data bytes for a {w}×{h} {enc} image with step {step}")
    rows = np.lib.stride_tricks.as_strided(buf, shape=(h, row), strides=(step, 1))
    a = np.ascontiguousarray(rows).view(dt).reshape((h, w, ch) if ch > 1 else (h, w))
    return a.astype(dt.newbyteorder("="))


def rgb_from_image(msg: Any) -> np.ndarray:
    """An RGB topic's image as uint8 H×W×3 in RGB order."""
    a = image_to_array(msg)
    enc = str(msg.encoding)
    if a.dtype != np.uint8:
        raise ConversionError(f"rgb: expected an 8-bit colour encoding, got {enc!r}")
    if a.ndim == 2:
        return np.repeat(a[..., None], 3, axis=2)
    if enc.startswith("bgr"):
        a = a[..., 2::-1]
    return np.ascontiguousarray(a[..., :3])


def depth_from_image(msg: Any, depth_scale: Optional[float] = None) -> np.ndarray:
    """A depth image as float32 metres H×W (0 = invalid): ``16UC1`` / ``mono16`` × ``depth_scale``
    (default millimetres), ``32FC1`` as it is (NaN and ±inf become 0)."""
    a = image_to_array(msg)
    enc = str(msg.encoding)
    if enc in ("16UC1", "mono16"):
        return a.astype(np.float32) * np.float32(DEPTH_MM if depth_scale is None else depth_scale)
    if enc in ("32FC1", "64FC1"):
        d = a.astype(np.float32)
        d[~np.isfinite(d) | (d < 0)] = 0.0
        return d
    raise ConversionError(f"depth: expected 16UC1/mono16 (millimetres) or 32FC1 (metres), got {enc!r}")


def depth_for_service(msg: Any, depth_scale: Optional[float] = None) -> tuple[np.ndarray, Optional[float]]:
    """A depth image as the service takes it: (uint16 units, metres per unit) for ``16UC1`` / ``mono16`` (sent as
    a PNG, exactly), (float32 metres, None) for ``32FC1`` (sent raw)."""
    if str(msg.encoding) in ("16UC1", "mono16"):
        return image_to_array(msg).astype(np.uint16), (DEPTH_MM if depth_scale is None else float(depth_scale))
    return depth_from_image(msg), None


def labels_from_image(msg: Any) -> np.ndarray:
    """An instance-label image as uint16 H×W (0 = background)."""
    a = image_to_array(msg)
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.integer):
        raise ConversionError(f"labels: expected a one-channel integer encoding (16UC1, mono16, 8UC1, mono8, 32SC1), "
                              f"got {msg.encoding!r}")
    if a.size and (int(a.min()) < 0 or int(a.max()) > 65535):
        raise ConversionError(f"labels: ids must lie in [0, 65535], got [{int(a.min())}, {int(a.max())}]")
    return a.astype(np.uint16)


def intrinsics_from_camera_info(msg: Any) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from a ``sensor_msgs/CameraInfo`` (``K`` in ROS 1, ``k`` in ROS 2)."""
    k = getattr(msg, "K", None)
    if k is None:
        k = getattr(msg, "k", None)
    k = np.asarray(k if k is not None else (), dtype=np.float64).ravel()
    if k.size != 9 or not (k[0] > 0 and k[4] > 0):
        raise ConversionError(f"camera_info: K must be a 3×3 matrix with fx, fy > 0, got {k.tolist()}")
    return float(k[0]), float(k[4]), float(k[2]), float(k[5])


def stamp_seconds(header: Any) -> float:
    """A header's stamp in seconds (ROS 1 ``secs``/``nsecs``, ROS 2 ``sec``/``nanosec``, or ``to_sec()``)."""
    s = header.stamp
    if hasattr(s, "secs"):
        return float(s.secs) + 1e-9 * float(s.nsecs)
    if hasattr(s, "sec"):
        return float(s.sec) + 1e-9 * float(s.nanosec)
    return float(s.to_sec())


def stamp_pair(header: Any) -> tuple[int, int]:
    """(sec, nanosec) of a header's stamp."""
    s = header.stamp
    if hasattr(s, "secs"):
        return int(s.secs), int(s.nsecs)
    if hasattr(s, "sec"):
        return int(s.sec), int(s.nanosec)
    t = float(s.to_sec())
    return int(math.floor(t)), int(round((t - math.floor(t)) * 1e9))


# --------------------------------------------------------------------------- numpy -> message fields
def image_fields(a: np.ndarray, encoding: str) -> dict[str, Any]:
    """The fields of a ``sensor_msgs/Image`` (all but ``header``) holding ``a`` in ``encoding``.

    ``data`` is ``bytes``; little-endian, no row padding.
    """
    if encoding not in ENCODINGS:
        raise ConversionError(f"unsupported image encoding {encoding!r}")
    code, ch = ENCODINGS[encoding]
    a = np.asarray(a)
    shape_ok = a.ndim == 2 if ch == 1 else (a.ndim == 3 and a.shape[2] == ch)
    if not shape_ok:
        raise ConversionError(f"{encoding}: expected {'H×W' if ch == 1 else f'H×W×{ch}'}, got shape {a.shape}")
    dt = np.dtype(code).newbyteorder("<")
    if np.issubdtype(dt, np.integer) and a.size:
        info = np.iinfo(dt)
        if np.issubdtype(a.dtype, np.floating) or int(a.min()) < info.min or int(a.max()) > info.max:
            raise ConversionError(f"{encoding}: values must be integers in [{info.min}, {info.max}]")
    data = np.ascontiguousarray(a, dtype=dt)
    h, w = a.shape[:2]
    return {"height": int(h), "width": int(w), "encoding": encoding, "is_bigendian": 0,
            "step": int(w * ch * dt.itemsize), "data": data.tobytes()}


def labels_fields(labels: np.ndarray) -> dict[str, Any]:
    """uint16 H×W labels as ``16UC1`` image fields."""
    return image_fields(np.asarray(labels, dtype=np.uint16), "16UC1")


def uncertainty_fields(unc: np.ndarray) -> dict[str, Any]:
    """float32 H×W in [0, 1] as ``32FC1`` image fields."""
    return image_fields(np.asarray(unc, dtype=np.float32), "32FC1")


def rgb_fields(rgb: np.ndarray) -> dict[str, Any]:
    """uint8 H×W×3 (RGB order) as ``rgb8`` image fields."""
    return image_fields(np.asarray(rgb, dtype=np.uint8), "rgb8")


def depth_fields(depth_m: np.ndarray, encoding: str = "16UC1") -> dict[str, Any]:
    """float32 metres as ``16UC1`` millimetres (rounded, clipped) or ``32FC1`` metres."""
    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if encoding == "32FC1":
        return image_fields(d, "32FC1")
    if encoding in ("16UC1", "mono16"):
        return image_fields(np.clip(np.round(d / DEPTH_MM), 0, 65535).astype(np.uint16), encoding)
    raise ConversionError(f"depth: expected 16UC1 or 32FC1, got {encoding!r}")


def camera_info_fields(width: int, height: int, intrinsics: Sequence[float], *, ros2: bool = False
                       ) -> dict[str, Any]:
    """The fields of a pinhole ``sensor_msgs/CameraInfo`` without distortion (all but ``header`` and ``roi``)."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    names = ("d", "k", "r", "p") if ros2 else ("D", "K", "R", "P")
    return {"height": int(height), "width": int(width), "distortion_model": "plumb_bob",
            names[0]: [0.0] * 5, names[1]: k, names[2]: r, names[3]: p, "binning_x": 0, "binning_y": 0}


# --------------------------------------------------------------------------- the objects JSON
def objects_document(objects: Iterable[Mapping[str, Any]], *, stamp: tuple[int, int], frame_id: str,
                     **extra: Any) -> dict[str, Any]:
    """The objects message's JSON document (the layout is in docs/ros.md):

    ``{"stamp": {"sec", "nanosec"}, "frame_id", "objects": [{"id", "area", "bbox": [x0, y0, x1, y1],
    "confidence", "uncertain", "doubts": {"delete", "split", "merge"}, "op"}], ...extra}``; ``extra`` holds
    e.g. ``num_objects``, ``score``, ``partial``, ``latency_s``, ``lag_s``, ``dropped``, ``model_version``.
    """
    objs = []
    for o in objects:
        objs.append({"id": int(o["id"]), "area": int(o["area"]), "bbox": [int(v) for v in o["bbox"]],
                     "confidence": float(o.get("confidence", 0.0)), "uncertain": bool(o.get("uncertain", False)),
                     "doubts": {k: float(v) for k, v in dict(o.get("doubts") or {}).items()},
                     "op": str(o.get("op", ""))})
    return {"stamp": {"sec": int(stamp[0]), "nanosec": int(stamp[1])}, "frame_id": str(frame_id),
            "objects": objs, **extra}


def objects_json(objects: Iterable[Mapping[str, Any]], *, stamp: tuple[int, int], frame_id: str,
                 **extra: Any) -> str:
    """:func:`objects_document` as one line of JSON (the ``data`` of a ``std_msgs/String``)."""
    return json.dumps(objects_document(objects, stamp=stamp, frame_id=frame_id, **extra), separators=(",", ":"),
                      allow_nan=False, default=_json_default)


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


# --------------------------------------------------------------------------- the overlay picture
def palette(n: int) -> np.ndarray:
    """uint8 (n+1)×3 distinct colours; row 0 (background) black. Golden-angle hues, deterministic."""
    i = np.arange(1, n + 1, dtype=np.float64)
    h = (i * 0.618033988749895) % 1.0
    s, v = 0.75, 0.95
    k = (np.array([5.0, 3.0, 1.0])[None, :] + h[:, None] * 6.0) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return np.vstack([np.zeros((1, 3)), rgb * 255.0]).round().astype(np.uint8)


def boundaries(labels: np.ndarray) -> np.ndarray:
    """bool H×W: pixels whose right or lower neighbour has another label (one pixel wide)."""
    b = np.zeros(labels.shape, dtype=bool)
    b[:, :-1] |= labels[:, :-1] != labels[:, 1:]
    b[:-1, :] |= labels[:-1, :] != labels[1:, :]
    return b


def overlay(rgb: np.ndarray, labels: np.ndarray, uncertainty: Optional[np.ndarray] = None, *,
            uncertain_ids: Iterable[int] = (), alpha: float = 0.45) -> np.ndarray:
    """uint8 H×W×3: the objects tinted in their colours over the image, outlined in white (objects on the
    "look here" list, ``uncertain_ids``, in red), with the uncertainty map drawn in yellow where it is high."""
    rgb = np.asarray(rgb, dtype=np.uint8)
    labels = np.asarray(labels)
    out = rgb.astype(np.float32)
    n = int(labels.max()) if labels.size else 0
    colours = palette(n).astype(np.float32)
    fg = labels > 0
    out[fg] = (1.0 - alpha) * out[fg] + alpha * colours[labels[fg]]
    if uncertainty is not None:
        u = np.clip(np.nan_to_num(np.asarray(uncertainty, dtype=np.float32)), 0.0, 1.0)[..., None]
        out = out * (1.0 - 0.8 * u) + 0.8 * u * np.array([255.0, 220.0, 0.0], dtype=np.float32)
    edge = boundaries(labels)
    edge[:, 1:] |= edge[:, :-1]  # two pixels wide: visible at rviz's scaled-down sizes
    out[edge] = 255.0
    flagged = np.isin(labels, np.fromiter((int(i) for i in uncertain_ids), dtype=np.int64))
    if flagged.any():
        out[edge & (flagged | np.roll(flagged, 1, axis=1))] = (230.0, 30.0, 30.0)
    return np.clip(out, 0, 255).astype(np.uint8)
