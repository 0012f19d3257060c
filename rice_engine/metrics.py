"""Unseen-object instance segmentation metrics (RICE paper section 4.2; Xie et al., CoRL 2019).

Inputs are label images: integer H×W arrays (any ids up to 65535, not
necessarily contiguous), 0 = background, every other id = one object. The
prediction has N objects S_i, the ground truth M objects Ŝ_j.

Matching. One Hungarian assignment maximising Σ F_ij
(``scipy.optimize.linear_sum_assignment``), where for a pair
P_ij = |S_i ∩ Ŝ_j| / |S_i|, R_ij = |S_i ∩ Ŝ_j| / |Ŝ_j| and F_ij is their
harmonic mean, 2|S_i ∩ Ŝ_j| / (|S_i| + |Ŝ_j|) (0 when they do not overlap).
Every assigned pair counts, as in the authors' code (``multilabel_metrics`` of
github.com/chrisdxie/rice, the same as in chrisdxie/uois): min(N, M) pairs,
some possibly without a common pixel. Such a pair adds nothing to the overlap
sums, but its boundary counts are summed like any other pair's (two disjoint
objects side by side have boundaries within tolerance of each other). The
boundary metrics reuse this overlap assignment. Ties between optimal
assignments are broken in a way that depends only on the masks (objects are
ordered by their first pixel in raster order, and the solved orientation of
the F matrix does not depend on which input is the prediction), so
relabelling ids never changes a result and swapping prediction and ground
truth exactly swaps precision and recall.
Where optimal assignments tie (typically which unmatched objects are paired
with zero F), the authors' ``munkres`` may pick another one; overlap metrics
do not depend on the choice, boundary metrics can.

Overlap (pixels):
* ``overlap_P/R/F`` (Xie et al.): P = Σ_matched |S_i ∩ Ŝ_j| / Σ_i |S_i|,
  R = Σ_matched |S_i ∩ Ŝ_j| / Σ_j |Ŝ_j|, F = 2PR / (P + R).
* ``overlap_Pn/Rn/Fn`` (object size normalised, the paper's OSN):
  P_n = Σ_matched P_ij / N, R_n = Σ_matched R_ij / M, F_n = Σ_matched F_ij / max(M, N).

Boundary (the authors' ``boundary_overlap`` / ``seg2bmap``): B(S) is the
outer contour of the binary mask S as ``cv2.findContours(S, RETR_EXTERNAL,
CHAIN_APPROX_NONE)`` traces it and ``cv2.drawContours(…, thickness=1)`` draws
it. Equivalently (``object_boundaries``): the pixels of S with a 4-neighbour in
the *outside* of S, the 4-connected component of the complement that reaches
past the image frame. So the image frame is part of a boundary (OpenCV pads the
image with zeros; a mask covering the whole image has the frame as boundary),
rims of holes are not, and neither is a part of S nested inside a hole of S.
The tolerance is a disk (``skimage.morphology.disk``) of radius
ceil(0.003 × image diagonal) px, 3 px at 640×480, applied with ``cv2.dilate``.
For an assigned pair, boundary precision = |B(S_i) ∩ dilate(B(Ŝ_j))| / |B(S_i)|
and recall = |B(Ŝ_j) ∩ dilate(B(S_i))| / |B(Ŝ_j)|; ``boundary_P/R/F`` pool
these counts over the assigned pairs and divide by all predicted / all
ground-truth boundary pixels; ``boundary_Pn/Rn/Fn`` average the per-pair values
as for overlap. Every non-empty mask has boundary pixels, so no ratio is 0/0.

``F@.75`` = #{matched pairs with F_ij ≥ 0.75} / M (Ochs et al.; the fraction
of objects segmented correctly) and ``Fn@.75`` = the same count / max(M, N),
which also penalises false positives. The paper writes ≥ 0.75; the authors'
reference code uses > 0.75. This module follows the paper and tests the
threshold exactly, in integers (8·|∩| ≥ 3·(|S_i| + |Ŝ_j|)).

Edge cases (every key gets a value, overlap and boundary alike):
* no prediction, ground truth present: every P = 1, R = 0, F = 0; F@.75 = Fn@.75 = 0;
* prediction, no ground truth: every P = 0, R = 1, F = 0; F@.75 = Fn@.75 = 0
  (F@.75 is 0/0 here; it is set to 0 because predicting objects in an empty
  scene is a failure, consistent with F = 0);
* neither: every metric is 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import cv2
import numpy as np
from scipy import ndimage
from scipy.optimize import linear_sum_assignment
from skimage.morphology import disk

from .types import InputError, validate_labels

METRIC_KEYS: tuple[str, ...] = (
    "overlap_P", "overlap_R", "overlap_F",
    "boundary_P", "boundary_R", "boundary_F",
    "overlap_Pn", "overlap_Rn", "overlap_Fn",
    "boundary_Pn", "boundary_Rn", "boundary_Fn",
    "F@.75", "Fn@.75",
)
BOUNDARY_TOLERANCE_FRACTION = 0.003  # of the image diagonal (Xie et al.)


# --------------------------------------------------------------------------- matching
@dataclass
class _Matching:
    """The overlap statistics and assignment of one (pred, gt) pair.

    ``pred``/``gt``: int64 H×W compact labels (0 = background, 1..N / 1..M,
    ordered by first pixel in raster order). ``inter``: int64 N×M intersection
    counts; ``pred_size``/``gt_size``: int64 N / M; ``rows``/``cols``: indices
    (0-based) of the min(N, M) assigned pairs (an intersection may be 0).
    """

    pred: np.ndarray
    gt: np.ndarray
    inter: np.ndarray
    pred_size: np.ndarray
    gt_size: np.ndarray
    rows: np.ndarray
    cols: np.ndarray

    @property
    def n(self) -> int:
        return int(self.pred_size.size)

    @property
    def m(self) -> int:
        return int(self.gt_size.size)


def _compact(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """uint16 H×W → (int64 H×W with ids 1..K ordered by first pixel, K)."""
    flat = labels.ravel()
    size = flat.size
    first = np.full(int(flat.max()) + 1 if size else 1, size, dtype=np.int64)
    np.minimum.at(first, flat, np.arange(size, dtype=np.int64))  # first pixel of every raw id
    first[0] = size
    present = np.flatnonzero(first < size)
    k = int(present.size)
    if k == 0:
        return np.zeros(labels.shape, dtype=np.int64), 0
    lut = np.zeros(first.size, dtype=np.int64)
    lut[present[np.argsort(first[present], kind="stable")]] = np.arange(1, k + 1)
    return np.take(lut, flat).reshape(labels.shape), k


def _assign(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row/column indices of a maximum-Σf assignment of the N×M matrix ``f``.

    Solved on whichever of f and fᵀ comes first in a fixed order (shape, then
    bytes), so that swapping the two inputs gives the transposed matching
    even among tied optima.
    """
    ft = np.ascontiguousarray(f.T)
    fc = np.ascontiguousarray(f)
    use_t = ft.shape < fc.shape or (ft.shape == fc.shape and ft.tobytes() < fc.tobytes())
    if use_t:
        c, r = linear_sum_assignment(ft, maximize=True)
    else:
        r, c = linear_sum_assignment(fc, maximize=True)
    order = np.argsort(r, kind="stable")
    return r[order], c[order]


def _check_pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(gt, np.ndarray) or gt.ndim not in (2, 3):
        raise InputError("gt", f"expected an integer H×W label image, got {type(gt).__name__}")
    gt = validate_labels(gt, gt.shape[:2], "gt")
    pred = validate_labels(pred, gt.shape, "pred")
    return pred, gt


def _match(pred: np.ndarray, gt: np.ndarray) -> _Matching:
    pred, gt = _check_pair(pred, gt)
    cp, n = _compact(pred)
    cg, m = _compact(gt)
    table = np.bincount((cp * (m + 1) + cg).ravel(), minlength=(n + 1) * (m + 1)).reshape(n + 1, m + 1)
    inter = table[1:, 1:]
    pred_size = table[1:, :].sum(axis=1)
    gt_size = table[:, 1:].sum(axis=0)
    rows = cols = np.zeros(0, dtype=np.int64)
    if n and m:
        f = 2.0 * inter / (pred_size[:, None] + gt_size[None, :])
        rows, cols = _assign(f)
    return _Matching(cp, cg, inter, pred_size, gt_size, rows, cols)


# --------------------------------------------------------------------------- helpers
def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den else 1.0


def _hmean(p: np.ndarray | float, r: np.ndarray | float) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    s = p + r
    return np.divide(2.0 * p * r, s, out=np.zeros_like(s), where=s > 0)


def _empty_case(n: int, m: int) -> dict[str, float] | None:
    if n and m:
        return None
    if n == 0 and m == 0:
        p, r, f, at = 1.0, 1.0, 1.0, 1.0
    elif n == 0:
        p, r, f, at = 1.0, 0.0, 0.0, 0.0
    else:
        p, r, f, at = 0.0, 1.0, 0.0, 0.0
    out: dict[str, float] = {}
    for kind in ("overlap", "boundary"):
        for suffix in ("", "n"):
            out[f"{kind}_P{suffix}"] = p
            out[f"{kind}_R{suffix}"] = r
            out[f"{kind}_F{suffix}"] = f
    out["F@.75"] = at
    out["Fn@.75"] = at
    return {k: out[k] for k in METRIC_KEYS}


def _n_at_75(mt: _Matching) -> int:
    i = mt.inter[mt.rows, mt.cols]
    a = mt.pred_size[mt.rows] + mt.gt_size[mt.cols]
    return int(np.count_nonzero(8 * i >= 3 * a))  # F = 2i/a ≥ 3/4, exactly


def _overlap(mt: _Matching) -> dict[str, float]:
    n, m = mt.n, mt.m
    i = mt.inter[mt.rows, mt.cols].astype(np.float64)
    p_ij = i / mt.pred_size[mt.rows]
    r_ij = i / mt.gt_size[mt.cols]
    f_ij = 2.0 * i / (mt.pred_size[mt.rows] + mt.gt_size[mt.cols])
    tp = float(i.sum())
    p = tp / float(mt.pred_size.sum())
    r = tp / float(mt.gt_size.sum())
    count = _n_at_75(mt)
    return {
        "overlap_P": p, "overlap_R": r, "overlap_F": float(_hmean(p, r)),
        "overlap_Pn": float(p_ij.sum()) / n, "overlap_Rn": float(r_ij.sum()) / m,
        "overlap_Fn": float(f_ij.sum()) / max(n, m),
        "F@.75": count / m, "Fn@.75": count / max(n, m),
    }


def boundary_tolerance(shape: tuple[int, int]) -> int:
    """Tolerance radius in pixels: ceil(0.003 × diagonal), 3 at 480×640, at least 1."""
    h, w = int(shape[0]), int(shape[1])
    # the authors' np.ceil(0.003 * np.linalg.norm(shape)), with the same rounding
    return max(1, math.ceil(BOUNDARY_TOLERANCE_FRACTION * math.sqrt(float(h * h + w * w))))


def boundary_labels(labels: np.ndarray) -> np.ndarray:
    """Integer H×W → same dtype H×W keeping each object's boundary pixels, 0 elsewhere.

    A boundary pixel belongs to an object and has a 4-neighbour (inside the
    image) with another label. (The contour maps of ``uncertainty``; the
    boundary metrics use ``object_boundaries``.)
    """
    edge = np.zeros(labels.shape, dtype=bool)
    dx = labels[:, 1:] != labels[:, :-1]
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    dy = labels[1:, :] != labels[:-1, :]
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    return np.where(edge, labels, 0).astype(labels.dtype, copy=False)


def _outer_boundaries(cl: np.ndarray, k: int) -> tuple[np.ndarray, list]:
    """Compact int64 labels (ids 1..k) → (int64 H×W of each object's outer contour pixels, bounding boxes).

    Per object, within its bounding box padded by one pixel of complement: the
    complement's 4-connected components; the one holding the padding is the
    outside. When it is the only one (no holes, the usual case) the outside is
    the whole complement.
    """
    out = np.zeros(cl.shape, dtype=np.int64)
    boxes = ndimage.find_objects(cl, max_label=k)
    for i, box in enumerate(boxes, 1):
        if box is None:
            continue
        sub = cl[box] == i
        comp = np.ones((sub.shape[0] + 2, sub.shape[1] + 2), dtype=np.uint8)
        comp[1:-1, 1:-1] = ~sub
        n_comp, lab = cv2.connectedComponents(comp, connectivity=4)
        outside = comp.view(bool) if n_comp <= 2 else lab == lab[0, 0]
        edge = outside[:-2, 1:-1] | outside[2:, 1:-1] | outside[1:-1, :-2] | outside[1:-1, 2:]
        edge &= sub
        out[box][edge] = i
    return out, boxes


def object_boundaries(labels: np.ndarray) -> np.ndarray:
    """Integer H×W → same dtype H×W keeping each object's outer contour pixels, 0 elsewhere.

    The boundary of the metrics (module docstring): for object k, the union of
    what the authors' ``seg2bmap(labels == k)`` draws, i.e. the pixels of k with
    a 4-neighbour in the outside of k (outside the image included).
    """
    ids = np.unique(labels)
    ids = ids[ids != 0]
    compact = np.searchsorted(ids, labels).astype(np.int64) + 1
    compact[labels == 0] = 0
    b, _ = _outer_boundaries(compact, int(ids.size))
    return np.concatenate([np.zeros(1, ids.dtype), ids])[b].astype(labels.dtype, copy=False)


def _boundary(mt: _Matching) -> dict[str, float]:
    n, m = mt.n, mt.m
    bp, boxes_p = _outer_boundaries(mt.pred, n)
    bg, boxes_g = _outer_boundaries(mt.gt, m)
    bp_size = np.bincount(bp.ravel(), minlength=n + 1)[1:]
    bg_size = np.bincount(bg.ravel(), minlength=m + 1)[1:]
    kernel = disk(boundary_tolerance(mt.pred.shape)).astype(np.uint8)
    tp_p = np.zeros(mt.rows.size)
    tp_r = np.zeros(mt.rows.size)
    for k, (i, j) in enumerate(zip(mt.rows.tolist(), mt.cols.tolist())):
        sp, sg = boxes_p[i], boxes_g[j]
        # every boundary pixel of both objects lies in this box, so dilating inside it is exact
        box = tuple(slice(min(a.start, b.start), max(a.stop, b.stop)) for a, b in zip(sp, sg))
        p_map = (bp[box] == i + 1).view(np.uint8)
        g_map = (bg[box] == j + 1).view(np.uint8)
        tp_p[k] = np.count_nonzero(p_map & cv2.dilate(g_map, kernel))
        tp_r[k] = np.count_nonzero(g_map & cv2.dilate(p_map, kernel))
    den_p = bp_size[mt.rows].astype(np.float64)
    den_r = bg_size[mt.cols].astype(np.float64)
    p_ij = np.divide(tp_p, den_p, out=np.ones_like(tp_p), where=den_p > 0)
    r_ij = np.divide(tp_r, den_r, out=np.ones_like(tp_r), where=den_r > 0)
    p = _ratio(tp_p.sum(), bp_size.sum())
    r = _ratio(tp_r.sum(), bg_size.sum())
    return {
        "boundary_P": p, "boundary_R": r, "boundary_F": float(_hmean(p, r)),
        "boundary_Pn": float(p_ij.sum()) / n, "boundary_Rn": float(r_ij.sum()) / m,
        "boundary_Fn": float(_hmean(p_ij, r_ij).sum()) / max(n, m),
    }


# --------------------------------------------------------------------------- public API
def frame_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """All metrics (``METRIC_KEYS``, floats in [0, 1]) of one predicted vs ground-truth label image.

    ``pred``, ``gt``: integer H×W label images of the same shape (0 = background).
    """
    mt = _match(pred, gt)
    empty = _empty_case(mt.n, mt.m)
    if empty is not None:
        return empty
    out = _overlap(mt)
    out.update(_boundary(mt))
    return {k: out[k] for k in METRIC_KEYS}


def overlap_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """The overlap keys and F@.75 / Fn@.75 of ``frame_metrics``, without the boundary work."""
    mt = _match(pred, gt)
    empty = _empty_case(mt.n, mt.m)
    if empty is not None:
        return {k: v for k, v in empty.items() if not k.startswith("boundary")}
    return _overlap(mt)


SCORE_TARGETS = ("paper", "objects")


def graph_score_target(pred: np.ndarray, gt: np.ndarray, kind: str = "paper") -> float:
    """SGS-Net regression target of a candidate segmentation.

    ``kind``: ``"paper"`` = 0.8·overlap_F + 0.2·F@.75 (the paper's); ``"objects"`` =
    0.5·overlap_Fn + 0.5·Fn@.75, the object-normalised measures RICE is judged by: pixel-pooled F
    barely moves when one of several objects is cut in two, merged with a neighbour or joined by
    a false positive (each counts by its pixels), while the normalised ones count objects.
    ``pred``, ``gt``: integer H×W label images. About a few milliseconds at 640×480
    (one contingency table by ``np.bincount``, no boundary maps).
    """
    o = overlap_metrics(pred, gt)
    if kind == "paper":
        return 0.8 * o["overlap_F"] + 0.2 * o["F@.75"]
    if kind == "objects":
        return 0.5 * o["overlap_Fn"] + 0.5 * o["Fn@.75"]
    raise ValueError(f"unknown score target {kind!r}; one of {', '.join(SCORE_TARGETS)}")


def dataset_metrics(pairs: Iterable[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """Mean over frames of every ``frame_metrics`` key; ``pairs`` yields (pred, gt)."""
    return mean_metrics(frame_metrics(p, g) for p, g in pairs)


def mean_metrics(rows: Iterable[dict[str, float]]) -> dict[str, float]:
    """Mean of each ``METRIC_KEYS`` entry over per-frame metric dicts (at least one)."""
    total = dict.fromkeys(METRIC_KEYS, 0.0)
    count = 0
    for row in rows:
        for k in METRIC_KEYS:
            total[k] += float(row[k])
        count += 1
    if count == 0:
        raise ValueError("no frames to average")
    return {k: v / count for k, v in total.items()}
