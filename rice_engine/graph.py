"""Segmentation graphs: masks as compact, hashable nodes; crops; adjacency.

A ``Mask`` stores its tight box and the bits inside it, plus a content key
(BLAKE2b of box and bits) under which its network encodings are cached for the
whole frame. A ``SegGraph`` is an immutable tuple of disjoint masks (the
background node is implicit: every pixel no mask covers); its edges are the
mask pairs whose set distance is ≤ ``edge_distance`` px (paper: 10 px).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from typing import Iterable, Optional, Sequence, Union

import cv2
import numpy as np
from scipy import ndimage

Box = tuple[int, int, int, int]  # y0, x0, y1, x1 (exclusive)
Objects = Union[np.ndarray, Sequence[np.ndarray]]


# ---------------------------------------------------------------- adjacency
# Set distance is Chebyshev (max(|Δrow|, |Δcol|)), as the reference's max-pool dilation: masks are
# "within d px" when a (2d+1)² square dilation of one meets the other. ``touching_pairs`` (d = 1, merge
# candidates) compares a label image with its shifted copies; ``neighbour_pairs`` (d = 10, graph edges)
# dilates each object inside its own bounding box. (Both were in ops/merge.py, which re-exports them.)


def _pairs_from_codes(codes: np.ndarray, base: int) -> list[tuple[int, int]]:
    u = np.unique(codes)
    return [(int(c // base), int(c % base)) for c in u]


def _label_image_pairs_shift(labels: np.ndarray, distance: int) -> list[tuple[int, int]]:
    """Pairs (a < b) of label ids within ``distance`` px, by comparing shifted copies."""
    lab = labels.astype(np.int64, copy=False)
    H, W = lab.shape
    base = int(lab.max()) + 1
    codes = []
    offsets = [(0, dx) for dx in range(1, distance + 1)]
    offsets += [(dy, dx) for dy in range(1, distance + 1) for dx in range(-distance, distance + 1)]
    for dy, dx in offsets:
        if dy >= H or abs(dx) >= W:
            continue
        a = lab[0:H - dy, max(0, -dx):W - max(0, dx)]
        b = lab[dy:H, max(0, dx):W - max(0, -dx)]
        sel = (a != b) & (a > 0) & (b > 0)
        if sel.any():
            x, y = a[sel], b[sel]
            codes.append(np.unique(np.minimum(x, y) * base + np.maximum(x, y)))
    if not codes:
        return []
    return _pairs_from_codes(np.concatenate(codes), base)


def _label_image_pairs_boxes(labels: np.ndarray, distance: int) -> list[tuple[int, int]]:
    """Pairs (a < b) of label ids within ``distance`` px: each object dilated inside its grown box."""
    H, W = labels.shape
    kernel = np.ones((2 * distance + 1, 2 * distance + 1), np.uint8)
    base = int(labels.max()) + 1
    codes = []
    for idx, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        r0, r1 = max(sl[0].start - distance, 0), min(sl[0].stop + distance, H)
        c0, c1 = max(sl[1].start - distance, 0), min(sl[1].stop + distance, W)
        crop = labels[r0:r1, c0:c1]
        dil = cv2.dilate((crop == idx).view(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        present = np.zeros(base, dtype=bool)
        present[crop[dil.view(bool)]] = True  # O(n) presence flags instead of sorting
        found = np.flatnonzero(present[idx + 1:]).astype(np.int64) + idx + 1
        if found.size:
            codes.append(idx * base + found)
    if not codes:
        return []
    return _pairs_from_codes(np.concatenate(codes), base)


def _mask_list_pairs(masks: Sequence[np.ndarray], distance: int) -> list[tuple[int, int]]:
    """Pairs (a < b) of list indices within ``distance`` px (masks may overlap)."""
    masks = [np.asarray(m, dtype=bool) for m in masks]
    if not masks:
        return []
    H, W = masks[0].shape
    boxes = np.full((len(masks), 4), -1, dtype=np.int64)  # r0, r1, c0, c1 (exclusive)
    for i, m in enumerate(masks):
        if m.shape != (H, W):
            raise ValueError(f"mask {i} has shape {m.shape}, expected {(H, W)}")
        rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        if rows.size:
            boxes[i] = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    valid = boxes[:, 0] >= 0
    kernel = np.ones((2 * distance + 1, 2 * distance + 1), np.uint8)
    pairs = []
    for a in np.flatnonzero(valid):
        r0, r1 = max(boxes[a, 0] - distance, 0), min(boxes[a, 1] + distance, H)
        c0, c1 = max(boxes[a, 2] - distance, 0), min(boxes[a, 3] + distance, W)
        cand = np.flatnonzero(valid & (np.arange(len(masks)) > a) & (boxes[:, 0] < r1) & (boxes[:, 1] > r0)
                              & (boxes[:, 2] < c1) & (boxes[:, 3] > c0))
        if cand.size == 0:
            continue
        dil = cv2.dilate(np.ascontiguousarray(masks[a][r0:r1, c0:c1]).view(np.uint8), kernel,
                         borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)
        for b in cand:
            if (dil & masks[b][r0:r1, c0:c1]).any():
                pairs.append((int(a), int(b)))
    return pairs


def _check_labels(labels: np.ndarray) -> np.ndarray:
    if labels.ndim != 2 or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"expected an integer label image [H, W], got {labels.dtype} {labels.shape}")
    if labels.size and labels.min() < 0:
        raise ValueError("label ids must be non-negative")
    return labels


def touching_pairs(labels: Objects, distance: int = 1) -> list[tuple[int, int]]:
    """Sorted pairs (a, b), a < b, of objects within ``distance`` px (Chebyshev; 1 = touching, diagonals count).

    ``labels``: an integer label image [H, W] (0 = background; pairs are label ids) or a list of
    bool[H, W] masks (pairs are list indices; overlapping masks count as touching).
    """
    if isinstance(labels, np.ndarray) and labels.ndim == 2:
        return _label_image_pairs_shift(_check_labels(labels), int(distance))
    return _mask_list_pairs(labels, int(distance))


def neighbour_pairs(labels: Objects, distance: int = 10) -> list[tuple[int, int]]:
    """Like ``touching_pairs`` for larger distances (graph edges, ≤ 10 px), one box-cropped dilation per object."""
    if isinstance(labels, np.ndarray) and labels.ndim == 2:
        return _label_image_pairs_boxes(_check_labels(labels), int(distance))
    return _mask_list_pairs(labels, int(distance))


def _key(box: Box, bits: np.ndarray) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    h.update(np.asarray(box, dtype=np.int32).tobytes())
    h.update(np.packbits(bits, axis=None).tobytes())
    return h.digest()


@dataclass(frozen=True, eq=False)
class Mask:
    box: Box
    bits: np.ndarray  # bool [y1-y0, x1-x0]
    key: bytes
    area: int
    origin: str = "initial"  # initial | split | merge | add

    @classmethod
    def from_bits(cls, box: Box, bits: np.ndarray, origin: str = "initial") -> Optional["Mask"]:
        """Trims ``bits`` to its tight box; None if empty."""
        ys = np.flatnonzero(bits.any(axis=1))
        if ys.size == 0:
            return None
        xs = np.flatnonzero(bits.any(axis=0))
        y0, x0 = box[0] + int(ys[0]), box[1] + int(xs[0])
        b = np.ascontiguousarray(bits[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1], dtype=bool)
        tb = (y0, x0, y0 + b.shape[0], x0 + b.shape[1])
        return cls(tb, b, _key(tb, b), int(b.sum()), origin)

    @classmethod
    def from_full(cls, full: np.ndarray, origin: str = "initial") -> Optional["Mask"]:
        return cls.from_bits((0, 0, full.shape[0], full.shape[1]), full.astype(bool, copy=False), origin)

    def full(self, hw: tuple[int, int]) -> np.ndarray:
        out = np.zeros(hw, dtype=bool)
        y0, x0, y1, x1 = self.box
        out[y0:y1, x0:x1] = self.bits
        return out

    def paint(self, canvas: np.ndarray, value) -> None:
        y0, x0, y1, x1 = self.box
        canvas[y0:y1, x0:x1][self.bits] = value

    def union(self, other: "Mask", origin: str = "merge") -> "Mask":
        y0, x0 = min(self.box[0], other.box[0]), min(self.box[1], other.box[1])
        y1, x1 = max(self.box[2], other.box[2]), max(self.box[3], other.box[3])
        bits = np.zeros((y1 - y0, x1 - x0), dtype=bool)
        for m in (self, other):
            bits[m.box[0] - y0:m.box[2] - y0, m.box[1] - x0:m.box[3] - x0] |= m.bits
        out = Mask.from_bits((y0, x0, y1, x1), bits, origin)
        assert out is not None
        return out

    def iou(self, other: "Mask") -> float:
        if self.key == other.key:
            return 1.0
        y0, x0 = max(self.box[0], other.box[0]), max(self.box[1], other.box[1])
        y1, x1 = min(self.box[2], other.box[2]), min(self.box[3], other.box[3])
        if y1 <= y0 or x1 <= x0:
            return 0.0
        a = self.bits[y0 - self.box[0]:y1 - self.box[0], x0 - self.box[1]:x1 - self.box[1]]
        b = other.bits[y0 - other.box[0]:y1 - other.box[0], x0 - other.box[1]:x1 - other.box[1]]
        inter = int(np.count_nonzero(a & b))
        return inter / float(self.area + other.area - inter)

    def crop_box(self, padding: float) -> tuple[float, float, float, float]:
        """Square box (x0, y0, x1, y1; float, exclusive) centred on the mask, side = max(h, w)·(1 + 2·padding).

        Not clipped to the image: pixels outside sample as zeros, so every crop keeps its aspect ratio.
        """
        y0, x0, y1, x1 = self.box
        side = max(y1 - y0, x1 - x0) * (1.0 + 2.0 * padding)
        cy, cx = (y0 + y1) / 2.0, (x0 + x1) / 2.0
        return (cx - side / 2.0, cy - side / 2.0, cx + side / 2.0, cy + side / 2.0)


def sample_grid(box: tuple[float, float, float, float], size: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-pixel row and column indices (int, may lie outside the image) of a size×size crop of box."""
    x0, y0, x1, y1 = box
    t = (np.arange(size) + 0.5) / size
    xs = np.floor(x0 + t * (x1 - x0)).astype(np.int64)
    ys = np.floor(y0 + t * (y1 - y0)).astype(np.int64)
    return ys, xs


def crop_mask(mask: Mask, box: tuple[float, float, float, float], size: int) -> np.ndarray:
    """float32 [size, size] nearest crop of ``mask`` over ``box`` (zeros outside the mask)."""
    ys, xs = sample_grid(box, size)
    ry = ys - mask.box[0]
    rx = xs - mask.box[1]
    vy = (ry >= 0) & (ry < mask.bits.shape[0])
    vx = (rx >= 0) & (rx < mask.bits.shape[1])
    out = np.zeros((size, size), dtype=np.float32)
    sub = mask.bits[np.ix_(ry[vy], rx[vx])]
    out[np.ix_(vy, vx)] = sub
    return out


def crop_image(img: np.ndarray, box: tuple[float, float, float, float], size: int) -> np.ndarray:
    """Nearest crop [size, size, C] of an H×W×C image over ``box`` (zeros outside the image)."""
    ys, xs = sample_grid(box, size)
    h, w = img.shape[:2]
    vy = (ys >= 0) & (ys < h)
    vx = (xs >= 0) & (xs < w)
    out = np.zeros((size, size) + img.shape[2:], dtype=img.dtype)
    out[np.ix_(vy, vx)] = img[np.ix_(ys[vy], xs[vx])]
    return out


@dataclass(frozen=True, eq=False)
class SegGraph:
    """An immutable segmentation: disjoint object masks over an H×W frame."""

    masks: tuple[Mask, ...]
    hw: tuple[int, int]
    edge_distance: int = 10
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_labels(cls, labels: np.ndarray, min_size: int = 1, edge_distance: int = 10) -> "SegGraph":
        """One node per label id > 0 with at least ``min_size`` pixels (ids in increasing order)."""
        labels = np.asarray(labels)
        ids = np.unique(labels)
        ids = ids[ids != 0]
        masks: list[Mask] = []
        if ids.size:
            lut = np.zeros(int(ids.max()) + 1, dtype=np.int32)
            lut[ids] = np.arange(1, ids.size + 1)
            dense = lut[labels]
            for i, sl in enumerate(ndimage.find_objects(dense), start=1):
                if sl is None:
                    continue
                bits = dense[sl] == i
                n = int(bits.sum())
                if n < min_size:
                    continue
                m = Mask.from_bits((sl[0].start, sl[1].start, sl[0].stop, sl[1].stop), bits)
                if m is not None:
                    masks.append(m)
        return cls(tuple(masks), (int(labels.shape[0]), int(labels.shape[1])), edge_distance)

    def replace(self, masks: Iterable[Mask]) -> "SegGraph":
        """A graph of other masks over the same frame. It remembers this graph, so its edges and
        touching pairs are derived from this graph's (if computed): pairs of masks both keep are
        unchanged (masks are disjoint), only the new masks' neighbours are searched."""
        child = SegGraph(tuple(masks), self.hw, self.edge_distance)
        child._cache["parent"] = self
        return child

    def __len__(self) -> int:
        return len(self.masks)

    @cached_property
    def keyset(self) -> frozenset:
        return frozenset(m.key for m in self.masks)

    @cached_property
    def labels(self) -> np.ndarray:
        """uint16 H×W, mask i painted as i + 1."""
        out = np.zeros(self.hw, dtype=np.uint16)
        for i, m in enumerate(self.masks):
            m.paint(out, i + 1)
        return out

    @cached_property
    def foreground_key(self) -> bytes:
        """Content key of the background node (the complement of the union of masks)."""
        return hashlib.blake2b(np.packbits(self.labels > 0).tobytes(), digest_size=16).digest()

    @cached_property
    def edges(self) -> list[tuple[int, int]]:
        """Undirected mask-index pairs (i < j) within ``edge_distance`` px."""
        if len(self.masks) < 2:
            return []
        inc = self._pairs_from_parent("edges", self.edge_distance)
        if inc is not None:
            return inc
        return [(int(a) - 1, int(b) - 1) for a, b in neighbour_pairs(self.labels, self.edge_distance)]

    @cached_property
    def touching(self) -> list[tuple[int, int]]:
        """Undirected mask-index pairs that touch (1 px, 8-connectivity): merge candidates."""
        if len(self.masks) < 2:
            return []
        inc = self._pairs_from_parent("touching", 1)
        if inc is not None:
            return inc
        return [(int(a) - 1, int(b) - 1) for a, b in touching_pairs(self.labels, 1)]

    def _pairs_from_parent(self, name: str, distance: int) -> Optional[list[tuple[int, int]]]:
        """``name`` ("edges" / "touching") from the parent graph's, or None (no parent, or the
        parent never computed them). Same result as the full search (tested)."""
        parent = self._cache.get("parent")
        if parent is None or name not in parent.__dict__:
            return None
        index = {m.key: i for i, m in enumerate(self.masks)}
        if len(index) != len(self.masks):
            return None
        pairs = set()
        for a, b in parent.__dict__[name]:
            i, j = index.get(parent.masks[a].key), index.get(parent.masks[b].key)
            if i is not None and j is not None:
                pairs.add((min(i, j), max(i, j)))
        old = parent.keyset
        labels = self.labels
        h, w = self.hw
        kernel = np.ones((2 * distance + 1, 2 * distance + 1), np.uint8)
        for i, m in enumerate(self.masks):
            if m.key in old:
                continue
            y0, x0, y1, x1 = m.box
            r0, c0 = max(y0 - distance, 0), max(x0 - distance, 0)
            r1, c1 = min(y1 + distance, h), min(x1 + distance, w)
            canvas = np.zeros((r1 - r0, c1 - c0), np.uint8)
            canvas[y0 - r0:y1 - r0, x0 - c0:x1 - c0] = m.bits
            near = cv2.dilate(canvas, kernel).view(bool)
            for v in np.unique(labels[r0:r1, c0:c1][near]):
                j = int(v) - 1
                if j >= 0 and j != i:
                    pairs.add((min(i, j), max(i, j)))
        return sorted(pairs)

    @property
    def num_nodes(self) -> int:
        """Graph nodes including the background node (what the budget counts)."""
        return len(self.masks) + 1

    @property
    def num_edges(self) -> int:
        """Directed edges (both directions of each pair), as the budget counts them."""
        return 2 * len(self.edges)
