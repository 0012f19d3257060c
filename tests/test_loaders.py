"""Dataset loaders: real YCB-Video frames, and fake OCID / OSD / YCB-Video / frame trees."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from rice_engine import io
from rice_engine.data import frame_format
from rice_engine.data.loaders import (KINECT_V1_INTRINSICS, XTION_INTRINSICS, YCBV_CAMERA_1, YCBV_CAMERA_2, Dataset,
                                      Sample, SampleRef, detect_format, list_samples, load_dataset, read_label_png,
                                      read_pcd)
from rice_engine.geometry import depth_to_xyz
from rice_engine.types import Frame, InputError, Intrinsics

H, W = 48, 64


# --------------------------------------------------------------------------- helpers
def _rgb(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _write_rgb_bgr(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _write_png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), arr)


def _label_image(ids: list[int]) -> np.ndarray:
    """Vertical stripes, one per id, in order."""
    lab = np.zeros((H, W), np.uint16)
    for k, i in enumerate(ids):
        lab[:, k * (W // len(ids)):(k + 1) * (W // len(ids))] = i
    return lab


def _depth_mm() -> np.ndarray:
    d = np.full((H, W), 1234, np.uint16)
    d[5, 7] = 0  # a hole
    d[10:20, 30:40] = 800
    return d


def _write_pcd(path: Path, xyz: np.ndarray, rgb: np.ndarray | None, kind: str, rgb_type: str = "F") -> None:
    """An organized PCD as PCL writes it: x y z [rgb], WIDTH×HEIGHT, NaN for missing points."""
    h, w = xyz.shape[:2]
    fields = "x y z" + (" rgb" if rgb is not None else "")
    n = 4 if rgb is not None else 3
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\n"
              f"SIZE {' '.join(['4'] * n)}\nTYPE {' '.join(['F'] * 3 + ([rgb_type] if rgb is not None else []))}\n"
              f"COUNT {' '.join(['1'] * n)}\nWIDTH {w}\nHEIGHT {h}\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {w * h}\nDATA {kind}\n")
    pts = xyz.reshape(-1, 3).astype(np.float32)
    packed = None
    if rgb is not None:
        c = rgb.reshape(-1, 3).astype(np.uint32)
        packed = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "binary":
        rec = np.zeros(w * h, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")] +
                       ([("rgb", "<u4")] if rgb is not None else []))
        rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        if packed is not None:
            rec["rgb"] = packed
        path.write_bytes(header.encode() + rec.tobytes())
    else:
        lines = []
        for i, p in enumerate(pts):
            vals = ["nan" if not np.isfinite(v) else repr(float(v)) for v in p]
            if packed is not None:
                vals.append(str(int(packed[i])))  # PCL writes packed colour as an integer
            lines.append(" ".join(vals))
        path.write_text(header + "\n".join(lines) + "\n")


def _cloud(depth_m: np.ndarray, K: Intrinsics) -> np.ndarray:
    xyz = depth_to_xyz(depth_m, K)
    xyz[depth_m <= 0] = np.nan
    return xyz


# --------------------------------------------------------------------------- real YCB-Video
EXPECTED_OBJECTS = {"0000": 3, "0001": 4, "0002": 6}


def test_ycbv_real_frames(ycbv_root):
    assert detect_format(ycbv_root) == "ycbv"
    refs = list_samples(ycbv_root, "ycbv")
    assert len(refs) == 15
    assert all(isinstance(r, SampleRef) for r in refs)
    ds = load_dataset(ycbv_root)
    assert isinstance(ds, Dataset) and len(ds) == 15
    assert ds.names == [r.name for r in refs]
    assert ds.names[0] == "0000/000001" and ds.names[-1] == "0002/000017"
    for s in ds:
        assert isinstance(s, Sample)
        video, frame = s.name.split("/")
        base = ycbv_root / video / frame
        raw_label = cv2.imread(f"{base}-label.png", cv2.IMREAD_UNCHANGED)
        raw_depth = cv2.imread(f"{base}-depth.png", cv2.IMREAD_UNCHANGED)
        n_raw = len(np.unique(raw_label[raw_label > 0]))
        assert n_raw == EXPECTED_OBJECTS[video]  # the files themselves
        f = s.frame
        assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
        assert f.depth.shape == (480, 640) and f.depth.dtype == np.float32
        assert s.labels.shape == (480, 640) and s.labels.dtype == np.uint16
        assert f.intrinsics == YCBV_CAMERA_1
        np.testing.assert_array_equal(np.unique(s.labels), np.arange(EXPECTED_OBJECTS[video] + 1))
        np.testing.assert_array_equal(s.labels == 0, raw_label == 0)  # background kept, objects renamed only
        np.testing.assert_allclose(f.depth, raw_depth.astype(np.float32) / 10000.0, rtol=1e-6)
        obj = (s.labels > 0) & (f.depth > 0)
        lo, hi = np.percentile(f.depth[obj], [1, 99])
        assert 0.3 < lo and hi < 3.0
        # RGB order: OpenCV reads BGR
        bgr = cv2.imread(f"{base}-color.png", cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(f.rgb, bgr[..., ::-1])


def test_ycbv_intrinsics_override_and_slicing(ycbv_root):
    K = Intrinsics(1000.0, 1000.0, 320.0, 240.0)
    ds = load_dataset(ycbv_root, "ycbv", intrinsics=K)
    part = ds[3:5]
    assert isinstance(part, Dataset) and len(part) == 2
    s = part[0]
    assert s.frame.intrinsics == K and s.name == "0000/000013"


# --------------------------------------------------------------------------- fake YCB-Video
def _fake_ycbv(root: Path, video: str, frame: str, classes: list[int], meta: dict | None = None,
               factor: float = 10000.0) -> np.ndarray:
    base = root / video / frame
    _write_rgb_bgr(Path(f"{base}-color.png"), _rgb(1))
    d = (_depth_mm().astype(np.float64) / 1000.0 * factor).astype(np.uint16)
    _write_png(Path(f"{base}-depth.png"), d)
    _write_png(Path(f"{base}-label.png"), _label_image([0] + classes).astype(np.uint8))
    if meta is not None:
        from scipy.io import savemat

        savemat(f"{base}-meta.mat", meta)
    return d


def test_ycbv_camera_2_and_meta_files(tmp_path):
    _fake_ycbv(tmp_path, "0007", "000001", [5, 21])
    _fake_ycbv(tmp_path, "0061", "000002", [3])
    k = np.array([[900.0, 0, 300.0], [0, 901.0, 250.0], [0, 0, 1]])
    _fake_ycbv(tmp_path, "0070", "000003", [2, 9, 11], meta={"intrinsic_matrix": k, "factor_depth": np.array([[5000.0]])},
               factor=5000.0)
    ds = load_dataset(tmp_path)
    assert ds.names == ["0007/000001", "0061/000002", "0070/000003"]
    a, b, c = list(ds)
    assert a.frame.intrinsics == YCBV_CAMERA_1 and b.frame.intrinsics == YCBV_CAMERA_2
    assert c.frame.intrinsics == Intrinsics(900.0, 901.0, 300.0, 250.0)
    for s in (a, b, c):
        assert s.frame.depth[0, 0] == pytest.approx(1.234, abs=2e-4)
        assert s.frame.depth[5, 7] == 0
    np.testing.assert_array_equal(np.unique(a.labels), [0, 1, 2])
    np.testing.assert_array_equal(np.unique(c.labels), [0, 1, 2, 3])
    # a caller's intrinsics win over the meta file
    K = Intrinsics(1.0e3, 1.0e3, 1.0, 1.0)
    assert load_dataset(tmp_path, intrinsics=K)[2].frame.intrinsics == K


# --------------------------------------------------------------------------- OCID
def _fake_ocid_scene(scene: Path, stems: list[str], label_ids: list[int], with_pcd: bool = False,
                     palette: bool = False) -> None:
    for i, stem in enumerate(stems):
        _write_rgb_bgr(scene / "rgb" / f"{stem}.png", _rgb(i))
        _write_png(scene / "depth" / f"{stem}.png", _depth_mm())
        lab = _label_image(label_ids)
        if palette:
            from PIL import Image

            im = Image.fromarray(lab.astype(np.uint8), mode="L").convert("P")
            pal = np.random.default_rng(0).integers(0, 256, 768).tolist()
            im.putpalette(pal)
            (scene / "label").mkdir(parents=True, exist_ok=True)
            im.save(scene / "label" / f"{stem}.png")
        else:
            _write_png(scene / "label" / f"{stem}.png", lab)
        if with_pcd:
            _write_pcd(scene / "pcd" / f"{stem}.pcd", _cloud(_depth_mm() / 1000.0, XTION_INTRINSICS), _rgb(i),
                       "binary")


@pytest.fixture
def ocid_root(tmp_path):
    root = tmp_path / "OCID-dataset"
    # table scene: 0 unlabelled, 1 floor, 2 table, objects 3 and 5
    _fake_ocid_scene(root / "ARID20" / "table" / "top" / "seq01",
                     ["result_2018-08-20-10-00-00", "result_2018-08-20-10-00-05"], [0, 1, 2, 3, 5], with_pcd=True)
    # floor scene: 0 unlabelled, 1 floor, objects 2 and 4 (palette PNG labels)
    _fake_ocid_scene(root / "ARID10" / "floor" / "bottom" / "box" / "seq02", ["result_2018-08-21-09-00-00"],
                     [0, 1, 2, 4], palette=True)
    return root


def test_ocid_conventions(ocid_root):
    assert detect_format(ocid_root) == "ocid"
    ds = load_dataset(ocid_root)
    assert len(ds) == 3
    assert ds.names[0] == "ARID10/floor/bottom/box/seq02/result_2018-08-21-09-00-00"
    floor, table0, table1 = list(ds)
    for s in (floor, table0, table1):
        assert s.frame.intrinsics == XTION_INTRINSICS
        assert s.frame.depth.dtype == np.float32
        assert s.frame.depth[0, 0] == pytest.approx(1.234) and s.frame.depth[15, 35] == pytest.approx(0.8)
        assert s.frame.depth[5, 7] == 0
        assert s.labels.dtype == np.uint16
    raw = _label_image([0, 1, 2, 3, 5])
    # table scene: floor (1) and table (2) are background, objects 3, 5 → 1, 2
    np.testing.assert_array_equal(table0.labels == 0, np.isin(raw, [0, 1, 2]))
    np.testing.assert_array_equal(table0.labels[raw == 3], 1)
    np.testing.assert_array_equal(table0.labels[raw == 5], 2)
    # floor scene: floor (1) is background, object ids 2, 4 → 1, 2 (read from palette indices)
    raw_f = _label_image([0, 1, 2, 4])
    np.testing.assert_array_equal(floor.labels == 0, np.isin(raw_f, [0, 1]))
    np.testing.assert_array_equal(floor.labels[raw_f == 2], 1)
    np.testing.assert_array_equal(floor.labels[raw_f == 4], 2)
    np.testing.assert_array_equal(table0.frame.rgb, _rgb(0))


def test_ocid_single_scene_root_and_pcd_source(ocid_root):
    scene = ocid_root / "ARID20" / "table" / "top" / "seq01"
    assert detect_format(scene) == "ocid"
    refs = list_samples(scene)
    assert [r.name for r in refs] == ["result_2018-08-20-10-00-00", "result_2018-08-20-10-00-05"]
    assert load_dataset(scene)[0].labels.max() == 2  # table still background from the scene's own path
    pcd = load_dataset(ocid_root, "ocid", xyz_source="pcd")
    assert len(pcd) == 2  # only the table scene has clouds
    s = pcd[0]
    expected = depth_to_xyz(_depth_mm() / 1000.0, XTION_INTRINSICS)
    np.testing.assert_allclose(s.frame.point_cloud(), expected, atol=1e-6)
    K = s.frame.intrinsics
    assert K.fx == pytest.approx(XTION_INTRINSICS.fx, rel=1e-3) and K.cx == pytest.approx(319.5, abs=0.1)


# --------------------------------------------------------------------------- OSD
OSD_K = Intrinsics(60.0, 60.0, 31.5, 23.5)  # for the fake clouds: 64×48 images


@pytest.fixture
def osd_root(tmp_path):
    root = tmp_path / "OSD-0.2-depth"
    for i, stem in enumerate(["learn0", "test1"]):
        _write_rgb_bgr(root / "image_color" / f"{stem}.png", _rgb(10 + i))
        _write_png(root / "disparity" / f"{stem}.png", _depth_mm())
        _write_png(root / "annotation" / f"{stem}.png", _label_image([0, 4, 7]).astype(np.uint8))
        _write_pcd(root / "pcd" / f"{stem}.pcd", _cloud(_depth_mm() / 1000.0, OSD_K), _rgb(10 + i),
                   "ascii" if i == 0 else "binary")
    return root


def test_osd_conventions(osd_root):
    assert detect_format(osd_root) == "osd"
    ds = load_dataset(osd_root)
    assert ds.names == ["learn0", "test1"]
    s = ds[0]
    assert s.frame.intrinsics == KINECT_V1_INTRINSICS
    # "disparity" PNGs hold depth in millimetres
    np.testing.assert_allclose(s.frame.depth, _depth_mm().astype(np.float32) / 1000.0, rtol=1e-6)
    np.testing.assert_array_equal(np.unique(s.labels), [0, 1, 2])
    np.testing.assert_array_equal(s.labels == 0, _label_image([0, 4, 7]) == 0)
    np.testing.assert_array_equal(s.frame.rgb, _rgb(10))


def test_osd_point_clouds(osd_root):
    ds = load_dataset(osd_root, "osd", xyz_source="pcd")
    expected = depth_to_xyz(_depth_mm() / 1000.0, OSD_K)
    for s in ds:  # learn0 is ASCII, test1 binary
        xyz = s.frame.point_cloud()
        assert xyz.shape == (H, W, 3) and xyz.dtype == np.float32
        np.testing.assert_allclose(xyz, expected, atol=1e-6)
        assert (xyz[5, 7] == 0).all()  # NaN point → invalid
        assert not s.frame.valid_depth()[5, 7]
        K = s.frame.intrinsics
        np.testing.assert_allclose([K.fx, K.fy, K.cx, K.cy], [60.0, 60.0, 31.5, 23.5], rtol=1e-4, atol=1e-3)
        np.testing.assert_array_equal(np.unique(s.labels), [0, 1, 2])
    K = Intrinsics(1.0, 1.0, 0.0, 0.0)  # a caller's camera wins over the fitted one
    assert load_dataset(osd_root, "osd", xyz_source="pcd", intrinsics=K)[0].frame.intrinsics == K


# --------------------------------------------------------------------------- PCD reader
@pytest.mark.parametrize("kind", ["ascii", "binary"])
def test_read_pcd_fields_and_colour(tmp_path, kind):
    xyz = _cloud(_depth_mm() / 1000.0, OSD_K)
    xyz[0, 1] = [np.nan, np.nan, np.nan]
    rgb = _rgb(3)
    p = tmp_path / f"c.{kind}.pcd"
    _write_pcd(p, xyz, rgb, kind, rgb_type="U" if kind == "ascii" else "F")
    got, colour = read_pcd(p)
    assert got.shape == (H, W, 3) and got.dtype == np.float32
    assert (got[0, 1] == 0).all() and (got[5, 7] == 0).all()
    ok = np.isfinite(xyz).all(axis=2)
    np.testing.assert_allclose(got[ok], xyz[ok], atol=1e-7)
    np.testing.assert_array_equal(colour, rgb)


def test_read_pcd_ascii_float_colour_bits(tmp_path):
    # A float rgb field written with the float's own value (a tiny denormal) must keep its bits.
    packed = np.array([0x00FF8001, 0x000000FF], dtype=np.uint32)
    f = packed.view(np.float32)
    txt = ("VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\n"
           f"POINTS 2\nDATA ascii\n0 0 1 {float(f[0])!r}\n0.5 nan 2 {float(f[1])!r}\n")
    p = tmp_path / "f.pcd"
    p.write_text(txt)
    xyz, rgb = read_pcd(p)
    np.testing.assert_array_equal(rgb[0], [[255, 128, 1], [0, 0, 255]])
    assert (xyz[0, 1] == 0).all() and xyz[0, 0, 2] == 1.0


def test_read_pcd_rejects_bad_files(tmp_path):
    p = tmp_path / "bad.pcd"
    p.write_text("VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n0 0\n")
    with pytest.raises(InputError, match="x, y and z"):
        read_pcd(p)
    p.write_text("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\n"
                 "DATA binary_compressed\n")
    with pytest.raises(InputError, match="binary_compressed"):
        read_pcd(p)
    p.write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\n"
                  b"DATA binary\n" + struct.pack("<3f", 0, 0, 1))
    with pytest.raises(InputError, match="truncated"):
        read_pcd(p)
    with pytest.raises(InputError):
        read_pcd(tmp_path / "missing.pcd")


# --------------------------------------------------------------------------- our frame format, detection
def test_frames_format(tmp_path):
    K = Intrinsics(50.0, 50.0, 31.5, 23.5)
    frame = Frame(rgb=_rgb(5), depth=(_depth_mm() / 1000.0).astype(np.float32), intrinsics=K)
    frame_format.write_frame(tmp_path / "a" / "f1", frame, labels=_label_image([0, 9, 3]),
                             initial=_label_image([0, 4]))
    assert detect_format(tmp_path) == "frames"
    ds = load_dataset(tmp_path)
    assert ds.names == ["a/f1"]
    s = ds[0]
    assert s.frame.intrinsics == K
    np.testing.assert_array_equal(np.unique(s.labels), [0, 1, 2])
    np.testing.assert_array_equal(s.labels[_label_image([0, 9, 3]) == 3], 1)  # sorted ids → 1..N
    np.testing.assert_array_equal(np.unique(s.initial), [0, 1])


def test_detection_and_errors(tmp_path, ocid_root, osd_root):
    assert detect_format(osd_root) == "osd" and detect_format(ocid_root) == "ocid"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError):
        detect_format(empty)
    with pytest.raises(InputError):
        detect_format(tmp_path / "nope")
    with pytest.raises(InputError):
        list_samples(osd_root, "kitti")
    with pytest.raises(InputError):
        list_samples(osd_root, "osd", xyz_source="lidar")
    assert list_samples(osd_root, "ocid") == []  # explicit format: no OCID scenes there


def test_listing_is_lazy(osd_root):
    refs = list_samples(osd_root)
    (osd_root / "disparity" / "learn0.png").unlink()  # listing already done: only loading needs the file
    with pytest.raises(InputError):
        refs[0].load()
    assert refs[1].load().name == "test1"


def test_read_label_png_keeps_uint16(tmp_path):
    lab = _label_image([0, 300, 70000 % 65536])
    p = tmp_path / "l.png"
    io.write_labels(p, lab)
    np.testing.assert_array_equal(read_label_png(p), lab)
