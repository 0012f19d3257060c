"""Overlap / boundary P/R/F, OSN variants and F@.75 (rice_engine.metrics)."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment
from skimage.morphology import disk
from skimage.segmentation import find_boundaries

from rice_engine.data.loaders import read_label_png

from rice_engine.metrics import (
    METRIC_KEYS,
    boundary_labels,
    boundary_tolerance,
    dataset_metrics,
    frame_metrics,
    graph_score_target,
    object_boundaries,
    overlap_metrics,
)
from rice_engine.types import InputError


def paint(*rects: tuple[int, tuple[int, int, int, int]], shape=(10, 10)) -> np.ndarray:
    """uint16 label image; each rect is (id, (y0, y1, x0, x1)) with inclusive bounds, painted in order."""
    a = np.zeros(shape, np.uint16)
    for i, (y0, y1, x0, x1) in rects:
        a[y0:y1 + 1, x0:x1 + 1] = i
    return a


# Ground truth for the hand-computed cases: two 4×4 squares touching at one corner.
# A = rows 1-4, cols 1-4 (16 px); B = rows 5-8, cols 5-8 (16 px). Each has a
# 12-px boundary ring. 10×10 → diagonal 14.1 px → tolerance ceil(0.042) = 1 px
# (a 3×3 cross).
GT = paint((1, (1, 4, 1, 4)), (2, (5, 8, 5, 8)))


def check(got: dict[str, float], want: dict[str, float]) -> None:
    assert set(got) == set(METRIC_KEYS)
    for k, v in want.items():
        assert got[k] == pytest.approx(v, abs=1e-12), k


def test_keys_and_tolerance() -> None:
    assert list(frame_metrics(GT, GT)) == list(METRIC_KEYS)
    assert boundary_tolerance((480, 640)) == 3  # ceil(0.003 × 800) = ceil(2.4)
    assert boundary_tolerance((10, 10)) == 1
    assert boundary_tolerance((1080, 1920)) == 7  # ceil(0.003 × 2202.9) = ceil(6.6)


def test_merge_two_objects() -> None:
    # One predicted mask = A ∪ B (32 px). Matched with A (or B, a tie with equal numbers):
    # |∩| = 16 → P_ij = 16/32, R_ij = 1, F_ij = 2·16/(32+16) = 2/3.
    # P = 16/32, R = 16/32, F = .5; P_n = .5/1, R_n = 1/2, F_n = (2/3)/2 = 1/3; no F_ij ≥ .75.
    # Boundary: B(pred) = both rings (24 px, the corner pixels still see outside).
    # B's ring is > 1 px from A's ring (the corners are √2 apart), so precision 12/24,
    # recall 12/12; pooled: P = 12/24, R = 12/(12+12).
    pred = paint((3, (1, 4, 1, 4)), (3, (5, 8, 5, 8)))
    check(frame_metrics(pred, GT), {
        "overlap_P": .5, "overlap_R": .5, "overlap_F": .5,
        "overlap_Pn": .5, "overlap_Rn": .5, "overlap_Fn": 1 / 3,
        "boundary_P": .5, "boundary_R": .5, "boundary_F": .5,
        "boundary_Pn": .5, "boundary_Rn": .5, "boundary_Fn": 1 / 3,
        "F@.75": 0.0, "Fn@.75": 0.0,
    })


def test_split_one_object() -> None:
    # Pred: A (id 5), B split into B1 = cols 5-6 (id 7, 8 px) and B2 = cols 7-8 (id 9, 8 px).
    # N = 3, M = 2. Matches: A↔A (F=1) and B1↔B (|∩|=8, P=1, R=.5, F=16/24=2/3), B2 unmatched.
    # Overlap: P = (16+8)/32 = .75, R = 24/32 = .75, F = .75;
    #   P_n = (1+1)/3, R_n = (1+.5)/2 = .75, F_n = (1+2/3)/3 = 5/9; F@.75 = 1/2, F_n@.75 = 1/3.
    # Boundary: all 8 px of B1 are boundary and lie within 1 px of B's ring → precision 1;
    #   B's ring pixels in cols 5-7 (8 of 12) are within 1 px of B1 → recall 2/3, F = .8.
    #   Pooled: P = (12+8)/(12+8+8) = 5/7, R = (12+8)/24 = 5/6, F = 10/13.
    #   P_n = (1+1)/3, R_n = (1+2/3)/2 = 5/6, F_n = (1+.8)/3 = .6.
    pred = paint((5, (1, 4, 1, 4)), (7, (5, 8, 5, 6)), (9, (5, 8, 7, 8)))
    m = frame_metrics(pred, GT)
    check(m, {
        "overlap_P": .75, "overlap_R": .75, "overlap_F": .75,
        "overlap_Pn": 2 / 3, "overlap_Rn": .75, "overlap_Fn": 5 / 9,
        "boundary_P": 5 / 7, "boundary_R": 5 / 6, "boundary_F": 10 / 13,
        "boundary_Pn": 2 / 3, "boundary_Rn": 5 / 6, "boundary_Fn": .6,
        "F@.75": .5, "Fn@.75": 1 / 3,
    })
    # SGS-Net target: .8·.75 + .2·.5; the object-normalised one .5·5/9 + .5·1/3
    assert graph_score_target(pred, GT) == pytest.approx(0.7)
    assert graph_score_target(pred, GT, "objects") == pytest.approx(4 / 9)
    with pytest.raises(ValueError, match="unknown score target"):
        graph_score_target(pred, GT, "f1")


def test_objects_target_counts_a_cut_object_where_pooled_f_barely_moves() -> None:
    """One of six equal objects cut in two: the paper's target keeps most of its score (pixels are
    nearly all matched), the object-normalised one loses a sixth or more (issue #25's judge target)."""
    gt = np.zeros((40, 60), np.uint16)
    for k in range(6):
        r, c = divmod(k, 3)
        gt[2 + 19 * r:18 + 19 * r, 2 + 19 * c:18 + 19 * c] = k + 1
    cut = gt.copy()
    cut[2:18, 10:18][gt[2:18, 10:18] == 1] = 7
    # paper: 1 − (.8·11/12 + .2·5/6) = 1/10; objects: 1 − (.5·(5 + 2/3)/7 + .5·5/7) = 5/21
    paper = 1 - graph_score_target(cut, gt)
    objects = 1 - graph_score_target(cut, gt, "objects")
    assert paper == pytest.approx(0.1) and objects == pytest.approx(5 / 21)
    assert objects > 1 / 6 > paper
    assert graph_score_target(gt, gt, "objects") == 1.0


def test_miss_one_object() -> None:
    # Pred: A only. P = 16/16, R = 16/32, F = 2/3; P_n = 1, R_n = 1/2, F_n = 1/2;
    # F@.75 = 1/2, F_n@.75 = 1/2. Boundary: 12/12 and 12/24, the same numbers.
    pred = paint((1, (1, 4, 1, 4)))
    check(frame_metrics(pred, GT), {
        "overlap_P": 1, "overlap_R": .5, "overlap_F": 2 / 3,
        "overlap_Pn": 1, "overlap_Rn": .5, "overlap_Fn": .5,
        "boundary_P": 1, "boundary_R": .5, "boundary_F": 2 / 3,
        "boundary_Pn": 1, "boundary_Rn": .5, "boundary_Fn": .5,
        "F@.75": .5, "Fn@.75": .5,
    })


def test_false_positive() -> None:
    # Pred: A, B and C = rows 0-1, cols 8-9 (4 px in the image corner, overlapping nothing).
    # Overlap: P = 32/36 = 8/9, R = 1, F = 16/17; P_n = 2/3, R_n = 1, F_n = 2/3;
    #   F@.75 = 2/2 (false positives are not penalised), F_n@.75 = 2/3.
    # Boundary: the image frame counts as outside (the authors' seg2bmap), so all 4 px of C
    #   are boundary: P = 24/28 = 6/7, R = 1, F = 12/13; P_n = 2/3, R_n = 1, F_n = 2/3.
    pred = paint((1, (1, 4, 1, 4)), (2, (5, 8, 5, 8)), (3, (0, 1, 8, 9)))
    check(frame_metrics(pred, GT), {
        "overlap_P": 8 / 9, "overlap_R": 1, "overlap_F": 16 / 17,
        "overlap_Pn": 2 / 3, "overlap_Rn": 1, "overlap_Fn": 2 / 3,
        "boundary_P": 6 / 7, "boundary_R": 1, "boundary_F": 12 / 13,
        "boundary_Pn": 2 / 3, "boundary_Rn": 1, "boundary_Fn": 2 / 3,
        "F@.75": 1, "Fn@.75": 2 / 3,
    })


def test_f_at_075_is_inclusive() -> None:
    # A shifted by one column: |∩| = 12 of 16 → P = R = F = .75 exactly. The paper's ≥
    # counts it (the reference code's > would not). Boundary rings are ≤ 1 px apart → 1.
    gt = paint((1, (1, 4, 1, 4)))
    pred = paint((4, (1, 4, 2, 5)))
    check(frame_metrics(pred, gt), {
        "overlap_P": .75, "overlap_R": .75, "overlap_F": .75, "overlap_Fn": .75,
        "boundary_P": 1, "boundary_R": 1, "boundary_Fn": 1,
        "F@.75": 1, "Fn@.75": 1,
    })
    # Shifted by two columns: F = .5 → not counted.
    assert frame_metrics(paint((4, (1, 4, 3, 6))), gt)["F@.75"] == 0.0


def test_boundary_tolerance_at_full_resolution() -> None:
    # A 640×480 disk shifted by 3 px keeps boundary P = R = 1 (3-px tolerance), 4 px does not.
    yy, xx = np.mgrid[:480, :640]
    gt = ((yy - 240) ** 2 + (xx - 320) ** 2 <= 80 ** 2).astype(np.uint16)
    near = ((yy - 240) ** 2 + (xx - 323) ** 2 <= 80 ** 2).astype(np.uint16) * 9
    far = ((yy - 240) ** 2 + (xx - 324) ** 2 <= 80 ** 2).astype(np.uint16) * 9
    assert frame_metrics(near, gt)["boundary_F"] == 1.0
    assert frame_metrics(far, gt)["boundary_F"] < 1.0


def test_edge_cases() -> None:
    empty = np.zeros_like(GT)
    none_pred = frame_metrics(empty, GT)
    for k in METRIC_KEYS:
        if k.endswith(("_P", "_Pn")):
            assert none_pred[k] == 1.0, k
        else:
            assert none_pred[k] == 0.0, k  # R, F, F@.75, Fn@.75
    none_gt = frame_metrics(GT, empty)
    for k in METRIC_KEYS:
        if k.endswith(("_R", "_Rn")):
            assert none_gt[k] == 1.0, k
        else:
            assert none_gt[k] == 0.0, k  # P, F, and F@.75 = 0 by convention
    assert frame_metrics(empty, empty) == dict.fromkeys(METRIC_KEYS, 1.0)
    assert graph_score_target(empty, GT) == 0.0
    assert graph_score_target(empty, empty) == 1.0


def test_assigned_pair_without_overlap_counts_for_boundary() -> None:
    # Pred and GT objects side by side, touching but disjoint. The assignment pairs them
    # (F = 0); as in the authors' code their boundary counts are summed anyway: the 4 px of
    # each ring along the shared edge (GT col 4, pred col 5) are within 1 px of the other ring.
    gt = paint((1, (1, 4, 1, 4)))
    pred = paint((2, (1, 4, 5, 8)))
    check(frame_metrics(pred, gt), {
        "overlap_P": 0, "overlap_R": 0, "overlap_F": 0, "overlap_Fn": 0,
        "boundary_P": 1 / 3, "boundary_R": 1 / 3, "boundary_F": 1 / 3,
        "boundary_Pn": 1 / 3, "boundary_Rn": 1 / 3, "boundary_Fn": 1 / 3,
        "F@.75": 0, "Fn@.75": 0,
    })


def test_image_frame_is_a_boundary() -> None:
    full = np.ones((10, 10), np.uint16)
    assert frame_metrics(full, full) == dict.fromkeys(METRIC_KEYS, 1.0)
    # The whole-image mask's boundary is the 36-px frame. Matched with A (or B, symmetric):
    # frame pixels within 1 px of A's ring: row 0 and col 0 next to A, 8 → P = 8/36;
    # A's ring pixels next to the frame: its top row and left column, 7 → R_ij = 7/12.
    m = frame_metrics(full, GT)
    f_ij = 2 * (2 / 9) * (7 / 12) / (2 / 9 + 7 / 12)
    check(m, {"boundary_P": 2 / 9, "boundary_R": 7 / 24, "boundary_Pn": 2 / 9, "boundary_Rn": 7 / 24,
              "boundary_Fn": f_ij / 2})
    assert np.array_equal(object_boundaries(full) > 0, np.pad(np.zeros((8, 8), bool), 1, constant_values=True))


def test_bad_input() -> None:
    with pytest.raises(InputError) as e:
        frame_metrics(np.zeros((10, 11), np.uint16), GT)
    assert e.value.field == "pred"
    with pytest.raises(InputError):
        frame_metrics(GT.astype(np.float32), GT)
    with pytest.raises(ValueError):
        dataset_metrics([])


def test_dataset_metrics_is_the_frame_mean() -> None:
    preds = [paint((3, (1, 4, 1, 4)), (3, (5, 8, 5, 8))), GT, paint((1, (1, 4, 1, 4)))]
    rows = [frame_metrics(p, GT) for p in preds]
    mean = dataset_metrics((p, GT) for p in preds)
    for k in METRIC_KEYS:
        assert mean[k] == pytest.approx(sum(r[k] for r in rows) / 3)
    assert mean["F@.75"] == pytest.approx((0 + 1 + .5) / 3)


def test_accepts_other_integer_dtypes_and_large_ids() -> None:
    pred = paint((60000, (1, 4, 1, 4)), (7, (5, 8, 5, 6)), (9, (5, 8, 7, 8))).astype(np.int32)
    assert frame_metrics(pred, GT.astype(np.uint8))["Fn@.75"] == pytest.approx(1 / 3)


# --------------------------------------------------------------------------- properties
@st.composite
def label_images(draw, shape: tuple[int, int]) -> np.ndarray:
    """A few painted rectangles with arbitrary ids (overlaps cut earlier ones)."""
    h, w = shape
    a = np.zeros(shape, np.uint16)
    for _ in range(draw(st.integers(0, 5))):
        y0, x0 = draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1))
        y1, x1 = draw(st.integers(y0, h - 1)), draw(st.integers(x0, w - 1))
        a[y0:y1 + 1, x0:x1 + 1] = draw(st.integers(0, 65535))
    return a


@st.composite
def pairs(draw) -> tuple[np.ndarray, np.ndarray]:
    shape = (draw(st.integers(3, 12)), draw(st.integers(3, 12)))
    gt = draw(label_images(shape))
    if draw(st.booleans()):  # a prediction derived from the GT: a few rectangles painted over it
        pred = gt.copy()
        for _ in range(draw(st.integers(1, 3))):
            y0, x0 = draw(st.integers(0, shape[0] - 1)), draw(st.integers(0, shape[1] - 1))
            pred[y0:y0 + draw(st.integers(1, 4)), x0:x0 + draw(st.integers(1, 4))] = draw(st.integers(0, 9))
    else:
        pred = draw(label_images(shape))
    return pred, gt


def permute_ids(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    ids = np.unique(labels)
    ids = ids[ids != 0]
    new = rng.choice(np.arange(1, 65536), size=ids.size, replace=False)
    lut = np.zeros(65536, np.uint16)
    lut[ids] = new
    return lut[labels]


@settings(max_examples=30, deadline=None)
@given(st.integers(3, 12).flatmap(lambda h: label_images((h, h + 1))))
def test_perfect_prediction_scores_one(gt: np.ndarray) -> None:
    assert frame_metrics(gt, gt) == pytest.approx(dict.fromkeys(METRIC_KEYS, 1.0))


@settings(max_examples=30, deadline=None)
@given(pairs(), st.integers(0, 2**32 - 1))
def test_relabelling_changes_nothing(pair, seed) -> None:
    pred, gt = pair
    rng = np.random.default_rng(seed)
    assert frame_metrics(permute_ids(pred, rng), permute_ids(gt, rng)) == pytest.approx(frame_metrics(pred, gt))


@settings(max_examples=30, deadline=None)
@given(pairs())
def test_swapping_swaps_precision_and_recall(pair) -> None:
    pred, gt = pair
    a = frame_metrics(pred, gt)
    b = frame_metrics(gt, pred)
    for kind in ("overlap", "boundary"):
        for s in ("", "n"):
            assert a[f"{kind}_P{s}"] == pytest.approx(b[f"{kind}_R{s}"])
            assert a[f"{kind}_R{s}"] == pytest.approx(b[f"{kind}_P{s}"])
            assert a[f"{kind}_F{s}"] == pytest.approx(b[f"{kind}_F{s}"])
    assert a["Fn@.75"] == pytest.approx(b["Fn@.75"])
    n, m = len(set(np.unique(pred)) - {0}), len(set(np.unique(gt)) - {0})
    if n and m:  # F@.75 divides the same count by M, resp. N
        assert a["F@.75"] * m == pytest.approx(b["F@.75"] * n)


def brute_force_best_f_sum(pred: np.ndarray, gt: np.ndarray) -> float:
    """Max over all one-to-one matchings of Σ F_ij, by enumeration (a per-mask loop)."""
    pi = [i for i in np.unique(pred) if i]
    gi = [j for j in np.unique(gt) if j]
    f = np.zeros((len(pi), len(gi)))
    for a, i in enumerate(pi):
        for b, j in enumerate(gi):
            inter = np.count_nonzero((pred == i) & (gt == j))
            f[a, b] = 2 * inter / (np.count_nonzero(pred == i) + np.count_nonzero(gt == j))
    if len(pi) > len(gi):
        f = f.T
    best = 0.0
    for cols in itertools.permutations(range(f.shape[1]), f.shape[0]):
        best = max(best, sum(f[r, c] for r, c in enumerate(cols)))
    return best


@settings(max_examples=30, deadline=None)
@given(pairs())
def test_assignment_is_optimal(pair) -> None:
    pred, gt = pair
    n, m = len(set(np.unique(pred)) - {0}), len(set(np.unique(gt)) - {0})
    if not (n and m):
        return
    got = frame_metrics(pred, gt)
    assert got["overlap_Fn"] * max(n, m) == pytest.approx(brute_force_best_f_sum(pred, gt))
    assert overlap_metrics(pred, gt) == pytest.approx({k: v for k, v in got.items() if not k.startswith("boundary")})


@settings(max_examples=30, deadline=None)
@given(st.integers(3, 12).flatmap(lambda h: label_images((h, 9))))
def test_boundary_matches_skimage(labels: np.ndarray) -> None:
    b = boundary_labels(labels.astype(np.int64))
    for i in np.unique(labels):
        if i:
            mask = labels == i
            want = find_boundaries(mask, connectivity=1, mode="inner") & mask
            assert np.array_equal(b == i, want)


# --------------------------------------------------------------------------- the authors' evaluation
# An independent, deliberately plain re-statement of the authors' evaluation
# (``multilabel_metrics``, ``boundary_overlap`` and ``seg2bmap`` in src/evaluation.py and
# src/util/utilities.py of github.com/chrisdxie/uois; the same in chrisdxie/rice): one binary
# mask at a time on the whole image, boundaries drawn from cv2's outer contours, the tolerance
# disk dilated over the whole image, and every optimal assignment enumerated (the authors'
# munkres picks one of them; which one is an implementation detail). Their objects are the ids
# ≥ 2 (0 background, 1 table); ours are all non-zero ids. F@.75 is counted with ≥ (the paper;
# the authors' code uses >, a documented departure).
def ref_seg2bmap(mask: np.ndarray) -> np.ndarray:
    """uint8 H×W: the 1-px outer contours of a binary mask, drawn as the authors draw them."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return cv2.drawContours(np.zeros(mask.shape, np.uint8), contours, -1, 1, 1)


def ref_optimal_assignments(f: np.ndarray) -> list[list[tuple[int, int]]]:
    """Every assignment of the smaller side of ``f`` (rows × cols) that maximises Σ f, as (row, col) lists."""
    flip = f.shape[0] > f.shape[1]
    g = f.T if flip else f
    r, c = linear_sum_assignment(g, maximize=True)
    best = g[r, c].sum()
    row_max = g.max(axis=1)
    found: list[list[tuple[int, int]]] = []

    def walk(row: int, used: set, total: float, pairs: list) -> None:
        if total + row_max[row:].sum() < best - 1e-9:
            return
        if row == g.shape[0]:
            found.append([(b, a) if flip else (a, b) for a, b in pairs])
            return
        for col in range(g.shape[1]):
            if col not in used:
                walk(row + 1, used | {col}, total + g[row, col], pairs + [(row, col)])

    walk(0, set(), 0.0, [])
    return found


def reference_metrics(pred: np.ndarray, gt: np.ndarray) -> list[dict[str, float]]:
    """The authors' metrics of (pred, gt), one dict per optimal assignment."""
    labels_gt = [i for i in np.unique(gt) if i != 0]
    labels_pred = [j for j in np.unique(pred) if j != 0]
    m, n = len(labels_gt), len(labels_pred)
    if n == 0 or m == 0:
        p, r, f = (1.0, 1.0, 1.0) if n == m else (1.0, 0.0, 0.0) if n == 0 else (0.0, 1.0, 0.0)
        row = {}
        for kind in ("overlap", "boundary"):
            for s in ("", "n"):
                row.update({f"{kind}_P{s}": p, f"{kind}_R{s}": r, f"{kind}_F{s}": f})
        row["F@.75"] = row["Fn@.75"] = 1.0 if n == m else 0.0
        return [row]
    radius = np.ceil(0.003 * np.linalg.norm(gt.shape))
    se = disk(radius)
    gt_masks = [gt == i for i in labels_gt]
    pred_masks = [pred == j for j in labels_pred]
    gt_b = [ref_seg2bmap(x) for x in gt_masks]
    pred_b = [ref_seg2bmap(x) for x in pred_masks]
    gt_dil = [cv2.dilate(b, se, iterations=1) for b in gt_b]
    pred_dil = [cv2.dilate(b, se, iterations=1) for b in pred_b]
    gt_bcount = [int(b.sum()) for b in gt_b]
    pred_bcount = [int(b.sum()) for b in pred_b]
    tp, size_sum, obj_p, obj_r, obj_f = (np.zeros((m, n)) for _ in range(5))
    b_tp_p, b_tp_r, b_p, b_r, b_f = (np.zeros((m, n)) for _ in range(5))
    for i in range(m):
        for j in range(n):
            tp[i, j] = np.count_nonzero(pred_masks[j] & gt_masks[i])
            size_sum[i, j] = np.count_nonzero(pred_masks[j]) + np.count_nonzero(gt_masks[i])
            obj_p[i, j] = tp[i, j] / np.count_nonzero(pred_masks[j])
            obj_r[i, j] = tp[i, j] / np.count_nonzero(gt_masks[i])
            s = obj_p[i, j] + obj_r[i, j]
            obj_f[i, j] = 2 * obj_p[i, j] * obj_r[i, j] / s if s else 0.0
            b_tp_p[i, j] = np.sum(np.logical_and(pred_b[j], gt_dil[i]))
            b_tp_r[i, j] = np.sum(np.logical_and(gt_b[i], pred_dil[j]))
            b_p[i, j] = b_tp_p[i, j] / pred_bcount[j]
            b_r[i, j] = b_tp_r[i, j] / gt_bcount[i]
            s = b_p[i, j] + b_r[i, j]
            b_f[i, j] = 2 * b_p[i, j] * b_r[i, j] / s if s else 0.0
    out = []
    for assignment in ref_optimal_assignments(obj_f):
        idx = tuple(np.array(assignment).T)
        prec = tp[idx].sum() / np.count_nonzero(pred)
        rec = tp[idx].sum() / np.count_nonzero(gt)
        bprec = b_tp_p[idx].sum() / sum(pred_bcount)
        brec = b_tp_r[idx].sum() / sum(gt_bcount)
        detected = int(np.count_nonzero(8 * tp[idx] >= 3 * size_sum[idx]))
        out.append({
            "overlap_P": prec, "overlap_R": rec,
            "overlap_F": 2 * prec * rec / (prec + rec) if prec + rec else 0.0,
            "boundary_P": bprec, "boundary_R": brec,
            "boundary_F": 2 * bprec * brec / (bprec + brec) if bprec + brec else 0.0,
            "overlap_Pn": obj_p[idx].sum() / n, "overlap_Rn": obj_r[idx].sum() / m,
            "overlap_Fn": obj_f[idx].sum() / max(n, m),
            "boundary_Pn": b_p[idx].sum() / n, "boundary_Rn": b_r[idx].sum() / m,
            "boundary_Fn": b_f[idx].sum() / max(n, m),
            "F@.75": detected / m, "Fn@.75": detected / max(n, m),
        })
    return out


def assert_equals_reference(pred: np.ndarray, gt: np.ndarray) -> None:
    got = frame_metrics(pred, gt)
    refs = reference_metrics(pred, gt)
    gaps = [max(abs(got[k] - ref[k]) for k in METRIC_KEYS) for ref in refs]
    assert min(gaps) <= 1e-9, (got, refs)


@st.composite
def noise_labels(draw, shape: tuple[int, int]) -> np.ndarray:
    """Pixel-wise random ids from a small set: thin, diagonal and nested shapes, holes, frame contact."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    ids = rng.choice(np.arange(0, 200), size=draw(st.integers(1, 4)), replace=False)
    a = ids[rng.integers(0, ids.size, size=shape)].astype(np.uint16)
    if draw(st.booleans()):  # blockier: repeat each pixel 2×2
        a = np.kron(a, np.ones((2, 2), np.uint16))[:shape[0], :shape[1]]
    return a


@settings(max_examples=60, deadline=None)
@given(st.tuples(st.integers(1, 14), st.integers(1, 14)).flatmap(
    lambda shape: st.one_of(label_images(shape), noise_labels(shape)) if min(shape) >= 3 else noise_labels(shape)))
def test_object_boundaries_are_seg2bmap(labels: np.ndarray) -> None:
    b = object_boundaries(labels)
    assert b.dtype == labels.dtype
    for i in np.unique(labels):
        if i:
            assert np.array_equal(b == i, ref_seg2bmap(labels == i) > 0), i
    assert not b[labels == 0].any()


@st.composite
def noise_pairs(draw) -> tuple[np.ndarray, np.ndarray]:
    shape = (draw(st.integers(3, 12)), draw(st.integers(3, 12)))
    return draw(noise_labels(shape)), draw(st.one_of(noise_labels(shape), label_images(shape)))


@settings(max_examples=80, deadline=None)
@given(st.one_of(pairs(), noise_pairs()))
def test_equals_authors_evaluation_on_random_labels(pair) -> None:
    pred, gt = pair
    assert_equals_reference(pred, gt)
    assert_equals_reference(gt, pred)


def test_equals_authors_evaluation_at_full_resolution() -> None:
    # 480×640 (3-px disk), objects touching the frame and each other, one with a hole
    # holding another object, one missed and one false positive beside it (an assigned pair
    # with no overlap but boundaries within tolerance).
    gt = np.zeros((480, 640), np.uint16)
    gt[0:120, 0:200] = 3
    gt[100:300, 180:400] = 5
    gt[150:250, 230:350] = 0  # a hole in 5 ...
    gt[180:220, 260:320] = 7  # ... holding object 7
    gt[350:480, 500:640] = 9
    gt[300:340, 50:90] = 11
    pred = np.zeros_like(gt)
    pred[2:118, 3:203] = 1
    pred[104:296, 183:397] = 2
    pred[183:217, 262:318] = 2  # merged with the inner object
    pred[352:480, 497:640] = 4
    pred[300:340, 92:130] = 6  # false positive right of the missed object 11
    assert_equals_reference(pred, gt)
    assert_equals_reference(gt, pred)


def perturbed(gt: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A prediction from a GT label image: objects eroded, dilated or shifted; one dropped, one spurious blob."""
    out = np.zeros_like(gt)
    ids = [i for i in np.unique(gt) if i]
    for i in ids:
        m = (gt == i).astype(np.uint8)
        kind = rng.integers(0, 4)
        if kind == 1:
            m = cv2.erode(m, np.ones((5, 5), np.uint8))
        elif kind == 2:
            m = cv2.dilate(m, np.ones((3, 3), np.uint8))
        elif kind == 3:
            m = np.roll(m, tuple(rng.integers(-4, 5, 2)), (0, 1))
        out[m > 0] = i + 100
    if len(ids) > 1:
        out[out == rng.choice(ids) + 100] = 0
    ys, xs = np.nonzero(gt == rng.choice(ids))
    y, x = int(ys.max()), int(xs[ys.argmax()])  # a blob just below the lowest pixel of some object
    out[y + 1:y + 25, max(0, x - 15):x + 15] = 250
    return out


def test_equals_authors_evaluation_on_real_frames(ycbv_root: Path) -> None:
    rng = np.random.default_rng(0)
    paths = sorted(ycbv_root.glob("*/*-label.png"))
    assert paths
    for path in paths:
        gt = read_label_png(path)
        pred = perturbed(gt, rng)
        assert_equals_reference(pred, gt)
