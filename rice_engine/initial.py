"""A classical initial instance segmenter: table-plane (or wall) foreground + discontinuity-aware components.

RICE refines an initial segmentation; this module makes one from an RGB-D
frame alone (no learned model), so real frames can be refined end to end.
It is deliberately simple and under-segments touching objects that no depth or
surface cue separates; RICE's Split operation is there to fix that.

Algorithm (``segment``), all vectorised (numpy, OpenCV, scipy.ndimage):

1. **Foreground.** The organized cloud's supporting plane is fitted by RANSAC
   and the foreground is what stands ``min_height``–``max_height`` above it
   and over its extent (``geometry.fit_table_plane`` / ``foreground_mask``),
   unless the caller passes ``foreground``. No plane → no objects (all 0).
   In a room seen from afar the best plane can be the floor: when a second plane,
   parallel to it within ``TABLE_PARALLEL_DEG`` = 10°, lies more than
   ``max_height`` above it (higher than any object, so not an object's top) and
   holds at least ``TABLE_MIN_FRACTION`` = 10 % of the valid points, that plane is
   the table.
1b. **Walls** (no caller's foreground). Up to ``WALL_MAX_PLANES`` = 6 more planes are
   fitted one after another (RANSAC on a 2×-subsampled cloud) to the valid points off
   the table and off the planes already found; an inlier (within ``WALL_INLIER`` =
   1.2 cm) must also face the plane's way (normals within 30°), so that a plane
   slicing through objects does not collect the strips it cuts out of them. A plane
   whose inlier pieces (joined across depth holes) hold ``WALL_MIN_FRACTION`` = 1 %
   of the valid points *bounds* the scene when at most ``WALL_BEHIND`` = 20 % of the
   valid points lie more than 3 cm behind it and its largest piece is ≥ 20 cm long
   (a shelf bin's floor, back and side walls, a tote's walls, the floor under a
   table): everything on or behind it goes. Pieces longer than ``WALL_LENGTH`` = 35 cm
   of the other planes are no object's face either (a board seen edge-on, a ceiling,
   a shelf's front frame). A **shelf frame** is one without a table to stand on: no
   plane was found, fewer than 2 % of the points stand on it, or a bounding wall
   stands upright on it (perpendicular within 12°). There the objects are what the
   walls (the table plane among them) leave, and step 7 keeps only its strip and
   border rules (all four borders). Elsewhere only bounding walls parallel or
   perpendicular to the table are removed, and the rest is as before.
2. **Holes.** Every invalid-depth pixel gets the depth and 3-D point of its
   nearest valid pixel (``distance_transform_edt(..., return_indices=True)``).
   Invalid pixels join the region to segment when they form a hole enclosed by
   the foreground (an invalid connected region touching only foreground
   pixels), or when their nearest valid pixel is foreground and they lie
   inside the foreground's morphological closing (disk of radius
   ``HOLE_CLOSE_PX`` = 7 px: a stripe of missing depth across an object, but
   not the sensor's shadow beside its outline). A hole is never a boundary by
   itself: it separates only where the filled depth jumps, i.e. where the valid
   pixels on its two sides differ in depth.
3. **Depth discontinuities.** A pixel is an edge when the depth range
   (max − min) of its 3×3 neighbourhood exceeds ``depth_jump`` × its nearest
   depth (relative: 0.02 is 2 cm at 1 m, ~10× the sensor's noise there, and
   more than neighbouring pixels of a surface at 75° to the ray differ at
   f ≈ 500–1000 px). The 3×3 range rather than a single neighbour difference
   catches edges that the sensor smears over two pixels. Edges are widened by
   one pixel (a band of ~4 px across the step) and are boundaries.
4. **Concave creases.** The cloud is smoothed by a normalized
   ``smooth_px``×``smooth_px`` box filter over measured pixels off the depth
   edges (so no surface is blurred across a step, which would fake a crease
   and leave a gap between the crease and the step through which two objects
   would stay connected); normals are the cross product of its Sobel
   derivatives along rows and columns, oriented towards the camera (usable
   where at least half the box was measured). For every pixel the normals and
   points ``crease_offset`` px before and after it (along rows and along
   columns) are compared: the pixel is a boundary when the angle between the
   two normals exceeds ``normal_angle_deg`` *and* the surface folds concavely
   between them, (p₂ − p₁)·(n₂ − n₁) < 0 (normals converge, as in a valley;
   diverging normals are a convex edge of one object, e.g. the corner of a
   box, and are not cut). Touching objects meet in concave creases. A gentler
   concave fold, more than ``colour_angle_deg`` (10°), is a boundary where the
   colour changes too: the two samples' CIELAB colours (box-smoothed like the
   points) differ by ΔE*76 > ``COLOUR_DELTA_E`` = 20 (one object resting on or
   against another of another colour; print on a flat face has no fold, and a
   bent face of one colour no colour change).
5. **Components.** 4-connected components of the region minus all boundary
   pixels (``cv2.connectedComponentsWithStats``); those of at least
   ``min_size`` px are kept as objects.
6. **Re-assignment.** Boundary pixels, hole pixels and the pixels of small
   components go to the nearest kept component (Euclidean, in the image) of
   the same connected piece of the region, so the boundary bands of steps 3–4
   do not eat into objects and small fragments merge into their neighbour. A
   connected piece of the region with no kept component (an object the cues
   cut into fragments) becomes one object if it has ``min_size`` px; smaller
   ones are dropped.
7. **What is not an object** (table-plane foreground only; a caller's
   foreground is taken as it is). A segment's height is the 95th percentile of
   its points' heights above the table (robust to a few stray points). Dropped:
   segments lower than ``min_peak`` (2 cm: the foreground starts at 1 cm, and a
   bent sheet of paper, a warped board edge or a carpet beyond the table rises
   1–2 cm); slabs, lower than ``SLAB_HEIGHT`` = 5 cm and longer than
   ``SLAB_LENGTH`` = 30 cm over the table (the length of a uniform strip with the
   spread of the segment's footprint along its main axis) — keyboards, mats,
   trays; tabletop objects that low are smaller; strips, narrower than
   ``STRIP_WIDTH`` = 3.5 cm and longer than ``STRIP_LENGTH`` = 20 cm (robust 5–95 %
   extents along the principal axes of the segment's points: a board's edge, a
   cable, a tote's rim); and, with ``border_cut``,
   segments cut by the top or a side border of the image: in a view of a table
   what leaves the image there is the surroundings (monitor, keyboard, cables,
   the table's far edge). The bottom border, next to the camera, is exempt (not
   in a shelf frame, whose camera looks into the bin from in front).

Ids are contiguous, 1..N (``relabel_sequential``); 0 is background.
The pixel parameters (``smooth_px``, ``crease_offset``, ``min_size``) suit
640×480 views of a table from 0.5–1.5 m; scale them with the image for other
resolutions. About 0.3 s per 640×480 frame on one CPU core.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np
from scipy import ndimage

from .geometry import Plane, fit_table_plane, foreground_mask, smoothed_normals, valid_mask
from .viz import overlay  # noqa: F401  (re-exported: initial.overlay; `rice segment --viz` is commands/segment.py)
from .types import Frame, InputError, relabel_sequential

__all__ = ["segment", "overlay"]

TABLE_PARALLEL_DEG = 10.0  # a table above the fitted floor is parallel to it within this angle (step 1)
TABLE_MIN_FRACTION = 0.1  # ... and holds at least this share of the valid points
HOLE_CLOSE_PX = 7  # invalid gaps up to ~2× this wide inside an object's outline join it (step 2)
COLOUR_DELTA_E = 20.0  # CIELAB ΔE*76 between two samples that is a colour change (step 4)
PEAK_QUANTILE = 0.95  # a segment's height above the table is this quantile of its points' (step 7)
SLAB_HEIGHT = 0.05  # m: a segment lower than this ...
SLAB_LENGTH = 0.30  # m: ... and longer than this over the table is a slab (keyboard, mat, tray), not an object
SUPPORT_MIN_FOREGROUND = 0.02  # a support plane has at least this share of the valid points standing on it (step 1b)
WALL_STEP = 2  # planes are searched on every WALL_STEP-th row and column
WALL_MAX_PLANES = 6  # at most this many planes besides the support are tried as walls (step 1b) ...
WALL_SAMPLE = 4000  # ... each fitted to this many random points left by the others ...
WALL_RANSAC = 100  # ... with this many RANSAC hypotheses
WALL_MIN_FRACTION = 0.01  # a wall holds at least this share of the valid points
WALL_INLIER = 0.012  # m: a point this close to a wall's plane is on it ...
WALL_NORMAL_DEG = 30.0  # ... when its surface faces the plane's way within this angle (or has no normal)
WALL_BEHIND = 0.2  # a plane with at most this share of the valid points behind it bounds the scene ...
WALL_MARGIN = 0.03  # m: ... "behind" meaning farther than this on its far side
WALL_LENGTH = 0.35  # m: a plane piece this long is no object's face (boxes are ≤ 30 cm), whatever lies behind it
WALL_SHORT = 0.2  # m: a bounding wall's largest piece is at least this long
WALL_ALIGN_DEG = 12.0  # a bounding wall is parallel or perpendicular to the support within this angle
STRIP_WIDTH = 0.035  # m: a segment narrower than this ...
STRIP_LENGTH = 0.20  # m: ... and longer than this is a board's edge, a cable or a wall's rim, not an object


# --------------------------------------------------------------------------- region and holes
def _foreground(frame: Frame, xyz: np.ndarray, valid: np.ndarray, foreground: Optional[np.ndarray],
                min_height: float, max_height: float, seed: int) -> tuple[np.ndarray, Optional[Plane]]:
    """(bool H×W: the caller's foreground, or the objects above the fitted table plane; that plane)."""
    if foreground is not None:
        fg = np.asarray(foreground)
        if fg.ndim == 3 and fg.shape[2] == 1:
            fg = fg[..., 0]
        if fg.shape != valid.shape:
            raise InputError("foreground", f"expected a mask of shape {valid.shape} to match rgb, got {fg.shape}")
        return fg.astype(bool), None
    plane = _table_plane(xyz, valid, max_height, seed)
    if plane is None:
        return np.zeros(valid.shape, dtype=bool), None
    return foreground_mask(xyz, plane, min_height=min_height, max_height=max_height, valid=valid), plane


def _table_plane(xyz: np.ndarray, valid: np.ndarray, max_height: float, seed: int) -> Optional[Plane]:
    """The supporting plane: the dominant plane, or a parallel plane above it that is a table on that floor.

    ``fit_table_plane`` returns the plane with the most (row-weighted) points; in a room
    seen from a distance that can be the floor below the table. When a plane parallel to
    it (within ``TABLE_PARALLEL_DEG``) lies more than ``max_height`` above it — higher
    than any object the foreground admits, so it cannot be the top of an object — and
    holds at least ``TABLE_MIN_FRACTION`` of the valid points, that higher plane is the table.
    """
    plane = fit_table_plane(xyz, valid, seed=seed)
    if plane is None:
        return None
    with np.errstate(invalid="ignore"):
        high = valid & (plane.signed_distance(xyz) > max_height)
    n_valid = int(valid.sum())
    if high.sum() < TABLE_MIN_FRACTION * n_valid:
        return plane
    upper = fit_table_plane(xyz, high, seed=seed)
    if upper is None or float(upper.inlier_fraction) * high.sum() < TABLE_MIN_FRACTION * n_valid:
        return plane
    if float(np.dot(upper.normal, plane.normal)) < np.cos(np.deg2rad(TABLE_PARALLEL_DEG)):
        return plane
    return upper


@dataclass
class _Wall:
    """A dominant plane of the scene (step 1b): ``on`` its large inlier pieces, ``long`` those of them
    longer than ``WALL_LENGTH`` (bool H×W); ``behind`` the share of the valid points more than ``WALL_MARGIN``
    behind it; ``length`` its largest piece's length (m); ``cos`` |cos| of its angle to the support."""

    plane: Plane
    on: np.ndarray
    long: np.ndarray
    behind: float
    length: float
    cos: float

    @property
    def bounding(self) -> bool:
        return self.behind <= WALL_BEHIND and self.length >= WALL_SHORT

    @property
    def aligned(self) -> bool:  # parallel or perpendicular to the support
        return self.cos > np.cos(np.deg2rad(WALL_ALIGN_DEG)) or self.cos < np.sin(np.deg2rad(WALL_ALIGN_DEG))

    @property
    def upright(self) -> bool:  # perpendicular to the support: a bin's back or side wall
        return self.cos < np.sin(np.deg2rad(WALL_ALIGN_DEG))


def _piece_length(pts: np.ndarray) -> float:
    """Length √(12 λ_max) (m) of a uniform strip with the spread of the N×3 points along their main axis."""
    q = pts.astype(np.float64) - pts.mean(axis=0, dtype=np.float64)
    return float(np.sqrt(12.0 * max(np.linalg.eigvalsh(q.T @ q / max(len(q), 1))[-1], 0.0)))


def _wall(xyz: np.ndarray, valid: np.ndarray, rest: np.ndarray, plane: Plane, support: Optional[Plane],
          n_valid: int, normals: tuple[list, np.ndarray]) -> tuple[Optional[_Wall], np.ndarray]:
    """(the plane as a wall candidate, or None when its pieces are small; its inliers among ``rest``).

    ``normals``: the cloud's unit normals (three float32 h×w planes) and where they are defined (bool h×w);
    an inlier's surface faces the way the plane does (within ``WALL_NORMAL_DEG``) where its normal is defined,
    so that a plane slicing through objects does not make pieces of the strips it cuts out of them."""
    d = np.nan_to_num(plane.signed_distance(xyz), nan=np.inf)
    nrm, ok = normals
    n_pl = np.asarray(plane.normal, np.float32)
    facing = np.abs(nrm[0] * n_pl[0] + nrm[1] * n_pl[1] + nrm[2] * n_pl[2]) > np.float32(np.cos(np.deg2rad(WALL_NORMAL_DEG)))
    inl = rest & (np.abs(d) < WALL_INLIER) & (facing | ~ok)
    # pieces: connected across the holes of sparse depth (a closing that only adds invalid pixels)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    joined = (cv2.morphologyEx(inl.astype(np.uint8), cv2.MORPH_CLOSE, k) > 0) & (inl | ~valid)
    n, comp, stats, _ = cv2.connectedComponentsWithStats(joined.astype(np.uint8), connectivity=8)
    comp = np.where(inl, comp, 0)
    stats[:, cv2.CC_STAT_AREA] = np.bincount(comp.ravel(), minlength=n)
    area = stats[:, cv2.CC_STAT_AREA].copy()
    area[0] = 0
    if n <= 1 or area.max() < WALL_MIN_FRACTION * n_valid:
        return None, inl
    big = np.flatnonzero((area >= 200 // WALL_STEP ** 2) & (area >= 0.1 * area.max()))
    on = np.isin(comp, big)
    long = np.zeros_like(on)
    length = 0.0
    for c in big:
        m = comp == c
        ln = _piece_length(xyz[m])
        length = ln if c == int(np.argmax(area)) else length
        if ln >= WALL_LENGTH:
            long |= m
    behind = float((valid & (d < -WALL_MARGIN)).sum()) / n_valid
    cos = abs(float(np.dot(plane.normal, support.normal))) if support is not None else 1.0
    return _Wall(plane, on, long, behind, length, cos), inl


def _walls(xyz: np.ndarray, valid: np.ndarray, support: Optional[Plane], seed: int,
           normals: tuple[list, np.ndarray]) -> list[_Wall]:
    """The scene's dominant planes besides ``support`` (step 1b), fitted one after another by RANSAC
    (``_ransac_plane``) to the valid points off the support and off the planes already found; those
    whose inlier pieces (≥ 200 px) hold less than ``WALL_MIN_FRACTION`` of the valid points are skipped."""
    n_valid = int(valid.sum())
    out: list[_Wall] = []
    if n_valid < 500:
        return out
    rest = valid.copy()
    if support is not None:
        with np.errstate(invalid="ignore"):
            rest &= ~(np.abs(support.signed_distance(xyz)) < WALL_INLIER)
    flat = xyz.reshape(-1, 3)
    rng = np.random.default_rng(seed + 1)
    for _ in range(WALL_MAX_PLANES):
        idx = np.flatnonzero(rest)
        if len(idx) < max(WALL_MIN_FRACTION * n_valid, 50):
            break
        plane = _ransac_plane(flat[idx[rng.integers(0, len(idx), WALL_SAMPLE)]], rng)
        if plane is None:
            break
        wall, inl = _wall(xyz, valid, rest, plane, support, n_valid, normals)
        rest &= ~inl
        if wall is not None:
            out.append(wall)
    return out


def _ransac_plane(pts: np.ndarray, rng: np.random.Generator) -> Optional[Plane]:
    """The plane with the most of the N×3 float32 points ``pts`` within ``WALL_INLIER`` (RANSAC, ``WALL_RANSAC``
    hypotheses from random triples, refined twice by total least squares), normal towards the camera."""
    tri = rng.integers(0, len(pts), size=(WALL_RANSAC, 3))
    p0 = pts[tri[:, 0]].astype(np.float64)
    n = np.cross(pts[tri[:, 1]] - p0, pts[tri[:, 2]] - p0)
    norm = np.linalg.norm(n, axis=1)
    good = norm > 1e-9
    if not good.any():
        return None
    n = n[good] / norm[good, None]
    off = -np.einsum("ij,ij->i", n, p0[good])
    x, y, z = (np.ascontiguousarray(pts[:, i]) for i in range(3))  # elementwise, not BLAS: cheap and thread-free
    n32, off32 = n.astype(np.float32), off.astype(np.float32)
    d = n32[:, :1] * x + n32[:, 1:2] * y + n32[:, 2:] * z + off32[:, None]
    cnt = (np.abs(d) < WALL_INLIER).sum(axis=1)
    nb, ob = n[int(np.argmax(cnt))], float(off[int(np.argmax(cnt))])
    inl = np.zeros(len(pts), bool)
    for _ in range(2):
        inl = np.abs(np.float32(nb[0]) * x + np.float32(nb[1]) * y + np.float32(nb[2]) * z + np.float32(ob)) < WALL_INLIER
        if inl.sum() < 3:
            return None
        c = pts[inl].mean(axis=0, dtype=np.float64)
        q = pts[inl].astype(np.float64) - c
        nb = np.linalg.svd(q.T @ q)[2][-1]
        ob = float(-nb @ c)
    if ob < 0:
        nb, ob = -nb, -ob
    return Plane(normal=nb, offset=ob, inlier_fraction=float(inl.mean()))


def _wall_mask(xyz: np.ndarray, valid: np.ndarray, walls: list[_Wall], table: bool) -> np.ndarray:
    """bool H×W: on or behind the bounding walls (on a ``table``, only those parallel or perpendicular to it),
    and, without a table, on the long pieces of the other walls. The walls' masks may be subsampled
    (``WALL_STEP``); a long piece is taken at full resolution as its plane's inliers next to the subsampled piece."""
    h, w = valid.shape
    out = np.zeros((h, w), dtype=bool)
    for wall in walls:
        bounding = wall.bounding and (wall.aligned or not table)
        if not bounding and (table or not wall.long.any()):
            continue
        d = np.nan_to_num(wall.plane.signed_distance(xyz), nan=np.inf)
        if bounding:
            out |= valid & (d < WALL_INLIER)
            continue
        near = cv2.resize(wall.long.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
        near = cv2.dilate(near, np.ones((2 * WALL_STEP + 1,) * 2, np.uint8)) > 0
        out |= near & valid & (np.abs(d) < WALL_INLIER)
    return out


def _inner_holes(core: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """bool H×W: invalid-depth regions whose every 4-neighbour outside them is in ``core``.

    ``core``: bool H×W foreground with valid depth; ``valid``: bool H×W valid depth.
    A hole touching the image border or a valid non-foreground pixel is not inner.
    """
    invalid = ~valid
    n, comp = cv2.connectedComponents(invalid.astype(np.uint8), connectivity=4)
    if n <= 1:
        return np.zeros_like(valid)
    outside = valid & ~core
    # invalid pixels next to a valid background pixel disqualify their hole
    near_out = cv2.dilate(outside.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))) > 0
    bad = np.zeros(n, dtype=bool)
    bad[np.unique(comp[invalid & near_out])] = True
    border = np.concatenate([comp[0], comp[-1], comp[:, 0], comp[:, -1]])
    bad[border] = True
    near_core = cv2.dilate(core.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))) > 0
    touches = np.zeros(n, dtype=bool)
    touches[np.unique(comp[invalid & near_core])] = True
    good = touches & ~bad
    good[0] = False
    return good[comp] & invalid


# --------------------------------------------------------------------------- cues
def _fill_nearest(xyz: np.ndarray, valid: np.ndarray, core: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(float32 h×w×3 ``xyz`` with each invalid pixel given its nearest valid pixel's point,
    bool h×w: that nearest valid pixel is in ``core``)."""
    if valid.all():
        return np.ascontiguousarray(xyz), core.copy()
    _, (ri, ci) = ndimage.distance_transform_edt(~valid, return_distances=True, return_indices=True)
    return np.ascontiguousarray(xyz[ri, ci]), core[ri, ci]


def _closing(mask: np.ndarray) -> np.ndarray:
    """bool h×w: morphological closing of ``mask`` with a disk of radius ``HOLE_CLOSE_PX``."""
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * HOLE_CLOSE_PX + 1,) * 2)
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, k) > 0


def _depth_edges(z: np.ndarray, depth_jump: float) -> np.ndarray:
    """bool h×w: pixels whose 3×3 depth range exceeds ``depth_jump`` × the nearest depth (z > 0 float32)."""
    k = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(z, k, borderType=cv2.BORDER_REPLICATE)
    zmin = cv2.erode(z, k, borderType=cv2.BORDER_REPLICATE)
    return (zmax - zmin) > np.float32(depth_jump) * zmin


def _lab(rgb: np.ndarray, smooth_px: int) -> list:
    """The three float32 h×w CIELAB planes (L 0–100) of uint8 h×w×3 RGB, box-smoothed like the points."""
    img = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.float32) * np.float32(1 / 255), cv2.COLOR_RGB2Lab)
    k = max(int(smooth_px), 1)
    return [cv2.blur(np.ascontiguousarray(img[..., c]), (k, k), borderType=cv2.BORDER_REPLICATE) for c in range(3)]


def _crease_edges(pts: list, n: list, ok: np.ndarray, offset: int, angle_deg: float,
                  lab: Optional[list] = None, colour_angle_deg: float = 0.0) -> np.ndarray:
    """bool h×w: pixels between two samples ``offset`` px before and after them (along rows, then
    columns) whose normals differ by more than ``angle_deg`` and fold concavely, (p₂−p₁)·(n₂−n₁) < 0;
    with ``lab`` (the three float32 h×w CIELAB planes) also where they fold concavely by more
    than ``colour_angle_deg`` and differ in colour by more than ``COLOUR_DELTA_E``.

    ``pts``, ``n``: the three float32 h×w planes of the points and unit normals.
    """
    h, w = ok.shape
    out = np.zeros((h, w), dtype=bool)
    r = max(int(offset), 1)
    cos_t = np.float32(np.cos(np.deg2rad(angle_deg)))
    cos_c = np.float32(np.cos(np.deg2rad(colour_angle_deg)))
    de2_t = np.float32(COLOUR_DELTA_E * COLOUR_DELTA_E)
    for axis in (0, 1):
        if (h, w)[axis] <= 2 * r:
            continue
        before, after = slice(None, -2 * r), slice(2 * r, None)
        sa = (before, slice(None)) if axis == 0 else (slice(None), before)
        sb = (after, slice(None)) if axis == 0 else (slice(None), after)
        cos = n[0][sa] * n[0][sb] + n[1][sa] * n[1][sb] + n[2][sa] * n[2][sb]
        fold = sum((pts[c][sb] - pts[c][sa]) * (n[c][sb] - n[c][sa]) for c in range(3))
        conc = ok[sa] & ok[sb] & (fold < 0)
        cut = conc & (cos < cos_t)
        if lab is not None and colour_angle_deg > 0:
            de2 = sum((lab[c][sb] - lab[c][sa]) ** 2 for c in range(3))
            cut |= conc & (cos < cos_c) & (de2 > de2_t)
        mid = (slice(r, h - r), slice(None)) if axis == 0 else (slice(None), slice(r, w - r))
        out[mid] |= cut
    return out


# --------------------------------------------------------------------------- object rules
def _label_quantile(lab: np.ndarray, val: np.ndarray, n: int, q: float) -> np.ndarray:
    """float64 n: the ``q`` quantile (lower) of ``val`` over the entries of each label 0..n-1 of
    ``lab`` (int64, same length); NaN for a label without entries."""
    order = np.lexsort((val, lab))
    cnt = np.bincount(lab, minlength=n)
    start = np.cumsum(cnt) - cnt
    out = np.full(n, np.nan)
    has = cnt > 0
    out[has] = val[order][start[has] + np.floor(q * (cnt[has] - 1)).astype(np.int64)]
    return out


def _plane_axes(normal: np.ndarray) -> np.ndarray:
    """float64 3×2: two orthonormal directions in the plane with unit ``normal``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(normal, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(normal, e1)], axis=1)


def _label_length(lab: np.ndarray, uv: np.ndarray, n: int) -> np.ndarray:
    """float64 n: per label, the length of a uniform strip with the spread of its 2-D points ``uv``
    (N×2) along their principal axis, √(12 λ_max) of their covariance (robust to stray points)."""
    cnt = np.maximum(np.bincount(lab, minlength=n), 1)
    d = [uv[:, i] - (np.bincount(lab, uv[:, i], minlength=n) / cnt)[lab] for i in range(2)]
    suu, svv, suv = (np.bincount(lab, x * y, minlength=n) / cnt for x, y in ((d[0], d[0]), (d[1], d[1]), (d[0], d[1])))
    lmax = 0.5 * (suu + svv) + np.sqrt(0.25 * (suu - svv) ** 2 + suv ** 2)
    return np.sqrt(12.0 * lmax)


def _label_extents(lab: np.ndarray, pts: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(width, length) float64 n per label of its 3-D points ``pts`` (N×3): the 5–95 % ranges of the points
    along their second and first principal axes, ÷ 0.9 (robust to flying pixels at depth edges)."""
    width, length = np.zeros(n), np.zeros(n)
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(n + 1))
    for k in range(1, n):
        p = pts[order[bounds[k]:bounds[k + 1]]]
        if len(p) < 3:
            continue
        q = p - p.mean(axis=0)
        _, vec = np.linalg.eigh(q.T @ q)
        proj = q @ vec[:, 1:]  # second and first principal axes
        lo, hi = np.percentile(proj, [5, 95], axis=0)
        width[k], length[k] = (hi - lo) / 0.9
    return width, length


def _drop_non_objects(labels: np.ndarray, xyz: np.ndarray, valid: np.ndarray, plane: Optional[Plane],
                      image_edges: tuple[bool, ...], min_peak: float, border_cut: bool) -> np.ndarray:
    """int32 h×w ``labels`` with the segments that step 7 rejects set to 0.

    ``xyz`` (float32 h×w×3), ``valid`` (bool h×w): the window's cloud; ``image_edges``: whether
    the window's top, left, right (and, if given, bottom) edges are the image's; ``plane`` None
    (a shelf frame): no height rules, only strips and borders.
    """
    n = int(labels.max()) + 1
    if n <= 1:
        return labels
    m = (labels > 0) & valid
    lab = labels[m].astype(np.int64)
    pts = xyz[m].astype(np.float64)
    bad = np.bincount(lab, minlength=n) == 0  # no valid point
    if plane is not None:
        normal = np.asarray(plane.normal, np.float64)
        peak = _label_quantile(lab, pts @ normal + plane.offset, n, PEAK_QUANTILE)
        with np.errstate(invalid="ignore"):
            bad |= ~(peak >= min_peak)  # too low
            low = peak < SLAB_HEIGHT
        if low.any():
            length = _label_length(lab, pts @ _plane_axes(normal), n)
            bad |= low & (length > SLAB_LENGTH)
    width, length = _label_extents(lab, pts, n)
    bad |= (width < STRIP_WIDTH) & (length > STRIP_LENGTH)
    if border_cut:
        for edge, line in zip(image_edges, (labels[0], labels[:, 0], labels[:, -1], labels[-1])):
            if edge:
                bad[line] = True
    bad[0] = False
    return np.where(bad[labels], 0, labels) if bad.any() else labels


# --------------------------------------------------------------------------- components
def _components(region: np.ndarray, boundary: np.ndarray, min_size: int) -> np.ndarray:
    """int32 h×w object ids (0 none) of ``region`` cut at ``boundary`` (bool h×w), re-assigned as in step 6."""
    seeds = region & ~boundary
    n, comp, stats, _ = cv2.connectedComponentsWithStats(seeds.astype(np.uint8), connectivity=4)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_size
    keep[0] = False
    lut = np.zeros(n, dtype=np.int32)
    lut[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    labels = lut[comp]
    nb, blob, bstats, _ = cv2.connectedComponentsWithStats(region.astype(np.uint8), connectivity=8)
    kept = labels > 0
    if kept.any():
        rest = region & ~kept
        if rest.any():
            _, (ri, ci) = ndimage.distance_transform_edt(~kept, return_distances=True, return_indices=True)
            near = labels[ri, ci]
            same_piece = blob == blob[ri, ci]
            take = rest & same_piece
            labels[take] = near[take]
    # Pieces of the region without any kept component become one object each if large enough.
    has = np.zeros(nb, dtype=bool)
    has[np.unique(blob[kept])] = True
    orphan = (~has) & (bstats[:, cv2.CC_STAT_AREA] >= min_size)
    orphan[0] = False
    if orphan.any():
        ids = np.zeros(nb, dtype=np.int32)
        ids[orphan] = labels.max() + np.arange(1, int(orphan.sum()) + 1, dtype=np.int32)
        add = orphan[blob]
        labels[add] = ids[blob[add]]
    return labels


def segment(frame: Frame, *, foreground: Optional[np.ndarray] = None, min_size: int = 250,
            depth_jump: float = 0.02, normal_angle_deg: float = 30.0, smooth_px: int = 5,
            crease_offset: int = 3, min_height: float = 0.01, max_height: float = 0.5,
            min_peak: float = 0.02, colour_angle_deg: float = 10.0, border_cut: bool = True,
            seed: int = 0) -> np.ndarray:
    """uint16 H×W initial instance labels of ``frame`` (ids 1..N, 0 background); see the module docstring.

    ``foreground``: optional bool H×W mask of what may be an object (default: above
    the fitted table plane, ``min_height``–``max_height`` metres). ``depth_jump`` is
    relative to depth; ``normal_angle_deg`` the smallest concave crease that is cut;
    ``min_size`` the smallest object in pixels; ``smooth_px`` and ``crease_offset``
    the normal smoothing box and the crease sampling distance in pixels;
    ``colour_angle_deg`` the smallest concave fold cut where the colour changes too (0: off);
    ``min_peak`` the height in metres an object must reach above the table;
    ``border_cut`` drops segments cut by the top or a side image border (step 7);
    ``seed`` the plane fits' RANSAC seed. Without ``foreground``, walls (a shelf bin's, a
    tote's) are background and a frame without a table is segmented between them (step 1b).
    """
    if min_size < 1:
        raise InputError("min_size", f"must be at least 1, got {min_size}")
    if not (np.isfinite(depth_jump) and depth_jump > 0):
        raise InputError("depth_jump", f"must be a positive fraction of depth, got {depth_jump}")
    if not (np.isfinite(normal_angle_deg) and 0 < normal_angle_deg < 180):
        raise InputError("normal_angle_deg", f"must be in (0, 180), got {normal_angle_deg}")
    if not (np.isfinite(colour_angle_deg) and 0 <= colour_angle_deg < 180):
        raise InputError("colour_angle_deg", f"must be in [0, 180), got {colour_angle_deg}")
    if not np.isfinite(min_peak):
        raise InputError("min_peak", f"must be a height in metres, got {min_peak}")
    xyz = np.asarray(frame.point_cloud(), dtype=np.float32)
    valid = valid_mask(xyz)
    h, w = valid.shape
    out = np.zeros((h, w), dtype=np.uint16)
    fg, plane = _foreground(frame, xyz, valid, foreground, min_height, max_height, seed)
    shelf = False
    if foreground is None:  # step 1b: no object is on or behind a wall (a shelf bin's, a tote's)
        xyz_s = np.ascontiguousarray(xyz[::WALL_STEP, ::WALL_STEP])  # planes are found on a subsampled cloud
        valid_s = valid[::WALL_STEP, ::WALL_STEP]
        _, nrm, ok = smoothed_normals(xyz_s, valid_s, 3)
        walls = _walls(xyz_s, valid_s, plane, seed, (nrm, ok))
        n_valid = int(valid_s.sum())
        shelf = bool(walls) and (plane is None or fg[::WALL_STEP, ::WALL_STEP].sum() < SUPPORT_MIN_FOREGROUND * n_valid
                                 or any(w.bounding and w.upright for w in walls))
        if shelf:  # no table to stand on: the objects are what the walls (the support among them) leave
            if plane is not None:
                sup, _ = _wall(xyz_s, valid_s, valid_s, plane, None, n_valid, (nrm, ok))
                walls = ([sup] if sup is not None else []) + walls
            plane, fg = None, valid & ~_wall_mask(xyz, valid, walls, table=False)
        else:
            fg &= ~_wall_mask(xyz, valid, walls, table=True)
    core = fg & valid
    if not core.any():
        return out

    # Work on the bounding box of the foreground, with a margin for the filters.
    rows, cols = np.nonzero(core)
    m = int(crease_offset) + int(smooth_px) + HOLE_CLOSE_PX + 3
    r0, r1 = max(rows.min() - m, 0), min(rows.max() + m + 1, h)
    c0, c1 = max(cols.min() - m, 0), min(cols.max() + m + 1, w)
    win = (slice(r0, r1), slice(c0, c1))
    xyz_c, valid_c, core_c, fg_c = xyz[win], valid[win], core[win], fg[win]
    if not valid_c.any():
        return out
    xyz_f, from_core = _fill_nearest(xyz_c, valid_c, core_c)
    region = core_c | (~valid_c & (_inner_holes(core_c, valid_c) | fg_c | (from_core & _closing(core_c))))

    # Depth edges, widened by a pixel so that no normal below is computed across one.
    edges = cv2.dilate(_depth_edges(np.ascontiguousarray(xyz_f[..., 2]), depth_jump).astype(np.uint8),
                       np.ones((3, 3), np.uint8)) > 0
    pts, nrm, ok = smoothed_normals(xyz_c, valid_c & ~edges, smooth_px)
    lab = _lab(frame.rgb[win], smooth_px) if colour_angle_deg > 0 else None
    boundary = edges | _crease_edges(pts, nrm, ok, crease_offset, normal_angle_deg, lab, colour_angle_deg)

    labels = _components(region, boundary, int(min_size))
    if plane is not None:  # step 7; a caller's foreground is taken as it is
        labels = _drop_non_objects(labels, xyz_c, valid_c, plane, (r0 == 0, c0 == 0, c1 == w), min_peak, border_cut)
    elif shelf:  # step 7 without a table: strips, and segments cut by any border of the image
        labels = _drop_non_objects(labels, xyz_c, valid_c, None, (r0 == 0, c0 == 0, c1 == w, r1 == h), min_peak,
                                   border_cut)
    out[win] = labels.astype(np.uint16)
    return relabel_sequential(out)
