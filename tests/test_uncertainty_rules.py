"""The "look here" rules of the ``evidence`` estimator, end to end through ``Refiner.refine``.

A checkpoint's ``uncertainty`` block sets the estimator, its Platt calibration (a, b) of
sigmoid(a · ln p + b) and the ``uncertain_below`` threshold; each object's confidence is
p = share · Π(1 − doubt) over all three SO-Net doubts (delete, split, merge), calibrated, and
the object is ``uncertain`` when that confidence is strictly below the threshold. These tests use
a checkpoint with a calibration, objects on both sides of its threshold and a merge doubt, so
that the calibration, the threshold, the strict comparison and the merge term are each exercised.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rice_engine import RefineParams
from rice_engine.nets.model import RiceNets
from rice_engine.refiner import Refiner
from rice_engine.uncertainty import PROB_FLOOR, doubted_confidence, estimator_graphs, object_confidence

from scenes import box_scene

# every child is weighed and turned down (margins above any score gap): the answer is the root, whose
# two touching boxes carry a merge doubt, and the turned-down children make the shares differ
PARAMS = dict(threshold=0.0, iterations=1, branch=2, min_size=30, seed=0, margin=1.0, add_margin=1.0,
              merge_margin=1.0, delete_margin=1.0)
CAL = (0.5, 1.0)  # a ≠ b, so a swap shows; sigmoid(a · ln p + b) = p only near p = 0.68, far above these p
TEMPERATURE = 0.1


def _sigmoid(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


def _calibrated(p: float, a: float, b: float) -> float:
    return _sigmoid(a * math.log(max(p, PROB_FLOOR)) + b)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def nets(random_nets) -> RiceNets:
    return random_nets


@pytest.fixture(scope="module")
def scene():
    return box_scene()  # boxes 1 and 2 touch: a merge doubt for both


def _evidence(nets, below=None, calibration=CAL) -> Refiner:
    unc = {"estimator": "evidence", "temperature": TEMPERATURE}
    if below is not None:
        unc["uncertain_below"] = below
    if calibration is not None:
        unc["calibration"] = list(calibration)
    return Refiner(nets, torch.device("cpu"), "test-evidence", {"uncertainty": unc})


# --------------------------------------------------------------------------- the formula alone
def test_doubted_confidence_uses_every_doubt_and_the_calibration_in_order():
    # the merge doubt (third) counts as much as the others
    assert doubted_confidence(1.0, [0.0, 0.0, 0.5]) == pytest.approx(0.5)
    assert doubted_confidence(0.8, [0.25, 0.5, 0.5]) == pytest.approx(0.8 * 0.75 * 0.5 * 0.5)
    assert doubted_confidence(1.0, [0.0, 0.0, 0.9]) < doubted_confidence(1.0, [0.0, 0.0, 0.1])
    # calibrated: sigmoid(a · ln p + b) with a the slope of ln p and b the offset
    p = 0.8 * 0.75 * 0.5 * 0.5
    got = doubted_confidence(0.8, [0.25, 0.5, 0.5], CAL)
    assert got == pytest.approx(_calibrated(p, *CAL), rel=1e-9)
    assert got != pytest.approx(_calibrated(p, CAL[1], CAL[0]), rel=1e-3)  # not (b, a)
    assert doubted_confidence(0.5, [], (1.0, 0.0)) == pytest.approx(1 / 3)  # (1, 0): sigmoid(ln p) = p / (1 + p)
    assert doubted_confidence(1.0, [], (3.0, 0.25)) == pytest.approx(_sigmoid(0.25))  # ln 1 = 0: b alone
    assert doubted_confidence(math.e ** -1, [], (2.0, 0.0)) == pytest.approx(_sigmoid(-2.0))  # a alone
    # p = 0 is taken at the floor, not log(0)
    assert doubted_confidence(1.0, [1.0], (1.0, 0.0)) == pytest.approx(_calibrated(PROB_FLOOR, 1.0, 0.0))


# --------------------------------------------------------------------------- through the refiner
@pytest.fixture(scope="module")
def calibrated_run(nets, scene):
    """One refinement under a calibrated evidence checkpoint, and what each object's confidence must be."""
    frame, gt = scene
    res = _evidence(nets, below=0.5).refine(frame, gt, params=RefineParams(**PARAMS), keep_tree=True)
    assert not res.partial and len(res.objects) == 3 and res.stats.rejected > 0
    graphs, w = estimator_graphs(res.tree, "evidence", TEMPERATURE)
    best = res.tree.nodes[res.tree.best()].graph
    rows = []
    for o, m in zip(res.objects, best.masks):
        assert set(o.doubts) == {"delete", "split", "merge"}
        share = object_confidence(m, graphs, weights=w)
        raw = share * np.prod([1.0 - o.doubts[k] for k in ("delete", "split", "merge")])
        no_merge = share * (1.0 - o.doubts["delete"]) * (1.0 - o.doubts["split"])
        rows.append({"conf": o.confidence, "raw": raw, "no_merge": no_merge})
    return frame, gt, res, rows


def test_calibration_is_applied_to_every_doubt(calibrated_run):
    _, _, res, rows = calibrated_run
    # the scene has a merge doubt that matters (the touching boxes), or the merge term is untested
    assert max(o.doubts["merge"] for o in res.objects) > 0.05
    assert any(abs(_calibrated(r["no_merge"], *CAL) - _calibrated(r["raw"], *CAL)) > 1e-3 for r in rows)
    for r in rows:
        assert r["conf"] == pytest.approx(_calibrated(r["raw"], *CAL), rel=1e-5, abs=1e-7)
        assert r["conf"] != pytest.approx(r["raw"], abs=1e-4)  # the calibration was applied
        assert r["conf"] != pytest.approx(_calibrated(r["raw"], CAL[1], CAL[0]), abs=1e-4)  # a and b in order


def _threshold_between(confs: list[float]) -> float:
    """A threshold between two neighbouring confidences that flags a different set than 0.5 would."""
    c = sorted(set(confs))
    assert len(c) >= 2, f"all objects have the same confidence {c}: nothing to split"
    for lo, hi in zip(c, c[1:]):
        t = (lo + hi) / 2
        if [x < t for x in confs] != [x < 0.5 for x in confs] and hi - lo > 1e-6:
            return t
    raise AssertionError(f"no threshold separates {c} differently from 0.5")


def test_the_checkpoints_threshold_splits_the_objects_strictly(nets, calibrated_run):
    frame, gt, first, rows = calibrated_run
    confs = [r["conf"] for r in rows]
    below = _threshold_between(confs)
    assert below != 0.5
    res = _evidence(nets, below=below).refine(frame, gt, params=RefineParams(**PARAMS))
    got = [o.confidence for o in res.objects]
    assert np.allclose(got, confs, rtol=1e-6, atol=1e-9)  # the threshold changes no confidence
    flags = [o.uncertain for o in res.objects]
    assert flags == [c < below for c in got]
    assert any(flags) and not all(flags), "objects on both sides of the checkpoint's threshold"
    assert flags != [c < 0.5 for c in got], "the checkpoint's threshold, not the default 0.5"
    assert [o.to_dict()["uncertain"] for o in res.objects] == flags


def test_a_confidence_equal_to_the_threshold_is_not_uncertain(nets, scene):
    """Calibration (0, b) maps every object to sigmoid(b) exactly; with that as the threshold,
    "below" is strict: no object is flagged, and the next float up flags them all."""
    frame, gt = scene
    b = 0.0  # sigmoid(0) = 0.5 exactly in IEEE arithmetic on any CPU
    at = _evidence(nets, below=0.5, calibration=(0.0, b)).refine(frame, gt, params=RefineParams(**PARAMS))
    assert at.objects and all(o.confidence == 0.5 for o in at.objects)
    assert not any(o.uncertain for o in at.objects)
    above = _evidence(nets, below=float(np.nextafter(0.5, 1.0)), calibration=(0.0, b))
    res = above.refine(frame, gt, params=RefineParams(**PARAMS))
    assert all(o.uncertain for o in res.objects)


def test_uncertain_below_is_read_from_the_checkpoint(nets):
    assert _evidence(nets, below=0.83).uncertain_below == 0.83
    assert _evidence(nets).uncertain_below == 0.5  # a checkpoint without one: 0.5
    assert _evidence(nets).uncertainty_calibration == CAL
    assert _evidence(nets, calibration=None).uncertainty_calibration is None


def test_without_a_calibration_the_raw_product_is_the_confidence(nets, calibrated_run):
    frame, gt, _, rows = calibrated_run
    res = _evidence(nets, below=0.5, calibration=None).refine(frame, gt, params=RefineParams(**PARAMS))
    assert np.allclose([o.confidence for o in res.objects], [r["raw"] for r in rows], rtol=1e-6, atol=1e-9)
    assert [o.uncertain for o in res.objects] == [o.confidence < 0.5 for o in res.objects]
