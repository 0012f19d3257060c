"""Contact sheet: RGB | depth | ground truth | simulated initial segmentation, a row per frame."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from .. import image_io as io
from ..types import InputError
from .frame_format import list_frames, read_frame
from ..viz import label_colours
from .perturb import simulate_initial


def colour_labels(labels: np.ndarray, rgb: Optional[np.ndarray] = None, seed: int = 7) -> np.ndarray:
    """uint16 H×W → uint8 H×W×3: random colour per id over a dimmed grey RGB, with white contours."""
    pal = label_colours(int(labels.max()) if labels.size else 0, seed)
    col = pal[labels]
    if rgb is not None:
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[..., None].astype(np.float32) * 0.45
        fg = (labels > 0)[..., None]
        col = np.where(fg, 0.7 * col + 0.3 * grey, grey).astype(np.uint8)
    edge = cv2.morphologyEx(labels.astype(np.uint16), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    col = col.copy()
    col[edge & (labels > 0)] = 255
    return col


def colour_depth(depth: np.ndarray) -> np.ndarray:
    """float32 metres H×W → uint8 RGB (turbo: near red, far blue; 1–85 % range, so the scene not the
    room sets the contrast); invalid black."""
    ok = np.isfinite(depth) & (depth > 0)
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not ok.any():
        return out
    lo, hi = np.percentile(depth[ok], [1, 85])
    t = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    cm = cv2.applyColorMap(((1 - t) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[ok] = cv2.cvtColor(cm, cv2.COLOR_BGR2RGB)[ok]
    return out


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    img = np.ascontiguousarray(img)
    cv2.rectangle(img, (0, 0), (img.shape[1], 18), (0, 0, 0), -1)
    cv2.putText(img, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def pick_frames(root: Path, n: int) -> list[Path]:
    """``n`` frames spread evenly over the sorted frames under ``root``."""
    frames = list_frames(root)
    if not frames:
        raise InputError("dir", f"no frames under {root}")
    if len(frames) <= n:
        return frames
    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    return [frames[i] for i in idx]


def _row(folder: Path, profiles: Sequence[str], seed: int, cell_width: int, with_depth: bool) -> np.ndarray:
    frame, gt, _ = read_frame(folder)
    if gt is None:
        gt = np.zeros(frame.rgb.shape[:2], np.uint16)
    h, w = frame.rgb.shape[:2]
    ch = int(round(h * cell_width / w))
    n_gt = len(np.unique(gt)) - int((gt == 0).any())
    items = [(frame.rgb, f"{folder.parent.name}/{folder.name}", cv2.INTER_AREA)]
    if with_depth:
        valid = frame.depth[frame.depth > 0]
        rng_txt = f"{valid.min():.2f}-{valid.max():.2f} m" if valid.size else "no valid depth"
        items.append((colour_depth(frame.depth), f"depth {rng_txt}", cv2.INTER_NEAREST))
    items.append((colour_labels(gt, frame.rgb), f"ground truth: {n_gt} objects", cv2.INTER_NEAREST))
    for prof in profiles:
        init = simulate_initial(gt, prof, seed=seed, depth=frame.depth, rgb=frame.rgb)
        items.append((colour_labels(init, frame.rgb), f"{prof}: {int(init.max())} segments", cv2.INTER_NEAREST))
    cells = [_caption(cv2.resize(img, (cell_width, ch), interpolation=interp), cap) for img, cap, interp in items]
    return np.concatenate(cells, axis=1)


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)


def contact_sheet(frames: Sequence[Path], profile: str = "uoisnet3d", seed: int = 0, cell_width: int = 320) -> np.ndarray:
    """uint8 RGB image, a row per frame folder: RGB | depth | ground truth | simulated initial (``profile``)."""
    return _stack([_row(f, [profile], seed + k, cell_width, True) for k, f in enumerate(frames)])


def profile_sheet(frames: Sequence[Path], profiles: Sequence[str], seed: int = 0, cell_width: int = 240) -> np.ndarray:
    """uint8 RGB image, a row per frame folder: RGB | ground truth | one column per profile."""
    return _stack([_row(f, list(profiles), seed + k, cell_width, False) for k, f in enumerate(frames)])


def _data_cells(rgb: np.ndarray, depth: Optional[np.ndarray], gt: Optional[np.ndarray], name: str,
                cell_width: int) -> list[np.ndarray]:
    """RGB | depth | ground truth cells of one frame, captioned, each ``cell_width`` wide."""
    h, w = rgb.shape[:2]
    ch = int(round(h * cell_width / w))
    gt = np.zeros((h, w), np.uint16) if gt is None else gt
    depth = np.zeros((h, w), np.float32) if depth is None else depth
    ok = np.isfinite(depth) & (depth > 0)
    fg = gt > 0
    holes = f", {100 * (1 - ok[fg].mean()):.0f}% holes on objects" if fg.any() else ""
    rng_txt = f"{depth[ok].min():.2f}-{depth[ok].max():.2f} m{holes}" if ok.any() else "no valid depth"
    n_gt = len(np.unique(gt)) - int((gt == 0).any())
    items = [(rgb, name, cv2.INTER_AREA), (colour_depth(depth), f"depth {rng_txt}", cv2.INTER_NEAREST),
             (colour_labels(gt, rgb), f"ground truth: {n_gt} objects", cv2.INTER_NEAREST)]
    return [_caption(cv2.resize(img, (cell_width, ch), interpolation=interp), cap) for img, cap, interp in items]


def comparison_sheet(frames: Sequence[Path], real: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray]],
                     cell_width: int = 240) -> np.ndarray:
    """uint8 RGB, a row per pair: synthetic RGB | depth | labels, then a real frame's RGB | depth | labels.

    ``real``: (caption, rgb uint8 H×W×3, depth float32 m H×W, labels uint16 H×W); rows repeat the real
    frames when there are fewer of them than synthetic ones.
    """
    rows = []
    for k, f in enumerate(frames):
        frame, gt, _ = read_frame(f)
        left = _data_cells(frame.rgb, frame.depth, gt, f"synthetic {f.parent.name}/{f.name}", cell_width)
        row = np.concatenate(left, axis=1)
        if real:
            cap, rgb, depth, lab = real[k % len(real)]
            right = np.concatenate(_data_cells(rgb, depth, lab, cap, cell_width), axis=1)
            if right.shape[0] != row.shape[0]:
                right = cv2.resize(right, (right.shape[1], row.shape[0]), interpolation=cv2.INTER_AREA)
            gap = np.full((row.shape[0], 6, 3), 255, np.uint8)
            row = np.concatenate([row, gap, right], axis=1)
        rows.append(row)
    return _stack(rows)


def write_comparison_sheet(root: Path, real_root: Path, out: Path, frames: int = 4, cell_width: int = 240,
                           real_format: str = "auto") -> Path:
    """Synthetic frames under ``root`` beside real labelled frames under ``real_root`` (any format
    ``rice_engine.data.loaders`` reads: YCB-Video, OCID, OSD, frame folders); the real frames are only
    drawn into the sheet. JPEG by suffix keeps it small."""
    from .loaders import list_samples

    picked = pick_frames(Path(root), frames)
    refs = list_samples(real_root, real_format)
    if not refs:
        raise InputError("compare", f"no labelled frames under {real_root}")
    idx = np.linspace(0, len(refs) - 1, min(frames, len(refs))).round().astype(int)
    real = []
    for i in idx:
        s = refs[int(i)].load()
        real.append((f"real {s.name}", s.frame.rgb, s.frame.depth, s.labels))
    sheet = comparison_sheet(picked, real, cell_width)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    io.write_rgb(out, sheet)
    return out


def write_contact_sheet(root: Path, out: Path, frames: int = 4, profile: str = "uoisnet3d", seed: int = 0,
                        cell_width: int = 320) -> Path:
    """Pick frames under ``root``, draw the sheet and write it (PNG or JPEG by suffix).

    ``profile="all"`` draws ``profile_sheet`` with every profile but ``clean`` instead.
    """
    from .perturb import PROFILES

    picked = pick_frames(Path(root), frames)
    if profile == "all":
        sheet = profile_sheet(picked, [p for p in PROFILES if p != "clean"], seed, cell_width)
    else:
        sheet = contact_sheet(picked, profile, seed, cell_width)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    io.write_rgb(out, sheet)
    return out
