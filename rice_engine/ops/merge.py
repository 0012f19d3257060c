"""Merge scoring (paper §3.3 "Merge").

Merge score. The paper writes m_ij = 1 − Σ(p ⊙ B_ij) / Σp with B_ij the *union* of the two
boundaries. Normalising by Σp measures how much of SplitNet's total boundary mass lies on
B_ij, which is near 1 for any crop whose only predicted boundary is (anywhere on) the two
contours, and the union of contours includes the outer silhouette, where SplitNet is trained
to predict 0. Neither says whether SplitNet sees a boundary *where the masks meet*. We follow
the reference: B is the **shared** boundary (each mask's boundary pixels within ``dilation``
px of the other mask's boundary, OR-ed) and m_ij = 1 − mean(p over B), so m ≈ 1 when p is
low where the masks meet (likely one object) and ≈ 0 when SplitNet sees a boundary there.
The same ``shared_boundary`` is the natural SplitNet training target for a merged pair.

Which masks touch (merge candidates, ``touching_pairs``) is the graph module's adjacency
(``rice_engine.graph``), importable from here under the old names.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

# adjacency lives in the graph module; the old names stay importable from here
from ..graph import neighbour_pairs, touching_pairs  # noqa: F401

_CROSS = ndimage.generate_binary_structure(2, 1)


def mask_boundary(mask: np.ndarray) -> np.ndarray:
    """bool[h, w]: mask pixels with a 4-neighbour outside the mask (the image border counts as outside).

    This is the 1-px border OpenCV's contour following traces, including the borders of holes
    (a mask filling another's hole shares that boundary).
    """
    mask = np.asarray(mask, dtype=bool)
    return mask & ~ndimage.binary_erosion(mask, structure=_CROSS, border_value=0)


def _dilate(mask: np.ndarray, d: int) -> np.ndarray:
    """bool: square (2d+1)² dilation, i.e. Chebyshev distance ≤ d."""
    if d <= 0:
        return mask.astype(bool, copy=True)
    k = np.ones((2 * d + 1, 2 * d + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def shared_boundary(mask_i: np.ndarray, mask_j: np.ndarray, dilation: int = 2) -> np.ndarray:
    """bool[h, w]: boundary pixels of each mask within ``dilation`` px (Chebyshev) of the other's boundary, OR-ed.

    Symmetric (the reference's 2×2 OpenCV kernel is not). Empty when the masks are more than
    ``dilation`` px apart.
    """
    bi, bj = mask_boundary(mask_i), mask_boundary(mask_j)
    return (bi & _dilate(bj, dilation)) | (bj & _dilate(bi, dilation))


def merge_score(prob_union: np.ndarray, mask_i: np.ndarray, mask_j: np.ndarray, dilation: int = 2) -> float:
    """1 − mean of SplitNet's p (float[h, w], on the union crop) over the shared boundary; 0 if it is empty."""
    b = shared_boundary(mask_i, mask_j, dilation)
    if not b.any():
        return 0.0
    return float(1.0 - np.asarray(prob_union, dtype=np.float64)[b].mean())
