"""The ``shelf`` synth style (objects in shelf bins and totes) and the classical segmenter without a table."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from rice_engine import Frame, Intrinsics
from rice_engine.initial import segment
from rice_engine.metrics import frame_metrics

# --------------------------------------------------------------------------- ray-cast scenes (no PyBullet)
# World: z up; a cubby's opening at y = 0 faces −y, its floor at z = 0. Boxes are axis-aligned (lo, hi).
W, H = 640, 480
INTR = Intrinsics(600.0, 600.0, 319.5, 239.5)


def _camera(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4×4 world_from_camera (x right, y down, z forward) looking from ``eye`` at ``target``."""
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r, d, f, eye
    return m


def _raycast(boxes: list[tuple[list[float], list[float], int]], wfc: np.ndarray, rng: np.random.Generator,
             holes: float = 0.0) -> tuple[Frame, np.ndarray]:
    """(frame with z-depth and flat-shaded RGB, labels uint16) of axis-aligned boxes ``(lo, hi, label)``
    (label 0 = background); ``holes``: share of pixels dropped in blobs, plus a band at depth edges."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays_c = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
    rays = rays_c @ wfc[:3, :3].T
    o = wfc[:3, 3]
    best = np.full(len(rays), np.inf)
    hit = np.full(len(rays), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / rays
        for i, (lo, hi, _) in enumerate(boxes):
            t1, t2 = (np.asarray(lo) - o) * inv, (np.asarray(hi) - o) * inv
            tn = np.nanmax(np.minimum(t1, t2), axis=1)
            tf = np.nanmin(np.maximum(t1, t2), axis=1)
            ok = (tn <= tf) & (tn > 0) & (tn < best)
            best[ok], hit[ok] = tn[ok], i
    z = np.where(hit >= 0, best, 0.0).reshape(H, W).astype(np.float32)  # rays have z = 1 in the camera frame
    hit = hit.reshape(H, W)
    colours = rng.integers(40, 220, (len(boxes), 3))
    rgb = np.where(hit[..., None] >= 0, colours[np.maximum(hit, 0)], 0).astype(np.uint8)
    labels = np.where(hit >= 0, np.array([b[2] for b in boxes])[np.maximum(hit, 0)], 0).astype(np.uint16)
    if holes > 0:
        blob = cv2.resize(rng.standard_normal((H // 12, W // 12)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
        z[blob > np.quantile(blob, 1 - holes)] = 0
        zmax = cv2.dilate(z, np.ones((3, 3), np.uint8))
        z[(zmax - z) > 0.03] = 0
    return Frame(rgb, depth=z, intrinsics=INTR), labels


def _bin(w: float = 0.5, d: float = 0.4, h: float = 0.35, t: float = 0.02) -> list[tuple[list[float], list[float], int]]:
    """A shelf cubby (floor, back, sides, ceiling) with its neighbours' panels and a room wall behind."""
    return [([-1.5, -0.05, -t], [1.5, d, 0.0], 0), ([-1.5, d, -1.0], [1.5, d + t, 1.0], 0),
            ([-w / 2 - t, 0, -1.0], [-w / 2, d, 1.0], 0), ([w / 2, 0, -1.0], [w / 2 + t, d, 1.0], 0),
            ([-1.5, 0, h], [1.5, d, h + t], 0), ([-1.5, -0.05, -1.0], [1.5, 0.0, -t], 0),
            ([-3, 2.0, -2], [3, 2.1, 3], 0)]


def _shelf_objects() -> list[tuple[list[float], list[float], int]]:
    """Five objects packed in the cubby: a row of upright boxes along the back wall (touching, at other
    depths), one standing against the left wall, one lying in front, one stacked on it."""
    return [([-0.20, 0.30, 0.0], [-0.08, 0.38, 0.22], 1),   # tall box against the back wall
            ([-0.08, 0.35, 0.0], [0.05, 0.38, 0.15], 2),    # touching it, 5 cm shallower
            ([0.10, 0.26, 0.0], [0.22, 0.38, 0.12], 3),     # against the back and the right wall
            ([-0.24, 0.08, 0.0], [-0.12, 0.20, 0.08], 4),   # against the left wall, in front
            ([-0.02, 0.06, 0.0], [0.16, 0.16, 0.05], 5),    # a flat box lying in front
            ([0.02, 0.10, 0.05], [0.12, 0.15, 0.11], 6)]    # stacked on it, 4 cm further back


@functools.lru_cache(maxsize=None)
def _shelf_frame(holes: float, seed: int = 0) -> tuple[Frame, np.ndarray]:
    wfc = _camera(np.array([0.03, -0.45, 0.30]), np.array([0.0, 0.22, 0.07]))
    return _raycast(_bin() + _shelf_objects(), wfc, np.random.default_rng(seed), holes)


def _tabletop_frame(seed: int = 0) -> tuple[Frame, np.ndarray]:
    boxes = [([-0.6, -0.4, -0.03], [0.6, 0.5, 0.0], 0), ([-3, 2.5, -1], [3, 2.6, 3], 0),
             ([-0.15, 0.0, 0.0], [-0.05, 0.08, 0.15], 1), ([-0.05, 0.02, 0.0], [0.06, 0.08, 0.08], 2),
             ([0.12, -0.05, 0.0], [0.2, 0.1, 0.2], 3), ([-0.1, -0.2, 0.0], [0.05, -0.12, 0.05], 4)]
    wfc = _camera(np.array([0.0, -0.75, 0.55]), np.array([0.0, 0.0, 0.05]))
    return _raycast(boxes, wfc, np.random.default_rng(seed), holes=0.05)


def _found(pred: np.ndarray, gt: np.ndarray) -> list[float]:
    """Per GT object, the best F-measure of a predicted segment."""
    out = []
    for k in range(1, int(gt.max()) + 1):
        m = gt == k
        best = 0.0
        for i in np.unique(pred[m]):
            if i:
                best = max(best, 2 * float((pred[m] == i).sum()) / (m.sum() + (pred == i).sum()))
        out.append(best)
    return out


@pytest.mark.parametrize("holes, found", [(0.0, 6), (0.15, 4)])
def test_segmenter_finds_objects_in_a_shelf_bin(holes, found):
    frame, gt = _shelf_frame(holes)
    assert gt.max() == 6 and all((gt == k).sum() > 500 for k in range(1, 7))
    pred = segment(frame)
    f = _found(pred, gt)
    assert sum(x > 0.75 for x in f) >= found, f  # with holes the box stacked on another joins it
    # the bin's walls, floor and ceiling, the neighbouring cubbies and the room are background
    valid = frame.depth > 0
    on_bg = valid & (gt == 0)
    assert (pred[on_bg] > 0).mean() < 0.02, (pred[on_bg] > 0).mean()
    assert frame_metrics(pred, gt)["Fn@.75"] >= 0.6


def test_segmenter_needs_no_table_plane(monkeypatch):
    # What the segmenter did before walls: no table plane found, no objects. Now the walls bound the objects.
    import rice_engine.initial as initial

    monkeypatch.setattr(initial, "_table_plane", lambda *a, **k: None)
    frame, gt = _shelf_frame(0.1, seed=1)
    pred = segment(frame)
    assert sum(x > 0.75 for x in _found(pred, gt)) >= 4
    assert (pred[(frame.depth > 0) & (gt == 0)] > 0).mean() < 0.02


def test_segmenter_still_finds_objects_on_a_table():
    frame, gt = _tabletop_frame()
    pred = segment(frame)
    f = _found(pred, gt)
    assert all(x > 0.85 for x in f), f
    assert int(pred.max()) == 4
    assert (pred[gt == 0] > 0).mean() < 0.01


def test_segmenter_without_any_plane_or_depth_returns_nothing():
    empty = Frame(np.zeros((H, W, 3), np.uint8), depth=np.zeros((H, W), np.float32), intrinsics=INTR)
    assert not segment(empty).any()


# --------------------------------------------------------------------------- the synth style
pytest.importorskip("pybullet")

from rice_engine.data import list_frames, read_frame  # noqa: E402
from rice_engine.data.scenes import run_synth  # noqa: E402
from rice_engine.data.synth import STYLES, SynthConfig  # noqa: E402

SMALL = dict(style="shelf", assets="none", width=192, height=144, views=2, min_objects=4, max_objects=6, min_area=30,
             settle_steps=120)


@pytest.fixture(scope="module")
def shelf_run(tmp_path_factory) -> tuple[Path, SynthConfig, dict]:
    out = tmp_path_factory.mktemp("shelf")
    cfg = SynthConfig(seed=1, **SMALL)
    stats = run_synth(cfg, out, scenes=3, workers=1, progress=False)
    return out, cfg, stats


def _world(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    frame, labels, _ = read_frame(folder)
    meta = json.loads((folder / "meta.json").read_text())
    xyz = frame.point_cloud()
    wfc = np.asarray(meta["camera"]["world_from_camera"])
    return xyz @ wfc[:3, :3].T + wfc[:3, 3], frame.depth > 0, labels, meta


def test_shelf_style_renders_frames_with_meta(shelf_run):
    out, cfg, stats = shelf_run
    assert "shelf" in STYLES and stats["generated"] == 3
    frames = list_frames(out)
    assert len(frames) == 6
    kinds = set()
    for f in frames:
        frame, labels, _ = read_frame(f)
        assert frame.rgb.shape == (144, 192, 3) and labels.dtype == np.uint16
        meta = json.loads((f / "meta.json").read_text())
        assert meta["synth"]["style"] == "shelf" and meta["synth"]["asset_split"] == "train"
        assert meta["container"]["kind"] in ("bin", "open", "tote")
        kinds.add(meta["container"]["kind"])
        ids = sorted(int(i) for i in np.unique(labels) if i)
        assert ids == [o["label"] for o in meta["objects"]] == list(range(1, len(ids) + 1))
        assert len(ids) >= 1  # objects are labelled
        assert all(o["kind"] and not o["kind"].startswith(("wall", "shelf", "tote")) for o in meta["objects"])
    assert json.loads((out / "synth_config.json").read_text())["style"] == "shelf"
    # resumable: a second run skips the finished scenes
    again = run_synth(cfg, out, scenes=3, workers=1, progress=False)
    assert again["generated"] == 0 and again["skipped"] == 3


def test_shelf_walls_and_floor_are_background(shelf_run):
    out, _, _ = shelf_run
    checked = 0
    for f in list_frames(out):
        world, valid, labels, meta = _world(f)
        c = meta["container"]
        if c["kind"] == "tote":
            x0, y0, z0 = c["tote_origin"]
            w, d, _ = c["tote_inner_size"]
        else:
            (w, d, _), x0, y0, z0 = c["inner_size"], 0.0, 0.0, 0.0
        inside_x = np.abs(world[..., 0] - x0) < w / 2 - 0.01
        back = valid & inside_x & (np.abs(world[..., 1] - (y0 + d)) < 0.004) & (world[..., 2] > z0 + 0.01)
        beyond = valid & (world[..., 1] > y0 + d + 0.01)  # behind the back wall: shelf, room
        for m in (back, beyond):
            if m.sum() > 50:
                assert (labels[m] == 0).mean() > 0.95, (f, (labels[m] == 0).mean())
                checked += 1
    assert checked >= 4


def test_shelf_depth_is_sparse(shelf_run):
    out, _, _ = shelf_run
    valid = []
    for f in list_frames(out):
        frame, labels, _ = read_frame(f)
        meta = json.loads((f / "meta.json").read_text())
        v = float((frame.depth > 0).mean())
        assert abs(v - meta["sensor"]["valid_fraction"]) < 0.01
        assert v < 0.97
        valid.append(v)
        for o in meta["objects"]:
            assert 0.0 <= o["valid_depth"] <= 1.0
    assert float(np.mean(valid)) < 0.9  # holes at edges, dark / shiny / grazing / textureless surfaces, dropouts


def test_shelf_test_split_uses_held_out_objects(tmp_path):
    cfg = SynthConfig(seed=1, split="test", **{**SMALL, "views": 1})
    run_synth(cfg, tmp_path, scenes=1, workers=1, progress=False)
    meta = json.loads((tmp_path / "scene_000000" / "view_0" / "meta.json").read_text())
    assert meta["synth"]["asset_split"] == "heldout"
    for o in meta["objects"]:
        if o["kind"] == "random_urdf":
            assert int(o["name"].split("_")[-1]) >= 900


def test_cli_synth_shelf(tmp_path):
    from rice_engine.commands import build_parser

    args = build_parser().parse_args(["data", "synth", "--style", "shelf", "--scenes", "1", "--views", "1",
                                      "--width", "160", "--height", "120", "--assets", "none", "--no-progress",
                                      "--out", str(tmp_path / "s")])
    assert args.func(args) == 0
    assert (tmp_path / "s" / "scene_000000" / "view_0" / "labels.png").is_file()
