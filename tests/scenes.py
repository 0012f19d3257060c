"""Small hand-built RGB-D scenes for engine tests (boxes standing on a table plane)."""

from __future__ import annotations

import numpy as np

from rice_engine import Frame, Intrinsics


def box_scene(h: int = 120, w: int = 160, boxes=None, seed: int = 0):
    """Frame + GT labels: a table plane at 1 m with axis-aligned boxes 5 cm in front of it.

    ``boxes``: list of (y0, x0, y1, x1) pixel rectangles; each gets its own colour and depth.
    """
    rng = np.random.default_rng(seed)
    if boxes is None:
        boxes = [(30, 20, 70, 60), (30, 60, 70, 100), (80, 110, 110, 150)]
    intr = Intrinsics(fx=w * 1.2, fy=w * 1.2, cx=(w - 1) / 2, cy=(h - 1) / 2)
    depth = np.full((h, w), 1.0, np.float32) + np.linspace(0, 0.1, h, dtype=np.float32)[:, None]
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:] = (120, 110, 100)
    labels = np.zeros((h, w), np.uint16)
    for i, (y0, x0, y1, x1) in enumerate(boxes, start=1):
        depth[y0:y1, x0:x1] -= 0.05 + 0.01 * i
        rgb[y0:y1, x0:x1] = rng.integers(30, 230, 3)
        labels[y0:y1, x0:x1] = i
    rgb = np.clip(rgb.astype(int) + rng.integers(-5, 6, rgb.shape), 0, 255).astype(np.uint8)
    return Frame(rgb, depth=depth, intrinsics=intr), labels
