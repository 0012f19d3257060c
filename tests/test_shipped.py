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
def ycbv_frame(ycbv_root):
    from rice_engine.data.loaders import load_dataset

    sample = next(s for s in load_dataset(str(ycbv_root), "ycbv") if s.name.startswith("0001") and "000009" in s.name)
    return sample.frame, sample.labels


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


@pytest.mark.parametrize("foreground", [False, True], ids=["estimated-foreground", "labelled-foreground"])
def test_refining_the_ground_truth_of_a_held_out_synthetic_frame_leaves_it(shipped, demo, foreground):
    """A perfect segmentation must survive RICE: SGS-Net has to turn down SplitNet's cuts along
    printed edges and the Add op's slivers, not accept them because they are more masks."""
    from rice_engine.experiments import labelled_foreground

    frame, gt, _ = demo
    fg = labelled_foreground(gt) if foreground else None
    res = shipped.refine(frame, gt, foreground=fg, params=RefineParams(seed=0))
    before, after = frame_metrics(gt, gt), frame_metrics(res.labels, gt)
    assert after["Fn@.75"] >= before["Fn@.75"] - 0.05, (res.stats, after["Fn@.75"])
    assert after["overlap_Fn"] >= 0.95


@pytest.mark.parametrize("foreground", [False, True], ids=["estimated-foreground", "labelled-foreground"])
def test_refining_the_ground_truth_of_a_real_frame_leaves_it(shipped, ycbv_frame, foreground):
    """The same on a real YCB-Video frame (validation video 0001, never trained on): its
    objects carry printed labels that the synthetic training objects lack."""
    from rice_engine.experiments import labelled_foreground

    from rice_engine.experiments.frames import engine_view

    frame, gt = ycbv_frame
    fg = labelled_foreground(gt) if foreground else None
    res = shipped.refine(frame, gt, foreground=fg, params=RefineParams(seed=0))
    kept = frame_metrics(engine_view(gt, 250), gt)  # what the engine starts from (masks ≥ 250 px)
    after = frame_metrics(res.labels, gt)
    assert after["Fn@.75"] >= kept["Fn@.75"], (res.stats, [o.op for o in res.objects])
