"""Overlap / boundary P/R/F, OSN variants and F@.75 (rice_engine.metrics)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage.segmentation import find_boundaries

from rice_engine.metrics import (
    METRIC_KEYS,
    boundary_labels,
    boundary_tolerance,
    dataset_metrics,
    frame_metrics,
    graph_score_target,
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
    # SGS-Net target: .8·.75 + .2·.5
    assert graph_score_target(pred, GT) == pytest.approx(0.7)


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
    # Boundary: C's corner pixel (0,9) has no 4-neighbour outside C inside the image,
    #   so |B(C)| = 3: P = 24/27 = 8/9, R = 1, F = 16/17; P_n = 2/3, R_n = 1, F_n = 2/3.
    pred = paint((1, (1, 4, 1, 4)), (2, (5, 8, 5, 8)), (3, (0, 1, 8, 9)))
    check(frame_metrics(pred, GT), {
        "overlap_P": 8 / 9, "overlap_R": 1, "overlap_F": 16 / 17,
        "overlap_Pn": 2 / 3, "overlap_Rn": 1, "overlap_Fn": 2 / 3,
        "boundary_P": 8 / 9, "boundary_R": 1, "boundary_F": 16 / 17,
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


def test_no_overlap_is_not_a_match() -> None:
    # Pred and GT objects side by side, touching but disjoint: F = 0 everywhere, and the
    # boundary sums stay 0 although the boundaries are within tolerance of each other.
    gt = paint((1, (1, 4, 1, 4)))
    pred = paint((2, (1, 4, 5, 8)))
    m = frame_metrics(pred, gt)
    assert m["overlap_F"] == 0.0 and m["boundary_P"] == 0.0 and m["boundary_Fn"] == 0.0


def test_whole_image_mask_has_no_boundary() -> None:
    full = np.ones((10, 10), np.uint16)
    assert frame_metrics(full, full) == dict.fromkeys(METRIC_KEYS, 1.0)
    m = frame_metrics(full, GT)  # boundary precision 0/0 → 1, recall 0
    assert m["boundary_Pn"] == 1.0 and m["boundary_Rn"] == 0.0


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
