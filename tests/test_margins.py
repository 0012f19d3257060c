"""Each op's acceptance margin binds its own op, from the request and from the checkpoint; the
foreground gate uses the request's share and the caller's foreground only; ``assess`` searches the
caller's foreground for missed regions.

A margin of +1 is above any SGS-Net score gap (scores lie in (0, 1)): no child of that op is kept;
a margin of −1 is below any gap: every child is kept. So the checks below do not depend on what
the (random) networks score, only on which margin the search applied to which op.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rice_engine import RefineParams
from rice_engine.graph import SegGraph
from rice_engine.nets.model import RiceNets
from rice_engine.refiner import Refiner, gate_by_foreground
from rice_engine.types import ALL_OPS

from scenes import box_scene

BASE = dict(threshold=0.0, iterations=1, branch=2, min_size=30, seed=0)
OWN = {"split": "margin", "merge": "merge_margin", "delete": "delete_margin", "add": "add_margin"}
STRICT, LOOSE = 1.0, -1.0


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def nets(random_nets) -> RiceNets:
    return random_nets


@pytest.fixture(scope="module")
def refiner(nets) -> Refiner:
    return Refiner(nets, torch.device("cpu"), "test-random")


@pytest.fixture(scope="module")
def scene():
    """The box scene with box 3 left out of the initial labels and a foreground that holds all three
    boxes: every op has something to propose (a cut, the touching pair, a mask, the missed box)."""
    frame, gt = box_scene()
    initial = np.where(gt == 3, 0, gt)
    return frame, gt, initial, gt > 0


def _margins(own_op: str, own: float, rest: float) -> dict[str, float]:
    """``own`` for ``own_op``'s margin, ``rest`` for every other margin (split has no margin of its own:
    it is judged by ``margin``)."""
    d = {name: rest for name in set(OWN.values())}
    d[OWN[own_op]] = own
    return d


def _run(refiner: Refiner, scene, op: str, **params):
    frame, _, initial, fg = scene
    return refiner.refine(frame, initial, foreground=fg, params=RefineParams(ops=(op,), **BASE, **params))


@pytest.mark.parametrize("op", ALL_OPS)
def test_margin_for_names_each_ops_own_margin(op):
    p = RefineParams(margin=0.125, add_margin=0.25, merge_margin=0.375, delete_margin=0.5)
    assert p.margin_for(op) == {"split": 0.125, "add": 0.25, "merge": 0.375, "delete": 0.5}[op]
    unset = RefineParams(margin=0.125)
    assert unset.margin_for(op) == 0.125  # an op without its own margin: the margin


@pytest.mark.parametrize("op", ALL_OPS)
def test_the_requests_margin_binds_its_own_op(refiner, scene, op):
    loose = _run(refiner, scene, op, **_margins(op, LOOSE, LOOSE))
    assert loose.stats.accepted > 0, f"{op} makes no children here: the test proves nothing"
    stopped = _run(refiner, scene, op, **_margins(op, STRICT, LOOSE))  # only its own margin is strict
    assert stopped.stats.accepted == 0 and stopped.stats.rejected > 0, op
    if op != "split":  # split's margin is the margin: there is no "other" margin to keep it strict
        kept = _run(refiner, scene, op, **_margins(op, LOOSE, STRICT))  # every margin but its own is strict
        assert kept.stats.rejected == 0 and kept.stats.accepted == loose.stats.accepted, op


@pytest.mark.parametrize("op", ALL_OPS)
def test_the_checkpoints_margin_binds_its_own_op(nets, scene, op):
    def ckpt(own, rest):
        return Refiner(nets, torch.device("cpu"), "meta-test", _margins(op, own, rest))

    strict = ckpt(STRICT, LOOSE)
    p = strict.resolve_params(RefineParams())
    assert p.margin_for(op) == STRICT
    assert all(p.margin_for(o) == LOOSE for o in ALL_OPS if o != op and OWN[o] != OWN[op])
    stopped = _run(strict, scene, op)
    assert stopped.stats.accepted == 0 and stopped.stats.rejected > 0, op
    loose = _run(ckpt(LOOSE, STRICT), scene, op)
    assert loose.stats.accepted > 0 and (op == "split" or loose.stats.rejected == 0), op
    # a value in the request wins over the checkpoint's (0 too: a value, not "unset")
    assert strict.resolve_params(RefineParams(**{OWN[op]: 0.0})).margin_for(op) == 0.0
    overridden = _run(strict, scene, op, **{OWN[op]: LOOSE})
    assert overridden.stats.accepted > 0, op


@pytest.mark.parametrize("name", ["merge_margin", "delete_margin", "add_margin"])
def test_an_op_margin_the_checkpoint_lacks_is_the_margin(nets, name):
    r = Refiner(nets, torch.device("cpu"), "meta-test", {"margin": 0.25})
    p = r.resolve_params(RefineParams())
    assert getattr(p, name) == 0.25 and p.margin == 0.25
    r2 = Refiner(nets, torch.device("cpu"), "meta-test", {"margin": 0.25, name: -0.5})
    p2 = r2.resolve_params(RefineParams())
    assert getattr(p2, name) == -0.5 and p2.margin == 0.25
    others = {"merge_margin", "delete_margin", "add_margin"} - {name}
    assert all(getattr(p2, o) == 0.25 for o in others)


def test_the_stricter_add_margin_for_an_estimated_foreground_binds_the_search(nets, scene):
    frame, _, initial, fg = scene
    r = Refiner(nets, torch.device("cpu"), "meta-test",
                {"margin": LOOSE, "add_margin": LOOSE, "add_margin_estimated_foreground": STRICT})
    params = RefineParams(ops=("add",), **BASE)
    given = r.refine(frame, initial, foreground=fg, params=params)
    assert given.stats.accepted > 0
    estimated = r.refine(frame, initial, params=params)  # the engine's table-plane foreground
    assert estimated.stats.accepted == 0 and estimated.stats.rejected > 0


# --------------------------------------------------------------------------- the foreground gate
def _boxes_kept(res, gt) -> set[int]:
    return {int(i) for i in np.unique(gt[res.labels > 0]) if i}


def test_gate_share_is_inclusive_and_per_mask():
    hw = (20, 40)
    lab = np.zeros(hw, np.int32)
    lab[0:10, 0:10] = 1  # 100 px
    lab[0:10, 20:30] = 2
    g = SegGraph.from_labels(lab, 1)
    fg = np.zeros(hw, bool)
    fg[0:10, 0:5] = True  # half of mask 1
    fg[0:10, 20:22] = True  # a fifth of mask 2
    for share, kept in ((0.5, 1), (0.2, 2), (0.21, 1), (0.51, 0), (0.0, 2)):
        out, gone = gate_by_foreground(g, fg, share)
        assert len(out.masks) == kept and gone == 2 - kept, share


@pytest.mark.parametrize("share, kept", [(0.9, {1}), (0.5, {1, 2}), (0.3, {1, 2}), (0.2, {1, 2, 3}),
                                         (0.0, {1, 2, 3})])
def test_the_requests_gate_share_decides_which_masks_stay(refiner, share, kept):
    frame, gt = box_scene()
    fg = gt == 1  # box 1 inside, box 2 (40 columns) 60 % inside, box 3 (40 columns) 25 % inside
    fg |= (gt == 2) & (np.arange(gt.shape[1])[None, :] < 84)
    fg |= (gt == 3) & (np.arange(gt.shape[1])[None, :] < 120)
    p = RefineParams(ops=("delete",), threshold=1.0, seed=0, min_size=30, foreground_gate=share)  # root = answer
    res = refiner.refine(frame, gt, foreground=fg, params=p)
    assert _boxes_kept(res, gt) == kept, (share, res.notes)
    dropped = 3 - len(kept)
    assert any(f"{dropped} of 3 initial masks" in n for n in res.notes) == bool(dropped), res.notes


def test_the_gate_leaves_the_estimated_foreground_alone(refiner):
    """Without a foreground from the caller the Add op uses the table-plane estimate; masks outside
    it (here one painted on the bare table) are not dropped by the gate."""
    frame, gt = box_scene()
    initial = gt.copy()
    initial[2:22, 2:42] = 4  # 800 px of bare table
    est = refiner._estimate_foreground(frame.point_cloud(), frame.valid_depth())
    assert est is not None and est[initial == 4].mean() < 0.5, "the table mask lies inside the estimate"
    p = RefineParams(ops=("add",), threshold=1.0, seed=0, min_size=30, foreground_gate=0.5)
    res = refiner.refine(frame, initial, params=p)
    assert len(res.objects) == 4 and (res.labels[initial == 4] > 0).all()
    assert not any("foreground_gate" in n for n in res.notes), res.notes
    # ... while the same estimate given as the caller's foreground does gate it
    given = refiner.refine(frame, initial, foreground=est, params=p)
    assert len(given.objects) == 3 and not (given.labels[initial == 4] > 0).any()


# --------------------------------------------------------------------------- assess
def test_assess_searches_the_callers_foreground_for_missed_regions(refiner):
    frame, gt = box_scene()
    fg = np.zeros(gt.shape, bool)
    fg[2:24, 2:62] = True  # bare table: never in the table-plane estimate, 1320 px
    fg |= gt > 0
    res = refiner.assess(frame, gt, fg)
    assert len(res.missed) == 1, [m.to_dict() for m in res.missed]
    m = res.missed[0]
    x0, y0, x1, y1 = m.bbox
    assert (x0, y0) >= (2, 2) and (x1, y1) <= (62, 24) and m.area > 0.8 * 22 * 60
    assert res.missed_labels[fg & (gt == 0)].min() == 1 and not res.missed_labels[~fg].any()
    # no foreground: the estimate (the boxes, all labelled) leaves nothing of the table to add
    est = refiner.assess(frame, gt)
    assert not (est.missed_labels[2:24, 2:62] > 0).any()
    # a different foreground, different missed regions: the caller's is the one searched
    fg2 = (gt > 0) | (np.arange(gt.shape[0])[:, None] >= 112)
    res2 = refiner.assess(frame, gt, fg2)
    assert res2.missed and all(mm.bbox[1] >= 112 for mm in res2.missed)
