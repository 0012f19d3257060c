"""The seam term (``RefineParams.seam_weight``): SGS-Net's score taken down, in logit units, by a
segmentation's seams that no surface evidence supports (``BoundaryEvidence.unsupported_seams``).

The scenes are pinhole point clouds (tests/test_boundary_evidence.py): two boxes side by side at
different depths (their seam has a step) and one box printed in two colours (the same seam on one
surface). The term must leave the first alone, take the second down by exactly w · u in logit
units, come from the checkpoint unless the request sets it, and let the search merge a cut along
a print that SGS-Net alone would keep.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import pytest
import torch

from rice_engine.boundary_evidence import SEAM_SHARE_FULL, BoundaryEvidence, seam_support
from rice_engine.graph import SegGraph
from rice_engine.types import Frame, InputError, Intrinsics, RefineParams

from test_boundary_evidence import F, H, W, cloud, flat, rect, valid_of

LEFT, RIGHT = rect(30, 30, 90, 80), rect(30, 80, 90, 130)


def labels_of(*masks: np.ndarray) -> np.ndarray:
    out = np.zeros((H, W), np.int32)
    for i, m in enumerate(masks, 1):
        out[m] = i
    return out


def depth(stepped: bool) -> np.ndarray:
    z = flat()
    z[LEFT] = 0.70
    z[RIGHT] = 0.74 if stepped else 0.70  # two boxes 4 cm apart in depth, or one box printed in two colours
    return z


def test_a_seam_is_supported_by_a_share_of_evidence_or_a_depth_gap():
    # (share of the measured band with evidence above 0.5, depth gap: 1 = a full step)
    assert seam_support(SEAM_SHARE_FULL / 2, 0.0) == pytest.approx(0.5)
    assert seam_support(0.0, 0.25) == pytest.approx(0.25)
    assert seam_support(SEAM_SHARE_FULL / 4, 0.5) == pytest.approx(0.5)  # the larger
    assert seam_support(0.9, 3.0) == 1.0  # capped
    assert seam_support(0.0, 0.0) == 0.0


def test_unsupported_seams_counts_a_print_and_not_a_step():
    g = SegGraph.from_labels(labels_of(LEFT, RIGHT), 250, 10)
    stepped = BoundaryEvidence(cloud(depth(True)), valid_of(cloud(depth(True))))
    printed = BoundaryEvidence(cloud(depth(False)), valid_of(cloud(depth(False))))
    assert stepped.unsupported_seams(g) == 0.0  # the seam has a full depth gap
    u = printed.unsupported_seams(g)
    assert 0.4 < u <= 0.5  # one seam of two masks, nearly unsupported (evidence only where it meets the table)
    apart = SegGraph.from_labels(labels_of(rect(30, 30, 90, 70), rect(30, 76, 90, 130)), 250, 10)
    assert apart.edges and not apart.touching
    assert printed.unsupported_seams(apart) == 0.0  # neighbours in the graph that share no boundary
    one = SegGraph.from_labels(labels_of(LEFT | RIGHT), 250, 10)
    assert printed.unsupported_seams(one) == 0.0
    assert printed.unsupported_seams(SegGraph.from_labels(np.zeros((H, W), np.int32), 250, 10)) == 0.0


def test_a_seam_without_depth_along_it_is_not_counted():
    g = SegGraph.from_labels(labels_of(LEFT, RIGHT), 250, 10)
    z = depth(False)
    z[:, 76:84] = 0.0  # the sensor has no depth along the printed seam (a shadow, sparse depth)
    ev = BoundaryEvidence(cloud(z), valid_of(cloud(z)))
    a, b = g.masks
    assert ev.measured_share(a, b) == 0.0
    assert ev.unsupported_seams(g) == 0.0  # a missing step is no evidence that the seam is false
    z = depth(False)
    z[:60, 76:84] = 0.0  # … along half of it
    half = BoundaryEvidence(cloud(z), valid_of(cloud(z)))
    assert 0.1 < half.measured_share(a, b) < 0.5
    full = BoundaryEvidence(cloud(depth(False)), valid_of(cloud(depth(False))))
    assert full.measured_share(a, b) == 1.0
    assert half.unsupported_seams(g) < full.unsupported_seams(g)


def test_masks_that_meet_at_a_corner_share_next_to_no_seam():
    z = depth(False)
    ev = BoundaryEvidence(cloud(z), valid_of(cloud(z)))
    corner = SegGraph.from_labels(labels_of(rect(30, 30, 60, 80), rect(60, 80, 90, 130)), 250, 10)
    assert corner.touching  # diagonal neighbours touch …
    assert ev.unsupported_seams(corner) < 0.05  # … along next to nothing
    side = SegGraph.from_labels(labels_of(LEFT, RIGHT), 250, 10)
    assert ev.unsupported_seams(side) > 0.4


def test_a_seam_at_the_image_edge_is_measured_only_inside_the_image():
    # two masks whose shared boundary runs to the bottom edge of the image: the last rows have no
    # neighbours below them, so the map cannot see a crease there
    z = flat()
    z[LEFT] = z[RIGHT] = 0.70
    left, right = rect(30, 30, H, 80), rect(30, 80, H, 130)
    z[left | right] = 0.70
    ev = BoundaryEvidence(cloud(z), valid_of(cloud(z)))
    a, b = SegGraph.from_labels(labels_of(left, right), 250, 10).masks
    inner = BoundaryEvidence(cloud(depth(False)), valid_of(cloud(depth(False))))
    ia, ib = SegGraph.from_labels(labels_of(LEFT, RIGHT), 250, 10).masks
    assert inner.measured_share(ia, ib) == 1.0
    assert ev.measured_share(a, b) < 1.0  # the rows within MEASURE_PX of the edge are not measured


def score_with(nets, z: np.ndarray, graphs, foreground: Optional[np.ndarray] = None, **params) -> list[float]:
    """``score_graphs`` of ``graphs`` on a grey image over depth ``z``, under ``RefineParams(**params)``, with the
    search's ``foreground``."""
    from rice_engine.encoding import FrameEncoder
    from rice_engine.tree import score_graphs

    class Ctx:
        pass

    ctx = Ctx()
    ctx.enc = FrameEncoder(nets, np.full((H, W, 3), 128, np.uint8), cloud(z), device=torch.device("cpu"))
    ctx.params = RefineParams(**params)
    ctx.foreground = foreground
    return score_graphs(ctx, graphs, [None] * len(graphs), expandable=False)


def _scores(nets, z: np.ndarray, graphs, w: float) -> list[float]:
    return score_with(nets, z, graphs, seam_weight=w)


def test_the_term_takes_the_score_down_in_logit_units(random_nets):
    two = SegGraph.from_labels(labels_of(LEFT, RIGHT), 250, 10)
    one = SegGraph.from_labels(labels_of(LEFT | RIGHT), 250, 10)
    z = depth(False)
    u = BoundaryEvidence(cloud(z), valid_of(cloud(z))).unsupported_seams(two)
    s0, s4 = _scores(random_nets, z, [two, one], 0.0), _scores(random_nets, z, [two, one], 4.0)
    logit = np.log(s0[0] / (1 - s0[0]))
    assert s4[0] == pytest.approx(1 / (1 + np.exp(-(logit - 4.0 * u))), rel=1e-4)
    assert s4[0] < s0[0]
    assert s4[1] == s0[1]  # no seam, nothing taken
    zs = depth(True)
    assert _scores(random_nets, zs, [two], 4.0) == pytest.approx(_scores(random_nets, zs, [two], 0.0), rel=1e-6)


def test_the_weight_comes_from_the_checkpoint_unless_the_request_sets_it(random_nets):
    from rice_engine import Refiner

    r = Refiner(random_nets, torch.device("cpu"), "meta-test", {"seam_weight": 4.0})
    assert r.resolve_params(RefineParams()).seam_weight == 4.0
    assert r.resolve_params(RefineParams(seam_weight=0.0)).seam_weight == 0.0  # 0 is a value, not "unset"
    assert Refiner(random_nets, torch.device("cpu"), "plain").resolve_params(RefineParams()).seam_weight == 0.0
    for bad in (-1.0, 101.0):
        with pytest.raises(InputError, match="params.seam_weight"):
            RefineParams(seam_weight=bad)


def test_the_search_merges_a_cut_along_a_print_that_sgsnet_alone_keeps(random_nets):
    from rice_engine import Refiner

    r = Refiner(random_nets, torch.device("cpu"), "test-random")
    frame = Frame(np.full((H, W, 3), 128, np.uint8), depth=depth(False),
                  intrinsics=Intrinsics(fx=F, fy=F, cx=W / 2, cy=H / 2))
    initial = labels_of(LEFT, RIGHT)
    base = dict(ops=("merge",), threshold=0.0, margin=0.0, seed=0)  # merges only, every proposal tried

    def run(w: float, merge_margin: float):
        return r.refine(frame, initial, params=RefineParams(seam_weight=w, merge_margin=merge_margin, **base),
                        keep_tree=True)

    probe = run(0.0, -1.0)  # every merge kept: what SGS-Net alone scores the root and the merge
    root = probe.tree.nodes[0].score
    merge = max(n.score for n in probe.tree.nodes[1:] if n.op == "merge")
    margin = max(merge - root, 0.0) + 0.05  # a margin SGS-Net's own difference does not clear
    assert merge > margin  # … but the merge clears it once the root's seam costs the root nearly everything
    alone, weighed = run(0.0, margin), run(50.0, margin)
    # the precondition, by construction of the margin: SGS-Net alone keeps the cut
    assert len(np.unique(alone.labels[alone.labels > 0])) == 2
    assert weighed.tree.nodes[0].score < 1e-6  # the root's printed seam costs it nearly everything
    assert len(np.unique(weighed.labels[weighed.labels > 0])) == 1  # the print's two halves merged


def test_the_score_of_a_segmentation_is_the_one_the_search_compares(random_nets):
    """``Refiner.assess`` (the Score RPC) applies the checkpoint's seam term, as the search does."""
    from rice_engine import Refiner

    frame = Frame(np.full((H, W, 3), 128, np.uint8), depth=depth(False),
                  intrinsics=Intrinsics(fx=F, fy=F, cx=W / 2, cy=H / 2))
    plain = Refiner(random_nets, torch.device("cpu"), "plain")
    seams = Refiner(random_nets, torch.device("cpu"), "seams", {"seam_weight": 50.0})
    cut = labels_of(LEFT, RIGHT)  # the print cut in two: an unsupported seam
    assert seams.assess(frame, cut).score < 1e-6 < plain.assess(frame, cut).score
    whole = labels_of(LEFT | RIGHT)  # no seam: nothing taken
    assert seams.assess(frame, whole).score == pytest.approx(plain.assess(frame, whole).score, rel=1e-6)
