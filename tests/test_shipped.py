"""The shipped weights: they load by default and improve a held-out synthetic frame.

The frame is the bundled demo frame (`rice_engine/assets/demo`), made by our generator from
the *test* split (objects never seen in training), with an initial segmentation from the
classical segmenter (`rice segment`) stored beside it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import rice_engine
from rice_engine import RefineParams
from rice_engine.data import read_frame
from rice_engine.data.perturb import simulate_initial
from rice_engine.metrics import frame_metrics
from rice_engine.refiner import DEFAULT_WEIGHTS, Refiner

DEMO = Path(rice_engine.__file__).resolve().parent / "assets" / "demo"


@pytest.fixture(scope="module")
def shipped() -> Refiner:
    assert DEFAULT_WEIGHTS.is_file(), "no shipped checkpoint"
    r = Refiner.load()
    assert r.version.startswith("rice")
    return r


@pytest.fixture(scope="module")
def demo():
    frame, gt, initial = read_frame(DEMO)
    assert gt is not None and initial is not None
    return frame, gt, initial


def test_shipped_checkpoint_is_small_and_loads_by_default(shipped):
    assert DEFAULT_WEIGHTS.stat().st_size < 20 * 2**20
    assert shipped.meta.get("steps1", 0) > 0 and shipped.meta.get("steps2", 0) > 0


def test_refining_a_good_classical_segmentation_does_not_hurt_it(shipped, demo):
    frame, gt, initial = demo  # the classical segmenter already gets F_n@.75 = 0.81 here
    res = shipped.refine(frame, initial, params=RefineParams(seed=0))
    before, after = frame_metrics(initial, gt), frame_metrics(res.labels, gt)
    assert after["Fn@.75"] >= before["Fn@.75"], (before["Fn@.75"], after["Fn@.75"])
    assert after["overlap_Fn"] >= before["overlap_Fn"] - 0.01


def test_refining_a_merge_heavy_initial_segmentation_splits_objects(shipped, demo):
    frame, gt, _ = demo
    initial = simulate_initial(gt, "pointgroup", seed=0, depth=frame.depth, rgb=frame.rgb)
    res = shipped.refine(frame, initial, params=RefineParams(seed=0))
    before, after = frame_metrics(initial, gt), frame_metrics(res.labels, gt)
    assert after["Fn@.75"] > before["Fn@.75"], (before["Fn@.75"], after["Fn@.75"])
    assert len(res.objects) > len(np.unique(initial)) - 1  # it split under-segmented masks
    assert any(o.op == "split" for o in res.objects)
