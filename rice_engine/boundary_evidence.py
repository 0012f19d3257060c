"""Geometric evidence of object boundaries, as inputs SGS-Net weighs (issue #25, item 2).

Colour statistics change from one scene to the next; the shape of the surfaces does not. Two
touching objects meet at a depth step or a concave crease, while a printed edge inside one object
lies on one smooth surface. This module turns the point cloud into that evidence once per frame
and summarises it per mask (a node) and per touching pair (an edge):

- ``boundary_map``: per pixel in [0, 1], the larger of a depth step (how far depth jumps
  between neighbouring pixels beyond the slope beside them, relative to the depth: a slanted plane
  and a fold have none) and a
  concave normal crease (the angle between the normals 3 px before and after
  a pixel, along rows and columns, where the surface folds inwards as it does where one object
  meets another or the table; a box's own convex edges do not count; the normals are those of
  the 5×5 box-smoothed points, ``geometry.smoothed_normals``, as in ``initial``);
- ``node_features``: how much of that evidence runs *inside* a mask (a merge of two objects holds
  their boundary), how well its outline follows it, and how much of the mask has depth;
- ``pair_features``: how much evidence lies along the boundary two masks share, and the depth gap
  between the two sides there (a cut along a print has neither);
- ``BoundaryEvidence.unsupported_seams``: how much of a segmentation's seams (boundaries between
  touching masks) no surface evidence supports, per mask: the seam term the search may weigh
  beside SGS-Net's score (``RefineParams.seam_weight``);
- ``BoundaryEvidence.unsupported_outlines``: how much of the masks' outlines against the uncovered
  background (more than ``BAND_PX`` off the search's foreground, when it has one) no surface
  evidence supports, per mask: an object stands off the table or wall behind it (a depth step) or
  meets it at a concave crease, while a false positive on a textured table is a patch of the table
  (the outline term, ``RefineParams.outline_weight``);
- ``BoundaryEvidence.crops``: the map under network crops, for SplitNet (``cfg.split_geo``), whose
  proposals and merge seams then follow the surfaces too.

The numbers are fixed transforms, not fitted to any real frame; SGS-Net learns their weight on
synthetic scenes. ``cut_discontinuity`` (geometry) stays the hard on/off check of a split's cut.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from .geometry import smoothed_normals
from .graph import Mask, crop_image

NODE_DIM = 4
EDGE_DIM = 4

STEP_FREE = 0.01  # a relative jump below this is sensor noise (1 cm at 1 m)
STEP_FULL = 0.04  # … and from STEP_FREE + this on, a full step
CREASE_FREE_DEG = 12.0  # normals within this angle: one smooth surface
CREASE_FULL_DEG = 45.0  # a concave fold of this much is a full crease
CREASE_OFFSET = 3  # px before / after a pixel whose normals are compared
SMOOTH_PX = 5  # box filter of the points before the normals
BAND_PX = 3  # width of an outline / shared-boundary band
GAP_FULL = 0.03  # relative depth gap across a shared boundary that counts as a full step
# a shared boundary is fully supported when this share of its band holds evidence above 0.5 (or a full
# depth gap lies across it); less is partly unsupported (``seam_support``)
SEAM_SHARE_FULL = 0.3
MEASURE_PX = 4  # the map sees a boundary at a point with depth on every point within this (normals, creases)


def _ramp(x: np.ndarray, free: float, full: float) -> np.ndarray:
    return np.clip((x - np.float32(free)) / np.float32(full - free), 0.0, 1.0).astype(np.float32)


def boundary_map(xyz: np.ndarray, valid: Optional[np.ndarray] = None) -> np.ndarray:
    """float32 H×W in [0, 1]: depth steps and concave creases of the organised point cloud ``xyz``
    (H×W×3, metres; invalid points: non-finite or z ≤ 0, or where ``valid`` is False). 0 where there
    is no depth."""
    xyz = np.asarray(xyz, dtype=np.float32)
    z = xyz[..., 2]
    if valid is None:
        valid = np.isfinite(xyz).all(axis=2) & (z > 0)
    h, w = valid.shape
    # depth step: how far the depth jumps between two neighbours beyond the slope on either side of them
    # (a plane, slanted or not, and a fold give none), relative to the depth; both pixels of the jump get it
    step = np.zeros((h, w), np.float32)
    zv = np.where(valid, z, np.float32(0)).astype(np.float32)
    for axis in (0, 1):
        n_ax = (h, w)[axis]
        if n_ax < 4:
            continue
        zz = zv if axis == 0 else zv.T
        ok = valid if axis == 0 else valid.T
        d = np.diff(zz, axis=0)  # d[i] = z[i+1] - z[i]
        dok = ok[1:] & ok[:-1]
        slope = np.zeros_like(d)
        slope[1:-1] = np.maximum(np.abs(d[:-2]) * dok[:-2], np.abs(d[2:]) * dok[2:])
        jump = np.abs(d) - slope
        rel = jump / np.maximum(np.minimum(zz[1:], zz[:-1]), np.float32(1e-3))
        sc = np.where(dok, _ramp(rel, STEP_FREE, STEP_FREE + STEP_FULL), np.float32(0))
        sc[0] = sc[-1] = 0  # no slope known on one side at the image border
        tgt = step if axis == 0 else step.T  # a view: writes land in step
        np.maximum(tgt[1:], sc, out=tgt[1:])
        np.maximum(tgt[:-1], sc, out=tgt[:-1])

    # normals of the box-smoothed points (invalid points do not blur in), OpenCV's default (reflected)
    # Sobel border as this map always had
    pts, n, ok = smoothed_normals(xyz, valid, SMOOTH_PX, sobel_border=cv2.BORDER_REFLECT_101)
    crease = np.zeros((h, w), np.float32)
    cos_free, cos_full = np.cos(np.deg2rad(CREASE_FREE_DEG)), np.cos(np.deg2rad(CREASE_FULL_DEG))
    r = CREASE_OFFSET
    for axis in (0, 1):
        if (h, w)[axis] <= 2 * r:
            continue
        before = (slice(None, -2 * r), slice(None)) if axis == 0 else (slice(None), slice(None, -2 * r))
        after = (slice(2 * r, None), slice(None)) if axis == 0 else (slice(None), slice(2 * r, None))
        mid = (slice(r, h - r), slice(None)) if axis == 0 else (slice(None), slice(r, w - r))
        cos = n[0][before] * n[0][after] + n[1][before] * n[1][after] + n[2][before] * n[2][after]
        fold = sum((pts[c][after] - pts[c][before]) * (n[c][after] - n[c][before]) for c in range(3))
        score = np.clip((np.float32(cos_free) - cos) / np.float32(cos_free - cos_full), 0.0, 1.0)
        score = np.where(ok[before] & ok[after] & (fold < 0), score, np.float32(0))
        crease[mid] = np.maximum(crease[mid], score)
    return np.maximum(step, crease).astype(np.float32)


def _window(hw: tuple[int, int], box: tuple[int, int, int, int], pad: int) -> tuple[slice, slice]:
    y0, x0, y1, x1 = box
    return slice(max(y0 - pad, 0), min(y1 + pad, hw[0])), slice(max(x0 - pad, 0), min(x1 + pad, hw[1]))


def _paste(m: Mask, win: tuple[slice, slice]) -> np.ndarray:
    out = np.zeros((win[0].stop - win[0].start, win[1].stop - win[1].start), np.uint8)
    y0, x0, y1, x1 = m.box
    out[y0 - win[0].start:y1 - win[0].start, x0 - win[1].start:x1 - win[1].start] = m.bits
    return out


def _kernel(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _sides(ba: np.ndarray, bb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two sides of the boundary two pasted masks share, each ``BAND_PX`` deep (empty: they do not touch)."""
    k = _kernel(BAND_PX)
    return ba.astype(bool) & (cv2.dilate(bb, k) > 0), bb.astype(bool) & (cv2.dilate(ba, k) > 0)


def _inner_band(bits: np.ndarray, outside: np.ndarray) -> np.ndarray:
    """``outside`` (pixels next to the mask ``bits``) and the mask's pixels within ``BAND_PX`` of them: a
    boundary band ``BAND_PX`` deep on both sides, as ``_sides`` makes for two masks."""
    return outside | (bits.astype(bool) & (cv2.dilate(outside.view(np.uint8), _kernel(BAND_PX)) > 0))


def seam_support(share: float, gap: float) -> float:
    """In [0, 1]: how well surface evidence supports a shared boundary: the larger of the share of its
    measured band with evidence above 0.5, over ``SEAM_SHARE_FULL``, and the depth gap across it (the
    pair's third feature: a full step at 1). Two touching objects meet at a supported seam; a cut
    along a print has none."""
    return float(min(max(share / SEAM_SHARE_FULL, gap), 1.0))


class BoundaryEvidence:
    """The evidence of one frame, with the per-mask and per-pair summaries cached by content key."""

    def __init__(self, xyz: np.ndarray, valid: np.ndarray):
        self.hw = valid.shape
        self.valid = valid
        self.z = np.where(valid, np.asarray(xyz, np.float32)[..., 2], np.float32(0))
        self.map = boundary_map(xyz, valid)
        self._nodes: dict[bytes, np.ndarray] = {}
        self._pairs: dict[tuple[bytes, bytes], np.ndarray] = {}
        # per touching pair: (share of the shared band the map can see, share of that part with evidence > 0.5)
        self._measured: dict[tuple[bytes, bytes], tuple[float, float]] = {}
        self._measurable: Optional[np.ndarray] = None
        self._fg: Optional[tuple[np.ndarray, np.ndarray]] = None  # a foreground and what lies off it (``_far``)
        self._maxed: dict[int, np.ndarray] = {}  # the map max-filtered k × k, for crops (k = 1, 2, 4, 8)
        # per mask: its window, bits, the ring just outside it and the size of its whole outline band
        self._rings: dict[bytes, tuple[tuple[slice, slice], np.ndarray, np.ndarray, int]] = {}
        self._outlines: dict[tuple[bytes, bytes], float] = {}  # (mask, its uncovered ring): unsupported share

    def crops(self, boxes: list[tuple[float, float, float, float]], size: int) -> np.ndarray:
        """float32 [N, size, size]: the map under each crop ``box`` (x0, y0, x1, y1, as the networks'
        crops). The map is max-filtered to the crop's scale first (2, 4, 8 or 16 px), so that a boundary one
        pixel wide survives the nearest-pixel subsampling."""
        out = np.zeros((len(boxes), size, size), np.float32)
        for i, box in enumerate(boxes):
            scale = max(box[2] - box[0], box[3] - box[1]) / size
            k = next((k for k in (1, 2, 4, 8, 16) if k >= scale), 16)
            out[i] = crop_image(self._pooled(k), box, size)
        return out

    def _pooled(self, k: int) -> np.ndarray:
        hit = self._maxed.get(k)
        if hit is None:
            hit = self._maxed[k] = self.map if k == 1 else cv2.dilate(self.map, np.ones((k, k), np.uint8))
        return hit

    def node(self, m: Mask) -> np.ndarray:
        """float32 [NODE_DIM]: inside edge length (edge pixels of the eroded mask / √area, /4),
        mean evidence inside, mean evidence on the outline band, share of the mask with depth."""
        f = self._nodes.get(m.key)
        if f is None:
            f = self._nodes[m.key] = self._node(m)
        return f

    def pair(self, a: Mask, b: Mask) -> np.ndarray:
        """float32 [EDGE_DIM]: mean evidence on the shared boundary band, its share above 0.5, the
        depth gap across it (relative, /GAP_FULL, ≤ 3), the band's length / √(smaller area)."""
        k = self._key(a, b)
        f = self._pairs.get(k)
        if f is None:
            f = self._pairs[k] = self._pair(a, b, k)
        return f

    def unsupported_seams(self, g) -> float:
        """Σ (1 − support) × measured × length over the touching pairs of ``g`` (a ``SegGraph``), over the
        number of masks. support: ``seam_support`` of the measured part of the shared band; measured: its
        share of the band (``measured_share``); length: the pair's band length / √(smaller area), at most 1
        (two masks that meet at a corner share next to no seam). 0 when every seam has a surface step or
        crease along it (or no depth to tell); about 1/n for one of n masks cut in two along a print."""
        if not g.masks:
            return 0.0
        total = 0.0
        for i, j in g.touching:
            a, b = g.masks[i], g.masks[j]
            f = self.pair(a, b)
            if f[3] > 0:  # the pair shares a band
                measured, share = self._measured[self._key(a, b)]
                total += (1.0 - seam_support(share, float(f[2]))) * measured * min(float(f[3]), 1.0)
        return total / len(g.masks)

    def unsupported_outlines(self, g, foreground: Optional[np.ndarray] = None) -> float:
        """Σ (1 − support) × measured over the masks of ``g`` (a ``SegGraph``), over their number. A mask's
        outline here is the boundary band it shares with the uncovered pixels of ``g`` (``BAND_PX`` deep on
        both sides; boundaries with other masks are seams, ``unsupported_seams``); measured: the part of it
        where the map can see a boundary (as ``measured_share``), as a share of the mask's whole outline band,
        so a sliver of background between neighbours counts little; support: ``seam_support`` of the share
        of the measured part with evidence above 0.5. An object meets the background at a depth step or a
        crease along much of its outline (0 for it, or where there is no depth to tell); a blob on a flat
        textured table has neither (close to 1).

        ``foreground`` (bool H×W, the search's: the caller's or the table-plane estimate): only the outline more
        than ``BAND_PX`` off it counts. Uncovered foreground is an object's part that no mask holds yet (a
        fragment meets its uncovered rest along one smooth surface), and a mask cut from the foreground (the Add
        op's regions) has the foreground's edge for an outline, a few px off the object's own step: neither is a
        patch of background, and counting them took every Add of a missed object down (session 23)."""
        if not g.masks:
            return 0.0
        labels = g.labels
        far = None if foreground is None else self._far(foreground)
        return sum(self._outline(m, labels, far) for m in g.masks) / len(g.masks)

    def _far(self, foreground: np.ndarray) -> np.ndarray:
        """bool H×W: more than ``BAND_PX`` off ``foreground`` (cached for the last foreground seen: a search has
        one)."""
        hit = self._fg
        if hit is None or hit[0] is not foreground:
            near = cv2.dilate(np.asarray(foreground, bool).astype(np.uint8), _kernel(BAND_PX)) > 0
            hit = self._fg = (foreground, ~near)
        return hit[1]

    def _outline(self, m: Mask, labels: np.ndarray, far: Optional[np.ndarray] = None) -> float:
        """``m``'s unsupported outline against the uncovered pixels of ``labels`` (0), only those of them in
        ``far`` (bool H×W: more than ``BAND_PX`` off the search's foreground) when given."""
        win, bits, out, n_band = self._outline_ring(m, labels, far)
        key = (m.key, np.packbits(out).tobytes())
        hit = self._outlines.get(key)
        if hit is None:
            hit = 0.0
            if out.any():
                n_seen, share = self._measure(_inner_band(bits, out), win)
                if n_seen:
                    hit = (1.0 - seam_support(share, 0.0)) * n_seen / n_band
            self._outlines[key] = hit
        return hit

    def _outline_ring(self, m: Mask, labels: np.ndarray, far: Optional[np.ndarray]
                      ) -> tuple[tuple[slice, slice], np.ndarray, np.ndarray, int]:
        """(``m``'s window, its bits there, the part of the ring just outside it that ``_outline`` counts, the size
        of its whole outline band)."""
        ring = self._rings.get(m.key)
        if ring is None:
            win = _window(self.hw, m.box, BAND_PX + 1)
            bits = _paste(m, win)
            around = (cv2.dilate(bits, _kernel(BAND_PX)) > 0) & ~bits.astype(bool)
            ring = self._rings[m.key] = (win, bits.astype(bool), around, int(np.count_nonzero(_inner_band(bits, around))))
        win, bits, around, n_band = ring
        out = around & (labels[win] == 0)
        if far is not None:
            out &= far[win]
        return win, bits, out, n_band

    def outline_band(self, m: Mask, labels: np.ndarray, foreground: Optional[np.ndarray] = None
                     ) -> tuple[tuple[slice, slice], np.ndarray]:
        """(``m``'s window, bool there: the outline band pixels that ``unsupported_outlines`` measures for ``m`` in
        the segmentation ``labels`` with the search's ``foreground``), for pictures of the term."""
        win, bits, out, _ = self._outline_ring(m, labels, None if foreground is None else self._far(foreground))
        return win, _inner_band(bits, out) & self.measurable[win]

    def _measure(self, band: np.ndarray, win: tuple[slice, slice]) -> tuple[int, float]:
        """For ``band`` (bool, the size of window ``win``): how many of its pixels the map can see a boundary
        at (``measurable``), and the share of those with evidence above 0.5 (0 when there are none)."""
        seen = band & self.measurable[win]
        n_seen = int(np.count_nonzero(seen))
        return n_seen, (float(np.count_nonzero(self.map[win][seen] > 0.5)) / n_seen if n_seen else 0.0)

    @property
    def measurable(self) -> np.ndarray:
        """bool H×W: depth on every point within ``MEASURE_PX`` (none beyond the image): where the map can
        see a boundary."""
        if self._measurable is None:
            size = 2 * MEASURE_PX + 1
            self._measurable = cv2.erode(self.valid.astype(np.uint8), np.ones((size, size), np.uint8),
                                         borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
        return self._measurable

    def measured_share(self, a: Mask, b: Mask) -> float:
        """The share of the boundary band ``a`` and ``b`` share where the map can see a boundary: depth on
        every point within ``MEASURE_PX`` (the normals' smoothing and the crease offset; none beyond the
        image's edge). Where the sensor has no depth along a seam (shadows at occlusion edges, sparse
        depth), a missing step is no evidence that the seam is false. 0 when they do not touch."""
        self.pair(a, b)
        return self._measured[self._key(a, b)][0]

    @staticmethod
    def _key(a: Mask, b: Mask) -> tuple[bytes, bytes]:
        return (a.key, b.key) if a.key < b.key else (b.key, a.key)

    def _node(self, m: Mask) -> np.ndarray:
        win = _window(self.hw, m.box, BAND_PX + 1)
        bits = _paste(m, win)
        g, valid = self.map[win], self.valid[win]
        inner = cv2.erode(bits, _kernel(BAND_PX)).astype(bool)
        ring = (cv2.dilate(bits, _kernel(BAND_PX)) > 0) & ~inner
        out = np.zeros(NODE_DIM, np.float32)
        if inner.any():
            gi = g[inner]
            out[0] = min(np.count_nonzero(gi > 0.5) / np.sqrt(max(m.area, 1)) / 4.0, 2.0)
            out[1] = float(gi.mean())
        if ring.any():
            out[2] = float(g[ring].mean())
        out[3] = float(np.count_nonzero(valid & bits.astype(bool))) / max(m.area, 1)
        return out

    def _pair(self, a: Mask, b: Mask, k: tuple[bytes, bytes]) -> np.ndarray:
        box = (min(a.box[0], b.box[0]), min(a.box[1], b.box[1]), max(a.box[2], b.box[2]), max(a.box[3], b.box[3]))
        win = _window(self.hw, box, BAND_PX + 1)
        side_a, side_b = _sides(_paste(a, win), _paste(b, win))
        band = side_a | side_b
        out = np.zeros(EDGE_DIM, np.float32)
        self._measured[k] = (0.0, 0.0)
        if not band.any():
            return out  # neighbours within the graph's edge distance that do not touch
        g = self.map[win]
        n_seen, share = self._measure(band, win)
        self._measured[k] = (n_seen / int(band.sum()), share)
        out[0] = float(g[band].mean())
        out[1] = float(np.count_nonzero(g[band] > 0.5)) / band.sum()
        z, valid = self.z[win], self.valid[win]
        za, zb = z[side_a & valid], z[side_b & valid]
        if za.size >= 5 and zb.size >= 5:
            ma, mb = float(np.median(za)), float(np.median(zb))
            out[2] = min(abs(ma - mb) / max(min(ma, mb), 1e-3) / GAP_FULL, 3.0)
        out[3] = min(band.sum() / (2 * BAND_PX) / np.sqrt(max(min(a.area, b.area), 1)), 3.0)
        return out
