"""Add candidates: connected components of the uncovered foreground F ∖ ∪S (paper §3.3 "Add").

Reference constants (``anchors/rice-reference.md`` §4): one 3×3 erosion of F ∖ ∪S,
8-connected components, keep those with more than 250 px (counted after erosion).

Decision: the kept components are **grown back** by the erosion (Chebyshev ``erosion`` px),
but only into F ∖ ∪S and each restored pixel going to its nearest component, so a candidate
never overlaps an existing mask or leaves F, and two blobs the erosion separated stay two
candidates. The erosion's job is to break thin bridges and drop the slivers F and the masks
leave along each other's borders; without growing back, every candidate would lose a 1-px
rim (~60 px on a 250-px blob), which costs overlap and boundary F for no gain.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

_SQUARE3 = np.ones((3, 3), np.uint8)


def add_candidates(foreground: np.ndarray, labels: np.ndarray, min_size: int = 250,
                   erosion: int = 1) -> list[np.ndarray]:
    """bool[H, W] candidate masks from foreground bool[H, W] and labels uint16[H, W] (0 = uncovered).

    Candidates are in raster order of their first pixel; they are pairwise disjoint and lie in
    ``foreground & (labels == 0)``.
    """
    foreground = np.asarray(foreground, dtype=bool)
    labels = np.asarray(labels)
    if foreground.shape != labels.shape or foreground.ndim != 2:
        raise ValueError(f"foreground {foreground.shape} and labels {labels.shape} must be the same 2-D shape")
    residual = foreground & (labels == 0)
    seed = residual.view(np.uint8)
    if erosion > 0:
        seed = cv2.erode(seed, _SQUARE3, iterations=int(erosion))
    n, comp, stats, _ = cv2.connectedComponentsWithStats(seed, connectivity=8)
    keep = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] > min_size)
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
    return [comp == i for i in range(1, keep.size + 1)]
