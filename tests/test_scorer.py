"""``Refiner.score`` / ``Refiner.assess`` with the shipped weights, and an empty initial segmentation.

The frames: the bundled demo frame (`rice_engine/assets/demo`, synthetic test split, with its
ground truth) and the small box scene of `tests/scenes.py`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import rice_engine
from rice_engine import InputError, RefineParams, ScoreResult
from rice_engine.data import read_frame
from rice_engine.graph import SegGraph
from rice_engine.refiner import DEFAULT_WEIGHTS, Refiner

from scenes import box_scene

DEMO = Path(rice_engine.__file__).resolve().parent / "assets" / "demo"


@pytest.fixture(scope="module")
def shipped() -> Refiner:
    assert DEFAULT_WEIGHTS.is_file(), "no shipped checkpoint"
    return Refiner.load(device="cpu")


@pytest.fixture(scope="module")
def demo():
    frame, gt, _ = read_frame(DEMO)
    return frame, gt


@pytest.fixture(scope="module")
def gt_score(shipped, demo) -> float:
    frame, gt = demo
    return shipped.score(frame, gt)


def merge_touching(gt: np.ndarray) -> tuple[np.ndarray, int, int]:
    """``gt`` with the first two touching objects merged into one id; (labels, kept id, merged id)."""
    ids = [int(i) for i in np.unique(gt) if i]
    i, j = SegGraph.from_labels(gt, 1).touching[0]
    merged = gt.copy()
    merged[merged == ids[j]] = ids[i]
    return merged, ids[i], ids[j]


def test_score_is_a_probability_and_prefers_the_truth_to_merges(shipped, demo, gt_score) -> None:
    frame, gt = demo
    merged, a, b = merge_touching(gt)
    s_gt, s_merged = gt_score, shipped.score(frame, merged)
    assert isinstance(s_gt, float) and 0.0 <= s_gt <= 1.0 and 0.0 <= s_merged <= 1.0
    assert shipped.score(frame, gt) == s_gt  # deterministic
    # merging two touching objects is a mistake SGS-Net mostly sees on this default-style (toy)
    # frame, where every score of the current weights (trained on realistic scenes) is near 0.99:
    # the truth wins 14 of the 21 single merges, and no merge beats it by more than 0.004
    g = SegGraph.from_labels(gt, 1)
    ids = [int(i) for i in np.unique(gt) if i]
    gaps = []
    for i, j in g.touching:
        one = gt.copy()
        one[one == ids[j]] = ids[i]
        gaps.append(s_gt - shipped.score(frame, one))
    assert len(gaps) >= 10
    assert np.mean(np.array(gaps) > 0) > 0.6, gaps
    assert min(gaps) > -0.01 and max(gaps) > 0.01, gaps


def test_score_is_the_search_roots_score(shipped, demo, gt_score) -> None:
    """What ``assess`` reports is what the sample tree scores the same graph with (no search)."""
    frame, gt = demo
    root = shipped.refine(frame, gt, params=RefineParams(iterations=0))
    assert root.score == gt_score


def test_assess_reports_every_input_id_with_keep(shipped, demo) -> None:
    frame, gt = demo
    labels = np.where(gt > 0, gt.astype(np.int64) * 7 + 100, 0).astype(np.uint16)  # non-contiguous ids
    speck_id = 9000
    labels[0:5, 0:5] = speck_id  # 25 px: under min_size
    res = shipped.assess(frame, labels)
    assert isinstance(res, ScoreResult) and res.model_version == shipped.version
    ids = [int(i) for i in np.unique(labels) if i]
    assert [o.id for o in res.objects] == ids
    for o in res.objects:
        m = labels == o.id
        ys, xs = np.nonzero(m)
        assert o.area == int(m.sum())
        assert o.bbox == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        if o.id == speck_id:
            assert o.keep is None
        else:
            assert o.keep is not None and 0.0 <= o.keep <= 1.0
    assert np.mean([o.keep for o in res.objects if o.keep is not None]) > 0.5  # true objects: mostly kept
    assert any("min_size=250" in n and "not scored" in n for n in res.notes), res.notes
    assert {"backbone", "total"} <= set(res.timings)
    # the speck is left out of the scored graph: the same score as without it
    assert res.score == pytest.approx(shipped.score(frame, np.where(labels == speck_id, 0, labels)), abs=1e-6)
    assert shipped.assess(frame, labels, min_size=10).objects[-1].keep is not None


def test_missed_regions_are_the_uncovered_foreground(shipped) -> None:
    frame, gt = box_scene()
    fg = gt > 0
    partial = np.where(gt == 3, 0, gt)  # object 3 is not segmented
    res = shipped.assess(frame, partial, foreground=fg)
    assert len(res.missed) == 1
    (m,) = res.missed
    assert m.id == 1 and 0.0 <= m.keep <= 1.0
    assert res.missed_labels.dtype == np.uint16 and res.missed_labels.shape == gt.shape
    assert np.array_equal(res.missed_labels == 1, gt == 3) and m.area == int((gt == 3).sum())
    assert m.bbox == (110, 80, 150, 110)
    full = shipped.assess(frame, gt, foreground=fg)
    assert full.missed == [] and not full.missed_labels.any()


def test_empty_labels_score_the_background_only_graph(shipped, demo, gt_score) -> None:
    frame, gt = demo
    res = shipped.assess(frame, np.zeros_like(gt))
    assert res.objects == [] and 0.0 <= res.score <= 1.0
    assert res.score < gt_score
    assert res.missed, "the table-plane foreground is estimated and nothing covers it"
    assert sum(m.area for m in res.missed) == int((res.missed_labels > 0).sum())


def test_bad_inputs_name_the_field(shipped) -> None:
    frame, gt = box_scene()
    for bad in (gt[:-1], gt[None], gt.astype(np.float32), [[1, 2]]):
        with pytest.raises(InputError) as e:
            shipped.assess(frame, bad)
        assert e.value.field == "labels"
    with pytest.raises(InputError) as e:
        shipped.score(frame, gt, foreground=np.ones((3, 3), bool))
    assert e.value.field == "foreground"
    with pytest.raises(InputError) as e:
        shipped.assess(frame, gt, min_size=0)
    assert e.value.field == "params.min_size"


def test_an_empty_initial_segmentation_is_refined_from_the_background(shipped) -> None:
    frame, gt = box_scene()
    empty = np.zeros_like(gt)
    nothing = shipped.refine(frame, empty, foreground=np.zeros(gt.shape, bool), params=RefineParams(seed=0))
    assert nothing.objects == [] and not nothing.labels.any() and nothing.labels.dtype == np.uint16
    assert any("initial segmentation was empty" in n and "nothing was added" in n for n in nothing.notes)
    assert 0.0 <= nothing.score <= 1.0 and nothing.uncertainty.shape == gt.shape
    # whether SGS-Net accepts an Add is the model's call (its calibrated margins); that Add can
    # grow objects out of the background-only graph is the search's: every child kept (use_sgs=False)
    add_only = dict(seed=0, ops=("add",), threshold=0.0, use_sgs=False)
    found = shipped.refine(frame, empty, foreground=gt > 0, params=RefineParams(**add_only))
    assert found.objects and all(o.op == "add" for o in found.objects)
    assert (found.labels > 0).sum() > 0.9 * (gt > 0).sum()
    assert any("initial segmentation was empty" in n and "added" in n for n in found.notes)
    uncached = shipped.refine(frame, empty, foreground=gt > 0, params=RefineParams(cache=False, **add_only))
    assert np.array_equal(uncached.labels, found.labels)
    scored = shipped.refine(frame, empty, foreground=gt > 0, params=RefineParams(seed=0))  # with SGS-Net
    assert scored.labels.shape == gt.shape and any("initial segmentation was empty" in n for n in scored.notes)
