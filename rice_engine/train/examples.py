"""Training examples: SplitNet targets, DeleteNet labels, SGS-Net candidate graphs.

Everything here is numpy on one frame's ground-truth labels; the trainers turn
it into crops and losses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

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


def random_blob(hw: tuple[int, int], rng: np.random.Generator, allowed: np.ndarray,
                area: tuple[int, int] = (300, 6000)) -> Optional[Mask]:
    """A random ellipse/polygon inside ``allowed`` (bool H×W), or None."""
    h, w = hw
    for _ in range(10):
        a = rng.uniform(*area)
        r = np.sqrt(a / np.pi)
        ax = (r * rng.uniform(0.6, 1.6), r * rng.uniform(0.6, 1.6))
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        img = np.zeros(hw, np.uint8)
        if rng.random() < 0.5:
            cv2.ellipse(img, (int(cx), int(cy)), (max(2, int(ax[0])), max(2, int(ax[1]))),
                        float(rng.uniform(0, 180)), 0, 360, 1, -1)
        else:
            n = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            rad = r * rng.uniform(0.5, 1.5, n)
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
            cv2.fillPoly(img, [pts], 1)
        m = img.astype(bool) & allowed
        if m.sum() >= area[0] * 0.5:
            out = Mask.from_full(m, "add")
            if out is not None:
                return out
    return None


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


def candidate_graphs(root: SegGraph, gt: np.ndarray, rng: np.random.Generator, *, iterations: int = 3,
                     branch: int = 3, max_graphs: int = 32, min_size: int = 250,
                     extra: Optional[list[SegGraph]] = None) -> tuple[list[SegGraph], np.ndarray]:
    """A random tree of perturbed graphs from ``root`` plus ``extra`` graphs (e.g. children that
    the SO-Nets propose, as at inference) and the GT graph, and their targets 0.8·F + 0.2·F@.75
    (the SGS-Net regression target)."""
    ops = RandomOps(gt, rng, min_size)
    graphs = [root]
    seen = {root.keyset}
    for g in extra or []:
        if g.keyset not in seen:
            seen.add(g.keyset)
            graphs.append(g)
    leaves = [root]
    for _ in range(iterations):
        new_leaves = []
        for leaf in leaves:
            for _b in range(branch):
                if len(graphs) >= max_graphs:
                    break
                c = ops.random_child(leaf)
                if c is None or c.keyset in seen:
                    continue
                seen.add(c.keyset)
                graphs.append(c)
                new_leaves.append(c)
        leaves = new_leaves or leaves
    gt_graph = SegGraph.from_labels(gt, min_size, root.edge_distance)
    if gt_graph.keyset not in seen and gt_graph.masks:
        graphs.append(gt_graph)
    targets = np.array([graph_score_target(g.labels, gt) for g in graphs], dtype=np.float32)
    return graphs, targets


__all__ = ["crop_labels", "split_target", "majority_label", "random_blob", "RandomOps", "candidate_graphs",
           "masks_of"]
