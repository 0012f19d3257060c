"""Training examples: SplitNet targets, DeleteNet labels, SGS-Net candidate graphs.

Everything here is numpy on one frame's ground-truth labels; the trainers turn
it into crops and losses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import cv2
import numpy as np

from ..data.mistakes import random_blob
from ..graph import Mask, SegGraph, sample_grid
from ..metrics import graph_score_target

SPLIT_PROFILES = ("uoisnet3d", "maskrcnn", "pointgroup", "ucn")


def crop_labels(labels: np.ndarray, box: tuple[float, float, float, float], size: int) -> np.ndarray:
    """Nearest crop [size, size] of a label image (−1 outside the image)."""
    ys, xs = sample_grid(box, size)
    h, w = labels.shape
    out = np.full((size, size), -1, dtype=np.int32)
    vy = (ys >= 0) & (ys < h)
    vx = (xs >= 0) & (xs < w)
    out[np.ix_(vy, vx)] = labels[np.ix_(ys[vy], xs[vx])]
    return out


def split_target(mask_crop: np.ndarray, gt_crop: np.ndarray) -> np.ndarray:
    """float32 [s, s]: mask pixels with a 4-neighbour inside the mask that has another GT label.

    A mask covering several ground-truth objects (or object and table) gets the boundaries
    between them — where a split should go; a mask of one object gets none.
    """
    m = mask_crop > 0.5
    g = gt_crop
    t = np.zeros(m.shape, dtype=bool)
    for dy, dx in ((0, 1), (1, 0)):
        a_m = m[: m.shape[0] - dy, : m.shape[1] - dx]
        b_m = m[dy:, dx:]
        diff = (g[: g.shape[0] - dy, : g.shape[1] - dx] != g[dy:, dx:]) & a_m & b_m
        t[: m.shape[0] - dy, : m.shape[1] - dx] |= diff
        t[dy:, dx:] |= diff
    return t.astype(np.float32)


def masks_of(labels: np.ndarray, min_size: int = 1) -> list[Mask]:
    return list(SegGraph.from_labels(labels, min_size).masks)


def majority_label(mask: Mask, gt: np.ndarray) -> tuple[int, float]:
    """(GT id covering most of the mask, that fraction)."""
    y0, x0, y1, x1 = mask.box
    vals = gt[y0:y1, x0:x1][mask.bits]
    ids, counts = np.unique(vals, return_counts=True)
    k = int(np.argmax(counts))
    return int(ids[k]), float(counts[k] / counts.sum())


# ---------------------------------------------------------------------- random graph perturbations
def split_by_line(mask: Mask, rng: np.random.Generator, min_size: int) -> Optional[list[Mask]]:
    """Cut a mask by a random line through its central 80 % (area ratio within 1:8)."""
    y0, x0, y1, x1 = mask.box
    hh, ww = mask.bits.shape
    yy, xx = np.mgrid[0:hh, 0:ww]
    for _ in range(10):
        py, px = rng.uniform(0.1, 0.9) * hh, rng.uniform(0.1, 0.9) * ww
        th = rng.uniform(0, np.pi)
        side = ((xx - px) * np.sin(th) - (yy - py) * np.cos(th)) > 0
        a = mask.bits & side
        b = mask.bits & ~side
        na, nb = int(a.sum()), int(b.sum())
        if min(na, nb) < min_size or max(na, nb) > 8 * min(na, nb):
            continue
        ma, mb = Mask.from_bits(mask.box, a, "split"), Mask.from_bits(mask.box, b, "split")
        if ma is not None and mb is not None:
            return [ma, mb]
    return None


def split_by_gt(mask: Mask, gt: np.ndarray, min_size: int) -> Optional[list[Mask]]:
    """Split a mask into its ground-truth parts (what a perfect SplitNet would propose)."""
    y0, x0, y1, x1 = mask.box
    sub = np.where(mask.bits, gt[y0:y1, x0:x1].astype(np.int64), -1)
    ids = [i for i in np.unique(sub) if i >= 0]
    parts = []
    for i in ids:
        b = sub == i
        if b.sum() >= min_size:
            m = Mask.from_bits(mask.box, b, "split")
            if m is not None:
                parts.append(m)
    return parts if len(parts) >= 2 else None


@dataclass
class RandomOps:
    gt: np.ndarray
    rng: np.random.Generator
    min_size: int = 250

    def split(self, g: SegGraph) -> Optional[SegGraph]:
        if not g.masks:
            return None
        masks = list(g.masks)
        order = self.rng.permutation(len(masks))[: int(self.rng.integers(1, 4))]
        changed = False
        out: list[Mask] = []
        for idx, m in enumerate(masks):
            if idx in order:
                good = self.rng.random() < 0.5
                parts = split_by_gt(m, self.gt, self.min_size) if good else None
                parts = parts or split_by_line(m, self.rng, self.min_size)
                if parts:
                    out.extend(parts)
                    changed = True
                    continue
            out.append(m)
        return g.replace(out) if changed else None

    def merge(self, g: SegGraph) -> Optional[SegGraph]:
        pairs = g.touching
        if not pairs:
            return None
        same = [p for p in pairs if majority_label(g.masks[p[0]], self.gt)[0] == majority_label(g.masks[p[1]], self.gt)[0]]
        pool = same if (same and self.rng.random() < 0.5) else pairs
        k = int(self.rng.integers(1, 4))
        chosen: list[tuple[int, int]] = []
        used: set[int] = set()
        for i in self.rng.permutation(len(pool)):
            a, b = pool[i]
            if a in used or b in used:
                continue
            chosen.append((a, b))
            used.update((a, b))
            if len(chosen) >= k:
                break
        masks = list(g.masks)
        gone = set()
        for a, b in chosen:
            masks[a] = masks[a].union(masks[b])
            gone.add(b)
        return g.replace(m for i, m in enumerate(masks) if i not in gone)

    def delete(self, g: SegGraph) -> Optional[SegGraph]:
        if len(g.masks) < 2:
            return None
        n = int(self.rng.integers(1, min(3, len(g.masks) - 1) + 1))
        fps = [i for i, m in enumerate(g.masks) if majority_label(m, self.gt)[0] == 0]
        if fps and self.rng.random() < 0.5:  # false positives (a good delete)
            gone = set(self.rng.permutation(fps)[:n].tolist())
        else:
            gone = set(self.rng.choice(len(g.masks), n, replace=False).tolist())
        return g.replace(m for i, m in enumerate(g.masks) if i not in gone)

    def add(self, g: SegGraph) -> Optional[SegGraph]:
        free = g.labels == 0
        new: list[Mask] = []
        if self.rng.random() < 0.5:  # a missed object (good add)
            missing = [m for m in masks_of(np.where(free, self.gt, 0), self.min_size)]
            if missing:
                new.append(missing[int(self.rng.integers(len(missing)))])
        if not new:
            blob = random_blob(g.hw, self.rng, free)
            if blob is not None:
                new.append(blob)
        return g.replace(list(g.masks) + new) if new else None

    def random_child(self, g: SegGraph) -> Optional[SegGraph]:
        ops = [self.split, self.merge, self.delete, self.add]
        for i in self.rng.permutation(4):
            c = ops[i](g)
            if c is not None:
                return c
        return None


@dataclass
class CandidateTree:
    """SGS-Net's training graphs for one frame: each graph's parent (−1 for the roots), the
    operation that made it and its regression target (``graph_score_target``; the paper's
    0.8·F + 0.2·F@.75 unless the trainer asks for another)."""

    graphs: list[SegGraph]
    parents: list[int]
    ops: list[str]
    targets: np.ndarray

    def pairs(self) -> list[tuple[int, int, str]]:
        """(child, parent, op) for every graph with a parent: the decisions the search makes."""
        return [(c, p, self.ops[c]) for c, p in enumerate(self.parents) if p >= 0]


Proposer = Callable[[SegGraph, str], list[SegGraph]]


def candidate_tree(root: SegGraph, gt: np.ndarray, rng: np.random.Generator, *, propose: Optional[Proposer] = None,
                   max_graphs: int = 32, min_size: int = 250, expand: int = 3,
                   target: str = "paper") -> CandidateTree:
    """Root, its children and some grandchildren, each a single operation away from its parent.

    Children come from three sources, for every operation type: the SO-Nets' own proposals
    (``propose(graph, op)``, what the search meets at inference), random operations that are
    right or wrong about equally often (``RandomOps``), and single mistakes
    (``rice_engine.data.mistakes``: a line cut through the centroid, a merge of touching
    objects, a deletion, a false-positive blob). ``expand`` children are expanded once more
    (the SO-Nets propose for the root and the first of them only: they are the costly part).
    The ground-truth graph is added last (parent −1) unless it is already there. ``target``: the
    kind of ``graph_score_target``.
    """
    from ..data.mistakes import KINDS, one_mistake

    ops = RandomOps(gt, rng, min_size)
    graphs, parents, kinds = [root], [-1], ["root"]
    seen = {root.keyset}

    def add(child: Optional[SegGraph], parent: int, op: str) -> bool:
        if child is None or child.keyset in seen or len(graphs) >= max_graphs:
            return False
        seen.add(child.keyset)
        graphs.append(child)
        parents.append(parent)
        kinds.append(op)
        return True

    def children_of(idx: int, budget: int, use_sonets: bool) -> None:
        g = graphs[idx]
        made: list[tuple[str, SegGraph]] = []
        for op in KINDS:
            if propose is not None and use_sonets:
                made += [(op, c) for c in propose(g, op)]
            made.append((op, getattr(ops, op)(g)))
            made.append((op, one_mistake(g, op, rng)))
        order = rng.permutation(len(made))
        n = 0
        for k in order:
            if n >= budget:
                break
            op, c = made[k]
            n += add(c, idx, op)

    per_root = max(1, (max_graphs - 1) * 2 // 3)
    children_of(0, per_root, True)
    first = list(range(1, len(graphs)))
    rest = max_graphs - 1 - len(graphs)
    for n, idx in enumerate(rng.permutation(first)[:expand]):  # the SO-Nets run on one of them (cost)
        children_of(int(idx), max(1, rest // max(1, expand)), n == 0)
    gt_graph = SegGraph.from_labels(gt, min_size, root.edge_distance)
    if gt_graph.masks and gt_graph.keyset not in seen:
        graphs.append(gt_graph)
        parents.append(-1)
        kinds.append("gt")
    targets = np.array([graph_score_target(g.labels, gt, target) for g in graphs], dtype=np.float32)
    return CandidateTree(graphs, parents, kinds, targets)


__all__ = ["crop_labels", "split_target", "majority_label", "random_blob", "RandomOps", "CandidateTree", "candidate_tree",
           "masks_of"]
