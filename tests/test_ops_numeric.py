"""Numeric core of the sampling operations: split sampling/upsampling, merge score, adjacency, add, selection."""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np
import pytest
from scipy.spatial.distance import cdist

from rice_engine.ops.add import add_candidates
from rice_engine.ops.merge import (mask_boundary, merge_score, neighbour_pairs, shared_boundary,
                                   touching_pairs)
from rice_engine.ops.select import draw_perturbations, draw_valid_perturbations
from rice_engine.ops.split import cut_mask, end_point_weights, sample_split, sample_splits


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def rect(shape, r0, r1, c0, c1) -> np.ndarray:
    m = np.zeros(shape, dtype=bool)
    m[r0:r1, c0:c1] = True
    return m


def match_ious(labels: np.ndarray, truths: list[np.ndarray]) -> list[float]:
    """IoU of each truth mask with its best piece; pieces must be distinct."""
    pieces = [labels == k for k in range(1, int(labels.max()) + 1)]
    best = [int(np.argmax([iou(p, t) for p in pieces])) for t in truths]
    assert len(set(best)) == len(truths), "two truths matched the same piece"
    return [iou(pieces[b], t) for b, t in zip(best, truths)]


# two touching rectangles in a 64×64 crop: side by side (different heights) and stacked
RECT_PAIRS = [
    (rect((64, 64), 12, 50, 6, 30), rect((64, 64), 18, 44, 30, 58)),
    (rect((64, 64), 8, 30, 10, 54), rect((64, 64), 30, 56, 16, 48)),
]


# ---------------------------------------------------------------- split


@pytest.mark.parametrize("pair", range(len(RECT_PAIRS)))
def test_sample_split_recovers_two_touching_rectangles(pair):
    a, b = RECT_PAIRS[pair]
    mask = a | b
    prob = shared_boundary(a, b).astype(np.float32)
    for seed in range(6):
        prop = sample_split(mask, prob, np.random.default_rng(seed))
        assert prop is not None, f"seed {seed}"
        assert prop.labels.dtype == np.int32 and prop.labels.shape == mask.shape
        assert prop.num_pieces == 2
        assert not prop.labels[~mask].any()
        assert (prop.labels[mask] > 0).all()  # path pixels assigned, nothing dropped here
        assert min(match_ious(prop.labels, [a, b])) > 0.9, f"seed {seed}"
        assert prop.score > 0.7, f"seed {seed}: {prop.score}"
        # the path starts and ends on the mask contour
        boundary = mask_boundary(mask)
        assert boundary[tuple(prop.path[0])] and boundary[tuple(prop.path[-1])]


def test_sample_split_score_is_mean_probability_on_path_without_end_points():
    a, b = RECT_PAIRS[0]
    mask = a | b
    # boundary at 0.5 in the interior, 0 on the contour (where the end points lie)
    prob = 0.5 * (shared_boundary(a, b) & ~mask_boundary(mask)).astype(np.float32)
    prop = sample_split(mask, prob, np.random.default_rng(3), boundary_threshold=0.3)
    assert prop is not None
    inner = prop.path[1:-1]
    assert prop.score == pytest.approx(float(prob[inner[:, 0], inner[:, 1]].mean()))
    assert prop.score > float(prob[prop.path[:, 0], prop.path[:, 1]].mean())
    assert 0.35 < prop.score <= 0.5


def test_end_point_is_far_from_start_along_the_contour():
    w = end_point_weights(100, 10)
    assert w[10] == 0.0 and w[8:13].max() < 0.01 and w[60] > 0.99
    assert np.all(np.diff(w[10:61]) >= 0) and np.all(np.diff(w[60:]) <= 0)
    np.testing.assert_allclose(w[:10][::-1], w[11:21])  # symmetric around the start, wraps around
    a, b = RECT_PAIRS[0]
    mask = a | b
    prob = shared_boundary(a, b).astype(np.float32)
    # a single try must already pick the end at the other end of the seam
    for seed in range(10):
        prop = sample_split(mask, prob, np.random.default_rng(seed), tries=1)
        assert prop is not None and prop.num_pieces == 2, seed


def test_path_follows_a_faint_ridge_not_the_contour():
    # tall seam next to a narrow piece: the way around the narrow piece is short; p on the
    # seam is below ν except at its two ends, so only the cost map keeps the path inside
    a, b = rect((64, 64), 6, 58, 10, 40), rect((64, 64), 6, 58, 40, 47)
    mask = a | b
    seam = shared_boundary(a, b)
    prob = np.where(seam, 0.1, 0.0).astype(np.float32)
    ends = seam & ((np.arange(64)[:, None] < 11) | (np.arange(64)[:, None] > 52))
    prob[ends] = 1.0
    prop = sample_split(mask, prob, np.random.default_rng(0))
    assert prop is not None and prop.num_pieces == 2
    assert min(match_ious(prop.labels, [a, b])) > 0.8
    band = mask_boundary(mask)
    assert band[prop.path[:, 0], prop.path[:, 1]].mean() < 0.3


def test_sample_split_is_reproducible():
    a, b = RECT_PAIRS[1]
    mask = a | b
    prob = np.clip(shared_boundary(a, b) + np.random.default_rng(9).random((64, 64)) * 0.2, 0, 1).astype(np.float32)
    p1 = sample_split(mask, prob, np.random.default_rng(42))
    p2 = sample_split(mask, prob, np.random.default_rng(42))
    assert p1 is not None and p2 is not None
    assert p1.score == p2.score
    np.testing.assert_array_equal(p1.labels, p2.labels)
    np.testing.assert_array_equal(p1.path, p2.path)


def test_sample_splits_pool_starts_with_the_best_cut_and_offers_other_cuts():
    # three stacked bars: two seams, so attempts find different cuts of one mask
    mask = rect((64, 64), 8, 56, 8, 56)
    prob = np.zeros((64, 64), np.float32)
    prob[23:25, 8:56] = 0.9
    prob[39:41, 8:56] = 0.8
    for seed in range(5):
        best = sample_split(mask, prob, np.random.default_rng(seed))
        pool = sample_splits(mask, prob, np.random.default_rng(seed), pool=3, tries=8)
        single = sample_splits(mask, prob, np.random.default_rng(seed), pool=1)
        assert best is not None and len(single) == 1
        np.testing.assert_array_equal(single[0].labels, best.labels)
        assert pool[0].score >= best.score  # more tries can only find a better best
        assert [p.score for p in pool] == sorted((p.score for p in pool), reverse=True)
        for i in range(len(pool)):  # every cut in the pool is a different set of pieces
            for j in range(i):
                assert not np.array_equal(pool[i].labels, pool[j].labels)
    same_tries = sample_splits(mask, prob, np.random.default_rng(3), pool=3)
    np.testing.assert_array_equal(same_tries[0].labels, sample_split(mask, prob, np.random.default_rng(3)).labels)
    assert max(len(sample_splits(mask, prob, np.random.default_rng(s), pool=3, tries=8)) for s in range(5)) >= 2


def test_sample_split_none_without_boundary():
    mask = rect((64, 64), 10, 50, 10, 50)
    rng = np.random.default_rng(0)
    assert sample_split(mask, np.zeros((64, 64), np.float32), rng) is None
    # responses below the threshold, or only outside the mask, do not count
    assert sample_split(mask, np.full((64, 64), 0.29, np.float32), rng) is None
    outside = np.zeros((64, 64), np.float32)
    outside[:, 55:] = 1.0
    assert sample_split(mask, outside, rng) is None
    # a tiny mask cannot give two pieces of more than 5 px
    tiny = rect((64, 64), 30, 33, 30, 33)
    assert sample_split(tiny, np.ones((64, 64), np.float32), rng) is None


def test_sample_split_rejects_cut_that_only_nicks_the_mask():
    # boundary probability only in one corner: any path cuts off at most a sliver
    mask = rect((64, 64), 10, 50, 10, 50)
    prob = np.zeros((64, 64), np.float32)
    prob[10:12, 10:12] = 1.0
    for seed in range(4):
        prop = sample_split(mask, prob, np.random.default_rng(seed))
        if prop is not None:  # a valid proposal must still have two real pieces
            sizes = np.bincount(prop.labels.ravel())[1:]
            assert (sizes > 5).all() and len(sizes) >= 2


def test_cut_mask_drops_small_pieces_and_assigns_path():
    mask = rect((20, 20), 2, 18, 2, 18)
    path = np.array([(r, 9) for r in range(2, 18)])
    labels = cut_mask(mask, path, min_piece=5)
    assert labels is not None and labels.max() == 2
    assert (labels[mask] > 0).all()
    assert set(np.unique(labels[path[:, 0], path[:, 1]])) <= {1, 2}
    assert len(np.unique(labels[path[:, 0], path[:, 1]])) == 1  # the whole straight path goes to one side
    # a path with a step: per pixel, its neighbours favour different sides; it still goes to one piece
    step = np.array([(r, 9) for r in range(2, 10)] + [(r, 10) for r in range(10, 18)])
    labels = cut_mask(mask, step, min_piece=5)
    assert labels is not None and len(np.unique(labels[step[:, 0], step[:, 1]])) == 1
    # a path that cuts off a 3-px corner: only one piece survives
    corner = np.array([(2, 4), (3, 3), (4, 2)])
    assert cut_mask(mask, corner, min_piece=5) is None
    # a path that does not separate anything
    assert cut_mask(mask, np.array([(9, 9)]), min_piece=5) is None


# ---------------------------------------------------------------- upsample (the engine's crop → full-res path)
from rice_engine.graph import Mask, crop_mask  # noqa: E402
from rice_engine.ops.graph_ops import upsample_pieces  # noqa: E402


def two_full_res_objects(shape=(480, 640)):
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    a = ((yy - 300) / 70.0) ** 2 + ((xx - 250) / 55.0) ** 2 <= 1
    b = rect(shape, 250, 360, 300, 420) & ~a
    return a, b


def crop_labels_of(a: np.ndarray, b: np.ndarray, box, size: int = 48) -> np.ndarray:
    ca = crop_mask(Mask.from_full(a), box, size) > 0.5
    cb = crop_mask(Mask.from_full(b), box, size) > 0.5
    return (ca * 1 + cb * 2).astype(np.int32)


def test_upsample_pieces_reproduces_full_res_objects():
    a, b = two_full_res_objects()
    union = Mask.from_full(a | b)
    box = union.crop_box(0.25)
    pieces = upsample_pieces(crop_labels_of(a, b, box), box, union, min_size=250)
    assert pieces is not None and len(pieces) == 2
    full = [p.full(a.shape) for p in pieces]
    assert iou(full[0], a) > 0.95 and iou(full[1], b) > 0.95
    np.testing.assert_array_equal(full[0] | full[1], a | b)  # every mask pixel labelled
    assert not (full[0] & full[1]).any() and all(p.origin == "split" for p in pieces)


def test_upsample_pieces_fills_cut_pixels_and_drops_small_pieces():
    a, b = two_full_res_objects()
    union = Mask.from_full(a | b)
    box = union.crop_box(0.25)
    crop = crop_labels_of(a, b, box)
    crop[:, 20:22] = 0  # a cut: crop pixels left unlabelled, filled from the nearest piece
    ys, xs = np.nonzero(crop == 1)
    crop[ys[0], xs[0]] = 3  # a one-pixel third piece (≈ 40 full-res px)
    pieces = upsample_pieces(crop, box, union, min_size=250)
    assert pieces is not None and len(pieces) == 2
    full = [p.full(a.shape) for p in pieces]
    assert iou(full[0], a) > 0.85 and iou(full[1], b) > 0.85
    missing = (a | b) & ~(full[0] | full[1])
    assert 0 < missing.sum() < 250  # the small piece became background, nothing else did
    assert upsample_pieces(crop, box, union, min_size=int(b.sum()) + 1) is None
    assert upsample_pieces(np.zeros_like(crop), box, union, min_size=10) is None


def test_split_then_upsample_on_a_real_frame(ycbv_root):
    """Union of two touching YCB-Video objects, p = their shared boundary in the crop."""
    gt = cv2.imread(str(sorted(ycbv_root.glob("*/*-label.png"))[0]), cv2.IMREAD_UNCHANGED)
    pairs = touching_pairs(gt.astype(np.uint16))
    sizes = np.bincount(gt.ravel())
    pairs = [(i, j) for i, j in pairs if min(sizes[i], sizes[j]) > 2000]
    if not pairs:
        pytest.skip("no pair of large touching objects in this frame")
    i, j = pairs[0]
    a, b = gt == i, gt == j
    union = Mask.from_full(a | b)
    box = union.crop_box(0.25)
    crop = crop_labels_of(a, b, box)
    prob = shared_boundary(crop == 1, crop == 2).astype(np.float32)
    prop = sample_split(crop > 0, prob, np.random.default_rng(0))
    assert prop is not None and prop.score > 0.7
    pieces = upsample_pieces(prop.cut_labels, box, union, min_size=250)
    assert pieces is not None and len(pieces) == 2
    lab = np.argmax(np.stack([np.zeros_like(a)] + [p.full(a.shape) for p in pieces]), 0)
    assert min(match_ious(lab, [a, b])) > 0.9


# ---------------------------------------------------------------- merge


def test_shared_boundary_and_merge_score():
    a, b = RECT_PAIRS[0]
    B = shared_boundary(a, b)
    np.testing.assert_array_equal(B, shared_boundary(b, a))
    assert B.any() and not (B & ~(a | b)).any()
    # B hugs the seam (columns 29/30), not the outer silhouette
    cols = np.nonzero(B)[1]
    assert cols.min() >= 27 and cols.max() <= 32
    union = a | b
    p = np.zeros((64, 64), np.float32)
    assert merge_score(p, a, b) == pytest.approx(1.0)
    p_on_b = B.astype(np.float32)
    assert merge_score(p_on_b, a, b) == pytest.approx(0.0)
    # boundary mass elsewhere (outer contour) does not change the score: normalised by ΣB, not Σp
    p_off = (mask_boundary(union) & ~B).astype(np.float32)
    assert merge_score(p_off, a, b) == pytest.approx(1.0)
    assert merge_score(0.5 * p_on_b + p_off, a, b) == pytest.approx(0.5)
    # masks far apart: empty shared boundary → 0
    far = rect((64, 64), 0, 5, 0, 5), rect((64, 64), 50, 60, 50, 60)
    assert not shared_boundary(*far).any()
    assert merge_score(np.zeros((64, 64)), *far) == 0.0


# ---------------------------------------------------------------- adjacency


def random_label_image(rng: np.random.Generator, shape=(36, 44), n=9) -> np.ndarray:
    """Random rectangles and blobs painted in turn; ids not contiguous."""
    lab = np.zeros(shape, np.uint16)
    ids = rng.choice(np.arange(1, 400), size=n, replace=False)
    for k in ids:
        r0, c0 = rng.integers(0, shape[0] - 2), rng.integers(0, shape[1] - 2)
        h, w = rng.integers(1, 12, size=2)
        blob = np.zeros(shape, bool)
        blob[r0:r0 + h, c0:c0 + w] = True
        blob &= rng.random(shape) < 0.85  # holes and ragged edges
        lab[blob] = k
    return lab


def brute_pairs(masks: dict[int, np.ndarray], d: int) -> set[tuple[int, int]]:
    pts = {k: np.argwhere(m) for k, m in masks.items() if m.any()}
    keys = sorted(pts)
    out = set()
    for x, a in enumerate(keys):
        for b in keys[x + 1:]:
            if cdist(pts[a], pts[b], metric="chebyshev").min() <= d:
                out.add((a, b))
    return out


@pytest.mark.parametrize("seed", range(12))
def test_pairs_match_brute_force_on_label_images(seed):
    rng = np.random.default_rng(seed)
    lab = random_label_image(rng)
    masks = {int(k): lab == k for k in np.unique(lab) if k}
    for d in (1, 2, 4, 10):
        truth = brute_pairs(masks, d)
        assert set(touching_pairs(lab, d)) == truth, d
        assert set(neighbour_pairs(lab, d)) == truth, d
    res = touching_pairs(lab)
    assert res == sorted(res) and all(a < b for a, b in res)


@pytest.mark.parametrize("seed", range(6))
def test_pairs_match_brute_force_on_overlapping_mask_lists(seed):
    rng = np.random.default_rng(100 + seed)
    masks = [random_label_image(rng, n=1) > 0 for _ in range(7)] + [np.zeros((36, 44), bool)]
    for d in (1, 3, 10):
        truth = brute_pairs({i: m for i, m in enumerate(masks)}, d)
        # overlapping masks are at distance 0
        assert set(touching_pairs(masks, d)) == truth
        assert set(neighbour_pairs(masks, d)) == truth


@pytest.mark.parametrize("d", [1, 2, 3])
def test_pairs_of_single_pixels_at_every_offset(d):
    for dy in range(-d - 1, d + 2):
        for dx in range(-d - 1, d + 2):
            if dy == dx == 0:
                continue
            lab = np.zeros((12, 12), np.uint16)
            lab[5, 5], lab[5 + dy, 5 + dx] = 7, 3
            want = [(3, 7)] if max(abs(dy), abs(dx)) <= d else []
            assert touching_pairs(lab, d) == want, (dy, dx)
            assert neighbour_pairs(lab, d) == want, (dy, dx)
            assert touching_pairs([lab == 7, lab == 3], d) == ([(0, 1)] if want else []), (dy, dx)


# ---------------------------------------------------------------- add


def test_add_candidates_finds_uncovered_blob_and_ignores_tiny_one():
    H, W = 120, 160
    labels = np.zeros((H, W), np.uint16)
    labels[10:60, 10:60] = 3
    fg = np.zeros((H, W), bool)
    fg[10:60, 10:60] = True       # covered by an existing mask
    fg[60:62, 10:60] = True       # a 2-px sliver along that mask: eroded away
    fg[70:100, 80:110] = True     # uncovered 30×30 blob
    fg[20:30, 120:130] = True     # uncovered 10×10 blob: too small
    cands = add_candidates(fg, labels, min_size=250)
    assert len(cands) == 1
    c = cands[0]
    assert c.dtype == bool and c.shape == (H, W)
    assert iou(c, rect((H, W), 70, 100, 80, 110)) == 1.0  # grown back to the full blob
    assert not (c & (labels > 0)).any() and not (c & ~fg).any()
    # without the width test (and a low threshold) the sliver and the tiny blob are candidates too
    assert len(add_candidates(fg, labels, min_size=50, min_width=1)) == 3


def test_add_candidates_ignore_the_ring_of_a_foreground_that_reaches_past_the_masks():
    """A learned foreground reaches a few px past the objects: the ring it leaves between them
    and the masks holds thousands of pixels but is no object. An uncovered object is found."""
    import cv2

    H, W = 240, 320
    labels = np.zeros((H, W), np.uint16)
    labels[40:140, 30:130] = 1
    labels[60:120, 131:220] = 2  # touching the first
    obj = rect((H, W), 170, 210, 240, 300)  # an object no mask covers
    for r in (3, 5, 7):
        k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        fg = cv2.dilate(((labels > 0) | obj).astype(np.uint8), k).astype(bool)
        ring = fg & (labels == 0) & ~cv2.dilate(obj.astype(np.uint8), k).astype(bool)
        assert ring.sum() > 1000  # far above min_size: the area test alone would keep it
        cands = add_candidates(fg, labels, min_size=250)
        assert len(cands) == 1, r
        assert (cands[0] & obj).sum() == obj.sum() and not (cands[0] & (labels > 0)).any()


def test_add_candidates_need_depth_on_a_tenth_of_their_pixels():
    """A hole in the depth image (a sensor shadow beside an object) is no object: with ``seen`` a
    candidate needs depth on MIN_SEEN of its pixels; one exactly at it is kept, one pixel less dropped."""
    from rice_engine.ops.add import MIN_SEEN

    H, W = 120, 160
    labels = np.zeros((H, W), np.uint16)
    shadow = rect((H, W), 10, 40, 10, 40)  # 900 px
    seen_obj = rect((H, W), 60, 90, 100, 130)
    fg = shadow | seen_obj
    seen = np.ones((H, W), bool)
    seen[shadow] = False
    assert [iou(c, seen_obj) for c in add_candidates(fg, labels, 250, seen=seen)] == [1.0]
    assert len(add_candidates(fg, labels, 250)) == 2  # without the depth: both
    ys, xs = np.nonzero(shadow)
    k = next(n for n in range(shadow.sum() + 1) if n >= MIN_SEEN * shadow.sum())  # the fewest pixels the rule keeps
    seen[ys[:k], xs[:k]] = True  # depth on the least share the rule keeps: kept
    assert len(add_candidates(fg, labels, 250, seen=seen)) == 2
    seen[ys[k - 1], xs[k - 1]] = False  # one pixel less: dropped
    assert len(add_candidates(fg, labels, 250, seen=seen)) == 1
    for bad in (seen[:-1], seen.astype(np.float32)):  # wrong shape; depth values instead of a mask
        with pytest.raises(ValueError):
            add_candidates(fg, labels, 250, seen=bad)
        with pytest.raises(ValueError):  # checked even when there is no candidate
            add_candidates(np.zeros_like(fg), labels, 250, seen=bad)
    with pytest.raises(ValueError):
        add_candidates(fg, labels, 250, seen=seen, min_seen=1.5)


def test_add_candidates_keeps_bridged_blobs_apart():
    H, W = 80, 120
    fg = rect((H, W), 10, 40, 10, 40) | rect((H, W), 10, 40, 60, 90) | rect((H, W), 25, 26, 40, 60)
    cands = add_candidates(fg, np.zeros((H, W), np.uint16), min_size=250)
    assert len(cands) == 2
    assert not (cands[0] & cands[1]).any()
    assert iou(cands[0], rect((H, W), 10, 40, 10, 40)) > 0.95
    assert iou(cands[1], rect((H, W), 10, 40, 60, 90)) > 0.95


# ---------------------------------------------------------------- selection


def test_draw_perturbations_threshold_k_no_replacement_seed():
    scores = np.array([0.1, 0.7, 0.95, 0.69999, 0.8, np.nan, 0.75, 1.0])
    eligible = {1, 2, 4, 6, 7}  # ≥ 0.7, the paper's rule (0.7 itself included)
    for seed in range(20):
        got = draw_perturbations(scores, 0.7, 3, np.random.default_rng(seed))
        assert len(got) == 3 and len(set(got)) == 3 and set(got) <= eligible
        assert got == draw_perturbations(scores, 0.7, 3, np.random.default_rng(seed))
    assert sorted(draw_perturbations(scores, 0.7, 10, np.random.default_rng(0))) == sorted(eligible)
    assert draw_perturbations(scores, 1.01, 3, np.random.default_rng(0)) == []
    assert draw_perturbations(np.array([]), 0.7, 3, np.random.default_rng(0)) == []
    seqs = {tuple(draw_perturbations(scores, 0.7, 3, np.random.default_rng(s))) for s in range(20)}
    assert len(seqs) > 5  # the seed matters


def test_draw_perturbations_is_proportional_to_score():
    scores = np.array([0.7, 0.8, 1.0])
    rng = np.random.default_rng(0)
    n = 4000
    first = Counter(draw_perturbations(scores, 0.7, 1, rng)[0] for _ in range(n))
    expected = scores / scores.sum()
    for i in range(3):
        assert abs(first[i] / n - expected[i]) < 0.03


def test_draw_valid_perturbations_skips_rejected_draws():
    scores = np.array([0.9, 0.9, 0.9, 0.9, 0.9, 0.2])
    calls = []

    def accept(i):
        calls.append(i)
        return None if i in (0, 1, 2) else f"ok{i}"

    got = draw_valid_perturbations(scores, 0.7, 2, np.random.default_rng(5), accept)
    assert [i for i, _ in got] and all(r == f"ok{i}" for i, r in got)
    assert {i for i, _ in got} == {3, 4}  # both valid ones found despite rejections
    assert len(calls) == len(set(calls)) and 5 not in calls
    # stops as soon as k are accepted
    calls.clear()
    got = draw_valid_perturbations(scores, 0.7, 1, np.random.default_rng(5), lambda i: calls.append(i) or True)
    assert len(got) == 1 and len(calls) == 1
    # nothing valid: every eligible candidate tried once, empty result
    calls.clear()
    assert draw_valid_perturbations(scores, 0.7, 3, np.random.default_rng(1), lambda i: calls.append(i)) == []
    assert sorted(calls) == [0, 1, 2, 3, 4]
