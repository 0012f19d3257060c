"""Synthetic scenes (PyBullet), load-time depth noise and the contact sheet."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from rice_engine import io  # noqa: E402
from rice_engine.commands import build_parser  # noqa: E402
from rice_engine.data import list_frames, read_frame  # noqa: E402
from rice_engine.data import noise  # noqa: E402
from rice_engine.data.scenes import run_synth  # noqa: E402
from rice_engine.data.synth import (  # noqa: E402
    RANDOM_URDF_SPLIT,
    SHIPPED_MESHES,
    SynthConfig,
    depth_buffer_to_z,
    sample_object,
    scene_done,
    tiny_intrinsics,
)
from rice_engine.types import Intrinsics  # noqa: E402

SMALL = dict(width=160, height=120, views=2, min_objects=6, max_objects=8, min_area=30, settle_steps=120)
FILES = ("rgb.png", "depth.png", "labels.png")


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> tuple[Path, SynthConfig, dict]:
    out = tmp_path_factory.mktemp("synth")
    cfg = SynthConfig(seed=3, **SMALL)
    stats = run_synth(cfg, out, scenes=2, workers=1, progress=False)
    return out, cfg, stats


def _world_points(folder: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    frame, labels, _ = read_frame(folder)
    meta = json.loads((folder / "meta.json").read_text())
    xyz = noise.backproject(frame.depth, frame.intrinsics)
    wfc = np.asarray(meta["camera"]["world_from_camera"])
    world = xyz @ wfc[:3, :3].T + wfc[:3, 3]
    return world, labels, meta


def test_two_scene_run_is_readable(small_run):
    out, cfg, stats = small_run
    assert stats["generated"] == 2 and stats["skipped"] == 0
    frames = list_frames(out)
    assert [f.relative_to(out).as_posix() for f in frames] == [
        "scene_000000/view_0", "scene_000000/view_1", "scene_000001/view_0", "scene_000001/view_1"]
    for f in frames:
        frame, labels, initial = read_frame(f)
        assert frame.rgb.shape == (120, 160, 3) and labels.shape == (120, 160)
        assert initial is None
        assert frame.intrinsics == tiny_intrinsics(160, 120, 45.0)
        meta = json.loads((f / "meta.json").read_text())
        ids = set(np.unique(labels).tolist()) - {0}
        assert ids == set(range(1, len(ids) + 1)) and len(ids) >= 2
        assert [o["label"] for o in meta["objects"]] == sorted(ids)
        for o in meta["objects"]:
            assert o["area"] == int((labels == o["label"]).sum()) >= cfg.min_area
        assert meta["synth"]["split"] == "train" and meta["synth"]["seed"] == 3
        assert 0.4 < meta["camera"]["distance"] <= 1.5 + 1e-9


def test_labels_consistent_with_depth(small_run):
    out, _, _ = small_run
    for f in list_frames(out):
        world, labels, meta = _world_points(f)
        frame, _, _ = read_frame(f)
        obj = labels > 0
        assert (frame.depth[obj] > 0).all()  # every object pixel has valid depth
        # objects rest on the table (world z = 0) or on each other: never below it
        assert world[obj][:, 2].min() > -0.004
        assert np.median(world[obj][:, 2]) > 0.005
        # the table is where the camera says: many background pixels lie on the plane z = 0
        on_table = (~obj) & (np.abs(world[..., 2]) < 0.003)
        assert on_table.mean() > 0.15
        # objects are closer to the camera than the table plane behind them
        eye = np.asarray(meta["camera"]["eye"])
        rays = world[obj] - eye
        t_plane = -eye[2] / rays[:, 2]  # ray parameter where it would hit z = 0
        assert (t_plane >= 1.0 - 0.004).all()


def test_fixed_seed_reproduces_images_with_any_worker_count(small_run, tmp_path):
    out, cfg, _ = small_run
    other = tmp_path / "again"
    stats = run_synth(cfg, other, scenes=2, workers=2, progress=False)  # spawn pool
    assert stats["generated"] == 2
    for f in list_frames(out):
        g = other / f.relative_to(out)
        for name in FILES:
            assert (f / name).read_bytes() == (g / name).read_bytes(), (f, name)
    # one scene on its own (resume order) gives the same bytes too
    solo = tmp_path / "solo"
    run_synth(cfg, solo, scenes=1, start=1, progress=False)
    for name in FILES:
        assert (out / "scene_000001/view_1" / name).read_bytes() == (solo / "scene_000001/view_1" / name).read_bytes()
    # another seed gives another scene
    run_synth(SynthConfig(seed=4, **SMALL), tmp_path / "seed4", scenes=1, progress=False)
    assert (tmp_path / "seed4/scene_000000/view_0/rgb.png").read_bytes() != (out / "scene_000000/view_0/rgb.png").read_bytes()


def test_resume_skips_finished_scenes(small_run, tmp_path):
    src, cfg, _ = small_run
    out = tmp_path / "resume"
    shutil.copytree(src, out)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.png")}
    stats = run_synth(cfg, out, scenes=2, progress=False)
    assert stats["generated"] == 0 and stats["skipped"] == 2
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.png")} == before
    # a half-written scene (a view without meta.json) is regenerated, identically
    (out / "scene_000001/view_1/meta.json").unlink()
    assert not scene_done(out, 1, cfg.views)
    stats = run_synth(cfg, out, scenes=3, progress=False)
    assert stats["generated"] == 2 and stats["skipped"] == 1
    assert scene_done(out, 1, cfg.views) and scene_done(out, 2, cfg.views)
    for name in FILES:
        assert (out / "scene_000001/view_1" / name).read_bytes() == (src / "scene_000001/view_1" / name).read_bytes()
    assert (out / "scene_000000/view_0/rgb.png").stat().st_mtime_ns == before[out / "scene_000000/view_0/rgb.png"]


def test_full_size_frame(tmp_path):
    cfg = SynthConfig(seed=11, views=1, min_objects=5, max_objects=6, settle_steps=120, split="test")
    run_synth(cfg, tmp_path, scenes=1, progress=False)
    frame, labels, _ = read_frame(tmp_path / "scene_000000/view_0")
    assert frame.rgb.shape == (480, 640, 3) and labels.shape == (480, 640)
    intr = frame.intrinsics
    assert intr.fx == pytest.approx(579.4112549695428) and intr.fy == intr.fx
    assert (intr.cx, intr.cy) == (320.0, 239.0)
    assert labels.max() >= 2
    z = frame.depth[labels > 0]
    assert 0.2 < z.min() and z.max() < 2.5
    assert frame.rgb.std() > 10  # not a blank render
    meta = json.loads((tmp_path / "scene_000000/view_0/meta.json").read_text())
    assert meta["synth"]["split"] == "test"
    for o in meta["objects"]:
        if o["kind"] == "random_urdf":
            assert int(o["name"].rsplit("_", 1)[1]) >= 900


def test_tiny_renderer_intrinsics_are_exact():
    """Back-projecting TinyRenderer depth with tiny_intrinsics reproduces a tilted plane to < 0.05 mm."""
    import pybullet as p
    from pybullet_utils import bullet_client

    w, h, near, far = 200, 150, 0.05, 6.0
    pb = bullet_client.BulletClient(connection_mode=p.DIRECT)
    try:
        q = pb.getQuaternionFromEuler([0.2, -0.3, 0.0])
        vs = pb.createVisualShape(p.GEOM_BOX, halfExtents=[3, 3, 1e-5], rgbaColor=[1, 1, 1, 1])
        pb.createMultiBody(0, -1, vs, basePosition=[0, 0, 0], baseOrientation=q)
        normal = np.asarray(pb.getMatrixFromQuaternion(q)).reshape(3, 3)[:, 2]
        view = pb.computeViewMatrix([0, 0, 1], [0, 0, 0], [0, 1, 0])
        proj = pb.computeProjectionMatrixFOV(45, w / h, near, far)
        _, _, _, dbuf, _ = pb.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER)
    finally:
        pb.disconnect()
    z = depth_buffer_to_z(np.asarray(dbuf).reshape(h, w), near, far)

    def plane_error(intr: Intrinsics) -> float:
        xyz = noise.backproject(z, intr)
        world = np.stack([xyz[..., 0], -xyz[..., 1], 1.0 - xyz[..., 2]], -1)  # camera at (0,0,1) looking down, up = +y
        return float(np.abs(world @ normal).max())

    assert plane_error(tiny_intrinsics(w, h, 45)) < 5e-5
    assert plane_error(Intrinsics.from_fov(w, h, 45)) > 2e-4  # the half-pixel offset is measurable


def test_object_sets_are_disjoint_between_splits():
    seen = {"train": set(), "test": set()}
    for split in seen:
        cfg = SynthConfig(split=split, kind_weights={"random_urdf": 0.7, "mesh": 0.3})
        rng = np.random.default_rng(0)
        for _ in range(300):
            seen[split].add(sample_object(rng, cfg).name)
    assert not seen["train"] & seen["test"]
    for split, names in seen.items():
        idx = [int(n.rsplit("_", 1)[1]) for n in names if n.startswith("random_urdf_")]
        assert idx and set(idx) <= set(RANDOM_URDF_SPLIT[split])
        meshes = {n for n in names if not n.startswith("random_urdf_")}
        assert meshes and all(SHIPPED_MESHES[n][2] == split for n in meshes)


def test_cli_synth_and_preview(small_run, tmp_path):
    out, _, _ = small_run
    parser = build_parser()
    args = parser.parse_args(["data", "synth", "--scenes", "1", "--out", str(tmp_path / "cli"), "--width", "96",
                              "--height", "72", "--views", "1", "--min-objects", "3", "--max-objects", "3",
                              "--min-area", "10", "--no-progress"])
    assert args.func(args) == 0
    assert len(list_frames(tmp_path / "cli")) == 1
    sheet = tmp_path / "sheet.png"
    args = parser.parse_args(["data", "preview", str(out), "--out", str(sheet), "--frames", "3", "--cell-width", "100"])
    assert args.func(args) == 0
    img = io.read_rgb(sheet)
    assert img.shape[1] == 400 and img.shape[0] == 3 * 75  # four columns, three rows at 160×120 → 100×75


# --------------------------------------------------------------------------- load-time noise
def test_depth_noise_follows_tod():
    h, w = 96, 128
    depth = np.full((h, w), 0.8, np.float32)
    depth[:10] = 0.0  # invalid rows stay invalid
    intr = Intrinsics(100.0, 100.0, 64.0, 48.0)
    rng = np.random.default_rng(0)
    scaled = noise.multiplicative_depth_noise(depth, rng)
    ratio = scaled[10:] / depth[10:]
    assert np.ptp(ratio) < 1e-6 and ratio[0, 0] != 1.0  # one scalar for the whole map
    assert (scaled[:10] == 0).all()
    gammas = [float(noise.multiplicative_depth_noise(depth, np.random.default_rng(s))[50, 50] / 0.8) for s in range(400)]
    assert np.mean(gammas) == pytest.approx(1.0, abs=0.01) and np.std(gammas) == pytest.approx(0.0316, abs=0.006)

    xyz = noise.noisy_point_cloud(depth, intr, np.random.default_rng(1))
    assert xyz.shape == (h, w, 3) and xyz.dtype == np.float32
    assert (xyz[:10] == 0).all()
    a = noise.noisy_point_cloud(depth, intr, np.random.default_rng(2))
    b = noise.noisy_point_cloud(depth, intr, np.random.default_rng(2))
    assert np.array_equal(a, b)
    # additive part: small (σ ≤ 3 mm) and spatially correlated
    for s in range(5):
        n = noise.correlated_xyz_noise((h, w), np.random.default_rng(s))
        assert np.abs(n).max() < 0.02
        if n.std() > 1e-4:
            corr = np.corrcoef(n[:, :-1, 0].ravel(), n[:, 1:, 0].ravel())[0, 1]
            assert corr > 0.9


def test_augment_frame_and_rgb_jitter():
    from rice_engine.types import Frame

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    depth = np.full((40, 50), 1.0, np.float32)
    fr = Frame(rgb=rgb, depth=depth, intrinsics=Intrinsics(50.0, 50.0, 25.0, 20.0))
    aug = noise.augment_frame(fr, np.random.default_rng(1))
    assert aug.xyz is not None and np.allclose(aug.depth, aug.xyz[..., 2])
    assert not np.allclose(aug.depth, depth) and np.abs(aug.depth - depth).max() < 0.2
    assert noise.augment_frame(fr, rng, None) is fr
    j1 = noise.jitter_rgb(rgb, np.random.default_rng(5), noise.RGBJitter(noise_std=2.0))
    j2 = noise.jitter_rgb(rgb, np.random.default_rng(5), noise.RGBJitter(noise_std=2.0))
    assert j1.dtype == np.uint8 and j1.shape == rgb.shape and np.array_equal(j1, j2)
    assert not np.array_equal(j1, rgb)
    ident = noise.jitter_rgb(rgb, rng, noise.RGBJitter(0, 0, 0, 0, 0))
    assert np.abs(ident.astype(int) - rgb).max() <= 3  # HSV round trip only
