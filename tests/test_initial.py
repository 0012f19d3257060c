"""The classical initial segmenter (rice_engine.initial): synthetic scenes, real YCB-Video frames, CLI."""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict

import numpy as np
import pytest

from rice_engine import Frame, InputError, Intrinsics, io
from rice_engine.commands.segment import register
from rice_engine.data.noise import augment_frame
from rice_engine.geometry import fit_table_plane, valid_mask
from rice_engine.initial import overlay, segment
from rice_engine.metrics import frame_metrics

# --------------------------------------------------------------------------- synthetic scenes
# A camera 50° above a table plane; objects are image rectangles standing in front of it.
H, W = 240, 320
ELEVATION = np.deg2rad(50.0)


def _intrinsics(h: int, w: int) -> Intrinsics:
    f = 300.0 * w / 320
    return Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2)


TABLE_NORMAL = np.array([0.0, -np.cos(ELEVATION), -np.sin(ELEVATION)])  # unit, towards the camera
TABLE_POINT = np.array([0.0, 0.35, 0.9])


def _table_depth(h: int, w: int, intr: Intrinsics, lift: float = 0.0) -> np.ndarray:
    """float32 h×w z-depth of the plane through (0, 0.35, 0.9) m with normal (0, −cos e, −sin e),
    or of the parallel plane ``lift`` m above it (towards the camera; negative: below)."""
    u = (np.arange(w) - intr.cx) / intr.fx
    v = (np.arange(h) - intr.cy) / intr.fy
    n = TABLE_NORMAL
    nr = n[0] * u[None, :] + n[1] * v[:, None] + n[2]
    return ((float(n @ TABLE_POINT) + lift) / nr).astype(np.float32)


class Scene:
    """Builder: depth, RGB and GT labels of a table with objects pasted in front (later ones occlude)."""

    def __init__(self, h: int = H, w: int = W, seed: int = 0):
        self.intr = _intrinsics(h, w)
        self.depth = _table_depth(h, w, self.intr)
        self.rng = np.random.default_rng(seed)
        self.rgb = np.full((h, w, 3), 128, np.uint8)
        self.labels = np.zeros((h, w), np.uint16)

    def add(self, y0: int, x0: int, y1: int, x1: int, height: float, profile: str = "flat",
            angle_deg: float = 35.0, depth: float | None = None) -> int:
        """A rectangle ``height`` m in front of the table at its bottom row (or at z = ``depth``).

        profile: "flat" (faces the camera), "valley" (two faces folding away from the camera
        at the middle column, a concave crease), "ridge" (folding towards it, convex).
        """
        z0 = float(depth) if depth is not None else float(self.depth[y1 - 1, (x0 + x1) // 2]) - height
        cols = np.arange(x0, x1)
        dist = np.abs(cols - (x0 + x1 - 1) / 2)
        slope = np.tan(np.deg2rad(angle_deg)) * z0 / self.intr.fx  # metres of depth per pixel
        if profile == "flat":
            z = np.full(len(cols), z0)
        elif profile == "valley":
            z = z0 - slope * dist  # the seam is the deepest
        elif profile == "ridge":
            z = z0 + slope * dist  # the seam is the nearest
        else:
            raise ValueError(profile)
        k = int(self.labels.max()) + 1
        self.depth[y0:y1, x0:x1] = z[None, :].astype(np.float32)
        self.rgb[y0:y1, x0:x1] = self.rng.integers(30, 230, 3)
        self.labels[y0:y1, x0:x1] = k
        return k

    def lay(self, y0: int, x0: int, y1: int, x1: int, height: float, label: bool = True) -> int:
        """A flat slab lying on the table: its top face, ``height`` m above the table, fills the image
        rectangle (a trapezoid on the table); ``label`` False leaves it background in the labels."""
        lifted = _table_depth(*self.depth.shape, self.intr, lift=height)
        self.depth[y0:y1, x0:x1] = lifted[y0:y1, x0:x1]
        self.rgb[y0:y1, x0:x1] = self.rng.integers(30, 230, 3)
        if not label:
            self.labels[y0:y1, x0:x1] = 0
            return 0
        k = int(self.labels.max()) + 1
        self.labels[y0:y1, x0:x1] = k
        return k

    def footprint(self, y0: int, x0: int, y1: int, x1: int, height: float) -> tuple[float, float]:
        """(width, depth) in metres on the table of the top face that ``lay`` makes (along its first row / column)."""
        def point(r: int, c: int) -> np.ndarray:
            ray = np.array([(c - self.intr.cx) / self.intr.fx, (r - self.intr.cy) / self.intr.fy, 1.0])
            return (float(TABLE_NORMAL @ TABLE_POINT) + height) / float(TABLE_NORMAL @ ray) * ray
        a = point(y0, x0)
        return float(np.linalg.norm(point(y0, x1 - 1) - a)), float(np.linalg.norm(point(y1 - 1, x0) - a))

    def frame(self, noise_seed: int | None = None) -> Frame:
        f = Frame(self.rgb.copy(), depth=self.depth.copy(), intrinsics=self.intr)
        if noise_seed is not None:
            f = augment_frame(f, np.random.default_rng(noise_seed))  # TOD depth noise (σ ≤ 3 mm, correlated)
        return f


def _best_f(pred: np.ndarray, gt: np.ndarray, k: int) -> tuple[int, float]:
    """(predicted id, its F-measure) of the predicted segment that best covers GT object k."""
    m = gt == k
    ids, counts = np.unique(pred[m], return_counts=True)
    best, best_f = 0, 0.0
    for i, c in zip(ids, counts):
        if i == 0:
            continue
        f = 2 * c / (m.sum() + (pred == i).sum())
        if f > best_f:
            best, best_f = int(i), float(f)
    return best, best_f


def _assert_table_is_background(pred: np.ndarray, gt: np.ndarray) -> None:
    table = gt == 0
    assert (pred[table] == 0).mean() > 0.99


# --------------------------------------------------------------------------- behaviour on synthetic scenes
def test_output_contract_and_well_separated_boxes():
    s = Scene()
    for x0 in (30, 130, 230):  # three boxes with table between them
        s.add(60, x0, 140, x0 + 60, height=0.06)
    pred = segment(s.frame())
    assert pred.dtype == np.uint16 and pred.shape == (H, W)
    assert sorted(np.unique(pred).tolist()) == [0, 1, 2, 3]  # ids 1..N, 0 background
    ids = {_best_f(pred, s.labels, k)[0] for k in (1, 2, 3)}
    assert len(ids) == 3
    assert all(_best_f(pred, s.labels, k)[1] > 0.95 for k in (1, 2, 3))
    _assert_table_is_background(pred, s.labels)


def test_objects_separated_in_depth_become_separate_segments():
    # Side by side and touching in the image, 15 cm apart in depth; and one occluding another.
    s = Scene()
    s.add(50, 40, 150, 110, height=0.05)
    s.add(50, 110, 150, 180, height=0.20)
    s.add(40, 200, 130, 280, height=0.05)
    s.add(90, 230, 170, 300, height=0.18)  # in front of the third box, hiding its lower right
    pred = segment(s.frame())
    got = [_best_f(pred, s.labels, k) for k in (1, 2, 3, 4)]
    assert len({i for i, _ in got}) == 4, got
    assert all(f > 0.9 for _, f in got), got
    assert int(pred.max()) == 4
    _assert_table_is_background(pred, s.labels)


def test_touching_objects_at_the_same_depth_stay_together():
    # No depth or surface cue between them: one segment (RICE's Split fixes it).
    s = Scene()
    s.add(60, 60, 160, 140, height=0.08, depth=0.95)
    s.add(60, 140, 160, 220, height=0.08, depth=0.95)
    pred = segment(s.frame())
    assert int(pred.max()) == 1
    assert ((pred == 1) == (s.labels > 0)).mean() > 0.99


def test_concave_crease_is_cut_convex_edge_is_not():
    s = Scene()
    s.add(50, 30, 150, 150, height=0.12, profile="valley")  # two faces meeting in a concave crease
    s.add(50, 180, 150, 300, height=0.12, profile="ridge")  # one object with a convex edge
    gt = s.labels.copy()
    pred = segment(s.frame())
    valley = pred[gt == 1]
    left, right = pred[50:150, 40:80], pred[50:150, 100:140]
    assert len(np.unique(valley[valley > 0])) == 2
    assert np.bincount(left.ravel()).argmax() != np.bincount(right.ravel()).argmax()
    ridge_id, ridge_f = _best_f(pred, gt, 2)
    assert ridge_f > 0.95  # the ridge stays whole
    assert set(np.unique(pred[gt == 2]).tolist()) <= {0, ridge_id}


def test_shallow_crease_below_the_angle_threshold_is_not_cut():
    s = Scene()
    s.add(50, 80, 150, 240, height=0.12, profile="valley", angle_deg=8.0)  # 16° between the faces
    pred = segment(s.frame())
    assert _best_f(pred, s.labels, 1)[1] > 0.95
    assert int(pred.max()) == 1
    # ... but a threshold below the fold does cut it
    assert int(segment(s.frame(), normal_angle_deg=10.0).max()) == 2


def test_depth_holes_do_not_split_and_are_filled():
    s = Scene()
    k = s.add(50, 60, 170, 200, height=0.06)
    far = s.add(50, 220, 170, 300, height=0.06)
    f = s.frame()
    depth = f.depth.copy()
    depth[100:106, 50:210] = 0.0  # an invalid stripe right across the first box (and onto the table)
    depth[70:80, 250:260] = np.nan  # a hole inside the second box
    pred = segment(Frame(f.rgb, depth=depth, intrinsics=f.intrinsics))
    assert int(pred.max()) == 2
    i1, f1 = _best_f(pred, s.labels, k)
    i2, f2 = _best_f(pred, s.labels, far)
    assert i1 != i2 and f1 > 0.95 and f2 > 0.95
    assert (pred[100:106, 62:198] == i1).all()  # stripe pixels inside the box take its label
    assert (pred[70:80, 250:260] == i2).all()
    assert (pred[100:106, 50:58] == 0).all()  # the part of the stripe over the table stays background


def test_hole_between_objects_at_different_depths_separates_them():
    s = Scene()
    a = s.add(60, 60, 160, 150, height=0.04)
    b = s.add(60, 150, 160, 240, height=0.20)
    f = s.frame()
    depth = f.depth.copy()
    depth[60:160, 144:156] = 0.0  # the sensor's shadow at the occluding edge
    pred = segment(Frame(f.rgb, depth=depth, intrinsics=f.intrinsics))
    (ia, fa), (ib, fb) = _best_f(pred, s.labels, a), _best_f(pred, s.labels, b)
    assert ia != ib and fa > 0.9 and fb > 0.9


def test_small_components_dropped_or_merged():
    s = Scene()
    s.add(60, 40, 160, 140, height=0.06)
    s.add(100, 250, 112, 262, height=0.06)  # 144 px on its own: dropped
    s.add(60, 140, 72, 152, height=0.10)  # 144 px nub touching the first box, nearer: merged into it
    pred = segment(s.frame(), min_size=250)
    assert int(pred.max()) == 1
    assert (pred[100:112, 250:262] == 0).all()
    assert (pred[60:72, 140:152] == 1).all()
    # with a smaller minimum both are objects of their own
    assert int(segment(s.frame(), min_size=30).max()) == 3


def test_flat_slab_and_low_patch_on_the_table_are_not_objects():
    # A keyboard-like slab (46 × 17 cm, 2.5 cm tall), a sheet of paper curling 1.2 cm up, and two
    # objects: a box and a packet lying flat (13 × 8.5 cm, 3 cm tall: lower than the slab, but small).
    s = Scene()
    slab = (150, 95, 195, 225)
    width, depth = s.footprint(*slab, height=0.025)
    assert 0.40 < width < 0.50 and 0.15 < depth < 0.20  # the test's own geometry: keyboard-sized
    s.lay(*slab, height=0.025, label=False)
    s.lay(185, 30, 210, 65, height=0.012, label=False)
    box = s.add(30, 130, 100, 190, height=0.08)
    packet = s.lay(190, 250, 215, 290, height=0.03)
    assert max(s.footprint(190, 250, 215, 290, 0.03)) < 0.15
    pred = segment(s.frame())
    assert int(pred.max()) == 2
    assert all(_best_f(pred, s.labels, k)[1] > 0.9 for k in (box, packet))
    assert (pred[slab[0]:slab[2], slab[1]:slab[3]] == 0).all()
    assert (pred[185:210, 30:65] == 0).all()
    # without the slab rule's reason (shorter than 30 cm) the same slab would be an object
    short = Scene()
    short.lay(150, 130, 195, 190, height=0.025)
    assert short.footprint(150, 130, 195, 190, 0.025)[0] < 0.25
    assert _best_f(segment(short.frame()), short.labels, 1)[1] > 0.9


def test_segments_cut_by_the_far_or_side_border_are_dropped():
    s = Scene()
    top = s.add(0, 130, 50, 190, height=0.08)  # leaves the image at the far side (top)
    left = s.add(90, 0, 150, 50, height=0.08)
    bottom = s.add(190, 130, 240, 190, height=0.06)  # next to the camera: kept
    inner = s.add(80, 200, 150, 260, height=0.06)
    pred = segment(s.frame())
    assert int(pred.max()) == 2
    assert (pred[s.labels == top] == 0).all() and (pred[s.labels == left] == 0).all()
    # (the bottom box's lowest rows lie over the table plane nearer than the table's visible edge,
    # outside its extent, so they are not foreground: F ≈ 0.89 with or without the rule)
    assert _best_f(pred, s.labels, bottom)[1] > 0.85 and _best_f(pred, s.labels, inner)[1] > 0.95
    kept = segment(s.frame(), border_cut=False)
    assert int(kept.max()) == 4
    assert all(_best_f(kept, s.labels, k)[1] > 0.85 for k in (top, left, bottom, inner))


def test_table_above_a_larger_floor_is_the_support():
    # The floor, 75 cm below the table and parallel to it, fills most of the view.
    s = Scene()
    table = np.zeros((H, W), bool)
    table[30:150, 60:260] = True
    s.depth = np.where(table, s.depth, _table_depth(H, W, s.intr, lift=-0.75))
    a = s.add(60, 90, 120, 150, height=0.06)
    b = s.add(70, 180, 135, 230, height=0.10)
    f = s.frame()
    xyz = f.point_cloud()
    floor = fit_table_plane(xyz, valid_mask(xyz))  # the dominant plane is the floor ...
    assert floor is not None and abs(float(np.nanmedian(floor.signed_distance(xyz)[table])) - 0.75) < 0.02
    pred = segment(f)  # ... but the objects stand on the table
    assert int(pred.max()) == 2
    assert all(_best_f(pred, s.labels, k)[1] > 0.9 for k in (a, b))


@pytest.mark.parametrize("noise_seed", [0, 1, 2])
def test_robust_to_sensor_noise(noise_seed):
    s = Scene()
    s.add(50, 30, 150, 100, height=0.06)
    s.add(50, 100, 150, 170, height=0.22)  # touching the first, 16 cm nearer
    s.add(60, 200, 170, 290, height=0.10, profile="ridge")
    pred = segment(s.frame(noise_seed=noise_seed))
    m = frame_metrics(pred, s.labels)
    assert int(pred.max()) == 3
    assert m["F@.75"] == 1.0 and m["overlap_Fn"] > 0.9
    _assert_table_is_background(pred, s.labels)


def test_given_foreground_is_respected_and_validated():
    s = Scene()
    s.add(60, 40, 160, 140, height=0.06)
    s.add(60, 180, 160, 280, height=0.06)
    fg = s.labels == 1
    pred = segment(s.frame(), foreground=fg)
    assert int(pred.max()) == 1 and (pred[s.labels == 2] == 0).all()
    with pytest.raises(InputError) as e:
        segment(s.frame(), foreground=np.ones((10, 10), bool))
    assert e.value.field == "foreground"
    with pytest.raises(InputError):
        segment(s.frame(), min_size=0)


def test_no_table_no_objects():
    s = Scene()
    f = s.frame()
    empty = Frame(f.rgb, depth=np.zeros_like(f.depth), intrinsics=f.intrinsics)
    out = segment(empty)
    assert out.shape == (H, W) and out.dtype == np.uint16 and not out.any()


def test_point_cloud_only_frame_matches_depth_frame():
    s = Scene()
    s.add(60, 40, 160, 140, height=0.06)
    s.add(60, 140, 160, 240, height=0.20)
    f = s.frame()
    xyz_only = Frame(f.rgb, xyz=f.point_cloud().copy())
    assert np.array_equal(segment(xyz_only), segment(f))


def test_speed_640x480():
    s = Scene(480, 640)
    for x0 in (60, 200, 260, 460):
        s.add(120, x0, 330, x0 + 120, height=0.05 + 0.04 * (x0 % 3))
    f = s.frame(noise_seed=0)
    f.point_cloud()
    segment(f)  # warm-up
    t = time.perf_counter()
    for _ in range(3):
        segment(f)
    per_frame = (time.perf_counter() - t) / 3
    assert per_frame < 1.0, per_frame  # ~0.1–0.2 s on an idle core; generous for a shared CI machine


# --------------------------------------------------------------------------- real frames (evaluation only)
@pytest.fixture(scope="module")
def ycbv_results(ycbv_root):
    """[(name, predicted labels, GT labels, frame_metrics)] of the 15 real YCB-Video frames."""
    from rice_engine.data.loaders import load_dataset

    ds = load_dataset(ycbv_root, "ycbv")
    assert len(ds) == 15
    out = []
    for sample in ds:
        pred = segment(sample.frame)
        out.append((sample.name, pred, sample.labels, frame_metrics(pred, sample.labels)))
    return out


def test_real_ycbv_frames_quality(ycbv_results):
    per_video = defaultdict(list)
    rows = []
    for name, pred, labels, m in ycbv_results:
        rows.append(m)
        per_video[name.split("/")[0]].append((int(pred.max()), int(labels.max())))
    fn = float(np.mean([r["overlap_Fn"] for r in rows]))
    f75 = float(np.mean([r["F@.75"] for r in rows]))
    fn75 = float(np.mean([r["Fn@.75"] for r in rows]))
    summary = {v: {"pred": [p for p, _ in c], "gt": c[0][1]} for v, c in per_video.items()}
    print(f"\nYCB-Video: mean overlap_Fn {fn:.3f}, F@.75 {f75:.3f}, Fn@.75 {fn75:.3f}; objects {summary}")
    # Measured with the defaults: overlap_Fn 0.605, F@.75 0.728, Fn@.75 0.545 (before the object
    # rules of step 7 and the colour creases: 0.383, 0.717, 0.344). Fn is still held down by a
    # mouse, a cable bundle and a pitcher whose inside and outside the rim's occlusion separates.
    assert fn > 0.5
    assert f75 >= 0.6  # most objects found with F ≥ 0.75, on average
    for v, c in per_video.items():  # never collapses a scene into fewer segments than half its objects
        assert all(p >= g / 2 for p, g in c), (v, c)


def test_real_ycbv_frames_unlabelled_clutter_is_not_segmented(ycbv_results):
    # Keyboards, a monitor, cables, a carpet and a raised board edge are background in the labels.
    # The segmenter before step 7 found 2–6 of them per frame (63 in all) and scored Fn@.75 0.344;
    # now 0–2 (a mouse and a cable bundle remain, 12 in all) and 0.545.
    fn75 = float(np.mean([m["Fn@.75"] for _, _, _, m in ycbv_results]))
    assert fn75 > 0.45, fn75
    clutter = []
    for name, pred, labels, _ in ycbv_results:
        ids, counts = np.unique(pred[pred > 0], return_counts=True)
        on_bg = np.array([(labels[pred == i] == 0).sum() for i in ids]) if len(ids) else np.zeros(0)
        clutter.append(int((on_bg > 0.5 * counts).sum()))
    assert max(clutter) <= 2 and sum(clutter) <= 20, clutter


# --------------------------------------------------------------------------- command line
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rice")
    register(p.add_subparsers(dest="command"))
    return p


def test_cli_segment_writes_labels_and_overlay(tmp_path, capsys):
    s = Scene()
    s.add(60, 40, 160, 140, height=0.06)
    s.add(60, 180, 160, 280, height=0.15)
    f = s.frame()
    io.write_rgb(tmp_path / "rgb.png", f.rgb)
    io.write_depth(tmp_path / "depth.png", f.depth, 0.0001)
    io.write_intrinsics(tmp_path / "K.json", f.intrinsics)
    out, viz = tmp_path / "labels.png", tmp_path / "overlay.png"
    args = _parser().parse_args(["segment", "--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"),
                                 "--intrinsics", str(tmp_path / "K.json"), "--depth-scale", "0.0001",
                                 "--out", str(out), "--viz", str(viz)])
    assert args.func(args) == 0
    labels = io.read_labels(out)
    depth = io.read_depth(tmp_path / "depth.png", 0.0001)
    assert np.array_equal(labels, segment(Frame(f.rgb, depth=depth, intrinsics=f.intrinsics)))
    assert int(labels.max()) == 2
    v = io.read_rgb(viz)
    assert v.shape == (H, W, 3)
    assert np.array_equal(v[labels == 0][:100], f.rgb[labels == 0][:100])  # background untouched
    assert not np.array_equal(v[labels > 0], f.rgb[labels > 0])  # objects tinted
    assert "2 objects" in capsys.readouterr().out


def test_cli_reports_bad_input(tmp_path, capsys):
    s = Scene()
    f = s.frame()
    io.write_rgb(tmp_path / "rgb.png", f.rgb)
    io.write_depth(tmp_path / "depth.png", f.depth)
    (tmp_path / "K.json").write_text(json.dumps({"fx": 300, "fy": 300, "cx": 160}))  # cy missing
    args = _parser().parse_args(["segment", "--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"),
                                 "--intrinsics", str(tmp_path / "K.json"), "--out", str(tmp_path / "l.png")])
    assert args.func(args) == 2
    assert "intrinsics" in capsys.readouterr().err
    assert not (tmp_path / "l.png").exists()


def test_overlay_colours_each_label():
    rgb = np.full((20, 30, 3), 100, np.uint8)
    lab = np.zeros((20, 30), np.uint16)
    lab[2:10, 2:12] = 1
    lab[2:10, 15:25] = 2
    o = overlay(rgb, lab)
    assert o.dtype == np.uint8 and o.shape == rgb.shape
    assert np.array_equal(o[lab == 0], rgb[lab == 0])
    assert not np.array_equal(o[5, 6], o[5, 20])  # different ids, different colours
