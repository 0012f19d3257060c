"""Back-projection, table-plane RANSAC and the geometric foreground mask."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from rice_engine.geometry import (Plane, depth_to_xyz, fit_table_plane, foreground_mask, intrinsics_from_xyz,
                                  valid_mask)
from rice_engine.types import Frame, InputError, Intrinsics

YCBV_K = Intrinsics(1066.778, 1067.487, 312.9869, 241.3109)


# --------------------------------------------------------------------------- synthetic scene
def _look_at(cam: np.ndarray, target: np.ndarray) -> np.ndarray:
    """3×3 rotation whose columns are the camera's x (right), y (down), z (forward) in world coordinates."""
    f = target - cam
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    return np.stack([r, d, f], axis=1)


WALL = -2


def _render(cam, target, boxes, K: Intrinsics, h: int, w: int, table_half=0.5, wall_y=1.2, floor_z=-0.75):
    """Ray-cast a world with a table (z = 0, |x|,|y| ≤ table_half), boxes on it, a floor and a back wall.

    Returns (depth float32 H×W, id map int H×W: 0 table, 1 floor, WALL wall, 2+k box k, -1 nothing), the
    camera-frame table normal and offset (camera side positive).
    """
    cam = np.asarray(cam, float)
    R = _look_at(cam, np.asarray(target, float))
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays_c = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], axis=-1)  # z = 1: t is depth
    d = rays_c @ R.T  # world directions
    best = np.full((h, w), np.inf)
    ids = np.full((h, w), -1)

    def take(t, ok, k):
        nonlocal best
        t = np.where(ok & (t > 0), t, np.inf)
        closer = t < best
        best = np.where(closer, t, best)
        ids[closer] = k

    with np.errstate(divide="ignore", invalid="ignore"):
        t = -cam[2] / d[..., 2]
        p = cam + t[..., None] * d
        take(t, (np.abs(p[..., 0]) <= table_half) & (np.abs(p[..., 1]) <= table_half), 0)
        take((floor_z - cam[2]) / d[..., 2], np.ones((h, w), bool), 1)
        take((wall_y - cam[1]) / d[..., 1], np.ones((h, w), bool), WALL)
        for k, (lo, hi) in enumerate(boxes):
            lo, hi = np.asarray(lo, float), np.asarray(hi, float)
            t1, t2 = (lo - cam) / d, (hi - cam) / d
            tmin = np.minimum(t1, t2).max(axis=-1)
            tmax = np.maximum(t1, t2).min(axis=-1)
            take(tmin, tmax >= np.maximum(tmin, 0), 2 + k)
    depth = np.where(np.isfinite(best), best, 0.0).astype(np.float32)
    normal = R.T @ np.array([0.0, 0.0, 1.0])
    return depth, ids, normal, float(cam[2])


BOXES = [((-0.25, -0.2, 0.0), (-0.1, -0.05, 0.12)),
         ((0.05, -0.1, 0.0), (0.2, 0.05, 0.08)),
         ((-0.05, 0.15, 0.0), (0.1, 0.3, 0.15))]
SMALL_K = Intrinsics(280.0, 280.0, 159.5, 119.5)


@pytest.fixture(scope="module")
def scene():
    """A tilted tabletop view (320×240) with three boxes, depth noise, outliers and holes."""
    depth, ids, normal, offset = _render((0.1, -0.9, 0.7), (0.0, 0.05, 0.0), BOXES, SMALL_K, 240, 320)
    rng = np.random.default_rng(42)
    noisy = depth + rng.normal(0, 0.002, depth.shape).astype(np.float32) * (depth > 0)
    out = rng.random(depth.shape) < 0.03
    noisy[out] = rng.uniform(0.3, 3.0, out.sum())
    holes = rng.random(depth.shape) < 0.02
    noisy[holes] = 0.0
    return {"depth": noisy.astype(np.float32), "ids": ids, "normal": normal, "offset": offset,
            "xyz": depth_to_xyz(noisy, SMALL_K)}


def _angle_deg(a, b) -> float:
    c = abs(float(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(min(1.0, c))))


# --------------------------------------------------------------------------- back-projection
def test_backprojection_of_a_fronto_parallel_plane():
    K = Intrinsics(500.0, 520.0, 30.5, 20.25)
    depth = np.full((40, 64), 1.5, np.float32)
    xyz = depth_to_xyz(depth, K)
    assert xyz.shape == (40, 64, 3) and xyz.dtype == np.float32
    for v, u in [(0, 0), (20, 30), (39, 63), (7, 50)]:
        np.testing.assert_allclose(xyz[v, u], [(u - 30.5) * 1.5 / 500.0, (v - 20.25) * 1.5 / 520.0, 1.5], rtol=1e-6)
    assert valid_mask(xyz).all()
    # x grows to the right, y downwards
    assert xyz[10, 40, 0] > xyz[10, 10, 0] and xyz[30, 5, 1] > xyz[5, 5, 1]


def test_backprojection_of_a_tilted_plane_is_planar():
    depth, ids, normal, offset = _render((0.0, -0.8, 0.6), (0.0, 0.0, 0.0), [], SMALL_K, 240, 320)
    xyz = depth_to_xyz(depth, SMALL_K)
    table = ids == 0
    assert table.sum() > 10000
    dist = xyz[table].astype(np.float64) @ normal + offset
    assert np.abs(dist).max() < 1e-4


def test_invalid_depth_maps_to_zero():
    d = np.full((10, 12), 1.0, np.float32)
    bad = {(0, 0): 0.0, (1, 1): -0.5, (2, 2): np.nan, (3, 3): np.inf, (4, 4): -np.inf, (5, 5): 0.01, (6, 6): 25.0}
    for (r, c), val in bad.items():
        d[r, c] = val
    xyz = depth_to_xyz(d, Intrinsics(10, 10, 6, 5))
    ok = valid_mask(xyz)
    for (r, c) in bad:
        assert (xyz[r, c] == 0).all()
        assert not ok[r, c]
    assert ok.sum() == d.size - len(bad)
    assert np.isfinite(xyz).all()
    # range limits are parameters
    xyz2 = depth_to_xyz(d, Intrinsics(10, 10, 6, 5), min_depth=0.005, max_depth=30.0)
    assert valid_mask(xyz2)[5, 5] and valid_mask(xyz2)[6, 6]


def test_valid_mask_rejects_nan_and_nonpositive_z():
    xyz = np.ones((3, 3, 3), np.float32)
    xyz[0, 0, 0] = np.nan
    xyz[1, 1, 2] = -1.0
    xyz[2, 2] = 0.0
    m = valid_mask(xyz)
    assert m.dtype == bool and m.shape == (3, 3)
    assert m.sum() == 6 and not m[0, 0] and not m[1, 1] and not m[2, 2]


def test_bad_depth_shape_is_an_input_error():
    with pytest.raises(InputError):
        depth_to_xyz(np.zeros((4, 4, 3), np.float32), Intrinsics(1, 1, 0, 0))


def test_frame_point_cloud_uses_depth_to_xyz():
    d = np.full((16, 16), 0.8, np.float32)
    d[3, 4] = np.nan
    K = Intrinsics(20.0, 20.0, 7.5, 7.5)
    f = Frame(rgb=np.zeros((16, 16, 3), np.uint8), depth=d, intrinsics=K)
    np.testing.assert_array_equal(f.point_cloud(), depth_to_xyz(d, K))
    assert not f.valid_depth()[3, 4] and f.valid_depth().sum() == 255


def test_intrinsics_from_xyz_recovers_the_camera(scene):
    K = intrinsics_from_xyz(depth_to_xyz(scene["depth"], SMALL_K))
    assert K is not None
    np.testing.assert_allclose([K.fx, K.fy, K.cx, K.cy], [SMALL_K.fx, SMALL_K.fy, SMALL_K.cx, SMALL_K.cy],
                               rtol=1e-3, atol=0.05)
    assert intrinsics_from_xyz(np.zeros((10, 10, 3), np.float32)) is None


# --------------------------------------------------------------------------- plane
def test_ransac_recovers_a_tilted_table(scene):
    plane = fit_table_plane(scene["xyz"], seed=0)
    assert plane is not None
    assert _angle_deg(plane.normal, scene["normal"]) < 2.0
    assert float(np.dot(plane.normal, scene["normal"])) > 0  # oriented towards the camera
    assert abs(plane.offset - scene["offset"]) < 0.005
    assert abs(np.linalg.norm(plane.normal) - 1) < 1e-9
    assert 0.3 < plane.inlier_fraction < 1.0


def test_ransac_is_deterministic_for_a_seed(scene):
    a = fit_table_plane(scene["xyz"], seed=7)
    b = fit_table_plane(scene["xyz"], seed=7)
    c = fit_table_plane(scene["xyz"], seed=8)
    assert a is not None and b is not None and c is not None
    np.testing.assert_array_equal(a.normal, b.normal)
    assert a.offset == b.offset and a.inlier_fraction == b.inlier_fraction
    assert _angle_deg(c.normal, scene["normal"]) < 2.0  # another seed: same answer within tolerance


def test_signed_distance_is_positive_above_the_table(scene):
    plane = fit_table_plane(scene["xyz"])
    dist = plane.signed_distance(scene["xyz"])
    assert dist.shape == scene["xyz"].shape[:2] and dist.dtype == np.float32
    ok = valid_mask(scene["xyz"])
    assert np.isnan(dist[~ok]).all()
    # box pixels (excluding outliers) are above, floor pixels below
    box = (scene["ids"] >= 2) & ok
    assert np.nanmedian(dist[box]) > 0.03
    floor = (scene["ids"] == 1) & ok
    assert np.nanmedian(dist[floor]) < -0.1


def test_table_is_preferred_over_a_larger_wall():
    # Camera close to a back wall: the wall fills more of the image than the table does.
    K = SMALL_K
    depth, ids, normal, offset = _render((0.0, -0.4, 0.33), (0.0, 0.45, 0.08), [], K, 240, 320,
                                         table_half=0.5, wall_y=0.55)
    table, wall = (ids == 0).sum(), (ids == WALL).sum()
    assert wall > 1.3 * table  # the plain largest plane would be the wall
    plane = fit_table_plane(depth_to_xyz(depth, K), seed=0)
    assert plane is not None
    assert _angle_deg(plane.normal, normal) < 2.0
    assert abs(plane.offset - offset) < 0.005


def test_too_few_points_give_no_plane():
    assert fit_table_plane(np.zeros((50, 50, 3), np.float32)) is None
    xyz = np.zeros((50, 50, 3), np.float32)
    xyz[:5, :5] = [0.0, 0.0, 1.0]
    assert fit_table_plane(xyz) is None  # 25 points < min_points
    assert not foreground_mask(np.zeros((50, 50, 3), np.float32)).any()


def test_scattered_points_give_no_plane():
    rng = np.random.default_rng(0)
    xyz = rng.uniform([-1, -1, 0.5], [1, 1, 3.0], size=(60, 80, 3)).astype(np.float32)
    assert fit_table_plane(xyz, min_inlier_fraction=0.1) is None


# --------------------------------------------------------------------------- foreground
def _iou(a, b) -> float:
    return float((a & b).sum()) / float((a | b).sum())


def test_foreground_finds_the_boxes_not_the_table(scene):
    fg = foreground_mask(scene["xyz"])
    assert fg.dtype == bool and fg.shape == scene["ids"].shape
    boxes = scene["ids"] >= 2
    assert _iou(fg, boxes) > 0.9
    assert (fg & (scene["ids"] == 0)).sum() < 0.005 * (scene["ids"] == 0).sum()
    # the back wall rises above the table plane but lies beyond the table's extent
    wall = (scene["ids"] == WALL) & (scene["depth"] > 0)
    assert wall.sum() > 1000
    assert (fg & wall).sum() < 0.01 * wall.sum()


def test_foreground_with_a_given_plane_and_height_band(scene):
    plane = fit_table_plane(scene["xyz"])
    low = foreground_mask(scene["xyz"], plane, max_height=0.1)
    full = foreground_mask(scene["xyz"], plane)
    assert low.sum() < full.sum()
    # the 0.15 m box loses its top face when the band stops at 0.1 m
    tall = scene["ids"] == 4
    assert (low & tall).sum() < 0.7 * (full & tall).sum()
    masked = foreground_mask(scene["xyz"], plane, valid=np.zeros(tall.shape, bool))
    assert not masked.any()


def test_small_speckles_are_removed():
    depth, ids, _, _ = _render((0.1, -0.9, 0.7), (0.0, 0.05, 0.0), [], SMALL_K, 240, 320)
    d = depth.copy()
    # a 4×4 speck 5 cm above the table in the middle of it
    xyz = depth_to_xyz(d, SMALL_K)
    plane = fit_table_plane(xyz)
    v, u = 150, 160
    assert ids[v, u] == 0
    n = plane.normal
    for dv in range(4):
        for du in range(4):
            p = xyz[v + dv, u + du] + 0.05 * n  # move towards the camera, off the table
            xyz[v + dv, u + du] = p
    speck = np.zeros(ids.shape, bool)
    speck[v:v + 4, u:u + 4] = True
    assert not foreground_mask(xyz, plane, min_component=50)[speck].any()
    assert foreground_mask(xyz, plane, min_component=1)[speck].sum() >= 12


# --------------------------------------------------------------------------- real frames
def _load_ycbv(path: Path):
    depth = cv2.imread(str(path) + "-depth.png", cv2.IMREAD_UNCHANGED).astype(np.float32) / 10000.0
    label = cv2.imread(str(path) + "-label.png", cv2.IMREAD_UNCHANGED)
    return depth, label


def _band_below_objects(label: np.ndarray, rows: int = 40) -> np.ndarray:
    """Label-0 pixels within ``rows`` pixels below the lowest object pixel of each column (the table there)."""
    obj = label > 0
    h = label.shape[0]
    has = obj.any(axis=0)
    bottom = np.where(has, h - 1 - np.argmax(obj[::-1], axis=0), -1)
    r = np.arange(h)[:, None]
    return (r > bottom[None, :]) & (r <= bottom[None, :] + rows) & has[None, :] & ~obj


def test_foreground_on_real_ycbv_frames(ycbv_root):
    """Measured (seed 0, defaults, all 15 frames): labelled object pixels with valid depth covered
    0.869–0.955 (mean 0.925; the lowest, 0001/000001, loses the 1 cm band at the objects' bases and
    depth-hole borders); label-0 table band (40 px below the objects) marked foreground 0.2–6.7 %
    (mean 2.8 %); the plane holds 56–82 % of the valid points. Unlabelled things on the table of
    video 0000 (keyboard, mouse, monitor foot) are foreground too, as they should be for Add."""
    frames = sorted(ycbv_root.glob("*/*-color.png"))
    assert len(frames) == 15
    cover, band_fg = [], []
    for f in frames:
        depth, label = _load_ycbv(Path(str(f)[: -len("-color.png")]))
        xyz = depth_to_xyz(depth, YCBV_K)
        plane = fit_table_plane(xyz)
        assert plane is not None and plane.inlier_fraction > 0.4
        fg = foreground_mask(xyz, plane)
        objects = (label > 0) & valid_mask(xyz)
        band = _band_below_objects(label) & valid_mask(xyz)
        cover.append((fg & objects).sum() / objects.sum())
        band_fg.append((fg & band).sum() / band.sum())
    assert min(cover) > 0.8, cover
    assert max(band_fg) < 0.15, band_fg
    assert float(np.mean(band_fg)) < 0.06


def test_bad_shapes_are_input_errors():
    with pytest.raises(InputError):
        fit_table_plane(np.zeros((10, 10), np.float32))
    with pytest.raises(InputError):
        foreground_mask(np.zeros((10, 10, 3), np.float32), valid=np.ones((5, 5), bool))
