"""This project's own frame format: one folder per frame.

```
<frame>/rgb.png        uint8 RGB (JPEG accepted as rgb.jpg)
<frame>/depth.png      uint16, metres = value × meta.depth_scale (0 = invalid)
<frame>/labels.png     uint16 ground-truth instances (optional; 0 = background)
<frame>/initial.png    uint16 initial segmentation to refine (optional)
<frame>/meta.json      {"intrinsics": {"fx", "fy", "cx", "cy"}, "depth_scale": 0.001, ...}
```
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .. import image_io as io
from ..types import Frame, InputError, Intrinsics, validate_labels

META = "meta.json"


def is_frame_dir(folder: Path) -> bool:
    folder = Path(folder)
    return (folder / META).is_file() and ((folder / "rgb.png").is_file() or (folder / "rgb.jpg").is_file())


def read_frame(folder: io.PathLike) -> tuple[Frame, Optional[np.ndarray], Optional[np.ndarray]]:
    """Returns (frame, ground-truth labels or None, initial segmentation or None)."""
    folder = Path(folder)
    meta_path = folder / META
    if not meta_path.is_file():
        raise InputError("meta.json", f"no {META} in {folder}")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise InputError("meta.json", f"not valid JSON: {e}") from None
    if "intrinsics" not in meta:
        raise InputError("meta.json", "missing 'intrinsics'")
    intr = Intrinsics.from_dict(meta["intrinsics"])
    scale = float(meta.get("depth_scale", io.DEFAULT_DEPTH_SCALE))
    rgb_path = folder / "rgb.png"
    if not rgb_path.is_file():
        rgb_path = folder / "rgb.jpg"
    rgb = io.read_rgb(rgb_path)
    depth = io.read_depth(folder / "depth.png", scale)
    frame = Frame(rgb=rgb, depth=depth, intrinsics=intr)
    labels = initial = None
    if (folder / "labels.png").is_file():
        labels = validate_labels(io.read_labels(folder / "labels.png"), rgb.shape[:2], "labels")
    if (folder / "initial.png").is_file():
        initial = validate_labels(io.read_labels(folder / "initial.png"), rgb.shape[:2], "initial")
    return frame, labels, initial


def read_meta(folder: io.PathLike) -> dict[str, Any]:
    return json.loads((Path(folder) / META).read_text())


def write_frame(folder: io.PathLike, frame: Frame, labels: Optional[np.ndarray] = None,
                initial: Optional[np.ndarray] = None, depth_scale: float = io.DEFAULT_DEPTH_SCALE,
                extra_meta: Optional[dict[str, Any]] = None) -> Path:
    """Write a frame folder; depth must be present (a point-cloud-only frame stores its z)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if frame.intrinsics is None:
        raise InputError("intrinsics", "write_frame needs intrinsics")
    depth = frame.depth if frame.depth is not None else frame.point_cloud()[..., 2]
    io.write_rgb(folder / "rgb.png", frame.rgb)
    io.write_depth(folder / "depth.png", depth, depth_scale)
    if labels is not None:
        io.write_labels(folder / "labels.png", labels)
    if initial is not None:
        io.write_labels(folder / "initial.png", initial)
    meta: dict[str, Any] = {"intrinsics": frame.intrinsics.to_dict(), "depth_scale": depth_scale}
    if extra_meta:
        meta.update(extra_meta)
    # meta.json last: its presence marks a complete frame (resumable writers rely on it)
    tmp = folder / (META + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2) + "\n")
    tmp.replace(folder / META)
    return folder


def list_frames(root: io.PathLike) -> list[Path]:
    """Every frame folder under ``root`` (recursively), sorted."""
    root = Path(root)
    if is_frame_dir(root):
        return [root]
    return sorted(p.parent for p in root.rglob(META) if is_frame_dir(p.parent))
