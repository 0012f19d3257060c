"""Loss-curve picture from the JSON-lines training log (OpenCV drawing, no plotting library)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

COLOURS = [(200, 60, 40), (40, 140, 40), (40, 60, 200), (160, 40, 160), (0, 140, 200), (90, 90, 90)]


def _panel(rows: list[dict], keys: list[str], title: str, w: int = 640, h: int = 300) -> np.ndarray:
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.putText(img, title, (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    series = [(k, [(r["step"], r[k]) for r in rows if k in r and np.isfinite(r[k])]) for k in keys]
    series = [(k, s) for k, s in series if len(s) >= 2]
    if not series:
        return img
    xs = np.array([p[0] for _, s in series for p in s], float)
    ys = np.array([p[1] for _, s in series for p in s], float)
    x0, x1 = xs.min(), max(xs.max(), xs.min() + 1)
    y0, y1 = min(0.0, ys.min()), max(ys.max(), 1e-6)
    L, R, T, B = 50, w - 10, 30, h - 30
    cv2.rectangle(img, (L, T), (R, B), (180, 180, 180), 1)
    for v in np.linspace(y0, y1, 5):
        y = int(B - (v - y0) / (y1 - y0) * (B - T))
        cv2.putText(img, f"{v:.2f}", (2, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (80, 80, 80), 1, cv2.LINE_AA)
    cv2.putText(img, f"step {int(x0)}..{int(x1)}", (L, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1)
    for ci, (k, s) in enumerate(series):
        a = np.array(s, float)
        # light smoothing so the trend is visible
        if len(a) > 10:
            kern = np.ones(5) / 5
            a[:, 1] = np.convolve(np.pad(a[:, 1], 2, mode="edge"), kern, mode="valid")
        pts = np.stack([L + (a[:, 0] - x0) / (x1 - x0) * (R - L), B - (a[:, 1] - y0) / (y1 - y0) * (B - T)], 1)
        col = COLOURS[ci % len(COLOURS)]
        cv2.polylines(img, [pts.astype(np.int32)], False, col, 2, cv2.LINE_AA)
        cv2.putText(img, k, (R - 150, T + 18 + 16 * ci), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA)
    return img


def plot_curves(log_path: Path, out_path: Path) -> None:
    rows = []
    p = Path(log_path)
    if not p.is_file():
        return
    for line in p.read_text().splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        if "step" in r and "error" not in r:
            rows.append(r)
    s1 = [r for r in rows if r.get("stage") == 1]
    s2 = [r for r in rows if r.get("stage") == 2]
    panels = [_panel(s1, ["split", "delete", "loss"], "stage 1: SplitNet (balanced BCE) + DeleteNet (BCE)"),
              _panel(s1, ["split_recall", "split_precision", "delete_acc"], "stage 1: accuracy"),
              _panel(s2, ["loss", "mae", "spearman"], "stage 2: SGS-Net (BCE to 0.8F + 0.2F@.75)")]
    cv2.imwrite(str(out_path), cv2.cvtColor(np.vstack(panels), cv2.COLOR_RGB2BGR))
