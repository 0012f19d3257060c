"""Initial-segmentation simulator: turn ground truth into what real methods predict.

``simulate_initial(gt, profile)`` applies, in this order and each with its own
rate (``PerturbConfig``):

* **missed objects** — a mask is deleted (→ background); small objects more often;
* **under-segmentation** — an object is merged with a touching neighbour
  (adjacency by dilation); merges chain into groups of up to ``max_group``
  objects, and the thin background cracks between merged masks are filled,
  as a real method would predict one blob; with depth, neighbours at a
  similar depth merge more often;
* **boundary bleeding** — a mask grows a few pixels into a touching neighbour;
* **over-segmentation** — an object is cut along a random straight line, or
  along its strongest depth/colour discontinuity (2-means on position, depth
  and colour);
* **border fragments** — a thin band along part of an object's boundary
  becomes its own segment (UCN's typical error);
* **false positives** — blobs on the table/background near objects.

Rates are per object (false positives: the mean number per image). Segments
under ``min_size`` px are dropped; the output is uint16 with ids 1..N.

Profiles (``PROFILES``) mimic the paper's four initial methods; the paper's
sampling-operation ablation (appendix) finds all four mainly under-segment, UCN
also over-segments by clustering object borders as separate objects, and Mask
R-CNN and PointGroup also predict false positives and miss objects:

=============  ===============================================================
``clean``      no change (the ground truth, relabelled)
``uoisnet3d``  mostly under-segmentation, some splits along depth/colour edges
``ucn``        border fragments plus some under-segmentation
``maskrcnn``   under-segmentation, false positives and misses, some bleeding
``pointgroup`` heavy under-segmentation (large merged groups) and misses
=============  ===============================================================

Two more profiles over-segment, for the Merge op (they are not among the paper's four):

=================  ===========================================================
``maskrcnn-over``  a Mask R-CNN that cuts objects in two (straight and edge
                   cuts), some misses, false positives and bleeding
``ucn-over``       a UCN that clusters one object as two or more segments:
                   cuts and border fragments
=================  ===========================================================
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Optional, Union

import cv2
import numpy as np
from scipy import ndimage
from scipy.cluster.vq import kmeans2

from ..types import InputError, relabel_sequential, validate_labels


@dataclass(frozen=True)
class PerturbConfig:
    """Error rates of a simulated initial segmentation (per object unless stated)."""

    miss_rate: float = 0.0
    merge_rate: float = 0.0  # probability an object is merged into a touching neighbour
    max_group: int = 4  # most objects one merged segment may hold
    bleed_rate: float = 0.0
    bleed_px: tuple[int, int] = (2, 6)
    split_rate: float = 0.0  # straight-line cut
    edge_split_rate: float = 0.0  # cut along a depth/colour discontinuity (a line cut without depth/rgb)
    fragment_rate: float = 0.0  # a border band splits off
    fragment_width: tuple[int, int] = (2, 6)  # px
    fragment_extent: tuple[float, float] = (0.25, 0.7)  # fraction of the object's border
    false_positives: float = 0.0  # mean number of false-positive blobs per image (Poisson)
    fp_area: tuple[int, int] = (150, 2500)  # px
    small_bias: float = 0.5  # misses and merges favour small objects: rate × (median area / area) ** small_bias
    adjacency_px: int = 3  # masks closer than this touch
    min_size: int = 30  # px; smaller segments are dropped

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("_rate") and not 0.0 <= float(v) <= 1.0:
                raise InputError(f"profile.{f.name}", f"must lie in [0, 1], got {v}")
        if self.false_positives < 0:
            raise InputError("profile.false_positives", f"must be >= 0, got {self.false_positives}")
        if self.max_group < 2:
            raise InputError("profile.max_group", f"must be >= 2, got {self.max_group}")


PROFILES: dict[str, PerturbConfig] = {
    "clean": PerturbConfig(),
    "uoisnet3d": PerturbConfig(merge_rate=0.22, max_group=3, edge_split_rate=0.04, split_rate=0.02, miss_rate=0.03,
                               bleed_rate=0.1, fragment_rate=0.02, false_positives=0.3),
    "ucn": PerturbConfig(fragment_rate=0.3, merge_rate=0.15, max_group=3, bleed_rate=0.05, miss_rate=0.02,
                         false_positives=0.2),
    "maskrcnn": PerturbConfig(merge_rate=0.22, max_group=3, miss_rate=0.12, false_positives=1.5, bleed_rate=0.2,
                              split_rate=0.03),
    "pointgroup": PerturbConfig(merge_rate=0.5, max_group=6, miss_rate=0.12, bleed_rate=0.1, false_positives=0.5,
                                edge_split_rate=0.02),
    "maskrcnn-over": PerturbConfig(split_rate=0.35, edge_split_rate=0.2, miss_rate=0.05, false_positives=0.5,
                                   bleed_rate=0.1),
    "ucn-over": PerturbConfig(split_rate=0.3, edge_split_rate=0.1, fragment_rate=0.3, bleed_rate=0.05, miss_rate=0.02),
}
UNDER_SEGMENTING = ("uoisnet3d", "ucn", "maskrcnn", "pointgroup")  # the paper's four
OVER_SEGMENTING = ("maskrcnn-over", "ucn-over")


# --------------------------------------------------------------------------- helpers
def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _bbox(mask: np.ndarray, pad: int, shape: tuple[int, int]) -> tuple[slice, slice]:
    ys, xs = np.nonzero(mask)
    return (slice(max(ys.min() - pad, 0), min(ys.max() + pad + 1, shape[0])),
            slice(max(xs.min() - pad, 0), min(xs.max() + pad + 1, shape[1])))


def _areas(labels: np.ndarray) -> dict[int, int]:
    ids, counts = np.unique(labels, return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, counts) if i != 0}


def touching_pairs(labels: np.ndarray, radius: int = 3) -> dict[tuple[int, int], int]:
    """{(a, b) with a < b: contact length in px} for masks within ``radius`` px (dilation-based)."""
    out: dict[tuple[int, int], int] = {}
    k = _disk(radius)
    for a in _areas(labels):
        m = labels == a
        sl = _bbox(m, radius + 1, labels.shape)
        ring = cv2.dilate(m[sl].astype(np.uint8), k).astype(bool) & ~m[sl]
        nb, cnt = np.unique(labels[sl][ring], return_counts=True)
        for b, c in zip(nb.tolist(), cnt.tolist()):
            if b != 0 and b > a:
                out[(a, b)] = out.get((a, b), 0) + c
            elif b != 0 and b < a:
                out[(b, a)] = out.get((b, a), 0) + c
    return out


def _size_factor(area: int, median: float, bias: float) -> float:
    return float(np.clip((median / max(area, 1)) ** bias, 0.25, 4.0)) if bias > 0 else 1.0


def _next_id(labels: np.ndarray) -> int:
    return int(labels.max()) + 1


# --------------------------------------------------------------------------- error types
def delete_objects(labels: np.ndarray, rate: float, rng: np.random.Generator, small_bias: float = 0.0) -> np.ndarray:
    """Missed objects: each mask is removed with probability rate × size factor."""
    out = labels.copy()
    areas = _areas(labels)
    if not areas:
        return out
    med = float(np.median(list(areas.values())))
    for i, a in areas.items():
        if rng.random() < min(1.0, rate * _size_factor(a, med, small_bias)):
            out[out == i] = 0
    return out


def merge_objects(labels: np.ndarray, rate: float, rng: np.random.Generator, max_group: int = 4,
                  radius: int = 3, small_bias: float = 0.0, depth: Optional[np.ndarray] = None) -> np.ndarray:
    """Under-segmentation: objects merge into touching neighbours (groups of ≤ ``max_group``).

    Each object, with probability rate × size factor, joins a touching neighbour
    chosen by contact length (and, with depth, by similar median depth). Background
    cracks inside the merged group's closing are filled.
    """
    pairs = touching_pairs(labels, radius)
    areas = _areas(labels)
    if not pairs or not areas:
        return labels.copy()
    med = float(np.median(list(areas.values())))
    zmed: dict[int, float] = {}
    if depth is not None:
        for i in areas:
            d = depth[(labels == i) & np.isfinite(depth) & (depth > 0)]
            zmed[i] = float(np.median(d)) if d.size else float("nan")
    nbrs: dict[int, list[tuple[int, float]]] = {i: [] for i in areas}
    for (a, b), c in pairs.items():
        w = float(c)
        if zmed and np.isfinite(zmed[a]) and np.isfinite(zmed[b]):
            w *= math.exp(-abs(zmed[a] - zmed[b]) / 0.05)
        nbrs[a].append((b, w))
        nbrs[b].append((a, w))
    parent = {i: i for i in areas}
    size = {i: 1 for i in areas}

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    order = list(areas)
    rng.shuffle(order)
    for i in order:
        if not nbrs[i] or rng.random() >= min(1.0, rate * _size_factor(areas[i], med, small_bias)):
            continue
        cand = [(j, w) for j, w in nbrs[i] if find(j) != find(i) and size[find(i)] + size[find(j)] <= max_group]
        if not cand:
            continue
        w = np.array([c[1] for c in cand]) + 1e-9
        j = cand[int(rng.choice(len(cand), p=w / w.sum()))][0]
        ri, rj = find(i), find(j)
        parent[rj] = ri
        size[ri] += size[rj]
    out = labels.copy()
    groups: dict[int, list[int]] = {}
    for i in areas:
        groups.setdefault(find(i), []).append(i)
    k = _disk(max(radius, 1))
    for root, members in groups.items():
        if len(members) < 2:
            continue
        m = np.isin(labels, members)
        sl = _bbox(m, radius + 1, labels.shape)
        closed = cv2.morphologyEx(m[sl].astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
        fill = (m[sl] | (closed & (out[sl] == 0)))
        out[sl][fill] = root
    return out


def bleed_objects(labels: np.ndarray, rate: float, rng: np.random.Generator, px: tuple[int, int] = (2, 6),
                  radius: int = 3) -> np.ndarray:
    """Boundary bleeding: for touching pairs, one mask grows ``px`` pixels into the other."""
    out = labels.copy()
    areas = _areas(labels)
    for a, b in sorted(touching_pairs(labels, radius)):
        if rng.random() >= rate:
            continue
        if rng.random() < 0.5:
            a, b = b, a
        ma, mb = labels == a, out == b  # grow from the original mask, into what b still holds
        if not mb.any():
            continue
        sl = _bbox(ma | mb, 1, labels.shape)
        k = int(rng.integers(px[0], px[1] + 1))
        dist = ndimage.distance_transform_edt(~ma[sl])
        grow = mb[sl] & (dist <= k)
        if grow.sum() < 0.5 * areas[b]:
            out[sl][grow] = a
    return out


def _line_split(mask: np.ndarray, rng: np.random.Generator, tries: int = 20) -> Optional[np.ndarray]:
    """bool H×W side of a random line through the central 80% of the mask's box (area ratio in (1/8, 8))."""
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max(), xs.min(), xs.max()
    for _ in range(tries):
        py = y0 + (y1 - y0) * rng.uniform(0.1, 0.9)
        px = x0 + (x1 - x0) * rng.uniform(0.1, 0.9)
        ang = rng.uniform(0, 2 * np.pi)
        side = (xs - px) * math.sin(ang) - (ys - py) * math.cos(ang) > 0
        n1 = int(side.sum())
        n2 = len(side) - n1
        if n1 and n2 and 1 / 8 < n1 / n2 < 8:
            out = np.zeros_like(mask)
            out[ys[side], xs[side]] = True
            return out
    return None


def _edge_split(mask: np.ndarray, rng: np.random.Generator, depth: Optional[np.ndarray],
                rgb: Optional[np.ndarray]) -> Optional[np.ndarray]:
    """bool H×W part of ``mask`` found by 2-means on (position, depth, colour); None if it does not split."""
    ys, xs = np.nonzero(mask)
    scale = max(float(np.ptp(ys)), float(np.ptp(xs)), 1.0)
    feats = [np.stack([ys, xs], 1) / scale * 0.5]
    if depth is not None:
        z = depth[ys, xs].astype(np.float64)
        ok = np.isfinite(z) & (z > 0)
        if ok.any():
            z = np.where(ok, z, np.median(z[ok]))
            feats.append(((z - z.mean()) / 0.02)[:, None])  # 2 cm ~ one unit
    if rgb is not None:
        feats.append(rgb[ys, xs].astype(np.float64) / 64.0)
    x = np.concatenate(feats, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "one of the clusters is empty" → no split below
        _, lab = kmeans2(x, 2, minit="++", seed=rng)
    part = np.zeros_like(mask)
    part[ys[lab == 1], xs[lab == 1]] = True
    # keep the largest connected piece of the part; the rest stays with the object
    n, cc = cv2.connectedComponents(part.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    sizes = np.bincount(cc.ravel())[1:]
    part = cc == 1 + int(np.argmax(sizes))
    frac = part.sum() / mask.sum()
    return part if 0.12 < frac < 0.88 else None


def split_objects(labels: np.ndarray, line_rate: float, edge_rate: float, rng: np.random.Generator,
                  depth: Optional[np.ndarray] = None, rgb: Optional[np.ndarray] = None) -> np.ndarray:
    """Over-segmentation: cut objects along a random line or along a depth/colour discontinuity."""
    out = labels.copy()
    for i in sorted(_areas(labels)):
        r = rng.random()
        mode = "line" if r < line_rate else ("edge" if r < line_rate + edge_rate else None)
        if mode is None:
            continue
        m = out == i
        if m.sum() < 40:
            continue
        part = None
        if mode == "edge" and (depth is not None or rgb is not None):
            part = _edge_split(m, rng, depth, rgb)
        if part is None:
            part = _line_split(m, rng)
        if part is not None:
            out[part] = _next_id(out)
    return out


def fragment_borders(labels: np.ndarray, rate: float, rng: np.random.Generator, width: tuple[int, int] = (2, 6),
                     extent: tuple[float, float] = (0.25, 0.7)) -> np.ndarray:
    """Border fragments: a thin band along part of an object's boundary becomes a separate segment."""
    out = labels.copy()
    for i in sorted(_areas(labels)):
        if rng.random() >= rate:
            continue
        m = out == i
        sl = _bbox(m, 1, labels.shape)
        mc = m[sl]
        w = int(rng.integers(width[0], width[1] + 1))
        inner = ndimage.distance_transform_edt(mc)
        band = mc & (inner <= w)
        if band.sum() < 20 or band.sum() > 0.6 * mc.sum():
            continue
        bys, bxs = np.nonzero(band)
        s = int(rng.integers(len(bys)))
        d = np.hypot(bys - bys[s], bxs - bxs[s])
        keep = np.argsort(d, kind="stable")[: max(1, int(len(d) * rng.uniform(*extent)))]
        frag = np.zeros_like(mc)
        frag[bys[keep], bxs[keep]] = True
        out[sl][frag] = _next_id(out)
    return out


def add_false_positives(labels: np.ndarray, mean: float, rng: np.random.Generator, area: tuple[int, int] = (150, 2500),
                        depth: Optional[np.ndarray] = None) -> np.ndarray:
    """False positives: irregular blobs on background pixels 3–40 px from objects (or anywhere if none)."""
    out = labels.copy()
    n = int(rng.poisson(mean)) if mean > 0 else 0
    if n == 0:
        return out
    h, w = labels.shape
    bg = labels == 0
    if depth is not None:
        bg &= np.isfinite(depth) & (depth > 0)
    dist = ndimage.distance_transform_edt(labels == 0) if (labels > 0).any() else np.full(labels.shape, 10.0)
    ring = bg & (dist >= 3) & (dist <= 40)
    cand = np.flatnonzero(ring if ring.any() else bg)
    if cand.size == 0:
        return out
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(n):
        c = int(cand[int(rng.integers(cand.size))])
        cy, cx = divmod(c, w)
        a = math.exp(rng.uniform(math.log(area[0]), math.log(area[1])))
        ratio = rng.uniform(0.4, 1.0)
        ry = math.sqrt(a / math.pi * ratio)
        rx = math.sqrt(a / math.pi / ratio)
        t = rng.uniform(0, np.pi)
        dy, dx = yy - cy, xx - cx
        u = (dx * math.cos(t) + dy * math.sin(t)) / rx
        v = (-dx * math.sin(t) + dy * math.cos(t)) / ry
        wobble = cv2.resize(rng.normal(0, 0.25, (6, 6)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        blob = (u * u + v * v <= 1.0 + wobble) & (out == 0)
        if depth is not None:
            blob &= np.isfinite(depth) & (depth > 0)
        ncc, cc = cv2.connectedComponents(blob.astype(np.uint8), connectivity=8)
        if ncc <= 1:
            continue
        keep = cc == (cc[cy, cx] if cc[cy, cx] else 1 + int(np.argmax(np.bincount(cc.ravel())[1:])))
        out[keep] = _next_id(out)
    return out


def drop_small(labels: np.ndarray, min_size: int) -> np.ndarray:
    """Segments under ``min_size`` px → background."""
    out = labels.copy()
    for i, a in _areas(labels).items():
        if a < min_size:
            out[out == i] = 0
    return out


def random_profile(rng: np.random.Generator) -> PerturbConfig:
    """A profile with random rates of every kind of error (under- and over-segmentation, bleeding,
    border fragments, misses, false positives): SGS-Net's training roots, so that every
    operation is sometimes better and sometimes worse than the graph it changes."""
    u = rng.uniform
    return PerturbConfig(merge_rate=u(0, 0.4), max_group=int(rng.integers(2, 5)), split_rate=u(0, 0.2),
                         edge_split_rate=u(0, 0.2), fragment_rate=u(0, 0.25), bleed_rate=u(0, 0.2),
                         miss_rate=u(0, 0.15), false_positives=u(0, 2.0))


# --------------------------------------------------------------------------- public API
def simulate_initial(gt: np.ndarray, profile: Union[str, PerturbConfig] = "uoisnet3d",
                     rng: Optional[np.random.Generator] = None, seed: Optional[int] = None,
                     depth: Optional[np.ndarray] = None, rgb: Optional[np.ndarray] = None) -> np.ndarray:
    """Ground-truth labels (uint16 H×W, 0 = background) → simulated initial segmentation (uint16, ids 1..N).

    ``profile`` is a name in ``PROFILES`` or a ``PerturbConfig``. ``rng`` wins over ``seed``
    (the same seed gives the same output). ``depth`` (float32 m H×W) and ``rgb`` (uint8 H×W×3)
    guide depth-aware merges, discontinuity splits and keep false positives on valid depth.
    """
    if isinstance(profile, str):
        if profile not in PROFILES:
            raise InputError("profile", f"unknown profile {profile!r}; expected one of {sorted(PROFILES)}")
        cfg = PROFILES[profile]
    elif isinstance(profile, PerturbConfig):
        cfg = profile
    else:
        raise InputError("profile", f"expected a profile name or PerturbConfig, got {type(profile).__name__}")
    gt = np.asarray(gt)
    if gt.ndim != 2:
        raise InputError("labels", f"expected a single-channel H×W label image, got shape {gt.shape}")
    labels = relabel_sequential(validate_labels(gt, gt.shape, "labels"))
    if depth is not None and np.asarray(depth).shape != gt.shape:
        raise InputError("depth", f"expected shape {gt.shape}, got {np.asarray(depth).shape}")
    if rgb is not None and np.asarray(rgb).shape[:2] != gt.shape:
        raise InputError("rgb", f"expected shape {gt.shape}×3, got {np.asarray(rgb).shape}")
    if rng is None:
        rng = np.random.default_rng(seed)
    labels = labels.astype(np.int64)  # room for new ids while editing
    if cfg.miss_rate > 0:
        labels = delete_objects(labels, cfg.miss_rate, rng, cfg.small_bias)
    if cfg.merge_rate > 0:
        labels = merge_objects(labels, cfg.merge_rate, rng, cfg.max_group, cfg.adjacency_px, cfg.small_bias, depth)
    if cfg.bleed_rate > 0:
        labels = bleed_objects(labels, cfg.bleed_rate, rng, cfg.bleed_px, cfg.adjacency_px)
    if cfg.split_rate > 0 or cfg.edge_split_rate > 0:
        labels = split_objects(labels, cfg.split_rate, cfg.edge_split_rate, rng, depth, rgb)
    if cfg.fragment_rate > 0:
        labels = fragment_borders(labels, cfg.fragment_rate, rng, cfg.fragment_width, cfg.fragment_extent)
    if cfg.false_positives > 0:
        labels = add_false_positives(labels, cfg.false_positives, rng, cfg.fp_area, depth)
    labels = drop_small(labels, cfg.min_size)
    return relabel_sequential(labels).astype(np.uint16)
