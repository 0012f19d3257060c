"""Contour uncertainty and per-object confidence from the leaves of the sample tree.

Each leaf is one sampled trajectory of perturbations. Per leaf, the object
contours (1-px boundaries, dilated by a disk of radius 3 px as in the paper's
code) form a binary map; the per-pixel mean over leaves is the *contour mean*
and the (population) standard deviation the *contour uncertainty*: contours
present in every leaf are certain (std 0), contours only some leaves drew are
uncertain (paper appendix, Algorithm 2 uses them to pick what to grasp).
With ``weights`` (e.g. SGS-Net leaf scores) both are weighted, and the std is
the square root of the weighted variance (the reference returns a variance).
"""

from __future__ import annotations

from typing import Optional, Sequence

import cv2
import numpy as np

from .graph import Mask, SegGraph
from .metrics import boundary_labels

DILATION_RADIUS = 3


def contour_map(labels: np.ndarray, radius: int = DILATION_RADIUS) -> np.ndarray:
    """bool H×W: inner boundaries of every object, dilated by a disk of ``radius`` px."""
    # = skimage's find_boundaries(connectivity=1, mode="inner") & (labels > 0); 0.34 vs 4.3 ms at 640×480
    b = boundary_labels(labels) > 0
    if radius > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        b = cv2.dilate(b.view(np.uint8), k).astype(bool)
    return b


def contour_statistics(graphs: Sequence[SegGraph], weights: Optional[Sequence[float]] = None,
                       radius: int = DILATION_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """(contour mean, contour std), float32 H×W in [0, 1], over the given leaf graphs."""
    if not graphs:
        raise ValueError("need at least one graph")
    w = np.ones(len(graphs)) if weights is None else np.clip(np.asarray(weights, dtype=np.float64), 0, None)
    if w.sum() <= 0:
        w = np.ones(len(graphs))
    w = w / w.sum()
    mean = np.zeros(graphs[0].hw, dtype=np.float64)
    sq = np.zeros_like(mean)
    for g, wi in zip(graphs, w):
        c = contour_map(g.labels, radius).astype(np.float64)
        mean += wi * c
        sq += wi * c  # c² = c for a binary map
    var = np.clip(sq - mean * mean, 0.0, None)
    return mean.astype(np.float32), np.sqrt(var).astype(np.float32)


def object_confidence(mask: Mask, leaves: Sequence[SegGraph], iou: float = 0.9,
                      weights: Optional[Sequence[float]] = None) -> float:
    """(Weighted) fraction of the graphs containing a mask with IoU ≥ ``iou`` with ``mask``."""
    if not leaves:
        return 1.0
    w = np.ones(len(leaves)) if weights is None else np.clip(np.asarray(weights, dtype=np.float64), 0, None)
    if w.sum() <= 0:
        w = np.ones(len(leaves))
    hit = np.array([mask.key in g.keyset or any(mask.iou(m) >= iou for m in g.masks) for g in leaves], float)
    return float((w * hit).sum() / w.sum())


def score_weights(scores: Sequence[float], temperature: float) -> np.ndarray:
    """Softmax weights exp((s − max s) / T) of SGS-Net scores: a posterior over the graphs the
    search weighed (T → 0: the best graph alone; large T: all alike)."""
    s = np.asarray(scores, dtype=np.float64)
    if temperature <= 0:
        return (s >= s.max()).astype(np.float64)
    return np.exp((s - s.max()) / temperature)


ESTIMATORS = ("leaves", "scored", "evidence")


def estimator_graphs(tree, estimator: str, temperature: float = 0.03) -> tuple[list[SegGraph], Optional[np.ndarray]]:
    """The graphs (and weights) an estimator takes the uncertainty over: ``"leaves"`` (the paper)
    or ``"scored"`` / ``"evidence"`` (every graph SGS-Net weighed, ``score_weights(·, temperature)``)."""
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown uncertainty estimator {estimator!r} (one of {ESTIMATORS})")
    if estimator in ("scored", "evidence"):
        graphs, scores = weighed_graphs(tree)
        return graphs, score_weights(scores, temperature)
    return [tree.nodes[i].graph for i in tree.leaves()], None


def weighed_graphs(tree) -> tuple[list[SegGraph], list[float]]:
    """Every graph SGS-Net scored in a sample tree: its nodes and the children it turned down."""
    nodes = list(tree.nodes) + list(getattr(tree, "rejected", []))
    return [n.graph for n in nodes], [float(n.score) for n in nodes]


PROB_FLOOR = 1e-6  # ln p of the calibration is taken at ≥ this


def doubted_confidence(share: float, doubts: Sequence[float],
                       calibration: Optional[Sequence[float]] = None) -> float:
    """The ``evidence`` estimator's object confidence: the (weighted) share of the graphs that
    hold the mask times the probability that none of the SO-Nets' doubts about it is right,
    p = share · Π(1 − doubt) (DeleteNet's p(not an object), SplitNet's best cut, the best merge).
    The SO-Nets' probabilities are not calibrated for this product (it runs low), so with
    ``calibration`` = (a, b), fitted on validation frames (``fit_calibration``), the answer is
    sigmoid(a · ln p + b): the same order of objects, a probability of being right."""
    d = np.clip(np.asarray(doubts, dtype=np.float64), 0.0, 1.0)
    p = float(share * np.prod(1.0 - d))
    if calibration is None:
        return p
    a, b = (float(v) for v in calibration)
    return float(1.0 / (1.0 + np.exp(-(a * np.log(max(p, PROB_FLOOR)) + b))))


def fit_calibration(raw: Sequence[float], right: Sequence[bool]) -> tuple[float, float]:
    """(a, b) of sigmoid(a · ln p + b) that maximise the likelihood of ``right`` (Platt scaling of
    ln p, by scipy's L-BFGS-B; a ≥ 0 keeps the order); (1, 0) when one class is empty."""
    from scipy.optimize import minimize

    x = np.log(np.maximum(np.asarray(raw, dtype=np.float64), PROB_FLOOR))
    y = np.asarray(right, dtype=np.float64)
    if y.size == 0 or y.min() == y.max():
        return 1.0, 0.0

    def nll(w: np.ndarray) -> tuple[float, np.ndarray]:
        z = w[0] * x + w[1]
        q = 1.0 / (1.0 + np.exp(-z))
        loss = float(np.sum(np.logaddexp(0.0, z) - y * z))
        g = q - y
        return loss, np.array([float(g @ x), float(g.sum())])

    res = minimize(nll, np.array([1.0, 0.0]), jac=True, method="L-BFGS-B", bounds=[(0.0, None), (None, None)])
    return float(res.x[0]), float(res.x[1])


def doubted_uncertainty(contour_std: np.ndarray, doubt_map: np.ndarray) -> np.ndarray:
    """The ``evidence`` estimator's pixel uncertainty: the contour std over the graphs, or, where
    larger, the SO-Nets' doubt map (``OpContext.mask_doubts``: SplitNet's boundary probability
    inside the refined masks, a boundary the network sees but the result does not draw; the Add
    op's p(object) on uncovered foreground, an object the result lacks), dilated like the contours."""
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * DILATION_RADIUS + 1, 2 * DILATION_RADIUS + 1))
    return np.maximum(contour_std, cv2.dilate(np.asarray(doubt_map, np.float32), k)).astype(np.float32)
