"""SGS-Net's training and judging material: single mistakes, candidate trees, the pair loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rice_engine.data.mistakes import KINDS, one_mistake, split_through_centroid
from rice_engine.graph import SegGraph
from rice_engine.metrics import graph_score_target


def _gt() -> np.ndarray:
    gt = np.zeros((120, 160), np.uint16)
    gt[10:60, 10:60] = 1
    gt[10:60, 60:110] = 2  # touches 1
    gt[70:110, 20:70] = 3
    gt[75:115, 100:150] = 4
    return gt


@pytest.mark.parametrize("kind", KINDS)
def test_each_single_mistake_makes_the_truth_worse(kind):
    gt = _gt()
    g = SegGraph.from_labels(gt, 1)
    rng = np.random.default_rng(0)
    for _ in range(5):
        c = one_mistake(g, kind, rng, **({"allowed": gt == 0} if kind == "add" else {}))
        assert c is not None
        assert graph_score_target(c.labels, gt) < graph_score_target(g.labels, gt)
        n = len(g.masks) + {"split": 1, "merge": -1, "delete": -1, "add": 1}[kind]
        assert len(c.masks) == n
        if kind == "add":
            assert not (c.masks[-1].full(gt.shape) & (gt > 0)).any()


def test_a_centroid_split_leaves_both_parts_at_least_a_fifth():
    g = SegGraph.from_labels(_gt(), 1)
    rng = np.random.default_rng(1)
    for m in g.masks:
        a, b = split_through_centroid(m, rng)
        assert a.area + b.area == m.area
        assert min(a.area, b.area) >= 0.2 * m.area


def test_candidate_tree_links_children_to_parents_with_every_op():
    from rice_engine.train.examples import candidate_tree

    gt = _gt()
    root = SegGraph.from_labels(gt, 1)
    tree = candidate_tree(root, gt, np.random.default_rng(0), max_graphs=24, min_size=50)
    assert tree.parents[0] == -1 and tree.ops[0] == "root"
    assert len(tree.graphs) == len(tree.parents) == len(tree.ops) == len(tree.targets)
    assert len({g.keyset for g in tree.graphs}) == len(tree.graphs)  # no duplicates
    pairs = tree.pairs()
    assert {op for _, _, op in pairs} == set(KINDS)
    for c, p, _ in pairs:
        assert 0 <= p < c
    # rooted in the truth, every child of the root is worse than it
    assert all(tree.targets[c] < tree.targets[0] for c, p, _ in pairs if p == 0)
    # the same draws with the object-normalised target: the same graphs, each scored by it
    objects = candidate_tree(root, gt, np.random.default_rng(0), max_graphs=24, min_size=50, target="objects")
    assert [g.keyset for g in objects.graphs] == [g.keyset for g in tree.graphs]
    assert np.allclose(objects.targets, [graph_score_target(g.labels, gt, "objects") for g in objects.graphs])
    assert not np.allclose(objects.targets, tree.targets)


def test_parent_child_loss_is_balanced_by_op_and_sign():
    from rice_engine.train.trainer import parent_child_loss

    target = torch.tensor([0.5, 0.9, 0.1, 0.2])
    # child 1 better than parent 0 (a split), children 2 and 3 worse (two deletes)
    pairs = [(1, 0, "split"), (2, 0, "delete"), (3, 0, "delete")]
    right = torch.tensor([0.0, 5.0, -5.0, -5.0])
    wrong = torch.tensor([0.0, -5.0, 5.0, 5.0])
    assert parent_child_loss(right, target, pairs) < 0.01 < parent_child_loss(wrong, target, pairs)
    # one wrong split weighs as much as two wrong deletes: the groups are averaged, not the pairs
    only_split_wrong = torch.tensor([0.0, -5.0, -5.0, -5.0])
    only_deletes_wrong = torch.tensor([0.0, 5.0, 5.0, 5.0])
    assert torch.isclose(parent_child_loss(only_split_wrong, target, pairs),
                         parent_child_loss(only_deletes_wrong, target, pairs), atol=1e-5)
    logits = torch.zeros(4, requires_grad=True)
    parent_child_loss(logits, target, pairs).backward()
    assert logits.grad[1] < 0 < logits.grad[2]  # pushes the better child up, the worse ones down
