"""``rice_engine.experiments.judgement.run_prefers_truth``: which pairs it forms and who wins each.

SGS-Net's scores are replaced by a table (keyed by the graph's masks), the single mistakes and
the SO-Net proposals by fixed graphs, so that every pair's outcome is known: the truth wins a
pair when the candidate scores *no more than* the truth plus the margin of the candidate's op
(``margin_for``: split → margin, merge → merge_margin, delete → delete_margin, add → add_margin),
ties going to the truth as in the tree's acceptance rule; a proposal that truly improves on the
kept truth is counted apart and left out of the wins.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rice_engine import RefineParams
from rice_engine.data.mistakes import KINDS
from rice_engine.experiments import judgement as J
from rice_engine.graph import Mask, SegGraph
from rice_engine.refiner import Refiner

from scenes import box_scene

# binary fractions: every sum below is exact
TRUTH = 0.5
MARGINS = dict(margin=0.125, merge_margin=0.0625, delete_margin=0.375, add_margin=0.25)
# kind → (candidate score, truth wins?) with truth + margin_for(op) as the bar
CASES = {
    "split": (0.625, True),  # = 0.5 + margin: a tie goes to the truth
    "merge": (0.625, False),  # > 0.5 + merge_margin (it would be a tie under the split margin)
    "delete": (0.75, True),  # ≤ 0.5 + delete_margin (it would lose under the margin)
    "add": (0.7, True),  # ≤ 0.5 + add_margin
    "splitnet": (0.45, True),  # below the truth: the one strict win (SGS-Net scores the truth higher)
    "merge-splitnet": (0.6, False),  # > 0.5625
    "deletenet": (0.9, False),  # > 0.875
    "add-deletenet": (0.75, True),  # = 0.5 + add_margin
}
IMPROVING = 0.99  # the Add proposal that restores the small object: better than the truth, left out


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def refiner(random_nets) -> Refiner:
    return Refiner(random_nets, torch.device("cpu"), "test-judgement")


def _rect(hw, y0, y1, x0, x1, origin="initial") -> Mask:
    a = np.zeros(hw, bool)
    a[y0:y1, x0:x1] = True
    return Mask.from_full(a, origin)


@pytest.fixture
def staged(monkeypatch):
    """One frame whose truth (masks ≥ min_size) lacks a small object, one frame with nothing the
    engine would hold; fixed candidates; SGS-Net scores from a table."""
    frame, gt = box_scene()
    gt = gt.copy()
    gt[2:14, 2:14] = 4  # 144 px: under min_size, so the kept truth lacks it
    empty_gt = np.zeros_like(gt)
    empty_gt[50:55, 50:55] = 1  # 25 px only: no mask is kept, the frame is skipped
    hw = gt.shape
    truth = SegGraph.from_labels(gt, 250)
    assert len(truth.masks) == 3
    m1, m2, m3 = truth.masks
    left, right = _rect(hw, 30, 70, 20, 40, "split"), _rect(hw, 30, 70, 40, 60, "split")
    merged = _rect(hw, 30, 70, 20, 100, "merge")
    blob = _rect(hw, 112, 118, 2, 80, "add")  # background only
    small = _rect(hw, 2, 14, 2, 14, "add")  # the missing object itself
    graphs = {
        "split": truth.replace([left, right, m2, m3]),
        "merge": truth.replace([merged, m3]),
        "delete": truth.replace([m1, m2]),
        "add": truth.replace([m1, m2, m3, blob]),
        "splitnet": truth.replace([m1, _rect(hw, 30, 50, 60, 100, "split"), _rect(hw, 50, 70, 60, 100, "split"), m3]),
        "merge-splitnet": truth.replace([_rect(hw, 30, 70, 21, 100, "merge"), m3]),
        "deletenet": truth.replace([m2, m3]),
        "add-deletenet": truth.replace([m1, m2, m3, _rect(hw, 100, 118, 90, 100, "add")]),
    }
    improving = truth.replace([m1, m2, m3, small])
    scores = {truth.keyset: TRUTH, improving.keyset: IMPROVING}
    for kind, g in graphs.items():
        assert g.keyset not in scores, kind
        scores[g.keyset] = CASES[kind][0]
    calls = {"mistakes": [], "proposals": 0}

    def one_mistake(g, kind, rng, **kw):
        assert g.keyset == truth.keyset
        if kind == "add":
            assert np.array_equal(kw["allowed"], gt == 0)  # false positives go on the background
        calls["mistakes"].append(kind)
        return graphs[kind]

    def proposal_children(ctx, g, threshold):
        assert g.keyset == truth.keyset and threshold == 0.25 and ctx.foreground is not None
        calls["proposals"] += 1
        return [(k, graphs[k]) for k in J.PROPOSAL_KINDS] + [("add-deletenet", improving)]

    def score_graphs(ctx, gs, scopes, expandable=True):
        return [scores[g.keyset] for g in gs]

    from rice_engine import tree as tree_mod

    monkeypatch.setattr(J, "one_mistake", one_mistake)
    monkeypatch.setattr(J, "_proposal_children", proposal_children)
    monkeypatch.setattr(tree_mod, "score_graphs", score_graphs)
    return [("f", frame, gt), ("empty", frame, empty_gt)], calls


def test_prefers_truth_pairs_and_win_rule(refiner, staged):
    frames, calls = staged
    r = J.run_prefers_truth(refiner, frames, RefineParams(threshold=0.25, **MARGINS), repeats=1,
                            foreground="labels")
    assert r["frames"] == 1  # the frame without a kept mask is skipped
    assert calls["mistakes"] == list(KINDS) and calls["proposals"] == 1
    assert (r["margin"], r["merge_margin"], r["delete_margin"], r["add_margin"]) == (0.125, 0.0625, 0.375, 0.25)
    for kind, (score, wins) in CASES.items():
        k = r["kinds"][kind]
        assert k["pairs"] == 1, kind
        assert k["truth_wins"] == float(wins), (kind, score, k)
        assert k["median_gap"] == pytest.approx(score - TRUTH), kind
    assert r["improving_proposals"] == {"splitnet": 0, "merge-splitnet": 0, "deletenet": 0, "add-deletenet": 1}
    n_wins = sum(w for _, w in CASES.values())
    assert r["overall"] == {"pairs": 8, "truth_wins": pytest.approx(n_wins / 8), "truth_wins_strict": 1 / 8}
    assert {k: v["truth_wins_strict"] for k, v in r["kinds"].items()} == {k: float(k == "splitnet") for k in CASES}
    assert set(r["groups"]) == {"f"} and r["groups"]["f"]["overall"] == r["overall"]
    assert r["mistakes_overall"] == {"pairs": 4, "truth_wins": pytest.approx(3 / 4)}
    (row,) = r["per_frame"]
    assert row["truth_sgs"] == TRUTH and row["truth_true"] < 1.0  # the kept truth lacks the small object
    assert len(row["candidates"]) == 9 and row["candidates"][-1]["sgs"] == IMPROVING
    assert row["candidates"][-1]["true"] > row["truth_true"]
    lines = "\n".join(J.markdown_prefers_truth(r))
    assert "| merge | 1 | 0.0 % | 0.0 % |" in lines and "| split | 1 | 100.0 % | 0.0 % |" in lines
    assert "| splitnet | 1 | 100.0 % | 100.0 % |" in lines and "add-deletenet 1" in lines


def test_prefers_truth_margins_come_from_the_checkpoint(refiner, staged, monkeypatch):
    """No margins in the request: the checkpoint's, per op (a merge is judged by merge_margin)."""
    frames, _ = staged
    ckpt = Refiner(refiner.nets, torch.device("cpu"), "meta", {"threshold": 0.25, **MARGINS})
    r = J.run_prefers_truth(ckpt, frames, None, repeats=1, foreground="labels")
    assert {k: r["kinds"][k]["truth_wins"] for k in CASES} == {k: float(w) for k, (_, w) in CASES.items()}
    # the same candidates under one margin for every op: merge ties, delete and add lose
    plain = Refiner(refiner.nets, torch.device("cpu"), "meta", {"threshold": 0.25, "margin": 0.125})
    r2 = J.run_prefers_truth(plain, frames, None, repeats=1, foreground="labels")
    assert r2["kinds"]["merge"]["truth_wins"] == 1.0 and r2["kinds"]["delete"]["truth_wins"] == 0.0
    assert r2["kinds"]["add"]["truth_wins"] == 0.0 and r2["kinds"]["add-deletenet"]["truth_wins"] == 0.0


def _proposal_context(refiner, threshold: float):
    from rice_engine.encoding import FrameEncoder
    from rice_engine.ops.graph_ops import OpContext

    frame, gt = box_scene()
    p = refiner.resolve_params(RefineParams(threshold=threshold, min_size=30))
    truth = SegGraph.from_labels(gt, 30)
    enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"))
    fg = gt > 0
    fg[2:24, 2:62] = True  # an uncovered region for the Add op
    return OpContext(enc, p, fg), OpContext(enc, p, None), truth


def _check_single_changes(out, truth) -> None:
    kinds = [k for k, _ in out]
    assert set(kinds) == set(J.PROPOSAL_KINDS)
    n = len(truth.masks)
    for kind, child in out:
        same = sum(any(c.iou(t) == 1.0 for t in truth.masks) for c in child.masks)
        if kind == "splitnet":  # one mask cut into two pieces or more, the others untouched
            assert len(child.masks) > n and same == n - 1, kind
        else:
            assert len(child.masks) == n + {"merge-splitnet": -1, "deletenet": -1, "add-deletenet": 1}[kind], kind
            assert same == n - {"merge-splitnet": 2, "deletenet": 1, "add-deletenet": 0}[kind], kind
    assert kinds.count("deletenet") == n and kinds.count("merge-splitnet") == len(truth.touching)


def test_proposal_children_apply_each_passing_proposal_alone(refiner):
    """Without the stand-ins: every proposal scoring ≥ threshold becomes one child, one change from the truth."""
    ctx, no_fg, truth = _proposal_context(refiner, 0.01)  # every proposal of the random networks passes
    _check_single_changes(J._proposal_children(ctx, truth, 0.01), truth)
    assert J._proposal_children(ctx, truth, 1.01) == []  # a threshold above every score: no child
    assert "add-deletenet" not in {k for k, _ in J._proposal_children(no_fg, truth, 0.01)}


# Proposals.only(i) once zeroed the other scores, which a threshold of 0 still admits, so each "single"
# proposal child applied up to params.perturbations proposals (every mask deleted at once, ...)
def test_proposal_children_at_threshold_zero_are_single_changes_too(refiner):
    ctx, _, truth = _proposal_context(refiner, 0.0)
    _check_single_changes(J._proposal_children(ctx, truth, 0.0), truth)


def _with_completion_scores(monkeypatch, hw, extra_scores=None):
    """Wrap the staged score table: a graph holding the completion regions (what the Add proposals
    add: the region of the ``add-deletenet`` case and the small object) scores as the graph without
    them plus 0.375 for the truth itself and plus 0.125 for any other graph."""
    from rice_engine import tree as tree_mod

    table = tree_mod.score_graphs
    added = {_rect(hw, 100, 118, 90, 100).key, _rect(hw, 2, 14, 2, 14).key}
    extra_scores = extra_scores or {}
    truth_keys: list = []

    def score_graphs(ctx, gs, scopes, expandable=True):
        out = []
        for g in gs:
            if g.keyset in extra_scores:
                out.append(extra_scores[g.keyset])
            elif added <= g.keyset:
                base = g.replace([m for m in g.masks if m.key not in added])
                bonus = 0.375 if base.keyset == truth_keys[0] else 0.125
                out.append(table(ctx, [base], [None])[0] + bonus)
            else:
                out.append(table(ctx, [g], [None])[0])
        return out

    monkeypatch.setattr(tree_mod, "score_graphs", score_graphs)
    return truth_keys


def test_prefers_truth_against_the_truth_completed_with_what_the_add_proposals_add(refiner, staged, monkeypatch,
                                                                                   tmp_path):
    """complete=True: the labels' column is unchanged; every candidate gets the completion regions too and
    meets the completed truth (0.875 here, the candidates +0.125: only those below 0.75 win); the Add
    proposal that is a completion region is no pair; the figure draws the regions."""
    frames, _ = staged
    params = RefineParams(threshold=0.25, **MARGINS)
    plain = J.run_prefers_truth(refiner, frames, params, repeats=1, foreground="labels")
    hw = frames[0][2].shape
    truth_keys = _with_completion_scores(monkeypatch, hw)
    truth_keys.append(SegGraph.from_labels(frames[0][2], 250).keyset)
    fig = tmp_path / "sheet" / "completion.jpg"
    r = J.run_prefers_truth(refiner, frames, params, repeats=1, foreground="labels", complete=True,
                            completion_figure=fig)
    assert r["spearman"] == plain["spearman"] or np.isnan(plain["spearman"])
    for a, b in zip(r["per_frame"], plain["per_frame"]):
        assert a["candidates"] == b["candidates"] and a["truth_sgs"] == b["truth_sgs"]
    for k, v in plain["kinds"].items():  # the figures against the labels as they are: the same
        assert {x: r["kinds"][k][x] for x in v} == pytest.approx(v, nan_ok=True), k
    want = {"split": 1.0, "merge": 1.0, "delete": 0.0, "add": 1.0, "splitnet": 1.0, "merge-splitnet": 1.0,
            "deletenet": 0.0}
    got = {k: v["truth_wins_strict_completed"] for k, v in r["kinds"].items() if v["completed_pairs"]}
    assert got == want  # delete: 0.75 + 0.125 ties the completed truth, and a tie is no strict win
    assert r["kinds"]["add-deletenet"]["completed_pairs"] == 0
    assert r["overall"]["completed_pairs"] == 7 and r["overall"]["truth_wins_strict_completed"] == 5 / 7
    assert r["overall"]["truth_wins_strict"] == plain["overall"]["truth_wins_strict"]
    assert r["groups"]["f"]["overall"]["truth_wins_strict_completed"] == 5 / 7
    assert r["groups"]["f"]["kinds"]["delete"]["truth_wins_strict_completed"] == 0.0
    assert r["completion"] == {"figure": str(fig), "frames": 1, "regions": 2, "on_it": {"add-deletenet": 1}}
    assert r["per_frame"][0]["completion"] == {"regions": 2, "pixels": 180 + 144, "truth_sgs": TRUTH + 0.375}
    from PIL import Image

    sheet = np.asarray(Image.open(fig).convert("RGB"))
    assert sheet.shape[1] == 200 and (sheet < 200).any()  # one titled panel, not the blank page
    J.run_prefers_truth(refiner, frames, params, repeats=1, foreground="labels",
                        completion_figure=tmp_path / "none.jpg")  # complete off: no figure
    assert not (tmp_path / "none.jpg").exists()
    md = "\n".join(J.markdown_prefers_truth(r))
    assert "| split | 1 | 100.0 % | 0.0 % | 100.0 % (1) |" in md and "| delete | 1 | 100.0 % | 0.0 % | 0.0 % (1) |" in md
    assert "**71.4 %** (7)" in md and "2 regions in 1 frames" in md and "1 Add proposals" in md
    assert f"`{fig}`" in md
    assert "strictly, against the completed truth" not in "\n".join(J.markdown_prefers_truth(plain))
    # a second group: the per-group table too; every table row has its header's number of cells
    two = frames + [("g/1", frames[0][1], frames[0][2])]
    for complete in (False, True):
        md = J.markdown_prefers_truth(J.run_prefers_truth(refiner, two, params, repeats=1, foreground="labels",
                                                          complete=complete))
        assert any(line.startswith("| g |") for line in md)
        tables, cells = 0, None
        for line in md:
            if not line.startswith("|"):
                cells = None
                continue
            n = line.count("|")
            if cells is None:
                cells, tables = n, tables + 1
            assert n == cells, (complete, line)
        assert tables == 2


def test_a_false_positive_on_a_completed_region_is_no_pair_against_the_completion(refiner, staged, monkeypatch):
    frames, _ = staged
    hw = frames[0][2].shape
    truth = SegGraph.from_labels(frames[0][2], 250)
    on_it = truth.replace(list(truth.masks) + [_rect(hw, 95, 110, 80, 95, "add")])  # overlaps the completion
    truth_keys = _with_completion_scores(monkeypatch, hw, {on_it.keyset: 0.3})
    truth_keys.append(truth.keyset)
    base = J.one_mistake
    monkeypatch.setattr(J, "one_mistake", lambda g, kind, rng, **kw: on_it if kind == "add" else base(g, kind, rng, **kw))
    r = J.run_prefers_truth(refiner, frames, RefineParams(threshold=0.25, **MARGINS), repeats=1,
                            foreground="labels", complete=True)
    assert r["kinds"]["add"]["pairs"] == 1 and r["kinds"]["add"]["truth_wins_strict"] == 1.0  # against the labels
    assert r["kinds"]["add"]["completed_pairs"] == 0
    assert r["completion"]["on_it"] == {"add": 1, "add-deletenet": 1} and r["completion"]["figure"] is None
    assert "no figure was written" in "\n".join(J.markdown_prefers_truth(r))


def test_completing_the_truth_keeps_the_labels_candidates_with_the_real_mistakes_and_networks(refiner, monkeypatch):
    """Without stand-ins for the mistakes or the judge (untrained networks, a foreground with an uncovered
    patch, so Add proposes a region): the same random draws, so the same candidates and, but for float
    rounding, the same scores with and without ``complete``; every labels pair is a completed pair or
    counted apart."""
    frame, gt = box_scene()
    fg = gt > 0
    fg[2:24, 2:62] = True  # an uncovered region for the Add op
    monkeypatch.setattr(J, "frame_foreground", lambda kind, g: fg)
    frames = [("v/1", frame, gt), ("w/1", frame, gt)]
    params = RefineParams(threshold=0.01, min_size=30)  # every proposal of the random networks passes
    plain = J.run_prefers_truth(refiner, frames, params, repeats=2, foreground="labels", seed=3)
    full = J.run_prefers_truth(refiner, frames, params, repeats=2, foreground="labels", seed=3, complete=True)
    # the completed graphs join the encodings' batches, which moves a score by float rounding only (6e-8 here)
    for fa, fb in zip(full["per_frame"], plain["per_frame"]):
        assert [c["kind"] for c in fa["candidates"]] == [c["kind"] for c in fb["candidates"]]
        assert [c["true"] for c in fa["candidates"]] == [c["true"] for c in fb["candidates"]]
        assert [c["sgs"] for c in fa["candidates"]] == pytest.approx([c["sgs"] for c in fb["candidates"]], abs=1e-5)
    assert full["spearman"] == pytest.approx(plain["spearman"], abs=1e-6)
    for k, v in plain["kinds"].items():
        assert {x: full["kinds"][k][x] for x in v} == pytest.approx(v, nan_ok=True, abs=1e-5), k
    assert full["completion"]["regions"] >= 2 and full["completion"]["on_it"]["add-deletenet"] >= 2
    n = sum(v["completed_pairs"] for v in full["kinds"].values())
    assert n + sum(full["completion"]["on_it"].values()) == full["overall"]["pairs"]
