"""Add candidates: connected components of the uncovered foreground F ∖ ∪S (paper §3.3 "Add").

Reference constants (``anchors/rice-reference.md`` §4): one 3×3 erosion of F ∖ ∪S,
8-connected components, keep those with more than 250 px (counted after erosion).

Decisions:

* **A minimum width, not only an area.** Every learned foreground reaches a few pixels past
  the objects, so F ∖ ∪S is mostly a thin ring around the masks, and a 7-px ring around a
  large object holds thousands of pixels. The reference's single 3×3 erosion keeps such rings
  as "objects". Here F ∖ ∪S is eroded by a (``min_width``)² square (11 px by default: Chebyshev
  radius 5), so only regions at least that wide anywhere seed a candidate; the area test
  (> ``min_size``) is made after growing back.
* **Grown back** by the erosion, but only into F ∖ ∪S and each restored pixel going to its
  nearest component, so a candidate never overlaps an existing mask or leaves F, and two
  blobs the erosion separated stay two candidates. Without growing back every candidate would
  lose its rim, which costs overlap and boundary F for no gain.
* **Seen by the depth sensor.** A candidate with depth on fewer than ``MIN_SEEN`` (10 %) of its
  pixels is not proposed: such a region is a hole in the depth image, most often the shadow the
  sensor casts beside an object's edge, which a foreground reaching past the objects covers (on a
  real frame, a 379-px gap between two objects with depth on 6 % of it was added as an object by
  weights trained to the objects target). On the held-out synthetic splits 0–2.9 % of the true
  objects have less depth than that (none of 260 on the real validation frames, whose least-seen
  object has 44 %); a depth-free region can still be found by the initial method and kept.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np
from scipy import ndimage

MIN_WIDTH = 11  # px: the narrowest uncovered region that can seed a candidate
MIN_SEEN = 0.1  # the least share of a candidate's pixels with depth (``seen``); RefineParams.add_min_seen's default


def add_candidates(foreground: np.ndarray, labels: np.ndarray, min_size: int = 250,
                   min_width: int = MIN_WIDTH, seen: Optional[np.ndarray] = None,
                   min_seen: float = MIN_SEEN) -> list[np.ndarray]:
    """bool[H, W] candidate masks from foreground bool[H, W] and labels uint16[H, W] (0 = uncovered).

    A candidate is a part of ``foreground & (labels == 0)`` that is at least ``min_width`` px
    wide somewhere (a ``min_width``² square fits in it) and holds more than ``min_size`` px.
    Candidates are in raster order of their first pixel; they are pairwise disjoint and lie in
    ``foreground & (labels == 0)``. ``min_width`` ≤ 1: no width test. With ``seen`` (bool[H, W]: the
    pixels with depth) a candidate needs depth on at least ``min_seen`` of its pixels.
    """
    erosion = max(int(min_width) - 1, 0) // 2
    foreground = np.asarray(foreground, dtype=bool)
    labels = np.asarray(labels)
    if foreground.shape != labels.shape or foreground.ndim != 2:
        raise ValueError(f"foreground {foreground.shape} and labels {labels.shape} must be the same 2-D shape")
    if seen is not None:
        seen = np.asarray(seen)
        if seen.dtype != bool or seen.shape != labels.shape:
            raise ValueError(f"seen must be a bool array of the shape of labels {labels.shape}, "
                             f"got {seen.dtype} {seen.shape}")
        if not 0.0 <= min_seen <= 1.0:
            raise ValueError(f"min_seen must be in [0, 1], got {min_seen}")
    residual = foreground & (labels == 0)
    seed = residual.view(np.uint8)
    if erosion > 0:
        seed = cv2.erode(seed, np.ones((2 * erosion + 1, 2 * erosion + 1), np.uint8))
    n, comp, stats, _ = cv2.connectedComponentsWithStats(seed, connectivity=8)
    keep = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] > (0 if erosion > 0 else min_size))
    keep = keep[keep > 0]
    if keep.size == 0:
        return []
    remap = np.zeros(n, dtype=np.int32)
    remap[keep] = np.arange(1, keep.size + 1, dtype=np.int32)
    comp = remap[comp]

    if erosion > 0:
        # grow back inside the residual, on the boxes of the kept components only
        x0 = max(int(stats[keep, cv2.CC_STAT_LEFT].min()) - erosion, 0)
        y0 = max(int(stats[keep, cv2.CC_STAT_TOP].min()) - erosion, 0)
        x1 = int((stats[keep, cv2.CC_STAT_LEFT] + stats[keep, cv2.CC_STAT_WIDTH]).max()) + erosion
        y1 = int((stats[keep, cv2.CC_STAT_TOP] + stats[keep, cv2.CC_STAT_HEIGHT]).max()) + erosion
        sub = comp[y0:y1, x0:x1]
        seeds = sub > 0
        k = np.ones((2 * erosion + 1, 2 * erosion + 1), np.uint8)
        near = cv2.dilate(seeds.view(np.uint8), k).view(bool)
        grow = near & residual[y0:y1, x0:x1] & ~seeds
        if grow.any():
            _, (ir, ic) = ndimage.distance_transform_edt(~seeds, return_indices=True)
            sub[grow] = sub[ir[grow], ic[grow]]
    sizes = np.bincount(comp.ravel(), minlength=keep.size + 1)
    ok = sizes > min_size
    if seen is not None:
        with_depth = np.bincount(comp[seen], minlength=keep.size + 1)
        ok &= with_depth >= min_seen * sizes
    return [comp == i for i in range(1, keep.size + 1) if ok[i]]
