"""Merge scoring and mask adjacency (paper §3.3 "Merge"; graph edges, §3.1 / appendix).

Merge score. The paper writes m_ij = 1 − Σ(p ⊙ B_ij) / Σp with B_ij the *union* of the two
boundaries. Normalising by Σp measures how much of SplitNet's total boundary mass lies on
B_ij, which is near 1 for any crop whose only predicted boundary is (anywhere on) the two
contours, and the union of contours includes the outer silhouette, where SplitNet is trained
to predict 0. Neither says whether SplitNet sees a boundary *where the masks meet*. We follow
the reference: B is the **shared** boundary (each mask's boundary pixels within ``dilation``
px of the other mask's boundary, OR-ed) and m_ij = 1 − mean(p over B), so m ≈ 1 when p is
low where the masks meet (likely one object) and ≈ 0 when SplitNet sees a boundary there.
The same ``shared_boundary`` is the natural SplitNet training target for a merged pair.

Adjacency. Set distance is Chebyshev (max(|Δrow|, |Δcol|)), as the reference's max-pool
dilation: masks are "within d px" when a (2d+1)² square dilation of one meets the other.
``touching_pairs`` (d = 1, merge candidates) compares a label image with its shifted copies;
``neighbour_pairs`` (d = 10, graph edges) dilates each object inside its own bounding box.
"""

from __future__ import annotations

from typing import Sequence, Union

import cv2
import numpy as np
from scipy import ndimage

_CROSS = ndimage.generate_binary_structure(2, 1)

Objects = Union[np.ndarray, Sequence[np.ndarray]]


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


# ---------------------------------------------------------------- adjacency


def _pairs_from_codes(codes: np.ndarray, base: int) -> list[tuple[int, int]]:
    u = np.unique(codes)
    return [(int(c // base), int(c % base)) for c in u]


def _label_image_pairs_shift(labels: np.ndarray, distance: int) -> list[tuple[int, int]]:
    """Pairs (a < b) of label ids within ``distance`` px, by comparing shifted copies."""
    lab = labels.astype(np.int64, copy=False)
    H, W = lab.shape
    base = int(lab.max()) + 1
    codes = []
    offsets = [(0, dx) for dx in range(1, distance + 1)]
    offsets += [(dy, dx) for dy in range(1, distance + 1) for dx in range(-distance, distance + 1)]
    for dy, dx in offsets:
        if dy >= H or abs(dx) >= W:
            continue
        a = lab[0:H - dy, max(0, -dx):W - max(0, dx)]
        b = lab[dy:H, max(0, dx):W - max(0, -dx)]
        sel = (a != b) & (a > 0) & (b > 0)
        if sel.any():
            x, y = a[sel], b[sel]
            codes.append(np.unique(np.minimum(x, y) * base + np.maximum(x, y)))
    if not codes:
        return []
    return _pairs_from_codes(np.concatenate(codes), base)


def _label_image_pairs_boxes(labels: np.ndarray, distance: int) -> list[tuple[int, int]]:
    """Pairs (a < b) of label ids within ``distance`` px: each object dilated inside its grown box."""
    H, W = labels.shape
    kernel = np.ones((2 * distance + 1, 2 * distance + 1), np.uint8)
    base = int(labels.max()) + 1
    codes = []
    for idx, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        r0, r1 = max(sl[0].start - distance, 0), min(sl[0].stop + distance, H)
        c0, c1 = max(sl[1].start - distance, 0), min(sl[1].stop + distance, W)
        crop = labels[r0:r1, c0:c1]
        dil = cv2.dilate((crop == idx).view(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        present = np.zeros(base, dtype=bool)
        present[crop[dil.view(bool)]] = True  # O(n) presence flags instead of sorting
        found = np.flatnonzero(present[idx + 1:]).astype(np.int64) + idx + 1
        if found.size:
            codes.append(idx * base + found)
    if not codes:
        return []
    return _pairs_from_codes(np.concatenate(codes), base)


def _mask_list_pairs(masks: Sequence[np.ndarray], distance: int) -> list[tuple[int, int]]:
    """Pairs (a < b) of list indices within ``distance`` px (masks may overlap)."""
    masks = [np.asarray(m, dtype=bool) for m in masks]
    if not masks:
        return []
    H, W = masks[0].shape
    boxes = np.full((len(masks), 4), -1, dtype=np.int64)  # r0, r1, c0, c1 (exclusive)
    for i, m in enumerate(masks):
        if m.shape != (H, W):
            raise ValueError(f"mask {i} has shape {m.shape}, expected {(H, W)}")
        rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        if rows.size:
            boxes[i] = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    valid = boxes[:, 0] >= 0
    kernel = np.ones((2 * distance + 1, 2 * distance + 1), np.uint8)
    pairs = []
    for a in np.flatnonzero(valid):
        r0, r1 = max(boxes[a, 0] - distance, 0), min(boxes[a, 1] + distance, H)
        c0, c1 = max(boxes[a, 2] - distance, 0), min(boxes[a, 3] + distance, W)
        cand = np.flatnonzero(valid & (np.arange(len(masks)) > a) & (boxes[:, 0] < r1) & (boxes[:, 1] > r0)
                              & (boxes[:, 2] < c1) & (boxes[:, 3] > c0))
        if cand.size == 0:
            continue
        dil = cv2.dilate(np.ascontiguousarray(masks[a][r0:r1, c0:c1]).view(np.uint8), kernel,
                         borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)
        for b in cand:
            if (dil & masks[b][r0:r1, c0:c1]).any():
                pairs.append((int(a), int(b)))
    return pairs


def _check_labels(labels: np.ndarray) -> np.ndarray:
    if labels.ndim != 2 or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"expected an integer label image [H, W], got {labels.dtype} {labels.shape}")
    if labels.size and labels.min() < 0:
        raise ValueError("label ids must be non-negative")
    return labels


def touching_pairs(labels: Objects, distance: int = 1) -> list[tuple[int, int]]:
    """Sorted pairs (a, b), a < b, of objects within ``distance`` px (Chebyshev; 1 = touching, diagonals count).

    ``labels``: an integer label image [H, W] (0 = background; pairs are label ids) or a list of
    bool[H, W] masks (pairs are list indices; overlapping masks count as touching).
    """
    if isinstance(labels, np.ndarray) and labels.ndim == 2:
        return _label_image_pairs_shift(_check_labels(labels), int(distance))
    return _mask_list_pairs(labels, int(distance))


def neighbour_pairs(labels: Objects, distance: int = 10) -> list[tuple[int, int]]:
    """Like ``touching_pairs`` for larger distances (graph edges, ≤ 10 px), one box-cropped dilation per object."""
    if isinstance(labels, np.ndarray) and labels.ndim == 2:
        return _label_image_pairs_boxes(_check_labels(labels), int(distance))
    return _mask_list_pairs(labels, int(distance))
