"""Readers for real RGB-D instance-segmentation datasets, mapped to our conventions.

Every sample becomes a ``Frame`` (RGB uint8, depth float32 metres, intrinsics)
and a uint16 label image where 0 is background *and* table/floor and objects
are 1..N (``relabel_sequential``). Images are read lazily, one sample at a time.

Formats (``format=``):

``ycbv``   YCB-Video (Xiang et al. 2018): ``<video>/<frame>-color.png``,
           ``-depth.png`` (uint16, metres = value / 10000, 0 invalid),
           ``-label.png`` (uint8 class ids; 0 = background and table; one
           instance per class, so class id = instance id). Intrinsics: the
           frame's ``-meta.mat`` (``intrinsic_matrix``, ``factor_depth``) when
           present, else camera 1 (fx 1066.778, fy 1067.487, cx 312.9869,
           cy 241.3109) for videos 0000–0059 and camera 2 (1077.836, 1078.189,
           323.7872, 279.6921) for videos ≥ 0060, the convention of the
           dataset's own tools.
``ocid``   OCID (Suchi et al. ICRA 2019): scene folders (found recursively)
           holding ``rgb/*.png``, ``depth/*.png`` (uint16 mm), ``label/*.png``
           and ``pcd/*.pcd``. Labels: 0 unlabelled, 1 floor, and in scenes
           under a ``table`` folder 2 = table; objects follow. 0, 1 (and 2 in
           table scenes) become background, as in the loaders of UCN and
           UOAIS for this dataset. Intrinsics: OCID publishes no calibration;
           we use the OpenNI2 driver's default for the ASUS Xtion at 640×480
           (fx = fy = 570.3422, cx = 319.5, cy = 239.5; derived by the
           driver from the sensor's nominal field of view, so expect an error
           of ~1–2 %). ``xyz_source="pcd"`` takes the organized point clouds
           OCID ships instead, which avoids the guess.
``osd``    OSD (Richtsfeld et al. IROS 2012): ``image_color/*.png``,
           ``disparity/*.png`` (despite the name: depth in mm, uint16, 0
           invalid), ``annotation/*.png`` (0 background, objects ≥ 1),
           ``pcd/*.pcd``. Kinect v1 defaults fx = fy = 525, cx = 319.5,
           cy = 239.5.
``frames`` this project's frame folders (``frame_format``).

With ``xyz_source="pcd"`` the frame's point cloud is the PCD's (NaN → 0),
its depth is the cloud's z and its intrinsics are fitted to the cloud
(``geometry.intrinsics_from_xyz``), so depth, xyz and intrinsics agree.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence, Union

import numpy as np

from .. import image_io as io
from ..geometry import intrinsics_from_xyz
from ..types import Frame, InputError, Intrinsics, relabel_sequential, validate_labels
from . import frame_format

PathLike = Union[str, Path]

FORMATS = ("ycbv", "ocid", "osd", "frames")

YCBV_CAMERA_1 = Intrinsics(1066.778, 1067.487, 312.9869, 241.3109)
YCBV_CAMERA_2 = Intrinsics(1077.836, 1078.189, 323.7872, 279.6921)
YCBV_DEPTH_SCALE = 1.0 / 10000.0
XTION_INTRINSICS = Intrinsics(570.3422, 570.3422, 319.5, 239.5)  # OCID (see module docstring)
KINECT_V1_INTRINSICS = Intrinsics(525.0, 525.0, 319.5, 239.5)  # OSD
MM = 0.001


# --------------------------------------------------------------------------- samples
@dataclass
class Sample:
    """One labelled frame: ``labels`` uint16 H×W, 0 = background/table, objects 1..N (None if unlabelled)."""

    name: str
    frame: Frame
    labels: Optional[np.ndarray]
    initial: Optional[np.ndarray] = None  # only our frame format carries one
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SampleRef:
    """A listed sample: its files, read only by ``load()``."""

    name: str
    format: str
    rgb: Path
    depth: Optional[Path] = None
    labels: Optional[Path] = None
    pcd: Optional[Path] = None
    meta_mat: Optional[Path] = None  # YCB-Video -meta.mat
    background_ids: tuple[int, ...] = (0,)
    intrinsics: Optional[Intrinsics] = None
    fixed_intrinsics: bool = False  # given by the caller: wins over meta files and fitted ones
    depth_scale: float = MM
    xyz_source: str = "depth"

    def load(self) -> Sample:
        if self.format == "frames":
            frame, labels, initial = frame_format.read_frame(self.rgb.parent)
            return Sample(self.name, frame, None if labels is None else relabel_sequential(labels),
                          None if initial is None else relabel_sequential(initial),
                          {"format": "frames", "folder": str(self.rgb.parent)})
        rgb = io.read_rgb(self.rgb)
        intr, scale = self.intrinsics, self.depth_scale
        if self.format == "ycbv" and self.meta_mat is not None:
            intr_m, scale_m = _read_ycbv_meta(self.meta_mat)
            intr = intr if self.fixed_intrinsics else (intr_m or intr)
            scale = scale_m or scale
        if self.xyz_source == "pcd":
            if self.pcd is None:
                raise InputError("pcd", f"no point cloud for sample {self.name}")
            xyz, _ = read_pcd(self.pcd)
            if xyz.shape[:2] != rgb.shape[:2]:
                raise InputError("pcd", f"{self.pcd}: organized cloud {xyz.shape[1]}×{xyz.shape[0]} "
                                        f"does not match the image {rgb.shape[1]}×{rgb.shape[0]}")
            if not self.fixed_intrinsics:
                intr = intrinsics_from_xyz(xyz) or intr
            frame = Frame(rgb=rgb, depth=xyz[..., 2].copy(), xyz=xyz, intrinsics=intr)
        else:
            if self.depth is None:
                raise InputError("depth", f"no depth image for sample {self.name}")
            depth = io.read_depth(self.depth, scale)
            frame = Frame(rgb=rgb, depth=depth, intrinsics=intr)
        labels = None
        if self.labels is not None:
            raw = validate_labels(read_label_png(self.labels), rgb.shape[:2], "labels")
            labels = relabel_sequential(_to_background(raw, self.background_ids))
        meta = {"format": self.format, "rgb": str(self.rgb), "depth_scale": scale, "xyz_source": self.xyz_source}
        return Sample(self.name, frame, labels, None, meta)


class Dataset(Sequence[Sample]):
    """A len-able, indexable, iterable list of samples; each is read when accessed."""

    def __init__(self, refs: list[SampleRef]):
        self.refs = refs

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return Dataset(self.refs[i])
        return self.refs[i].load()

    def __iter__(self) -> Iterator[Sample]:
        for r in self.refs:
            yield r.load()

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.refs]


# --------------------------------------------------------------------------- label images
def read_label_png(path: PathLike) -> np.ndarray:
    """Label PNG → uint16 H×W; a palette (indexed-colour) PNG gives its indices, not colours."""
    data = Path(path).read_bytes() if Path(path).is_file() else b""
    if not data:
        raise InputError("labels", f"no such file: {path}")
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 25 and data[12:16] == b"IHDR" and data[25] == 3:
        from PIL import Image  # OpenCV expands palettes to BGR; Pillow keeps the indices

        with Image.open(Path(path)) as im:
            return np.asarray(im).astype(np.uint16)
    return io.decode_labels(data, "labels")


def _to_background(labels: np.ndarray, background_ids: tuple[int, ...]) -> np.ndarray:
    ids = [b for b in background_ids if b != 0]
    if not ids:
        return labels
    out = labels.copy()
    out[np.isin(out, ids)] = 0
    return out


def _read_ycbv_meta(path: Path) -> tuple[Optional[Intrinsics], Optional[float]]:
    """(intrinsics, metres per depth unit) from a YCB-Video ``-meta.mat``; None for what it lacks."""
    from scipy.io import loadmat

    try:
        m = loadmat(str(path), variable_names=["intrinsic_matrix", "factor_depth"])
    except Exception as e:  # a broken .mat should not hide the frame's images
        raise InputError("meta", f"{path}: not a readable .mat file ({e})") from None
    intr = scale = None
    k = m.get("intrinsic_matrix")
    if k is not None and np.asarray(k).shape == (3, 3):
        k = np.asarray(k, dtype=np.float64)
        intr = Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    f = m.get("factor_depth")
    if f is not None and np.size(f) == 1 and float(np.ravel(f)[0]) > 0:
        scale = 1.0 / float(np.ravel(f)[0])
    return intr, scale


# --------------------------------------------------------------------------- PCD point clouds
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
              ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}


def _pcd_header(data: bytes, path: PathLike) -> tuple[dict[str, list[str]], int]:
    """Header fields of a PCD file (keyword → tokens) and the offset where its data starts."""
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise InputError("pcd", f"{path}: PCD header has no DATA line")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            return header, pos


def _ascii_packed_colour(v: np.ndarray) -> np.ndarray:
    """uint32 colours of an ASCII float ``rgb`` column.

    A packed 0x00RRGGBB read as float32 is a tiny denormal, so a value ≥ 1 is
    the colour written as an integer (PCL's writer does that); anything else
    is the float whose bits are the colour.
    """
    v = np.asarray(v, dtype=np.float64)
    as_int = np.isfinite(v) & (v >= 1) & (v == np.floor(v)) & (v < 2 ** 32)
    out = np.zeros(v.shape, dtype=np.uint32)
    out[as_int] = v[as_int].astype(np.uint32)
    out[~as_int] = v[~as_int].astype(np.float32).view(np.uint32)
    return out


def read_pcd(path: PathLike) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Organized PCD (ASCII or binary; fields x y z [rgb|rgba], …) → (xyz, rgb).

    xyz: float32 HEIGHT×WIDTH×3 metres, NaN/inf points → (0, 0, 0) (invalid);
    rgb: uint8 HEIGHT×WIDTH×3 from PCL's packed 0x00RRGGBB field, or None.
    The VIEWPOINT is assumed to be the identity (points in the camera frame).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError("pcd", f"no such file: {p}")
    data = p.read_bytes()
    header, start = _pcd_header(data, p)
    try:
        names = header["FIELDS"]
        sizes = [int(v) for v in header.get("SIZE", ["4"] * len(names))]
        types = header.get("TYPE", ["F"] * len(names))
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(names))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        npts = int(header.get("POINTS", [str(width * height)])[0])
        kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as e:
        raise InputError("pcd", f"{p}: malformed PCD header ({e})") from None
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise InputError("pcd", f"{p}: FIELDS, SIZE, TYPE and COUNT disagree in length")
    if npts != width * height:
        raise InputError("pcd", f"{p}: POINTS {npts} ≠ WIDTH×HEIGHT {width}×{height}")
    if not {"x", "y", "z"} <= set(names):
        raise InputError("pcd", f"{p}: needs x, y and z fields, has {names}")
    fields = []
    for i, (n, s, t, c) in enumerate(zip(names, sizes, types, counts)):
        code = _PCD_TYPES.get((t.upper(), s))
        if code is None:
            raise InputError("pcd", f"{p}: unsupported field type {t}{s} for {n!r}")
        fields.append((n if n != "_" else f"_pad{i}", "<" + code, (c,) if c > 1 else ()))
    dtype = np.dtype(fields)
    if kind == "binary":
        if len(data) - start < npts * dtype.itemsize:
            raise InputError("pcd", f"{p}: binary data truncated")
        arr = np.frombuffer(data, dtype=dtype, count=npts, offset=start)
    elif kind == "ascii":
        toks = data[start:].split()
        ncol = sum(counts)
        if len(toks) < npts * ncol:
            raise InputError("pcd", f"{p}: ASCII data has {len(toks)} values, expected {npts * ncol}")
        vals = np.array(toks[: npts * ncol], dtype=np.float64).reshape(npts, ncol)
        arr = np.zeros(npts, dtype=dtype)
        col = 0
        for fname, n, c in zip(dtype.names, names, counts):
            v = vals[:, col] if c == 1 else vals[:, col:col + c]
            col += c
            if n in ("rgb", "rgba") and arr.dtype[fname].kind == "f":
                arr[fname] = _ascii_packed_colour(v).view("<f4")
            else:
                arr[fname] = v
    elif kind == "binary_compressed":
        raise InputError("pcd", f"{p}: binary_compressed PCD is not supported; convert it to binary "
                                "(e.g. pcl_convert_pcd_ascii_binary in.pcd out.pcd 1)")
    else:
        raise InputError("pcd", f"{p}: unknown DATA kind {kind!r}")
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=-1).astype(np.float32).reshape(height, width, 3)
    bad = ~np.isfinite(xyz).all(axis=2)
    xyz[bad] = 0.0
    rgb = None
    cname = "rgb" if "rgb" in names else ("rgba" if "rgba" in names else None)
    if cname is not None:
        packed = np.ascontiguousarray(arr[cname])
        if packed.dtype.itemsize != 4:
            raise InputError("pcd", f"{p}: {cname} field must be 4 bytes")
        u = packed.view("<u4").reshape(height, width)
        rgb = np.stack([(u >> 16) & 255, (u >> 8) & 255, u & 255], axis=-1).astype(np.uint8)
    return xyz, rgb


# --------------------------------------------------------------------------- listing
def _stem_map(folder: Path, suffix: str) -> dict[str, Path]:
    if not folder.is_dir():
        return {}
    return {p.stem: p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == suffix}


def _rel(path: Path, root: Path) -> str:
    try:
        r = path.relative_to(root).as_posix()
    except ValueError:
        r = path.name
    return "" if r == "." else r


def _list_ycbv(root: Path, intrinsics: Optional[Intrinsics]) -> list[SampleRef]:
    refs = []
    for color in sorted(root.rglob("*-color.png")):
        base = color.name[: -len("-color.png")]
        depth = color.with_name(base + "-depth.png")
        if not depth.is_file():
            continue
        label = color.with_name(base + "-label.png")
        meta = color.with_name(base + "-meta.mat")
        video = color.parent.name
        intr = intrinsics
        if intr is None:
            intr = YCBV_CAMERA_2 if video.isdigit() and int(video) >= 60 else YCBV_CAMERA_1
        rel = _rel(color.parent, root)
        refs.append(SampleRef(name=f"{rel}/{base}" if rel else base, format="ycbv", rgb=color, depth=depth,
                              labels=label if label.is_file() else None,
                              meta_mat=meta if meta.is_file() else None,
                              intrinsics=intr, fixed_intrinsics=intrinsics is not None,
                              depth_scale=YCBV_DEPTH_SCALE))
    return refs


def _scene_refs(scene: Path, root: Path, fmt: str, rgb_dir: str, depth_dir: str, label_dir: str,
                intrinsics: Intrinsics, fixed: bool, background_ids: tuple[int, ...],
                xyz_source: str) -> list[SampleRef]:
    rgbs = _stem_map(scene / rgb_dir, ".png")
    depths = _stem_map(scene / depth_dir, ".png")
    labels = _stem_map(scene / label_dir, ".png")
    pcds = _stem_map(scene / "pcd", ".pcd")
    rel = _rel(scene, root)
    refs = []
    for stem in sorted(rgbs):
        if xyz_source == "pcd" and stem not in pcds:
            continue
        if xyz_source == "depth" and stem not in depths:
            continue
        refs.append(SampleRef(name=f"{rel}/{stem}" if rel else stem, format=fmt, rgb=rgbs[stem],
                              depth=depths.get(stem), labels=labels.get(stem), pcd=pcds.get(stem),
                              background_ids=background_ids, intrinsics=intrinsics, fixed_intrinsics=fixed,
                              depth_scale=MM,
                              xyz_source=xyz_source))
    return refs


def _scene_dirs(root: Path, marker: str) -> list[Path]:
    """Folders under ``root`` (itself included) that hold a ``marker`` sub-folder, sorted."""
    found = [root] if (root / marker).is_dir() else []
    found += [p.parent for p in root.rglob(marker) if p.is_dir() and p.parent != root]
    return sorted(set(found))


def _ocid_background(scene: Path) -> tuple[int, ...]:
    """OCID label ids that are not objects: 0 and floor 1, plus table 2 when a path folder is ``table``."""
    parts = {p.lower() for p in scene.resolve().parts}
    return (0, 1, 2) if "table" in parts else (0, 1)


def _list_ocid(root: Path, intrinsics: Optional[Intrinsics], xyz_source: str) -> list[SampleRef]:
    refs: list[SampleRef] = []
    for scene in _scene_dirs(root, "rgb"):
        if not ((scene / "depth").is_dir() or (scene / "pcd").is_dir()):
            continue
        refs += _scene_refs(scene, root, "ocid", "rgb", "depth", "label", intrinsics or XTION_INTRINSICS,
                            intrinsics is not None, _ocid_background(scene), xyz_source)
    return refs


def _list_osd(root: Path, intrinsics: Optional[Intrinsics], xyz_source: str) -> list[SampleRef]:
    refs: list[SampleRef] = []
    for scene in _scene_dirs(root, "image_color"):
        refs += _scene_refs(scene, root, "osd", "image_color", "disparity", "annotation",
                            intrinsics or KINECT_V1_INTRINSICS, intrinsics is not None, (0,), xyz_source)
    return refs


def _list_frames(root: Path) -> list[SampleRef]:
    refs = []
    for folder in frame_format.list_frames(root):
        rgb = folder / "rgb.png" if (folder / "rgb.png").is_file() else folder / "rgb.jpg"
        rel = _rel(folder, root)
        refs.append(SampleRef(name=rel or folder.name, format="frames", rgb=rgb))
    return refs


# --------------------------------------------------------------------------- entry points
def _format_of_dir(folder: Path, dirs: list[str], files: list[str]) -> Optional[str]:
    names = set(files)
    if frame_format.META in names and ("rgb.png" in names or "rgb.jpg" in names):
        return "frames"
    for f in files:
        if f.endswith("-color.png") and f[: -len("-color.png")] + "-depth.png" in names:
            return "ycbv"
    subdirs = set(dirs)
    if "image_color" in subdirs and subdirs & {"disparity", "pcd"}:
        return "osd"
    if "rgb" in subdirs and subdirs & {"depth", "pcd"}:
        return "ocid"
    return None


def detect_format(root: PathLike) -> str:
    """The dataset format of ``root`` ("frames", "ycbv", "ocid" or "osd"); InputError if none.

    Walks the tree top-down (sorted) and answers with the first folder that
    looks like one of the formats, so a large dataset is not listed in full.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("root", f"no such directory: {root}")
    for folder, dirs, files in os.walk(root):
        dirs.sort()
        fmt = _format_of_dir(Path(folder), dirs, files)
        if fmt is not None:
            return fmt
    raise InputError("root", f"{root} holds no dataset this loader knows ({', '.join(FORMATS)})")


def list_samples(root: PathLike, format: str = "auto", *, intrinsics: Optional[Intrinsics] = None,
                 xyz_source: str = "depth") -> list[SampleRef]:
    """Every sample under ``root``, sorted by name; nothing is read but directory listings.

    ``intrinsics`` overrides the format's default camera (and YCB-Video meta
    files); ``xyz_source`` is "depth" (depth PNG + intrinsics) or "pcd" (the
    organized point clouds of OCID and OSD).
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("root", f"no such directory: {root}")
    fmt = detect_format(root) if format == "auto" else format
    if fmt not in FORMATS:
        raise InputError("format", f"expected one of {['auto', *FORMATS]}, got {format!r}")
    if xyz_source not in ("depth", "pcd"):
        raise InputError("xyz_source", f"expected 'depth' or 'pcd', got {xyz_source!r}")
    if xyz_source == "pcd" and fmt not in ("ocid", "osd"):
        raise InputError("xyz_source", f"format {fmt!r} has no point-cloud files")
    if intrinsics is not None and not isinstance(intrinsics, Intrinsics):
        intrinsics = Intrinsics.from_dict(intrinsics)  # type: ignore[arg-type]
    if fmt == "ycbv":
        refs = _list_ycbv(root, intrinsics)
    elif fmt == "ocid":
        refs = _list_ocid(root, intrinsics, xyz_source)
    elif fmt == "osd":
        refs = _list_osd(root, intrinsics, xyz_source)
    else:
        refs = _list_frames(root)
    return sorted(refs, key=lambda r: _natural_key(r.name))


def load_dataset(root: PathLike, format: str = "auto", **options: Any) -> Dataset:
    """The samples of ``root`` as a lazily-loading ``Dataset`` (iterate it, index it, take len)."""
    return Dataset(list_samples(root, format, **options))


def _natural_key(name: str) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]
