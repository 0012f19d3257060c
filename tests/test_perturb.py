"""The initial-segmentation simulator: each error type does what it says; profiles move the metrics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from rice_engine.data.perturb import (
    PROFILES,
    PerturbConfig,
    add_false_positives,
    bleed_objects,
    delete_objects,
    fragment_borders,
    merge_objects,
    simulate_initial,
    split_objects,
    touching_pairs,
)
from rice_engine.metrics import frame_metrics
from rice_engine.types import InputError


def clutter(h: int = 240, w: int = 320, seed: int = 0):
    """GT labels uint16 (a 4×4 block of touching boxes + 2 isolated discs), depth (m), rgb."""
    rng = np.random.default_rng(seed)
    gt = np.zeros((h, w), np.uint16)
    depth = np.full((h, w), 1.0, np.float32)
    rgb = np.full((h, w, 3), 100, np.uint8)
    k = 0
    for r in range(4):
        for c in range(4):
            k += 1
            y0, x0 = 20 + r * 40, 20 + c * 45
            gt[y0:y0 + 39, x0:x0 + 44] = k  # 1 px gaps: touching neighbours
            depth[y0:y0 + 39, x0:x0 + 44] = 0.9 - 0.01 * rng.random()
            rgb[y0:y0 + 39, x0:x0 + 44] = rng.integers(0, 256, 3)
    yy, xx = np.mgrid[0:h, 0:w]
    for cy, cx in ((60, 270), (170, 270)):
        k += 1
        disc = (yy - cy) ** 2 + (xx - cx) ** 2 <= 18 ** 2
        gt[disc] = k
        depth[disc] = 0.92
        rgb[disc] = rng.integers(0, 256, 3)
    return gt, depth, rgb


def objects_of(labels: np.ndarray) -> set[int]:
    return set(np.unique(labels).tolist()) - {0}


def purity(pred: np.ndarray, gt: np.ndarray) -> float:
    """Fraction of predicted foreground pixels that lie in the predicted segment's majority GT object."""
    good = 0
    for i in objects_of(pred):
        v, c = np.unique(gt[pred == i], return_counts=True)
        good += c.max()
    return good / max(int((pred > 0).sum()), 1)


def test_touching_pairs_uses_dilation():
    gt, _, _ = clutter()
    pairs = touching_pairs(gt.astype(np.int64), 3)
    assert (1, 2) in pairs and (1, 5) in pairs  # right and lower neighbours, 1 px apart
    assert not any(17 in p or 18 in p for p in pairs)  # the discs touch nothing
    assert (1, 3) not in pairs


def test_delete_objects():
    gt, _, _ = clutter()
    g = gt.astype(np.int64)
    assert np.array_equal(delete_objects(g, 0.0, np.random.default_rng(0)), g)
    assert not delete_objects(g, 1.0, np.random.default_rng(0)).any()
    out = delete_objects(g, 0.5, np.random.default_rng(1))
    kept = objects_of(out)
    assert 0 < len(kept) < 18
    for i in kept:  # survivors untouched
        assert np.array_equal(out == i, g == i)


def test_merge_objects_merges_only_touching_whole_objects():
    gt, depth, _ = clutter()
    g = gt.astype(np.int64)
    out = merge_objects(g, 1.0, np.random.default_rng(0), max_group=4, radius=3, depth=depth)
    assert len(objects_of(out)) < len(objects_of(g))
    pairs = touching_pairs(g, 3)
    for i in objects_of(out):
        members = objects_of(np.where(out == i, g, 0))
        # every GT object lands in exactly one segment
        for j in members:
            assert set(np.unique(out[g == j]).tolist()) == {i}
        assert len(members) <= 4
        if len(members) > 1:  # members form a connected group in the touching graph
            seen, todo = set(), [min(members)]
            while todo:
                a = todo.pop()
                seen.add(a)
                todo += [b for b in members if b not in seen and ((a, b) in pairs or (b, a) in pairs)]
            assert seen == members
    for disc in (17, 18):
        assert np.array_equal(out == disc, g == disc)
    # the 1 px cracks between merged boxes are filled: merged segments have no holes bigger than 0
    merged = [i for i in objects_of(out) if len(objects_of(np.where(out == i, g, 0))) > 1]
    assert merged
    m = out == merged[0]
    assert (m & (g == 0)).any()  # background cracks became part of the merged segment


def test_bleed_objects_grows_into_neighbour_only():
    gt, _, _ = clutter()
    g = gt.astype(np.int64)
    out = bleed_objects(g, 1.0, np.random.default_rng(0), px=(4, 4))
    assert np.array_equal(out > 0, g > 0)  # the foreground itself does not change
    changed = out != g
    assert changed.any()
    # every changed pixel lies within 4 px of the segment that took it
    for i in objects_of(out):
        took = changed & (out == i)
        if took.any():
            dist = ndimage.distance_transform_edt(g != i)
            assert dist[took].max() <= 4.0 + 1e-9


def test_split_objects_line_cuts_stay_inside_objects():
    gt, _, _ = clutter()
    g = gt.astype(np.int64)
    out = split_objects(g, 1.0, 0.0, np.random.default_rng(0))
    assert len(objects_of(out)) > len(objects_of(g))
    assert np.array_equal(out > 0, g > 0)
    assert purity(out, g) == 1.0  # a split never crosses objects


def test_edge_split_follows_depth_discontinuity():
    h, w = 120, 160
    gt = np.zeros((h, w), np.int64)
    gt[20:100, 30:130] = 1
    depth = np.full((h, w), 1.0, np.float32)
    depth[20:100, 30:80] = 0.80  # one object, two depth levels (e.g. a box in front of a box)
    depth[20:100, 80:130] = 0.90
    out = split_objects(gt, 0.0, 1.0, np.random.default_rng(0), depth=depth)
    assert len(objects_of(out)) == 2
    left = out[20:100, 30:80]
    right = out[20:100, 80:130]
    a = np.bincount(left.ravel()).argmax()
    b = np.bincount(right.ravel()).argmax()
    assert a != b
    assert (left == a).mean() > 0.95 and (right == b).mean() > 0.95


def test_fragment_borders_are_thin_bands():
    gt, _, _ = clutter()
    g = gt.astype(np.int64)
    out = fragment_borders(g, 1.0, np.random.default_rng(0), width=(3, 3))
    new = objects_of(out) - objects_of(g)
    assert len(new) >= 10
    inner = np.zeros(g.shape)
    for j in objects_of(g):
        inner = np.maximum(inner, ndimage.distance_transform_edt(np.pad(g == j, 1))[1:-1, 1:-1])
    for i in new:
        frag = out == i
        assert inner[frag].max() <= 3.0 + 1e-9  # within 3 px of the object's border
        assert purity(np.where(frag, 1, 0), g) == 1.0
    assert np.array_equal(out > 0, g > 0)


def test_false_positives_land_on_background_near_objects():
    gt, depth, _ = clutter()
    g = gt.astype(np.int64)
    out = add_false_positives(g, 5.0, np.random.default_rng(3), area=(200, 400), depth=depth)
    new = objects_of(out) - objects_of(g)
    assert new
    for i in objects_of(g):
        assert np.array_equal(out == i, g == i)  # objects untouched
    dist = ndimage.distance_transform_edt(g == 0)
    for i in new:
        blob = out == i
        assert (g[blob] == 0).all()
        assert dist[blob].min() <= 40  # near an object
        assert 50 < blob.sum() < 2000


def test_simulate_initial_contract_and_determinism():
    gt, depth, rgb = clutter()
    gt_sparse = np.where(gt > 0, gt.astype(np.int64) * 7 + 100, 0)  # non-contiguous ids are fine
    for name in PROFILES:
        a = simulate_initial(gt_sparse, name, seed=5, depth=depth, rgb=rgb)
        b = simulate_initial(gt_sparse, name, rng=np.random.default_rng(5), depth=depth, rgb=rgb)
        assert a.dtype == np.uint16 and a.shape == gt.shape
        assert np.array_equal(a, b)
        ids = objects_of(a)
        assert ids == set(range(1, len(ids) + 1))
    clean = simulate_initial(gt, "clean", seed=0)
    assert np.array_equal(clean, gt)
    outs = {simulate_initial(gt, "uoisnet3d", seed=s, depth=depth).tobytes() for s in range(4)}
    assert len(outs) > 1  # different seeds, different errors
    with pytest.raises(InputError):
        simulate_initial(gt, "nope")
    with pytest.raises(InputError):
        PerturbConfig(merge_rate=1.5)


def _mean_metrics(profile, frames):
    rows = [frame_metrics(simulate_initial(gt, profile, seed=s, depth=d, rgb=c), gt) for s, (gt, d, c) in enumerate(frames)]
    n = [int(simulate_initial(gt, profile, seed=s, depth=d, rgb=c).max()) for s, (gt, d, c) in enumerate(frames)]
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}, float(np.mean(n))


def test_profiles_move_metrics_in_the_expected_direction():
    frames = [clutter(seed=s) for s in range(4)]
    n_gt = float(np.mean([gt.max() for gt, _, _ in frames]))
    clean, n_clean = _mean_metrics("clean", frames)
    assert clean["Fn@.75"] == 1.0 and n_clean == n_gt
    merge_heavy = PerturbConfig(merge_rate=0.8, max_group=4)
    m, n_m = _mean_metrics(merge_heavy, frames)
    assert m["Fn@.75"] < 0.8 and n_m < n_gt
    frag_heavy = PerturbConfig(fragment_rate=0.8)
    f, n_f = _mean_metrics(frag_heavy, frames)
    assert n_f > n_gt
    for name in ("uoisnet3d", "pointgroup", "maskrcnn"):
        r, n = _mean_metrics(name, frames)
        assert r["Fn@.75"] < 1.0 and n < n_gt, name  # mostly under-segmentation
    pg, n_pg = _mean_metrics("pointgroup", frames)
    uo, n_uo = _mean_metrics("uoisnet3d", frames)
    assert pg["Fn@.75"] < uo["Fn@.75"] and n_pg < n_uo  # PointGroup merges more
    ucn, _ = _mean_metrics("ucn", frames)
    assert ucn["Fn@.75"] < 1.0


def test_profiles_on_real_labels(ycbv_root):
    """On real YCB-Video ground truth the merge-heavy profiles also lower Fn@.75 and the object count."""
    from rice_engine import io

    paths = sorted(ycbv_root.glob("*/*-label.png"))[:6]
    assert paths
    gts = [io.read_labels(p) for p in paths]
    for name in ("pointgroup",):
        fn, n_pred, n_gt = [], [], []
        for s, gt in enumerate(gts):
            pred = simulate_initial(gt, name, seed=s)
            fn.append(frame_metrics(pred, gt)["Fn@.75"])
            n_pred.append(int(pred.max()))
            n_gt.append(len(objects_of(gt)))
        assert np.mean(fn) < 1.0 and np.sum(n_pred) < np.sum(n_gt)
