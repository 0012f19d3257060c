"""Contour maps and statistics (rice_engine.uncertainty)."""

import cv2
import numpy as np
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
