"""Scene geometry: depth → organized point cloud, the supporting table plane, foreground.

Camera frame as everywhere in the project: x right, y down, z forward, metres.
All functions are vectorised numpy (OpenCV for hulls, connected components and the
box and Sobel filters of the surface normals).

The foreground mask is what the Add operation of RICE (paper §3.3) uses as F
when a client sends none: points that stand above the table plane and lie
over the table's extent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from .types import InputError, Intrinsics, depth_to_xyz  # depth_to_xyz lives with Intrinsics (types.py)

__all__ = [
    "Plane",
    "depth_to_xyz",
    "valid_mask",
    "fit_table_plane",
    "foreground_mask",
    "intrinsics_from_xyz",
    "smoothed_normals",
]


def valid_mask(xyz: np.ndarray) -> np.ndarray:
    """bool H×W: points that are finite with z > 0."""
    xyz = np.asarray(xyz)
    with np.errstate(invalid="ignore", over="ignore"):
        # NaN and ±inf survive the sum (inf − inf is NaN), so one isfinite on H×W instead of H×W×3
        # (8× faster on a 640×480 cloud; |x|+|y|+|z| would overflow only beyond 1e38 m)
        s = xyz[..., 0] + xyz[..., 1] + xyz[..., 2]
        return np.isfinite(s) & (xyz[..., 2] > 0)


def intrinsics_from_xyz(xyz: np.ndarray, min_points: int = 100) -> Optional[Intrinsics]:
    """Least-squares pinhole intrinsics of an organized H×W×3 cloud; None if too few points.

    For every valid pixel u = fx·X/Z + cx and v = fy·Y/Z + cy, so each axis is
    a line fit. Lets point-cloud-only frames (PCD files) get intrinsics.
    """
    ok = valid_mask(xyz)
    if int(ok.sum()) < min_points:
        return None
    rows, cols = np.nonzero(ok)
    p = xyz[ok].astype(np.float64)
    a = p[:, 0] / p[:, 2]
    b = p[:, 1] / p[:, 2]
    if np.ptp(a) < 1e-6 or np.ptp(b) < 1e-6:
        return None
    fx, cx = np.polyfit(a, cols.astype(np.float64), 1)
    fy, cy = np.polyfit(b, rows.astype(np.float64), 1)
    if fx <= 0 or fy <= 0:
        return None
    return Intrinsics(float(fx), float(fy), float(cx), float(cy))


def _usable(xyz: np.ndarray, valid: Optional[np.ndarray]) -> np.ndarray:
    """bool H×W: valid points of an H×W×3 cloud, restricted to ``valid`` when given."""
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise InputError("xyz", f"expected an H×W×3 point cloud, got shape {xyz.shape}")
    ok = valid_mask(xyz)
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != ok.shape:
            raise InputError("valid", f"expected a mask of shape {ok.shape}, got {valid.shape}")
        ok &= valid.astype(bool)
    return ok


# --------------------------------------------------------------------------- surface normals
def smoothed_normals(xyz: np.ndarray, weight: np.ndarray, smooth_px: int, *,
                     sobel_border: int = cv2.BORDER_REPLICATE) -> tuple[list, list, np.ndarray]:
    """(points [X, Y, Z], unit normals [nx, ny, nz] towards the camera, bool ok), each plane float32 h×w.

    ``xyz``: h×w×3 organized cloud (metres). The points are a normalized ``smooth_px``×``smooth_px``
    box average (border replicated) over the pixels where ``weight`` (bool h×w) holds, so invalid
    depth (whatever it holds there, NaN included) and other excluded pixels do not blur into
    surfaces. Normals: the cross product of the 3×3 Sobel derivatives of the smoothed points along
    columns and rows (``sobel_border``: OpenCV's border mode of the Sobel filters), unit length and
    oriented towards the camera (n·p < 0). ``ok``: where ``weight`` holds, the normal is defined
    (non-zero cross product) and at least half the box was weighted. ``initial`` uses the replicated
    Sobel border, ``boundary_evidence`` OpenCV's default (reflected), each as before they shared this.
    """
    xyz = np.asarray(xyz, dtype=np.float32)
    k = max(int(smooth_px), 1)
    wt = weight.astype(np.float32)
    support = cv2.blur(wt, (k, k), borderType=cv2.BORDER_REPLICATE)
    inv = 1.0 / np.maximum(support, np.float32(1e-6))
    pts = [cv2.blur(np.where(weight, xyz[..., c], np.float32(0)), (k, k), borderType=cv2.BORDER_REPLICATE) * inv
           for c in range(3)]
    du = [cv2.Sobel(p, cv2.CV_32F, 1, 0, ksize=3, borderType=sobel_border) for p in pts]
    dv = [cv2.Sobel(p, cv2.CV_32F, 0, 1, ksize=3, borderType=sobel_border) for p in pts]
    n = [du[1] * dv[2] - du[2] * dv[1], du[2] * dv[0] - du[0] * dv[2], du[0] * dv[1] - du[1] * dv[0]]
    norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    ok = weight & (norm > 1e-12) & (support >= 0.5)
    sign = np.where(n[0] * pts[0] + n[1] * pts[1] + n[2] * pts[2] > 0, -1.0, 1.0).astype(np.float32)
    length = np.maximum(norm, np.float32(1e-12))
    return pts, [c * sign / length for c in n], ok


# --------------------------------------------------------------------------- plane
@dataclass(frozen=True)
class Plane:
    """The plane n·p + offset = 0, ``normal`` a unit 3-vector pointing to the camera.

    ``offset`` > 0 is the camera's distance to the plane; ``signed_distance``
    is positive on the camera's side ("above the table").
    ``inlier_fraction`` is the share of valid points within the fit threshold.
    """

    normal: np.ndarray
    offset: float
    inlier_fraction: float

    def signed_distance(self, xyz: np.ndarray) -> np.ndarray:
        """float32 (…) signed distance in metres of every point of a (…)×3 array; NaN where invalid."""
        xyz = np.asarray(xyz, dtype=np.float32)
        n = np.asarray(self.normal, dtype=np.float32)
        d = xyz @ n + np.float32(self.offset)
        return np.where(valid_mask(xyz), d, np.float32(np.nan)).astype(np.float32, copy=False)


def _orient(normal: np.ndarray, offset: float) -> tuple[np.ndarray, float]:
    """Flip (n, offset) so the camera (the origin) lies on the positive side."""
    if offset < 0:
        return -normal, -offset
    return normal, offset


def _plane_inliers(points: np.ndarray, normal: np.ndarray, offset: float, threshold: float) -> np.ndarray:
    """bool N: points within ``threshold`` of the plane (in the points' precision)."""
    d = points @ normal.astype(points.dtype) + points.dtype.type(offset)
    return np.abs(d, out=d) < threshold


def _lsq_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Total-least-squares plane of N×3 points: unit normal (towards camera), offset.
    Float32 points are centred in float64 (a table a metre away, millimetre residuals)."""
    c = points.mean(axis=0, dtype=np.float64)
    q = points.astype(np.float64) - c
    _, _, vt = np.linalg.svd(q.T @ q)
    n = vt[-1]
    return _orient(n, float(-n @ c))


def fit_table_plane(xyz: np.ndarray, valid: Optional[np.ndarray] = None, *, iterations: int = 200,
                    inlier_threshold: float = 0.01, seed: int = 0, max_points: int = 20000,
                    min_inlier_fraction: float = 0.1, min_points: int = 500,
                    refine_steps: int = 3) -> Optional[Plane]:
    """RANSAC for the supporting table plane of an organized H×W×3 cloud; None if not found.

    All ``iterations`` hypotheses (three random valid points each, seeded) are
    scored at once on at most ``max_points`` subsampled points. The score is
    the inlier count weighted by where the inliers lie in the image,
    ``count × (0.5 + mean row / H)``: a tabletop camera looks down at the
    table, so the support fills the lower part of the image while walls and
    background clutter fill the upper part; a wall must have about 1.6× the
    inliers of a table to win, which does not happen in tabletop views but
    still lets a top-down view (table everywhere) pick the table. The best
    hypothesis is refined by total least squares on its inliers
    (``refine_steps`` times: on the subsample, the last time on all valid
    points). A plane holding fewer than
    ``min_inlier_fraction`` of the valid points is rejected (None).
    """
    xyz = np.asarray(xyz, dtype=np.float32)
    ok = _usable(xyz, valid)
    idx = np.flatnonzero(ok)  # flat pixel indices of the valid points (row = idx // W)
    n_valid = len(idx)
    if n_valid < max(min_points, 3):
        return None
    h, w = xyz.shape[:2]
    pts_all = xyz.reshape(-1, 3)[idx]  # float32; float64 only where sums are taken (_lsq_plane)
    rng = np.random.default_rng(seed)
    sel = rng.choice(n_valid, size=max_points, replace=False) if n_valid > max_points else slice(None)
    pts, rows = pts_all[sel].astype(np.float64), (idx[sel] // w).astype(np.float64) / max(h - 1, 1)

    # Hypotheses from random triples, all at once.
    tri = rng.integers(0, len(pts), size=(iterations, 3))
    p0, p1, p2 = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    normals = np.cross(p1 - p0, p2 - p0)
    norms = np.linalg.norm(normals, axis=1)
    good = norms > 1e-9
    normals[good] /= norms[good, None]
    offsets = -np.einsum("ij,ij->i", normals, p0)
    scores = np.zeros(iterations)
    pts32, rows32 = pts.astype(np.float32), rows.astype(np.float32)
    nrm32, off32 = normals.astype(np.float32), offsets.astype(np.float32)
    chunk = max(1, int(4_000_000 // max(len(pts), 1)))
    for s in range(0, iterations, chunk):
        sl = slice(s, s + chunk)
        inl = np.abs(nrm32[sl] @ pts32.T + off32[sl, None]) < inlier_threshold  # chunk × N
        cnt = inl.sum(axis=1)
        mean_row = (inl.astype(np.float32) @ rows32) / np.maximum(cnt, 1)
        scores[sl] = cnt * (0.5 + mean_row)
    scores[~good] = -1.0
    best = int(np.argmax(scores))
    if scores[best] <= 0:
        return None
    n, off = _orient(normals[best], float(offsets[best]))

    # Least-squares refinement on the inliers: on the subsample, then once on all valid points.
    for i in range(max(refine_steps, 1)):
        p = pts if i < refine_steps - 1 else pts_all
        inl = _plane_inliers(p, n, off, inlier_threshold)
        if inl.sum() < 3:
            return None
        n, off = _lsq_plane(p[inl])
    frac = float(_plane_inliers(pts_all, n, off, inlier_threshold).sum()) / n_valid
    if frac < min_inlier_fraction:
        return None
    return Plane(normal=n.astype(np.float64), offset=float(off), inlier_fraction=frac)


# --------------------------------------------------------------------------- foreground
def _plane_basis(normal: np.ndarray) -> np.ndarray:
    """3×2 orthonormal basis of the plane with the given unit normal."""
    a = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(normal, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    return np.stack([e1, e2], axis=1)


def _inside_convex(points: np.ndarray, hull: np.ndarray, margin: float) -> np.ndarray:
    """bool N: 2-D points inside a convex polygon (K×2, any orientation), grown by ``margin``."""
    if len(hull) < 3:
        return np.zeros(len(points), dtype=bool)
    a = hull
    b = np.roll(hull, -1, axis=0)
    e = b - a
    lengths = np.linalg.norm(e, axis=1)
    keep = lengths > 1e-12
    a, e, lengths = a[keep], e[keep], lengths[keep]
    area2 = np.sum(a[:, 0] * np.roll(a[:, 1], -1) - np.roll(a[:, 0], -1) * a[:, 1])
    sign = 1.0 if area2 >= 0 else -1.0
    inside = np.ones(len(points), dtype=bool)
    for (ax, ay), (ex, ey), length in zip(a, e, lengths):  # one vectorised test per edge
        # signed distance of every point to this edge's line, positive inside
        d = (ex * (points[:, 1] - ay) - ey * (points[:, 0] - ax)) * (sign / length)
        inside &= d >= -margin
    return inside


def _table_extent(xyz: np.ndarray, valid: np.ndarray, plane: Plane, dist: np.ndarray, threshold: float,
                  min_component: int) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(basis 3×2, convex hull K×2) of the table's inliers in plane coordinates, or None.

    Inlier pixels are cleaned by connected components (pieces smaller than 5 %
    of the largest, or than ``min_component``, are dropped) so that stray
    points elsewhere on the extended plane do not inflate the hull.
    """
    with np.errstate(invalid="ignore"):
        inl = valid & (np.abs(dist) < threshold)
    if inl.sum() < 3:
        return None
    ncomp, comp, stats, _ = cv2.connectedComponentsWithStats(inl.astype(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    if len(areas) == 0:
        return None
    keep_ids = np.nonzero(areas >= max(min_component, 0.05 * areas.max()))[0] + 1
    keep = np.zeros(ncomp, dtype=bool)
    keep[keep_ids] = True
    table = keep[comp]
    # The hull of a plane region is the hull of its outline: only contour pixels are projected.
    contours, _ = cv2.findContours(table.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    px = np.concatenate([c.reshape(-1, 2) for c in contours], axis=0)  # (col, row)
    basis = _plane_basis(np.asarray(plane.normal, dtype=np.float64))
    uv = (xyz[px[:, 1], px[:, 0]].astype(np.float64) @ basis).astype(np.float32)
    if len(uv) < 3:
        return None
    hull = cv2.convexHull(uv.reshape(-1, 1, 2))
    # A hull of contour pixels has hundreds of nearly collinear vertices; dropping those within
    # 2 mm of the outline keeps it convex and makes the inside test (one pass per edge) cheap.
    hull = cv2.approxPolyDP(hull, 0.002, True).reshape(-1, 2).astype(np.float64)
    return basis, hull


def foreground_mask(xyz: np.ndarray, plane: Optional[Plane] = None, *, min_height: float = 0.01,
                    max_height: float = 0.5, valid: Optional[np.ndarray] = None, min_component: int = 50,
                    inlier_threshold: float = 0.01, hull_margin: float = 0.0, seed: int = 0) -> np.ndarray:
    """bool H×W: what stands above the table and over its extent.

    A point is foreground when its signed distance to the table plane lies in
    [min_height, max_height] and its orthogonal projection onto the plane
    falls inside the convex hull of the table's inlier points (in plane
    coordinates, grown by ``hull_margin`` metres). Testing the footprint in
    3-D rather than the image keeps tall objects at the back of the table
    whose tops rise above the table's image outline, and drops walls and
    clutter beyond the table's edge. Connected components smaller than
    ``min_component`` pixels are removed. No plane found → all False.
    """
    xyz = np.asarray(xyz, dtype=np.float32)
    ok = _usable(xyz, valid)
    out = np.zeros(xyz.shape[:2], dtype=bool)
    if plane is None:
        plane = fit_table_plane(xyz, ok, inlier_threshold=inlier_threshold, seed=seed)
        if plane is None:
            return out
    height = plane.signed_distance(xyz)
    extent = _table_extent(xyz, ok, plane, height, inlier_threshold, min_component)
    if extent is None:
        return out
    basis, hull = extent
    with np.errstate(invalid="ignore"):
        cand = ok & (height >= min_height) & (height <= max_height)
    if not cand.any():
        return out
    uv = xyz[cand].astype(np.float64) @ basis  # projection onto the plane, in plane coordinates
    over = _inside_convex(uv, hull, hull_margin)
    out[cand] = over
    if min_component > 1 and out.any():
        ncomp, comp, stats, _ = cv2.connectedComponentsWithStats(out.astype(np.uint8), connectivity=8)
        big = stats[:, cv2.CC_STAT_AREA] >= min_component
        big[0] = False
        out = big[comp]
    return out


# --------------------------------------------------------------------------- surfaces across a cut
def cut_discontinuity(xyz: np.ndarray, a: np.ndarray, b: np.ndarray, band: int = 6,
                      min_points: int = 20) -> Optional[float]:
    """How far apart, in metres, the surfaces on the two sides of a cut between masks ``a`` and
    ``b`` (bool H×W, disjoint, touching) lie: the median distance of each side's points near the
    cut to the plane fitted to the other side's points near the cut, the larger of the two.

    A cut along a printed edge has one smooth surface on both sides (a few mm, the sensor's
    noise); a cut between two objects has a depth step or a crease (a surface-normal change).
    None when either side has fewer than ``min_points`` valid points within ``band`` px.
    """
    k = np.ones((2 * band + 1, 2 * band + 1), np.uint8)
    ys, xs = np.nonzero(a | b)
    if ys.size == 0:
        return None
    sl = (slice(max(ys.min() - band, 0), ys.max() + band + 1), slice(max(xs.min() - band, 0), xs.max() + band + 1))
    a, b, xyz = np.ascontiguousarray(a[sl]), np.ascontiguousarray(b[sl]), xyz[sl]
    valid = np.isfinite(xyz).all(axis=2) & (xyz[..., 2] > 0)
    near_b = cv2.dilate(b.view(np.uint8), k).view(bool)
    near_a = cv2.dilate(a.view(np.uint8), k).view(bool)
    pa = xyz[a & near_b & valid].astype(np.float64)
    pb = xyz[b & near_a & valid].astype(np.float64)
    if len(pa) < min_points or len(pb) < min_points:
        return None
    out = 0.0
    for p, q in ((pa, pb), (pb, pa)):
        normal, offset = _lsq_plane(p)
        out = max(out, float(np.median(np.abs(q @ normal + offset))))
    return out
