"""The outline term (``RefineParams.outline_weight``): SGS-Net's score taken down, in logit units, by
how much of the masks' outlines against the uncovered background no surface evidence supports
(``BoundaryEvidence.unsupported_outlines``).

The scenes are pinhole point clouds (tests/test_boundary_evidence.py) of a flat table: a box standing
on it (its outline is a depth step all round) and a patch of the table itself (a false positive on a
printed cloth: no step, no crease). The term must leave the box alone, count the patch, ignore what
the sensor does not see and the boundaries with other masks (seams, the seam term's), take the
score down by exactly w · u, come from the checkpoint unless the request sets it, and let the search
delete a patch of table that SGS-Net alone keeps.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rice_engine.boundary_evidence import BoundaryEvidence
from rice_engine.graph import SegGraph
from rice_engine.types import Frame, InputError, Intrinsics, RefineParams

from test_boundary_evidence import F, H, W, cloud, flat, rect, valid_of
from test_seam_weight import depth as printed_pair, labels_of, score_with, LEFT, RIGHT

BOX, PATCH = rect(30, 20, 80, 70), rect(40, 100, 90, 145)


def scene() -> np.ndarray:
    z = flat()
    z[BOX] = 0.70  # a box 10 cm in front of the table; the patch is the table itself
    return z


def evidence(z: np.ndarray) -> BoundaryEvidence:
    return BoundaryEvidence(cloud(z), valid_of(cloud(z)))


def test_a_box_has_a_supported_outline_and_a_patch_of_table_has_none():
    ev = evidence(scene())
    box = SegGraph.from_labels(labels_of(BOX), 250, 10)
    patch = SegGraph.from_labels(labels_of(PATCH), 250, 10)
    assert ev.unsupported_outlines(box) == 0.0
    assert ev.unsupported_outlines(patch) > 0.9  # measured all round, no evidence anywhere
    both = SegGraph.from_labels(labels_of(BOX, PATCH), 250, 10)
    assert ev.unsupported_outlines(both) == pytest.approx(ev.unsupported_outlines(patch) / 2)  # per mask
    assert ev.unsupported_outlines(SegGraph.from_labels(np.zeros((H, W), np.int32), 250, 10)) == 0.0


def test_an_outline_without_depth_is_not_counted():
    z = scene()
    ring = rect(35, 95, 95, 150) & ~rect(45, 105, 85, 140)
    z[ring] = 0.0  # no depth around the patch (a shadow, sparse depth): a missing step is no evidence
    patch = SegGraph.from_labels(labels_of(PATCH), 250, 10)
    assert evidence(z).unsupported_outlines(patch) == 0.0
    z = scene()
    z[35:95, 95:122] = 0.0  # … on the patch's left half
    half = evidence(z).unsupported_outlines(patch)
    assert 0.1 < half < evidence(scene()).unsupported_outlines(patch)


def test_boundaries_with_other_masks_are_seams_not_outlines():
    """A patch of table cut in two: each half counts only the part of its outline band that lies against
    the background, as a share of its whole band (the cut between them is the seam term's to weigh), so
    each counts less than the whole patch does; beside a box, a patch counts only its sides on the table."""
    ev = evidence(scene())
    whole = SegGraph.from_labels(labels_of(PATCH), 250, 10)
    left, right = PATCH.copy(), PATCH.copy()
    left[:, 122:], right[:, :122] = False, False
    halves = SegGraph.from_labels(labels_of(left, right), 250, 10)
    assert halves.touching
    assert ev.unsupported_outlines(whole) > 0.9
    assert 0.5 < ev.unsupported_outlines(halves) < 0.85  # about three of each half's four sides
    beside = SegGraph.from_labels(labels_of(BOX, rect(30, 70, 80, 110)), 250, 10)  # touches the box's right side
    assert beside.touching
    # the box counts nothing (a step all round); the patch its three sides on the table, not the one it shares
    assert 0.35 < 2 * ev.unsupported_outlines(beside) < 0.85


def test_a_sliver_of_background_between_neighbours_counts_little():
    """A mask enclosed by others but for a gap of table 4 px wide on one short side: its outline band against
    the background is a small part of its whole band, and it counts about that much."""
    ev = evidence(scene())
    inner = rect(50, 100, 80, 140)
    ring = rect(40, 90, 90, 150) & ~inner
    ring[50:80, 140:144] = False  # the gap: table between the mask and its neighbour on the right
    g = SegGraph.from_labels(labels_of(inner, ring), 250, 10)
    u_inner = ev._outline(g.masks[0], g.labels)
    assert 0.0 < u_inner < 0.35


def test_an_outline_counts_only_off_the_foreground():
    """With the search's foreground, only the outline that stands off it (more than ``BAND_PX``) is measured.
    Uncovered foreground is an object's part that no mask holds yet, and a mask cut from the foreground (the Add
    op's regions) has the foreground's edge for an outline, a few px off the object's own: neither is a patch of
    background. A fragment of a patch of table, beside its uncovered rest in the foreground, counts only its
    other sides; inside the foreground it counts nothing; a blob on the table away from the foreground counts as
    it does without one. Without a foreground (or an empty one) every uncovered pixel is background."""
    ev = evidence(scene())
    left = PATCH.copy()
    left[:, 122:] = False
    frag = SegGraph.from_labels(labels_of(left), 250, 10)
    u_bg = ev.unsupported_outlines(frag)
    assert u_bg > 0.9
    assert ev.unsupported_outlines(frag, None) == u_bg
    assert ev.unsupported_outlines(frag, np.zeros((H, W), bool)) == u_bg
    u_rest = ev.unsupported_outlines(frag, PATCH & ~left)  # its rest: foreground, uncovered
    assert 0.45 < u_rest < 0.85  # about three of its four sides
    assert ev.unsupported_outlines(frag, PATCH) == 0.0  # the fragment lies in the foreground: all its outline does
    # a foreground beside its left side: within BAND_PX of that side it hides it, 8 px off it hides nothing
    assert ev.unsupported_outlines(frag, rect(40, 96, 90, 100)) < u_bg - 0.1
    assert ev.unsupported_outlines(frag, rect(40, 88, 90, 92)) == u_bg
    assert ev.unsupported_outlines(frag, (PATCH & ~left).astype(np.uint8)) == u_rest  # a 0/1 mask reads as bool
    blob = SegGraph.from_labels(labels_of(rect(106, 20, 118, 80)), 250, 10)  # on the table, away from the patch
    assert ev.unsupported_outlines(blob, PATCH) == pytest.approx(ev.unsupported_outlines(blob))
    assert ev.unsupported_outlines(blob) > 0.5  # (its bottom side lies within the image edge's unmeasured rim)


def test_the_search_weighs_the_outline_against_its_foreground(random_nets):
    """``score_graphs`` takes the outline term against the uncovered pixels away from ``ctx.foreground``."""
    z = scene()
    left = PATCH.copy()
    left[:, 122:] = False
    frag = SegGraph.from_labels(labels_of(left), 250, 10)
    ev = evidence(z)
    s0 = score_with(random_nets, z, [frag], outline_weight=0.0)[0]
    logit = np.log(s0 / (1 - s0))
    for fg in (None, PATCH & ~left):
        s4 = score_with(random_nets, z, [frag], foreground=fg, outline_weight=4.0)[0]
        assert s4 == pytest.approx(1 / (1 + np.exp(-(logit - 4.0 * ev.unsupported_outlines(frag, fg)))), rel=1e-4)
    assert score_with(random_nets, z, [frag], foreground=PATCH & ~left, outline_weight=4.0)[0] > \
        score_with(random_nets, z, [frag], outline_weight=4.0)[0]
    assert score_with(random_nets, z, [frag], foreground=PATCH, outline_weight=4.0)[0] == pytest.approx(s0, rel=1e-6)


def _scores(nets, z: np.ndarray, graphs, w: float) -> list[float]:
    return score_with(nets, z, graphs, outline_weight=w, seam_weight=0.0)


def test_the_term_takes_the_score_down_in_logit_units(random_nets):
    z = scene()
    box = SegGraph.from_labels(labels_of(BOX), 250, 10)
    with_patch = SegGraph.from_labels(labels_of(BOX, PATCH), 250, 10)
    u = evidence(z).unsupported_outlines(with_patch)
    s0, s4 = _scores(random_nets, z, [with_patch, box], 0.0), _scores(random_nets, z, [with_patch, box], 4.0)
    logit = np.log(s0[0] / (1 - s0[0]))
    assert s4[0] == pytest.approx(1 / (1 + np.exp(-(logit - 4.0 * u))), rel=1e-4)
    assert s4[0] < s0[0]
    assert s4[1] == pytest.approx(s0[1], rel=1e-6)  # the box alone: nothing taken


def test_the_seam_and_outline_terms_add_up(random_nets):
    """A box printed in two colours (an unsupported seam) beside a patch of table (an unsupported outline):
    with both weights the logit loses w_seam · u_seam + w_outline · u_outline."""
    z = printed_pair(False)
    g = SegGraph.from_labels(labels_of(LEFT, RIGHT, rect(100, 30, 118, 130)), 250, 10)
    ev = evidence(z)
    u_seam, u_out = ev.unsupported_seams(g), ev.unsupported_outlines(g)
    assert u_seam > 0.1 and u_out > 0.1
    s0 = score_with(random_nets, z, [g], seam_weight=0.0, outline_weight=0.0)[0]
    both = score_with(random_nets, z, [g], seam_weight=2.0, outline_weight=3.0)[0]
    logit = np.log(s0 / (1 - s0))
    assert both == pytest.approx(1 / (1 + np.exp(-(logit - 2.0 * u_seam - 3.0 * u_out))), rel=1e-4)


def test_the_weight_comes_from_the_checkpoint_unless_the_request_sets_it(random_nets):
    from rice_engine import Refiner

    r = Refiner(random_nets, torch.device("cpu"), "meta-test", {"outline_weight": 4.0})
    assert r.resolve_params(RefineParams()).outline_weight == 4.0
    assert r.resolve_params(RefineParams(outline_weight=0.0)).outline_weight == 0.0  # 0 is a value
    assert Refiner(random_nets, torch.device("cpu"), "plain").resolve_params(RefineParams()).outline_weight == 0.0
    for bad in (-1.0, 101.0):
        with pytest.raises(InputError, match="params.outline_weight"):
            RefineParams(outline_weight=bad)


def test_the_search_deletes_a_patch_of_table_that_sgsnet_alone_keeps(random_nets):
    from rice_engine import Refiner

    r = Refiner(random_nets, torch.device("cpu"), "test-random")
    frame = Frame(np.full((H, W, 3), 128, np.uint8), depth=scene(),
                  intrinsics=Intrinsics(fx=F, fy=F, cx=W / 2, cy=H / 2))
    initial = labels_of(BOX, PATCH)
    # one delete per child, every proposal tried: the children are the box alone and the patch alone
    base = dict(ops=("delete",), threshold=0.0, margin=0.0, seed=0, seam_weight=0.0, perturbations=1, branch=4,
                iterations=1)

    def run(w: float, delete_margin: float):
        return r.refine(frame, initial, params=RefineParams(outline_weight=w, delete_margin=delete_margin, **base),
                        keep_tree=True)

    probe = run(0.0, -1.0)  # every delete kept: what SGS-Net alone scores the root and its children
    root = probe.tree.nodes[0].score
    box_only = [n.score for n in probe.tree.nodes[1:] if n.op == "delete" and len(n.graph.masks) == 1
                and n.graph.masks[0].area == int(BOX.sum())]
    assert box_only
    margin = max(box_only[0] - root, 0.0) + 0.05  # a margin SGS-Net's own difference does not clear
    alone, weighed = run(0.0, margin), run(50.0, margin)
    assert len(np.unique(alone.labels[alone.labels > 0])) == 2  # SGS-Net alone keeps the patch
    kept = np.unique(weighed.labels[weighed.labels > 0])
    assert len(kept) == 1 and np.array_equal(weighed.labels > 0, BOX)  # the patch deleted, the box kept


def test_a_search_without_the_add_op_measures_off_the_table_plane_estimate(random_nets):
    """Without a caller's foreground the search measures the outline off the engine's table-plane estimate, with
    the Add op or without it (``Score`` always does): a piece of the box's flat top, the rest of the box
    uncovered, is no patch of table, so the term leaves the root's score as SGS-Net gives it; measured against
    every uncovered pixel it would take it down."""
    from rice_engine import Refiner

    r = Refiner(random_nets, torch.device("cpu"), "test-random")
    z = scene()
    frame = Frame(np.full((H, W, 3), 128, np.uint8), depth=z, intrinsics=Intrinsics(fx=F, fy=F, cx=W / 2, cy=H / 2))
    piece = rect(45, 35, 65, 55)  # 10 px or more inside the box's edges
    assert r._estimate_foreground(cloud(z), valid_of(cloud(z)))[BOX].all()  # the box stands off the plane
    assert evidence(z).unsupported_outlines(SegGraph.from_labels(labels_of(piece), 250, 10)) > 0.9

    def root(w: float, ops: tuple) -> float:
        p = RefineParams(outline_weight=w, seam_weight=0.0, ops=ops, iterations=0, seed=0)
        return r.refine(frame, labels_of(piece), params=p, keep_tree=True).tree.nodes[0].score

    for ops in (("delete",), ("delete", "add")):
        assert root(4.0, ops) == pytest.approx(root(0.0, ops), rel=1e-6), ops
