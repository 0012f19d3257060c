"""Contour maps and statistics (rice_engine.uncertainty)."""

import cv2
import numpy as np
import pytest
from skimage.segmentation import find_boundaries

from rice_engine.graph import SegGraph
from rice_engine.uncertainty import DILATION_RADIUS, contour_map, contour_statistics


def _random_labels(rng: np.random.Generator, h: int = 60, w: int = 80) -> np.ndarray:
    lab = np.zeros((h, w), np.int32)
    for k in range(1, 7):  # overlapping rectangles: touching objects, objects on the image frame
        y, x = rng.integers(-5, h - 5), rng.integers(-5, w - 5)
        lab[max(y, 0):y + rng.integers(5, 30), max(x, 0):x + rng.integers(5, 30)] = k
    return lab


def test_contour_map_matches_skimage_inner_boundaries():
    rng = np.random.default_rng(0)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * DILATION_RADIUS + 1,) * 2)
    for _ in range(25):
        lab = _random_labels(rng)
        want = find_boundaries(lab, connectivity=1, mode="inner", background=0) & (lab > 0)
        assert np.array_equal(contour_map(lab, 0), want)
        assert np.array_equal(contour_map(lab), cv2.dilate(want.astype(np.uint8), k).astype(bool))


def test_contour_statistics_mean_and_std_over_leaves():
    a = np.zeros((40, 40), np.int32)
    a[10:30, 10:30] = 1
    b = a.copy()
    b[10:30, 20:30] = 2  # the second leaf splits the object: a contour only it has
    ga, gb = SegGraph.from_labels(a, 1, 10), SegGraph.from_labels(b, 1, 10)
    mean, std = contour_statistics([ga, gb])
    ca, cb = contour_map(a), contour_map(b)
    assert np.allclose(mean, (ca.astype(float) + cb) / 2)
    assert np.all(std[ca & cb] == 0) and np.allclose(std[ca ^ cb], 0.5)
    # weighted: all weight on the first leaf → its contours, certain
    mean_w, std_w = contour_statistics([ga, gb], weights=[1.0, 0.0])
    assert np.array_equal(mean_w > 0.5, ca) and not std_w.any()


# -- the uncertainty experiment's checks against the truth (rice_engine.experiments.uncertainty) --

def _square_pair() -> tuple[np.ndarray, np.ndarray]:
    gt = np.zeros((60, 60), np.int32)
    gt[10:50, 10:30] = 1
    gt[10:50, 30:50] = 2
    merged = (gt > 0).astype(np.int32)  # the refined result misses the boundary between them
    return gt, merged


def test_boundary_error_pixels_find_the_missed_boundary_and_keep_the_shared_one():
    from rice_engine.experiments.uncertainty import boundary_error_pixels

    gt, merged = _square_pair()
    pos, neg = boundary_error_pixels(merged, gt)
    assert pos[25, 29] and pos[25, 30]  # the missed boundary between the two objects
    assert not pos[10, 12] and neg[10, 12]  # the outline both have
    assert not (pos & neg).any()
    pos2, neg2 = boundary_error_pixels(gt, gt)
    assert not pos2.any() and neg2.any()


def test_object_rightness_uses_iou_075():
    from rice_engine.experiments.uncertainty import object_rightness

    gt, merged = _square_pair()
    right = object_rightness(SegGraph.from_labels(gt, 1, 10).masks, gt)
    assert right == [True, True]
    assert object_rightness(SegGraph.from_labels(merged, 1, 10).masks, gt) == [False]  # IoU 0.5


def test_score_weights_and_weighted_confidence():
    from rice_engine.uncertainty import object_confidence, score_weights

    w = score_weights([0.5, 0.4, 0.5], 0.1)
    assert np.allclose(w, [1.0, np.exp(-1.0), 1.0])
    assert np.allclose(score_weights([0.2, 0.3], 0.0), [0.0, 1.0])
    gt, merged = _square_pair()
    g_split, g_merged = SegGraph.from_labels(gt, 1, 10), SegGraph.from_labels(merged, 1, 10)
    m = g_merged.masks[0]
    assert object_confidence(m, [g_merged, g_split]) == 0.5
    assert np.isclose(object_confidence(m, [g_merged, g_split], weights=[3.0, 1.0]), 0.75)


def test_reliability_bins_and_ece():
    from rice_engine.experiments.uncertainty import reliability

    r = reliability([0.95, 0.95, 0.15, 0.15], [True, True, False, True])
    bins = {round(b["bin"][0], 1): b for b in r["bins"]}
    assert bins[0.9]["right"] == 1.0 and bins[0.1]["right"] == 0.5
    assert np.isclose(r["ece"], 0.5 * 0.05 + 0.5 * 0.35)


def test_best_threshold_separates_wrong_from_right():
    from rice_engine.experiments.uncertainty import best_threshold

    t = best_threshold([0.2, 0.3, 0.9, 0.95, 0.4], [False, False, True, True, True])
    assert 0.3 < t["below"] <= 0.4 and t["wrong_flagged"] == 1.0 and t["right_flagged"] == 0.0
    assert best_threshold([0.5, 0.6], [True, True])["below"] == 0.0  # nothing wrong: flag nothing


def test_doubted_confidence_and_uncertainty():
    from rice_engine.uncertainty import doubted_confidence, doubted_uncertainty

    assert doubted_confidence(1.0, [0.0, 0.0, 0.0]) == 1.0
    assert doubted_confidence(0.5, [0.5, 0.2, 0.0]) == pytest.approx(0.5 * 0.5 * 0.8)
    assert doubted_confidence(1.0, [1.5, -1.0]) == 0.0  # clipped to probabilities
    std = np.zeros((20, 20), np.float32)
    std[0, 0] = 0.9
    belief = np.zeros((20, 20), np.float32)
    belief[10, 10] = 0.4
    u = doubted_uncertainty(std, belief)
    assert u[0, 0] == pytest.approx(0.9) and u[10, 10] == pytest.approx(0.4)
    assert u[10, 10 + DILATION_RADIUS] == pytest.approx(0.4) and u[10, 11 + DILATION_RADIUS] == 0.0


def test_fit_calibration_recovers_a_platt_map_of_ln_p_and_keeps_the_order():
    from rice_engine.uncertainty import doubted_confidence, fit_calibration

    rng = np.random.default_rng(0)
    p = rng.uniform(1e-3, 0.5, 4000)
    truth = 1 / (1 + np.exp(-(2.0 * np.log(p) + 4.0)))
    right = rng.random(p.size) < truth
    a, b = fit_calibration(p, right)
    assert a == pytest.approx(2.0, abs=0.25) and b == pytest.approx(4.0, abs=0.6)
    c = [doubted_confidence(x, (), (a, b)) for x in (0.01, 0.1, 0.4)]
    assert c == sorted(c) and 0 < c[0] < c[-1] < 1
    assert fit_calibration([0.1, 0.2], [True, True]) == (1.0, 0.0)  # one class only: nothing to fit
