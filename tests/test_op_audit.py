"""examples/op_audit.py: every child of the search, SGS-Net's gap against the true change."""

from __future__ import annotations


from rice_engine import RefineParams
from rice_engine.metrics import graph_score_target
from rice_engine.refiner import Refiner

from example_scripts import load_example
from scenes import box_scene


def _example():
    return load_example("op_audit")


def test_audit_rows_follow_the_tree_and_the_truth_is_never_improved(capsys):
    ex = _example()
    frame, gt = box_scene()
    refiner = Refiner.load(device="cpu")
    frames = [("f", frame, gt)]
    # one iteration: every child's parent is the truth itself
    loose = RefineParams(min_size=30, threshold=0.0, iterations=1, margin=-1.0, merge_margin=-1.0,
                         delete_margin=-1.0, add_margin=-1.0)
    rows = ex.audit(refiner, frames, ["truth"], "labels", loose)
    assert rows and all(kept for *_, kept in rows), "margins of -1: every child the budget allows is kept"
    assert {op for op, *_ in rows} >= {"merge", "delete"}
    assert graph_score_target(gt, gt) == 1.0
    assert all(change <= 1e-9 for _, _, _, _, change, _ in rows), "no child of the truth beats it"
    strict = ex.audit(refiner, frames, ["truth"], "labels", RefineParams(min_size=30, threshold=0.0, margin=1.0,
                                                                       merge_margin=1.0, delete_margin=1.0,
                                                                       add_margin=1.0))
    assert strict and not any(kept for *_, kept in strict), "margins of 1: every child is turned down"
    ex.report(rows)
    out = capsys.readouterr().out
    n_merge = sum(op == "merge" for op, *_ in rows)
    assert f"merge: {n_merge} children, 0 help, " in out, out
    assert "harming children the search kept:" in out and " truth " in out
