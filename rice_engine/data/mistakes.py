"""Single-mistake copies of a segmentation: what a judge of segmentations must rank below it.

Each function takes a ``SegGraph`` (usually the ground truth) and returns a copy with exactly
one mistake of one kind, or None when the graph offers no place for it:

=========  ==================================================================================
``split``  one object cut in two by a straight line through its centroid (both parts ≥ 20 %)
``merge``  two touching objects joined into one
``delete`` one object removed
``add``    one false-positive blob on the background
=========  ==================================================================================

They serve the ``prefers-truth`` experiment (``rice_engine.experiments``) and SGS-Net's
training (``rice_engine.train.examples``), so both measure and teach the same mistakes.
"""

from __future__ import annotations

from typing import Callable, Optional

import cv2
import numpy as np

from ..graph import Mask, SegGraph

KINDS = ("split", "merge", "delete", "add")


def split_through_centroid(mask: Mask, rng: np.random.Generator, min_fraction: float = 0.2,
                           tries: int = 20) -> Optional[tuple[Mask, Mask]]:
    """Two halves of ``mask`` on either side of a random line through its centroid, each at
    least ``min_fraction`` of it; None after ``tries`` angles without such a cut."""
    ys, xs = np.nonzero(mask.bits)
    if ys.size < 2:
        return None
    cy, cx = ys.mean(), xs.mean()
    for _ in range(tries):
        th = rng.uniform(0.0, np.pi)
        side = (xs - cx) * np.sin(th) - (ys - cy) * np.cos(th) > 0
        n = int(side.sum())
        if min(n, ys.size - n) < min_fraction * ys.size:
            continue
        a = np.zeros_like(mask.bits)
        a[ys[side], xs[side]] = True
        pa = Mask.from_bits(mask.box, a, "split")
        pb = Mask.from_bits(mask.box, mask.bits & ~a, "split")
        if pa is not None and pb is not None:
            return pa, pb
    return None


def with_split(g: SegGraph, rng: np.random.Generator) -> Optional[SegGraph]:
    for i in rng.permutation(len(g.masks)):
        parts = split_through_centroid(g.masks[i], rng)
        if parts is not None:
            masks = list(g.masks)
            masks[i:i + 1] = parts
            return g.replace(masks)
    return None


def with_merge(g: SegGraph, rng: np.random.Generator) -> Optional[SegGraph]:
    pairs = g.touching
    if not pairs:
        return None
    i, j = pairs[int(rng.integers(len(pairs)))]
    masks = list(g.masks)
    masks[i] = masks[i].union(masks[j])
    del masks[j]
    return g.replace(masks)


def with_delete(g: SegGraph, rng: np.random.Generator) -> Optional[SegGraph]:
    if len(g.masks) < 2:  # deleting the only object leaves nothing to compare
        return None
    k = int(rng.integers(len(g.masks)))
    return g.replace(m for i, m in enumerate(g.masks) if i != k)


def random_blob(hw: tuple[int, int], rng: np.random.Generator, allowed: np.ndarray,
                area: tuple[int, int] = (300, 6000), min_area: Optional[int] = None) -> Optional[Mask]:
    """A random ellipse or polygon of about ``area`` px inside ``allowed`` (bool H×W), or None.
    At least ``min_area`` (default half the lower bound) of it must fall inside ``allowed``."""
    h, w = hw
    need = area[0] * 0.5 if min_area is None else min_area
    for _ in range(10):
        a = rng.uniform(*area)
        r = np.sqrt(a / np.pi)
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        img = np.zeros(hw, np.uint8)
        if rng.random() < 0.5:
            ax = (max(2, int(r * rng.uniform(0.6, 1.6))), max(2, int(r * rng.uniform(0.6, 1.6))))
            cv2.ellipse(img, (int(cx), int(cy)), ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        else:
            n = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            rad = r * rng.uniform(0.5, 1.5, n)
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
            cv2.fillPoly(img, [pts], 1)
        m = img.astype(bool) & allowed
        if m.sum() >= need:
            out = Mask.from_full(m, "add")
            if out is not None:
                return out
    return None


def with_false_positive(g: SegGraph, rng: np.random.Generator,
                        allowed: Optional[np.ndarray] = None) -> Optional[SegGraph]:
    """``g`` plus one blob on pixels no mask covers (and inside ``allowed``, e.g. the table)."""
    free = g.labels == 0
    if allowed is not None:
        free &= allowed
    blob = random_blob(g.hw, rng, free, min_area=250)
    return None if blob is None else g.replace(list(g.masks) + [blob])


MISTAKES: dict[str, Callable[..., Optional[SegGraph]]] = {
    "split": with_split, "merge": with_merge, "delete": with_delete, "add": with_false_positive,
}


def one_mistake(g: SegGraph, kind: str, rng: np.random.Generator, **kw) -> Optional[SegGraph]:
    if kind not in MISTAKES:
        raise ValueError(f"unknown mistake {kind!r}; expected one of {KINDS}")
    return MISTAKES[kind](g, rng, **kw)


__all__ = ["KINDS", "MISTAKES", "one_mistake", "random_blob", "split_through_centroid", "with_split", "with_merge",
           "with_delete", "with_false_positive"]
