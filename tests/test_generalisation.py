"""Leave-one-video-out (`rice eval --experiment generalisation`): the fold logic, the preset choice,
the op audit, the resumable cache, and one real run end to end on a tiny labelled set."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from rice_engine.experiments import generalisation as G
from rice_engine.graph import SegGraph
from rice_engine.tree import SampleTree, TreeNode
from rice_engine.types import RefineParams, TreeStats


def rec(group, frame, preset, method, fg, initial, rice, **kw) -> G.Record:
    return G.Record("d", group, frame, preset, method, fg, initial, rice, **kw)


def records(gains: dict[tuple[str, str], float], truth_loss: dict[tuple[str, str], float]) -> list[G.Record]:
    """Every method on two frames of each of three videos: initial 0.5, RICE 0.5 · (1 + gain) for a
    (preset, video); the truth 1.0 → 1.0 − loss."""
    out = []
    for (preset, video), g in gains.items():
        for f in range(2):
            name = f"{video}/{f:06d}"
            for fg in G.FOREGROUNDS:
                for m in G.METHODS:
                    if m == "truth":
                        out.append(rec(video, name, preset, m, fg, 1.0, 1.0 - truth_loss.get((preset, video), 0.0)))
                    else:
                        out.append(rec(video, name, preset, m, fg, 0.5, 0.5 * (1 + g)))
    return out


def test_gain_is_relative_for_methods_and_points_for_the_truth():
    rs = [rec("a", "a/1", "p", "uoisnet3d", "labels", 0.5, 0.6), rec("a", "a/2", "p", "uoisnet3d", "labels", 0.3, 0.4)]
    assert G.gain(rs, "uoisnet3d") == pytest.approx(100 * (0.5 - 0.4) / 0.4)
    assert G.gain([rec("a", "a/1", "p", "truth", "labels", 1.0, 0.97)], "truth") == pytest.approx(-3.0)
    assert np.isnan(G.gain([], "truth"))


def test_each_fold_chooses_on_the_other_videos_and_reports_the_held_out_one():
    # preset A is better on videos 0000 and 0001, B on 0002; B costs the truth 1 point on 0000
    gains = {("A", "0000"): 0.3, ("A", "0001"): 0.3, ("A", "0002"): 0.0,
             ("B", "0000"): 0.1, ("B", "0001"): 0.1, ("B", "0002"): 0.9}
    rs = records(gains, {("B", "0000"): 0.01})
    out = G.lovo(rs, ["A", "B"])
    chosen = {f["held_out"]: f["preset"] for f in out["folds"]}
    # held out 0002: fit on 0000+0001 → A (+30 %); reported on 0002 with A: +0 %
    assert chosen["0002"] == "A" and out["folds"][2]["table"]["uoisnet3d/labels"]["gain"] == pytest.approx(0.0)
    # held out 0000: fit on 0001+0002 → B has the larger mean gain (+50 % vs +15 %) and loses no truth there
    assert chosen["0000"] == "B"
    # held out 0001: on 0000+0002 B's mean gain is larger and its truth loss (1 point on half the frames:
    # 0.5) within the limit → B
    assert chosen["0001"] == "B"
    # the truth limit decides when it binds: B loses 4 points on 0000 (2 on 0000+0002)
    rs = records(gains, {("B", "0000"): 0.04})
    chosen = {f["held_out"]: f["preset"] for f in G.lovo(rs, ["A", "B"])["folds"]}
    assert chosen["0001"] == "A" and chosen["0002"] == "A" and chosen["0000"] == "B"


def test_when_every_preset_harms_the_truth_on_the_fit_videos_the_smallest_loss_wins():
    """A and B both cost the truth more than the limit on the fit videos; B gains more elsewhere but
    loses more truth: A is taken (the gain decided until 2026-12-24). Within the limit the gain decides."""
    gains = {(p, v): g for p, g in (("A", 0.1), ("B", 0.5)) for v in ("0000", "0001", "0002")}
    rs = records(gains, {("A", v): 0.03 for v in ("0000", "0001", "0002")} | {("B", v): 0.2 for v in ("0000", "0001", "0002")})
    assert G.choose(rs, ["A", "B"]) == "A"
    assert all(f["preset"] == "A" for f in G.lovo(rs, ["A", "B"])["folds"])
    rs = records(gains, {("A", v): 0.005 for v in ("0000", "0001", "0002")} | {("B", v): 0.008 for v in ("0000", "0001", "0002")})
    assert G.choose(rs, ["A", "B"]) == "B"  # both within 1 point: the larger gain
    rs = records(gains, {("B", v): 0.03 for v in ("0000", "0001", "0002")})
    assert G.choose(rs, ["A", "B"]) == "A"  # only A within the limit


def test_a_preset_that_harms_the_truth_on_a_holdout_split_is_not_chosen():
    gains = {("A", v): 0.1 for v in ("0000", "0001", "0002")} | {("B", v): 0.5 for v in ("0000", "0001", "0002")}
    rs = records(gains, {})
    hold = [G.Record("synth", "s0", "s0/v0", p, "truth", fg, 1.0, 0.95 if p == "B" else 1.0)
            for p in ("A", "B") for fg in G.FOREGROUNDS]
    assert G.choose(rs, ["A", "B"]) == "B"
    assert G.choose(rs, ["A", "B"], hold) == "A"


def test_when_every_preset_harms_the_truth_somewhere_the_fewest_failed_splits_win():
    """B gains most but fails on two splits, A and C on one each: the better of A and C (C) is taken,
    not B (the old fallback allowed every preset then)."""
    gains = {(p, v): g for p, g in (("A", 0.1), ("B", 0.5), ("C", 0.2)) for v in ("0000", "0001", "0002")}
    rs = records(gains, {})
    loss = {("A", "s0"): 0.05, ("B", "s0"): 0.05, ("B", "s1"): 0.05, ("C", "s1"): 0.02}
    hold = [G.Record(ds, ds, f"{ds}/v0", p, "truth", fg, 1.0, 1.0 - loss.get((p, ds), 0.0))
            for ds in ("s0", "s1") for p in ("A", "B", "C") for fg in G.FOREGROUNDS]
    assert [G.truth_violations(p, hold) for p in "ABC"] == [1, 2, 1]
    assert G.choose(rs, ["A", "B", "C"], hold) == "C"


def test_complete_keeps_only_runs_every_preset_has():
    rs = [rec("a", "a/1", "A", "truth", "labels", 1, 1), rec("a", "a/1", "B", "truth", "labels", 1, 1),
          rec("a", "a/2", "A", "truth", "labels", 1, 1)]
    assert {(r.frame, r.preset) for r in G.complete(rs, ["A", "B"])} == {("a/1", "A"), ("a/1", "B")}


def test_path_op_audit_counts_each_merged_mask_and_whether_it_was_right():
    gt = np.zeros((20, 30), np.uint16)
    gt[2:8, 2:12], gt[2:8, 14:26], gt[12:18, 2:26] = 1, 2, 3
    halves = gt.copy()
    halves[2:8, 7:12] = 4  # object 1 in two pieces (1, 4); object 3 in two pieces (3, 5)
    halves[12:18, 14:26] = 5
    root = SegGraph.from_labels(halves, 1, 10)
    right = halves.copy()
    right[right == 4], right[right == 5] = 1, 3  # both merges right
    wrong = halves.copy()
    wrong[wrong == 2] = 1  # object 1's left half joined with object 2: wrong
    for merged, n_right in ((right, 2), (wrong, 0)):
        child = SegGraph.from_labels(merged, 1, 10)
        tree = SampleTree([TreeNode(root, 0.5, None, "root", 0), TreeNode(child, 0.6, 0, "merge", 1)], TreeStats())
        audit = G.path_op_audit(tree, 1, gt)
        assert audit["merges"] == (2 if merged is right else 1) and audit["merges_right"] == n_right
    # a split of object 1 into its halves is wrong (one object); the split of the root's merged 1+2 is right
    split_child = SegGraph.from_labels(halves, 1, 10)
    tree = SampleTree([TreeNode(SegGraph.from_labels(wrong, 1, 10), 0.5, None, "root", 0),
                       TreeNode(split_child, 0.6, 0, "split", 1)], TreeStats())
    assert G.path_op_audit(tree, 1, gt) == {"merges": 0, "merges_right": 0, "splits": 1, "splits_right": 1}


def test_run_on_real_weights_is_resumable_and_reported(tmp_path):
    """Two tiny 'videos' of box scenes, the real engine, two presets: a second call reads everything
    from the cache (no refinement), and the report has a row per fold."""
    from rice_engine.refiner import Refiner

    from scenes import box_scene

    frame, gt = box_scene()
    frames = [(f"v{v}/{f:06d}", frame, gt) for v in range(2) for f in range(1)]
    cache = tmp_path / "g.jsonl"
    refiner = Refiner.load(device="cpu")
    base = RefineParams(iterations=1, branch=2)
    methods = ("truth", "uoisnet3d")
    out = G.run_generalisation(refiner, frames, "boxes", base, presets=("shipped", "paper"), methods=methods,
                               cache=cache)
    lines = cache.read_text().splitlines()
    assert len(lines) == 2 * 2 * 2 * 2  # presets × methods × foregrounds × frames
    assert {json.loads(x)["group"] for x in lines} == {"v0", "v1"}
    assert [f["held_out"] for f in out["folds"]] == ["v0", "v1"]
    md = G.markdown(out)
    assert "| v0 |" in md and "| **worst** |" in md

    class NoRefine:  # a resumed run must not refine again
        version = refiner.version

        def refine(self, *a, **k):
            raise AssertionError("refined although cached")

    again = G.run_generalisation(NoRefine(), frames, "boxes", base, presets=("shipped", "paper"), methods=methods,
                                 cache=cache)
    assert G.markdown(again) == md
    other = NoRefine()
    other.version = "rice@another-checkpoint"  # other weights, or the same with other rules in their meta
    with pytest.raises(AssertionError, match="refined although cached"):
        G.run_generalisation(other, frames, "boxes", base, presets=("shipped", "paper"), methods=methods,
                             cache=cache)
    assert G.run_generalisation(other, frames, "boxes", base, presets=("shipped", "paper"), methods=methods,
                                cache=cache, run=False)["folds"] == []  # nothing of the other checkpoint's is reported
    with pytest.raises(AssertionError):
        G.run_generalisation(NoRefine(), frames, "boxes", replace(base), presets=("shipped", "paper+surface"),
                             methods=methods, cache=cache)
    # a record made under another engine rule (here: before the Add op's depth rule, model = the bare version)
    stale = tmp_path / "stale.jsonl"
    stale.write_text("".join(json.dumps({**json.loads(x), "model": refiner.version}) + "\n" for x in lines))
    assert json.loads(lines[0])["model"] == G.model_key(refiner, base) != refiner.version
    assert G.model_key(refiner, base) == f"{refiner.version}|add_min_seen=0.1|iterations=1|branch=2"  # base's own
    with pytest.raises(AssertionError, match="refined although cached"):
        G.run_generalisation(NoRefine(), frames, "boxes", base, presets=("shipped", "paper"), methods=methods,
                             cache=stale)
    # the same checkpoint run with the depth rule off (rice eval --add-min-seen 0), or with another base rule
    # (rice eval --outline-weight 4), reuses nothing either
    for other_rule in ({"add_min_seen": 0.0}, {"outline_weight": 4.0}):
        with pytest.raises(AssertionError, match="refined although cached"):
            G.run_generalisation(NoRefine(), frames, "boxes", replace(base, **other_rule), presets=("shipped", "paper"),
                                 methods=methods, cache=cache)
    # … and a base that turns the outline term on says what the term measures (its earlier definition's records differ)
    assert G.model_key(refiner, replace(base, outline_weight=4.0)).endswith(
        f"|outline_weight=4.0|outline_measure={G.OUTLINE_MEASURE}")


def test_update_checkpoint_meta_changes_the_rule_and_nothing_else(tmp_path):
    import shutil

    import torch

    from pathlib import Path

    import rice_engine
    from rice_engine.nets.model import update_checkpoint_meta
    from rice_engine.refiner import Refiner

    shipped = Path(rice_engine.__file__).parent / "weights" / "rice_v1.pt"
    ck = tmp_path / "c.pt"
    shutil.copy(shipped, ck)
    meta = update_checkpoint_meta(ck, merge_margin=0.123, rules_note="test")
    assert meta["merge_margin"] == 0.123 and meta["threshold"] == torch.load(shipped, weights_only=True)["meta"]["threshold"]
    a, b = torch.load(shipped, weights_only=True)["state"], torch.load(ck, weights_only=True)["state"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert Refiner.load(str(ck)).resolve_params().merge_margin == 0.123


def test_every_preset_is_a_valid_set_of_rules():
    """A preset names RefineParams fields (a typo would fail only when a long run reaches it), and
    margins-x2 doubles every margin of the shipped rules but the add margins (the checkpoint's)."""
    from rice_engine.types import RefineParams

    for name, rules in G.PRESETS.items():
        replace(RefineParams(), **rules)  # raises on an unknown field
        key = json.loads(G.rules_of(name))
        # records of the outline term carry what it measures, so that those of its earlier definition are not reused
        assert key.pop("outline_measure", None) == (G.OUTLINE_MEASURE if rules.get("outline_weight") else None)
        assert key == rules
    from rice_engine import Refiner

    shipped = Refiner.load(device="cpu").resolve_params(RefineParams())
    doubled = replace(shipped, **G.PRESETS["margins-x2"])
    for field in ("margin", "merge_margin", "delete_margin"):
        assert getattr(doubled, field) == pytest.approx(2 * getattr(shipped, field)), field
    assert doubled.add_margin == shipped.add_margin
    assert set(G.DEFAULT_PRESETS) <= set(G.PRESETS)


@pytest.mark.parametrize("name", ["shipped+splits0.075", "shipped+splits0.1"])
def test_the_split_margin_presets_raise_the_split_margin_alone(name):
    """With the shipped weights, whose meta leaves the delete margin to follow the margin: only splits
    need more (merges, deletes and adds as shipped, with either foreground)."""
    from rice_engine import Refiner
    from rice_engine.types import RefineParams

    r = Refiner.load(device="cpu")
    for estimated in (False, True):
        shipped = r.resolve_params(RefineParams(), estimated_foreground=estimated)
        preset = r.resolve_params(RefineParams(**G.PRESETS[name]), estimated_foreground=estimated)
        ops = ("merge", "delete", "add")
        assert {o: preset.margin_for(o) for o in ops} == {o: shipped.margin_for(o) for o in ops}
        assert preset.margin_for("split") == G.PRESETS[name]["margin"] > shipped.margin_for("split")


def test_a_cache_read_with_another_selection_reuses_only_records_of_the_same_initial(tmp_path):
    """A simulated method's initial is seeded by the frame's place in the selection, which a limit changes: a run
    on a smaller selection reuses the truth's records (no seed) but refines the simulated method again where the
    frame's place moved, and reports only its own frames; the first selection again refines nothing."""
    from rice_engine.refiner import Refiner

    from scenes import box_scene

    frame, gt = box_scene()
    a, b = ("v0/000000", frame, gt), ("v1/000000", frame, gt)
    cache = tmp_path / "g.jsonl"
    refiner = Refiner.load(device="cpu")
    base = RefineParams(iterations=1, branch=2)
    methods = ("truth", "uoisnet3d")

    class Counting:
        version = refiner.version

        def __init__(self):
            self.calls = 0

        def refine(self, *args, **kw):
            self.calls += 1
            return refiner.refine(*args, **kw)

    first = Counting()
    recs = G.run_records(first, [a, b], "boxes", ("shipped",), methods, G.FOREGROUNDS, base, cache)
    assert first.calls == 2 * 2 * 2 and len(recs) == 8  # methods × foregrounds × frames
    assert {r.initial_seed for r in recs if r.method == "uoisnet3d"} == {0, 1}
    assert {r.initial_seed for r in recs if r.method == "truth"} == {None}
    moved = Counting()
    recs = G.run_records(moved, [b], "boxes", ("shipped",), methods, G.FOREGROUNDS, base, cache)
    assert moved.calls == 2  # uoisnet3d on b, now the selection's first frame, with both foregrounds
    assert {r.frame for r in recs} == {"v1/000000"} and len(recs) == 4
    assert {r.initial_seed for r in recs if r.method == "uoisnet3d"} == {0}
    again = Counting()
    recs = G.run_records(again, [a, b], "boxes", ("shipped",), methods, G.FOREGROUNDS, base, cache)
    assert again.calls == 0 and len(recs) == 8
    report = G.run_generalisation(again, [b], "boxes", base, presets=("shipped",), methods=methods, cache=cache,
                                  run=False)
    assert [f["held_out"] for f in report["folds"]] == ["v1"]  # the report of a run in progress: its selection only
