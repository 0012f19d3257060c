"""Synthetic cluttered tabletop scenes: PyBullet physics + CPU rendering (TOD-like).

Each scene drops ``min_objects``–``max_objects`` objects into a tight square
(30–50 cm) on a randomly textured table in a randomly textured room, lets them
settle (they touch, stack and occlude), then renders ``views`` RGB-D views with
``ER_TINY_RENDERER`` from cameras that look at the clutter from 0.5–1.5 m.

Output, one frame folder per view (``rice_engine.data.frame_format``)::

    DIR/scene_000123/view_0/{rgb.png, depth.png, labels.png, meta.json}

``labels.png``: 0 = table/room, 1..N = visible objects (≥ ``min_area`` px).
``meta.json`` carries the intrinsics plus ``synth`` (scene index/seed/split),
``camera`` (4×4 ``world_from_camera``; camera frame x right, y down,
z forward), ``table`` (top at world z = ``height``) and ``objects`` (label →
name, kind, scene object index, visible area).

Objects: the 1,000 procedural ``pybullet_data/random_urdfs`` meshes (indices
0–899 train, 900–999 test), other shipped meshes (split by name, see
``SHIPPED_MESHES``) and primitives (boxes, cylinders, spheres, ellipsoids,
capsules; both splits, drawn from split-specific seeds). Textures are
procedural (stripes, checks, "packaging" labels with text, blotches, wood) or
crops of photos bundled with scikit-image and pybullet_data.

Intrinsics: PyBullet's TinyRenderer with ``computeProjectionMatrixFOV(fov)``
renders exactly a pinhole camera with ``f = (H/2)/tan(fov/2)`` and principal
point ``(W/2, H/2 − 1)`` in pixel-index coordinates (measured: silhouette
edges and back-projected tilted planes agree to < 0.01 px / 1e-4 mm); that is
half a pixel off ``Intrinsics.from_fov`` in each axis, so ``tiny_intrinsics``
stores the exact values. The depth buffer ``d`` is converted to metric z-depth
by ``z = far·near / (far − (far − near)·d)``.

Determinism: a scene's random stream is ``SeedSequence([seed, split, index])``,
so the output does not depend on the number of workers or on resuming.

Styles: everything above is ``style="default"`` (unchanged output for a given seed).
``style="realistic"`` (``rice_engine.data.realistic``) builds tabletop scenes as robots see them from
the asset cache of ``rice data assets``, generated packaging and some of the objects above, with the
intrinsics and depth/colour defects of common RGB-D sensors (``rice_engine.data.sensors``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Optional

import cv2
import numpy as np

from ..types import Frame, Intrinsics
from .frame_format import META, write_frame

GENERATOR_VERSION = 1
SPLITS = {"train": 0, "test": 1}
STYLES = ("default", "realistic", "shelf")
RANDOM_URDF_SPLIT = {"train": range(0, 900), "test": range(900, 1000)}

# name → (visual obj, collision obj or None for the visual's convex hull, split, (min, max) size in m)
SHIPPED_MESHES: dict[str, tuple[str, Optional[str], str, tuple[float, float]]] = {
    "duck": ("duck.obj", "duck_vhacd.obj", "train", (0.06, 0.15)),
    "lego": ("lego/lego.obj", None, "train", (0.04, 0.10)),
    "jenga": ("jenga/jenga.obj", None, "train", (0.06, 0.16)),
    "toy_cube": ("toys/cube.obj", None, "train", (0.04, 0.10)),
    "toy_prism": ("toys/prism.obj", None, "train", (0.05, 0.14)),
    "toy_cylinder": ("toys/cylinder.obj", None, "train", (0.05, 0.14)),
    "torus": ("torus/torus_textured.obj", None, "train", (0.06, 0.14)),
    "stone": ("stone.obj", None, "train", (0.04, 0.10)),
    "concave_box": ("toys/concave_box.obj", None, "train", (0.08, 0.18)),
    "teddy": ("teddy2_VHACD_CHs.obj", "teddy2_VHACD_CHs.obj", "test", (0.08, 0.20)),
    "mug": ("objects/mug.obj", "objects/mug_col.obj", "test", (0.08, 0.14)),
    "bunny": ("bunny.obj", None, "test", (0.06, 0.16)),
    "domino": ("domino/domino.obj", None, "test", (0.05, 0.12)),
    "shape_sorter": ("toys/shape_sorter.obj", None, "test", (0.08, 0.18)),
}

# kinds of objects and their default sampling weights (real tabletop sets are mostly boxes, cans, fruit)
DEFAULT_KIND_WEIGHTS: dict[str, float] = {
    "box": 0.28, "cylinder": 0.20, "sphere": 0.05, "ellipsoid": 0.07, "capsule": 0.05,
    "random_urdf": 0.25, "mesh": 0.10,
}


@dataclass
class SynthConfig:
    """Everything that shapes a scene; the defaults follow TOD / the issue."""

    split: str = "train"
    seed: int = 0
    width: int = 640
    height: int = 480
    views: int = 5
    min_objects: int = 20
    max_objects: int = 30
    min_area: int = 200  # px; smaller visible objects are dropped from the labels
    fov_deg: float = 45.0  # vertical
    near: float = 0.05
    far: float = 12.0
    drop_side: tuple[float, float] = (0.30, 0.50)  # m, side of the square objects are dropped into
    object_size: tuple[float, float] = (0.03, 0.25)  # m, largest extent
    cam_distance: tuple[float, float] = (0.5, 1.5)  # m, camera to target
    cam_elevation_deg: tuple[float, float] = (25.0, 80.0)  # above the table plane
    texture_prob: float = 0.6  # objects with a texture (the rest are plain colours)
    shadow_prob: float = 0.7
    blur_sigma: tuple[float, float] = (0.3, 0.9)  # px, soften the renderer's aliasing
    exposure_target: tuple[float, float] = (190.0, 245.0)  # 95th-percentile luminance after auto-exposure
    settle_steps: int = 300
    kind_weights: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_KIND_WEIGHTS))
    # "default" (the scenes above) or "realistic" (rice_engine.data.realistic: scanned products, packaging,
    # photo-textured tables, sensor intrinsics and depth/colour defects); only realistic reads the two below
    style: str = "default"
    assets: Optional[str] = None  # asset cache (rice data assets); None = the default cache, "none" = no assets
    sensors: Optional[tuple[str, ...]] = None  # sensor models to draw from (None = all, see sensors.SENSORS)
    # realistic: share of objects textured with a crop of the table top's own texture (a brown box on a wooden
    # table, a white cup on a white cloth), so that only depth and shape tell them from the table; 0 draws nothing
    camouflage: float = 0.0
    # realistic / shelf: looks that mislead appearance (rice_engine.data.lookalikes): the share of objects that
    # are an identical copy of the object made before them (same product, beside it), and the share that get
    # colour edges of their own (two-tone default-style objects, stickers on scans and packages); 0 draws nothing
    twins: float = 0.0
    two_tone: float = 0.0
    # realistic / shelf: the share of objects that are open containers (procedural cups and bowls, packaging's
    # OPEN_KINDS): one object whose inside lies behind a depth step at its front rim; 0 draws nothing
    open_containers: float = 0.0
    # realistic / shelf: draw only on cached assets whose licence lets the weights trained on them be used
    # commercially (no HOPE scans, no TurboSquid models: rice_engine.licences.classify)
    commercial_only: bool = False

    def __post_init__(self) -> None:
        if self.style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {self.style!r}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {sorted(SPLITS)}, got {self.split!r}")
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}")
        if self.views < 1 or self.width < 8 or self.height < 8:
            raise ValueError("views must be >= 1 and images at least 8×8")
        if not 0.0 <= self.camouflage <= 1.0:
            raise ValueError(f"camouflage must be a share in [0, 1], got {self.camouflage}")
        if self.camouflage and self.style != "realistic":
            raise ValueError("camouflage applies to the realistic style only")
        for name in ("twins", "two_tone", "open_containers"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a share in [0, 1], got {v}")
            if v and self.style == "default":
                raise ValueError(f"{name} applies to the realistic and shelf styles")
        if self.commercial_only and self.style == "default":
            raise ValueError("commercial_only applies to the realistic and shelf styles (the default style uses no asset cache)")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if self.style == "default":  # the default style's synth_config.json stays as it was
            for k in ("style", "assets", "sensors", "camouflage", "twins", "two_tone", "open_containers",
                      "commercial_only"):
                d.pop(k)
            return d
        for k in ("camouflage", "twins", "two_tone", "open_containers"):  # realistic splits made before the options keep their config
            if not d[k]:
                d.pop(k)
        if not self.commercial_only:
            d.pop("commercial_only")
        return d


# --------------------------------------------------------------------------- small helpers
def scene_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The random stream of one scene; independent of workers and run order."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), SPLITS[split], int(index)]))


def scene_dir(out: Path, index: int) -> Path:
    return Path(out) / f"scene_{index:06d}"


def scene_done(out: Path, index: int, views: int) -> bool:
    """A scene is finished when every view's meta.json exists (written last)."""
    d = scene_dir(out, index)
    return all((d / f"view_{v}" / META).is_file() for v in range(views))


def tiny_intrinsics(width: int, height: int, fov_deg: float) -> Intrinsics:
    """Exact pinhole intrinsics of TinyRenderer with computeProjectionMatrixFOV (see module doc)."""
    f = Intrinsics.from_fov(width, height, fov_deg).fx
    return Intrinsics(f, f, width / 2.0, height / 2.0 - 1.0)


def depth_buffer_to_z(buf: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth buffer in [0, 1] → float32 metric z-depth (metres)."""
    d = np.asarray(buf, dtype=np.float64)
    return (far * near / (far - (far - near) * d)).astype(np.float32)


@functools.lru_cache(maxsize=None)
def pybullet_data_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence PyBullet's C-level prints to stdout (they would garble the progress bar)."""
    try:
        fd = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)


# --------------------------------------------------------------------------- meshes
@functools.lru_cache(maxsize=64)
def load_obj(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices float64 V×3 and triangles int64 F×3 of a Wavefront OBJ (polygons fanned)."""
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    with open(path, "r", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                idx = []
                for tok in line.split()[1:]:
                    i = int(tok.split("/")[0])
                    idx.append(i - 1 if i > 0 else len(verts) + i)
                for k in range(1, len(idx) - 1):
                    faces.append([idx[0], idx[k], idx[k + 1]])
    return np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def mesh_arrays(verts: np.ndarray, faces: np.ndarray, uv_scale: float,
                smooth_deg: float = 40.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Unshared triangle soup with auto-smoothed normals and box-projected UVs.

    verts V×3 (metres, centred), faces F×3 → (vertices 3F×3, indices 3F, uvs 3F×2, normals 3F×3).
    A face keeps the smooth vertex normal unless it bends more than ``smooth_deg`` from the
    face normal (so boxes stay crisp and blobs smooth); UVs project each face on the plane
    of its dominant normal axis, ``uv_scale`` texture repeats per metre.
    """
    tri = verts[faces]  # F×3×3
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn_unit = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    corner_n = vn[faces]  # F×3×3
    bent = np.einsum("fkc,fc->fk", corner_n, fn_unit) < math.cos(math.radians(smooth_deg))
    corner_n = np.where(bent[..., None], fn_unit[:, None, :], corner_n)
    axis = np.argmax(np.abs(fn_unit), axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # F×2 coordinates to project on
    uv = np.take_along_axis(tri, keep[:, None, :].repeat(3, axis=1), axis=2) * uv_scale
    n = len(faces) * 3
    return (tri.reshape(n, 3), np.arange(n, dtype=np.int64), uv.reshape(n, 2), corner_n.reshape(n, 3))


# --------------------------------------------------------------------------- textures
def _hsv_colour(rng: np.random.Generator) -> np.ndarray:
    """A plausible object colour, float RGB in [0, 1]."""
    r = rng.random()
    if r < 0.12:
        v = rng.uniform(0.75, 0.98)
        return np.array([v, v, v]) * rng.uniform(0.95, 1.0, 3)  # white-ish
    if r < 0.2:
        v = rng.uniform(0.05, 0.25)
        return np.array([v, v, v])  # black-ish
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(0.25, 1.0) * 255, rng.uniform(0.3, 1.0) * 255]]], np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """float32 size×size in [0, 1]: bicubically upsampled random grid."""
    g = rng.random((cells, cells)).astype(np.float32)
    n = cv2.resize(g, (size, size), interpolation=cv2.INTER_CUBIC)
    n -= n.min()
    return n / max(float(n.max()), 1e-6)


def _palette(rng: np.random.Generator, k: int) -> list[np.ndarray]:
    return [_hsv_colour(rng) for _ in range(k)]


def _tex_stripes(rng: np.random.Generator, s: int) -> np.ndarray:
    cols = _palette(rng, int(rng.integers(2, 5)))
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)
    ang = rng.uniform(0, np.pi)
    t = (xx * np.cos(ang) + yy * np.sin(ang)) / rng.uniform(8, 48)
    idx = np.floor(t).astype(np.int64) % len(cols)
    return np.stack(cols)[idx]


def _tex_checker(rng: np.random.Generator, s: int) -> np.ndarray:
    a, b = _palette(rng, 2)
    c = int(rng.integers(8, 64))
    yy, xx = np.mgrid[0:s, 0:s]
    m = ((yy // c + xx // c) % 2).astype(bool)
    return np.where(m[..., None], a, b)


def _tex_blotches(rng: np.random.Generator, s: int) -> np.ndarray:
    cols = _palette(rng, int(rng.integers(2, 4)))
    n = _smooth_noise(rng, s, int(rng.integers(3, 10)))
    idx = np.minimum((n * len(cols)).astype(np.int64), len(cols) - 1)
    return np.stack(cols)[idx]


_LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 "


def _tex_label(rng: np.random.Generator, s: int) -> np.ndarray:
    """Packaging: a base colour, bands, a logo disc and lines of text."""
    base, band, ink, logo = _palette(rng, 4)
    img = np.ones((s, s, 3)) * base
    for _ in range(int(rng.integers(0, 3))):
        y0 = int(rng.integers(0, s - 8))
        img[y0:y0 + int(rng.integers(8, s // 3)), :] = band
    img8 = np.ascontiguousarray((img * 255).astype(np.uint8))
    if rng.random() < 0.6:
        c = (int(rng.integers(0, s)), int(rng.integers(0, s)))
        cv2.circle(img8, c, int(rng.integers(10, s // 4)), tuple(int(x) for x in logo * 255), -1, cv2.LINE_AA)
    for _ in range(int(rng.integers(1, 6))):
        txt = "".join(rng.choice(list(_LETTERS), size=int(rng.integers(3, 12))))
        scale = rng.uniform(0.4, 2.0)
        org = (int(rng.integers(0, s // 2)), int(rng.integers(20, s)))
        col = tuple(int(x) for x in (ink if rng.random() < 0.7 else band) * 255)
        cv2.putText(img8, txt, org, int(rng.choice([0, 1, 2, 3, 4])), scale, col, int(rng.integers(1, 4)), cv2.LINE_AA)
    return img8.astype(np.float64) / 255.0


def _tex_noise(rng: np.random.Generator, s: int) -> np.ndarray:
    base = _hsv_colour(rng)
    n = 0.6 * _smooth_noise(rng, s, int(rng.integers(4, 32))) + 0.4 * rng.random((s, s))
    amp = rng.uniform(0.05, 0.3)
    return np.clip(base * (1 - amp + amp * 2 * n[..., None]), 0, 1)


def _tex_wood(rng: np.random.Generator, s: int) -> np.ndarray:
    hsv = np.array([[[rng.uniform(8, 22), rng.uniform(0.3, 0.8) * 255, rng.uniform(0.35, 0.9) * 255]]], np.uint8)
    base = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)
    warp = _smooth_noise(rng, s, 4) * rng.uniform(10, 40)
    grain = 0.5 + 0.5 * np.sin((yy + warp) / rng.uniform(2, 8))
    fine = rng.random((s, s)) * 0.15
    shade = 0.75 + 0.2 * grain + fine
    return np.clip(base * shade[..., None], 0, 1)


_OBJECT_PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "immunohistochemistry", "hubble_deep_field", "camera",
                  "coins", "page", "text", "colorwheel", "tex256.png", "duckCM.png", "jenga/jenga.png",
                  "domino/domino.jpg", "laikago/laikago_tex.jpg", "uvmap.png")
_SURFACE_PHOTOS = ("brick", "grass", "gravel", "moon", "table/table.png", "tray/tray.jpg")


# pybullet_data is zlib as a whole; the Stanford bunny keeps its own terms (and is a test-split object)
MESH_LICENCES = {"bunny": "Stanford 3D Scanning Repository terms (research use; non-commercial without permission)"}


def default_style_assets(split: str = "train") -> list[dict[str, Any]]:
    """What a default-style scene of ``split`` may draw on, by source and licence (every frame's
    ``meta["assets"]``, read by ``rice train`` to state its weights' licence; ``rice_engine.train.provenance``)."""
    from .packaging import skimage_sources

    photos = list(_OBJECT_PHOTOS + _SURFACE_PHOTOS)
    meshes = sorted(n for n, v in SHIPPED_MESHES.items() if v[2] == split)
    own = [{"source": "pybullet_data", "licence": MESH_LICENCES[n], "items": [n]} for n in meshes if n in MESH_LICENCES]
    return [{"source": "pybullet_data", "licence": "zlib (pybullet_data)",
             "items": ["random_urdfs", *(n for n in meshes if n not in MESH_LICENCES)] + [n for n in photos if "." in n]},
            *own,
            {"source": "procedural", "licence": "generated (rice_engine)",
             "items": ["primitives", *sorted((set(OBJECT_TEXTURES) | set(SURFACE_TEXTURES)) - {"photo", "surface_photo"}),
                       "OpenCV Hershey fonts"]},
            *skimage_sources([n for n in photos if "." not in n])]


@functools.lru_cache(maxsize=None)
def _photo(name: str) -> Optional[np.ndarray]:
    """uint8 RGB photo/texture bundled with scikit-image (a name) or pybullet_data (a path); no download."""
    if "." in name:
        p = pybullet_data_dir() / name
        img = cv2.imread(str(p), cv2.IMREAD_COLOR) if p.is_file() else None
        return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    import skimage.data as skd

    try:
        a = getattr(skd, name)()
    except Exception:  # a data file missing from this install
        return None
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    return np.ascontiguousarray(a[..., :3].astype(np.uint8))


def _photo_crop(rng: np.random.Generator, s: int, names: tuple[str, ...]) -> np.ndarray:
    srcs = [a for a in (_photo(n) for n in names) if a is not None]
    src = srcs[int(rng.integers(len(srcs)))]
    h, w = src.shape[:2]
    c = int(rng.integers(min(h, w) // 3, min(h, w) + 1))
    y0, x0 = int(rng.integers(0, h - c + 1)), int(rng.integers(0, w - c + 1))
    img = cv2.resize(src[y0:y0 + c, x0:x0 + c], (s, s), interpolation=cv2.INTER_AREA).astype(np.float64) / 255.0
    if rng.random() < 0.5:
        img = np.clip(img * (0.5 + _hsv_colour(rng)), 0, 1)
    return img


def _tex_photo(rng: np.random.Generator, s: int) -> np.ndarray:
    return _photo_crop(rng, s, _OBJECT_PHOTOS)


def _tex_surface_photo(rng: np.random.Generator, s: int) -> np.ndarray:
    return _photo_crop(rng, s, _SURFACE_PHOTOS)


def _tex_plain(rng: np.random.Generator, s: int) -> np.ndarray:
    """Surfaces: a muted colour with faint noise (laminate, painted walls, cloth)."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(0.0, 0.5) * 255, rng.uniform(0.25, 0.95) * 255]]], np.uint8)
    base = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    n = 0.5 * _smooth_noise(rng, s, int(rng.integers(4, 32))) + 0.5 * rng.random((s, s))
    amp = rng.uniform(0.02, 0.12)
    return np.clip(base * (1 - amp + amp * 2 * n[..., None]), 0, 1)


OBJECT_TEXTURES = {"stripes": _tex_stripes, "checker": _tex_checker, "blotches": _tex_blotches,
                   "label": _tex_label, "noise": _tex_noise, "photo": _tex_photo}
OBJECT_TEXTURE_WEIGHTS = {"stripes": 0.12, "checker": 0.06, "blotches": 0.12, "label": 0.35, "noise": 0.15, "photo": 0.2}
SURFACE_TEXTURES = {"wood": _tex_wood, "plain": _tex_plain, "surface_photo": _tex_surface_photo, "noise": _tex_noise,
                    "blotches": _tex_blotches}
SURFACE_TEXTURE_WEIGHTS = {"wood": 0.3, "plain": 0.37, "surface_photo": 0.2, "noise": 0.08, "blotches": 0.05}


def _choose(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    p = np.array([weights[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def make_texture(rng: np.random.Generator, kind: str, size: int = 256) -> np.ndarray:
    """uint8 size×size×3 RGB texture of the given kind (see OBJECT/SURFACE_TEXTURES)."""
    fn = {**OBJECT_TEXTURES, **SURFACE_TEXTURES}[kind]
    return (np.clip(fn(rng, size), 0, 1) * 255).astype(np.uint8)


# --------------------------------------------------------------------------- scene contents
@dataclass
class ObjectSpec:
    """One object to drop: a primitive or a mesh, its size in metres and its look."""

    name: str
    kind: str  # box | cylinder | sphere | ellipsoid | capsule | random_urdf | mesh
    dims: tuple[float, ...]  # box half extents / (radius, length) / (radius,) / ellipsoid semi-axes / mesh scale
    mesh: Optional[str] = None  # visual OBJ path for mesh kinds
    collision: Optional[str] = None  # collision OBJ path (None = convex hull of the visual)
    colour: tuple[float, float, float] = (0.5, 0.5, 0.5)
    texture: Optional[str] = None  # texture kind, or None for a plain colour
    uv_scale: float = 8.0


def _mesh_extent(path: str) -> tuple[np.ndarray, np.ndarray]:
    v, _ = load_obj(path)
    lo, hi = v.min(axis=0), v.max(axis=0)
    return (lo + hi) / 2, hi - lo


def sample_object(rng: np.random.Generator, cfg: SynthConfig) -> ObjectSpec:
    """Draw one object of a random kind from the split's object set."""
    kind = _choose(rng, cfg.kind_weights)
    smin, smax = cfg.object_size
    colour = tuple(float(c) for c in _hsv_colour(rng))
    texture = _choose(rng, OBJECT_TEXTURE_WEIGHTS) if rng.random() < cfg.texture_prob else None
    uv_scale = float(rng.uniform(3, 15))
    common = dict(colour=colour, texture=texture, uv_scale=uv_scale)
    if kind == "box":  # product boxes: one side often thin
        dims = np.sort(rng.uniform(max(smin, 0.03), min(smax, 0.22), 3))
        if rng.random() < 0.4:
            dims[0] = rng.uniform(max(smin, 0.02), 0.06)
        rng.shuffle(dims)
        return ObjectSpec("box", "box", tuple(float(d) / 2 for d in dims), **common)
    if kind == "cylinder":  # cans, bottles, cups
        r = rng.uniform(0.02, 0.055)
        h = rng.uniform(max(smin, 0.04), min(smax, 0.22))
        return ObjectSpec("cylinder", "cylinder", (float(r), float(h)), **common)
    if kind == "sphere":  # fruit, balls
        return ObjectSpec("sphere", "sphere", (float(rng.uniform(max(smin / 2, 0.02), 0.06)),), **common)
    if kind == "ellipsoid":
        axes = rng.uniform(max(smin / 2, 0.015), 0.07, 3)
        path = str(pybullet_data_dir() / "sphere_smooth.obj")
        return ObjectSpec("ellipsoid", "ellipsoid", tuple(float(a) for a in axes), mesh=path, **common)
    if kind == "capsule":  # markers, bananas-ish
        r = rng.uniform(0.012, 0.035)
        length = rng.uniform(0.03, 0.14)
        return ObjectSpec("capsule", "capsule", (float(r), float(length)), **common)
    if kind == "random_urdf":
        idx = int(rng.choice(np.asarray(RANDOM_URDF_SPLIT[cfg.split])))
        path = str(pybullet_data_dir() / "random_urdfs" / f"{idx:03d}" / f"{idx:03d}.obj")
        size = math.exp(rng.uniform(math.log(max(smin, 0.04)), math.log(min(smax, 0.2))))
        _, ext = _mesh_extent(path)
        scale = size / float(ext.max())
        return ObjectSpec(f"random_urdf_{idx:03d}", "random_urdf", (scale,), mesh=path, **common)
    # shipped meshes of this split
    names = sorted(n for n, v in SHIPPED_MESHES.items() if v[2] == cfg.split)
    name = names[int(rng.integers(len(names)))]
    vis, col, _, (lo, hi) = SHIPPED_MESHES[name]
    path = str(pybullet_data_dir() / vis)
    size = rng.uniform(lo, hi)
    _, ext = _mesh_extent(path)
    return ObjectSpec(name, "mesh", (size / float(ext.max()),), mesh=path,
                      collision=str(pybullet_data_dir() / col) if col else None, **common)


def _rgba(c: tuple[float, float, float] | np.ndarray) -> list[float]:
    return [float(c[0]), float(c[1]), float(c[2]), 1.0]


def create_body(pb: Any, spec: ObjectSpec, pos: list[float], orn: list[float], tex_id: int) -> tuple[int, float]:
    """Create the object in the simulation; returns (body id, radius of its bounding sphere)."""
    import pybullet as p

    colour = [1.0, 1.0, 1.0] if tex_id >= 0 else list(spec.colour)
    if spec.kind == "box":
        he = list(spec.dims)
        vs = pb.createVisualShape(p.GEOM_BOX, halfExtents=he, rgbaColor=_rgba(colour))
        cs = pb.createCollisionShape(p.GEOM_BOX, halfExtents=he)
        radius, vol = float(np.linalg.norm(he)), 8 * he[0] * he[1] * he[2]
    elif spec.kind in ("cylinder", "capsule"):
        geom = p.GEOM_CYLINDER if spec.kind == "cylinder" else p.GEOM_CAPSULE
        r, length = spec.dims
        vs = pb.createVisualShape(geom, radius=r, length=length, rgbaColor=_rgba(colour))
        cs = pb.createCollisionShape(geom, radius=r, height=length)
        radius, vol = math.hypot(r, length / 2 + (r if spec.kind == "capsule" else 0)), math.pi * r * r * length
    elif spec.kind == "sphere":
        (r,) = spec.dims
        vs = pb.createVisualShape(p.GEOM_SPHERE, radius=r, rgbaColor=_rgba(colour))
        cs = pb.createCollisionShape(p.GEOM_SPHERE, radius=r)
        radius, vol = r, 4 / 3 * math.pi * r**3
    else:  # meshes: our own visual arrays (UVs for textures), hull or file collision
        assert spec.mesh is not None
        v, f = load_obj(spec.mesh)
        centre, ext = _mesh_extent(spec.mesh)
        if spec.kind == "ellipsoid":
            scale = np.asarray(spec.dims) / (ext / 2)
        else:
            scale = np.full(3, spec.dims[0])
        verts = (v - centre) * scale
        va, ia, uva, na = mesh_arrays(verts, f, spec.uv_scale)
        vs = pb.createVisualShape(p.GEOM_MESH, vertices=va.tolist(), indices=ia.tolist(), uvs=uva.tolist(),
                                  normals=na.tolist(), rgbaColor=_rgba(colour))
        if spec.collision:
            cs = pb.createCollisionShape(p.GEOM_MESH, fileName=spec.collision, meshScale=scale.tolist(),
                                         collisionFramePosition=(-centre * scale).tolist())
        else:
            hull = np.unique(np.round(verts, 6), axis=0)
            cs = pb.createCollisionShape(p.GEOM_MESH, vertices=hull.tolist())
        half = ext * scale / 2
        radius, vol = float(np.linalg.norm(half)), float(np.prod(2 * half)) * 0.5
    mass = float(np.clip(500.0 * vol, 0.02, 2.0))
    body = pb.createMultiBody(baseMass=mass, baseCollisionShapeIndex=cs, baseVisualShapeIndex=vs,
                              basePosition=pos, baseOrientation=orn)
    if tex_id >= 0:
        pb.changeVisualShape(body, -1, textureUniqueId=tex_id)
    return body, radius


@dataclass
class Scene:
    """What one settled scene holds."""

    objects: list[tuple[int, ObjectSpec]]  # (body id, spec), in drop order
    static_ids: set[int]
    table_size: tuple[float, float]
    centre: np.ndarray  # xy of the clutter
    light: dict[str, Any]


def _static_box(pb: Any, half: list[float], pos: list[float], colour: list[float], tex_id: int,
                collide: bool = True) -> int:
    import pybullet as p

    vs = pb.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=_rgba(colour))
    cs = pb.createCollisionShape(p.GEOM_BOX, halfExtents=half) if collide else -1
    b = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=cs, baseVisualShapeIndex=vs, basePosition=pos)
    if tex_id >= 0:
        pb.changeVisualShape(b, -1, textureUniqueId=tex_id)
    return b


def drop_fence(pb, rng: np.random.Generator, tx: float, ty: float, side: float) -> tuple[float, float, list[int]]:
    """Invisible walls around a ``side``-metre square at a random place on a tx × ty table, into
    which objects are dropped: (centre x, centre y, the walls' body ids)."""
    import pybullet as p

    cx = float(rng.uniform(-(tx / 2 - side / 2 - 0.05), tx / 2 - side / 2 - 0.05)) if tx > side + 0.1 else 0.0
    cy = float(rng.uniform(-(ty / 2 - side / 2 - 0.05), ty / 2 - side / 2 - 0.05)) if ty > side + 0.1 else 0.0
    fence = []
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        half = [0.01, side / 2 + 0.02, 0.5] if sx else [side / 2 + 0.02, 0.01, 0.5]
        cs = pb.createCollisionShape(p.GEOM_BOX, halfExtents=half)
        fence.append(pb.createMultiBody(0, cs, -1, [cx + sx * (side / 2 + 0.01), cy + sy * (side / 2 + 0.01), 0.5]))
    return cx, cy, fence


def build_scene(pb: Any, cfg: SynthConfig, rng: np.random.Generator, texdir: Path) -> Scene:
    """Room, table and settled clutter in the connected client ``pb``; table top at z = 0."""
    pb.resetSimulation()
    pb.setGravity(0, 0, -9.81)
    pb.setPhysicsEngineParameter(deterministicOverlappingPairs=1)

    def texture(kind: str, size: int = 256) -> int:
        path = texdir / f"tex_{len(list(texdir.iterdir())):03d}.png"
        cv2.imwrite(str(path), cv2.cvtColor(make_texture(rng, kind, size), cv2.COLOR_RGB2BGR))
        return pb.loadTexture(str(path))

    static: set[int] = set()
    # room: floor and walls (table height 0.7–0.8 m)
    floor_z = -rng.uniform(0.7, 0.8)
    room = rng.uniform(2.0, 4.0)
    floor_tex = texture(_choose(rng, SURFACE_TEXTURE_WEIGHTS), 512)
    static.add(_static_box(pb, [room, room, 0.01], [0, 0, floor_z - 0.01], [1, 1, 1], floor_tex, collide=False))
    wall_tex = texture(_choose(rng, SURFACE_TEXTURE_WEIGHTS), 512)
    wall_h = 3.0
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        half = [0.01, room, wall_h / 2] if sx else [room, 0.01, wall_h / 2]
        static.add(_static_box(pb, half, [sx * room, sy * room, floor_z + wall_h / 2], [1, 1, 1], wall_tex, collide=False))
    # table: a textured slab on four legs
    tx, ty = float(rng.uniform(0.9, 1.8)), float(rng.uniform(0.7, 1.3))
    thick = float(rng.uniform(0.02, 0.05))
    table_tex = texture(_choose(rng, SURFACE_TEXTURE_WEIGHTS), 512)
    table_col = [1, 1, 1] if rng.random() < 0.8 else list(_hsv_colour(rng))
    static.add(_static_box(pb, [tx / 2, ty / 2, thick / 2], [0, 0, -thick / 2], table_col, table_tex))
    leg_col = list(_hsv_colour(rng))
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg_h = -floor_z - thick
            static.add(_static_box(pb, [0.025, 0.025, leg_h / 2], [sx * (tx / 2 - 0.06), sy * (ty / 2 - 0.06), floor_z + leg_h / 2],
                                   leg_col, -1, collide=False))

    # clutter: drop objects one after another into a tight square with invisible walls
    side = float(rng.uniform(*cfg.drop_side))
    cx, cy, fence = drop_fence(pb, rng, tx, ty, side)
    n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    n_tex = max(3, n // 3)
    tex_kinds = [_choose(rng, OBJECT_TEXTURE_WEIGHTS) for _ in range(n_tex)]
    tex_ids = {k: [] for k in OBJECT_TEXTURES}  # texture kind → loaded ids (shared by a few objects)
    for k in tex_kinds:
        tex_ids[k].append(texture(k))
    objects: list[tuple[int, ObjectSpec]] = []
    top = 0.0
    for _ in range(n):
        spec = sample_object(rng, cfg)
        tid = -1
        if spec.texture is not None:
            pool = tex_ids[spec.texture] or [i for ids in tex_ids.values() for i in ids]
            tid = int(pool[int(rng.integers(len(pool)))])
        q = pb.getQuaternionFromEuler(rng.uniform(-np.pi, np.pi, 3).tolist())
        margin = min(0.05, side / 4)
        pos = [cx + float(rng.uniform(-side / 2 + margin, side / 2 - margin)),
               cy + float(rng.uniform(-side / 2 + margin, side / 2 - margin)), 0.0]
        body, radius = create_body(pb, spec, pos, q, tid)
        pos[2] = top + radius + 0.01
        pb.resetBasePositionAndOrientation(body, pos, q)
        round_kind = spec.kind in ("sphere", "cylinder", "capsule", "ellipsoid")
        pb.changeDynamics(body, -1, lateralFriction=float(rng.uniform(0.5, 1.0)),
                          rollingFriction=0.003 if round_kind else 0.0005, spinningFriction=0.003,
                          linearDamping=0.1, angularDamping=0.3 if round_kind else 0.1)
        objects.append((body, spec))
        for _ in range(30):
            pb.stepSimulation()
        top = max(pb.getAABB(b)[1][2] for b, _ in objects)
    for _ in range(cfg.settle_steps // 2):
        pb.stepSimulation()
    for f in fence:
        pb.removeBody(f)
    for _ in range(cfg.settle_steps):
        pb.stepSimulation()
    kept = []
    for body, spec in objects:
        pos, _ = pb.getBasePositionAndOrientation(body)
        if pos[2] < -0.02 or abs(pos[0]) > tx / 2 or abs(pos[1]) > ty / 2:
            pb.removeBody(body)  # fell off the table
        else:
            kept.append((body, spec))
    centre = np.mean([pb.getBasePositionAndOrientation(b)[0][:2] for b, _ in kept], axis=0) if kept else np.array([cx, cy])
    el = math.radians(rng.uniform(35, 85))
    az = rng.uniform(0, 2 * np.pi)
    light = {
        "lightDirection": [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)],
        "lightColor": (1.0 - rng.uniform(0, 0.15, 3)).tolist(),
        "lightDistance": float(rng.uniform(2.0, 5.0)),
        "lightAmbientCoeff": float(rng.uniform(0.25, 0.6)),
        "lightDiffuseCoeff": float(rng.uniform(0.35, 0.8)),
        "lightSpecularCoeff": float(rng.uniform(0.0, 0.3)),
        "shadow": int(rng.random() < cfg.shadow_prob),
    }
    return Scene(kept, static, (tx, ty), np.asarray(centre, dtype=np.float64), light)


# --------------------------------------------------------------------------- cameras
def look_at(pb: Any, eye: np.ndarray, target: np.ndarray, roll_deg: float) -> tuple[list[float], np.ndarray]:
    """(PyBullet view matrix, 4×4 world_from_camera with x right, y down, z forward)."""
    fwd = (target - eye) / np.linalg.norm(target - eye)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    up_c = np.cross(right, fwd)
    r = math.radians(roll_deg)
    up_r = math.cos(r) * up_c + math.sin(r) * right
    view = pb.computeViewMatrix(eye.tolist(), target.tolist(), up_r.tolist())
    gl_from_world = np.asarray(view, dtype=np.float64).reshape(4, 4).T  # column-major
    cam_from_world = np.diag([1.0, -1.0, -1.0, 1.0]) @ gl_from_world
    return list(view), np.linalg.inv(cam_from_world)


def project(points: np.ndarray, world_from_camera: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """World points N×3 → (pixels N×2 (u, v), z N)."""
    cam_from_world = np.linalg.inv(world_from_camera)
    pc = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = np.stack([intr.fx * pc[:, 0] / zs + intr.cx, intr.fy * pc[:, 1] / zs + intr.cy], axis=1)
    return uv, z


def sample_camera(pb: Any, cfg: SynthConfig, rng: np.random.Generator, scene: Scene, view_index: int,
                  az0: float, intr: Intrinsics) -> tuple[list[float], np.ndarray, dict[str, Any]]:
    """A robot-like view of the clutter: pulled back until nearly all objects are well inside.

    Returns (view matrix, 4×4 world_from_camera, camera info for meta.json).
    """
    target = np.array([scene.centre[0], scene.centre[1], 0.0]) + np.r_[rng.normal(0, 0.03, 2), rng.uniform(0.0, 0.05)]
    az = az0 + 2 * np.pi * view_index / cfg.views + rng.uniform(-0.4, 0.4)
    el = math.radians(rng.uniform(*cfg.cam_elevation_deg))
    lo, hi = cfg.cam_distance
    dist = float(lo + (hi - lo) * rng.beta(1.2, 2.5))  # mostly close; pulled back below as needed
    roll = float(rng.uniform(-4, 4))
    centres = np.array([pb.getBasePositionAndOrientation(b)[0] for b, _ in scene.objects]).reshape(-1, 3)
    corners = np.array([[(lo[0], hi[0])[i & 1], (lo[1], hi[1])[(i >> 1) & 1], (lo[2], hi[2])[i >> 2]]
                        for lo, hi in (pb.getAABB(b) for b, _ in scene.objects) for i in range(8)]).reshape(-1, 3)

    def inside(pts: np.ndarray, wfc: np.ndarray, margin: float) -> np.ndarray:
        uv, z = project(pts, wfc, intr)
        mx, my = margin * cfg.width, margin * cfg.height
        return (z > 0) & (uv[:, 0] > mx) & (uv[:, 0] < cfg.width - mx) & (uv[:, 1] > my) & (uv[:, 1] < cfg.height - my)

    while True:
        eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        view, wfc = look_at(pb, eye, target, roll)
        if len(centres) == 0 or dist >= cfg.cam_distance[1]:
            break
        if inside(centres, wfc, 0.08).mean() >= 0.97 and inside(corners, wfc, 0.02).mean() >= 0.95:
            break
        dist = min(dist * 1.05, cfg.cam_distance[1])
    info = {"eye": eye.tolist(), "target": target.tolist(), "distance": dist, "elevation_deg": math.degrees(el),
            "azimuth_deg": math.degrees(az) % 360, "roll_deg": roll, "world_from_camera": wfc.tolist()}
    return view, wfc, info


# --------------------------------------------------------------------------- rendering
def render_view(pb: Any, cfg: SynthConfig, scene: Scene, view: list[float], rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
    """(rgb uint8 H×W×3, depth float32 m H×W, labels uint16 H×W, per-label object info)."""
    import pybullet as p

    w, h = cfg.width, cfg.height
    proj = pb.computeProjectionMatrixFOV(cfg.fov_deg, w / h, cfg.near, cfg.far)
    _, _, rgba, dbuf, seg = pb.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER, **scene.light)
    rgb = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3])
    seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
    depth = depth_buffer_to_z(np.asarray(dbuf).reshape(h, w), cfg.near, cfg.far)
    depth[seg < 0] = 0.0  # nothing rendered there
    # auto-exposure, as a real camera: bright parts of the frame end up near the top of the range
    luma = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    gain = float(np.clip(rng.uniform(*cfg.exposure_target) / max(float(np.percentile(luma, 95)), 1.0), 0.8, 2.5))
    if abs(gain - 1.0) > 1e-3:
        rgb = np.clip(np.round(rgb.astype(np.float32) * gain), 0, 255).astype(np.uint8)
    sigma = float(rng.uniform(*cfg.blur_sigma))
    if sigma > 0:
        rgb = cv2.GaussianBlur(rgb, (0, 0), sigma)
    labels = np.zeros((h, w), dtype=np.uint16)
    objects = []
    body_to_index = {b: i for i, (b, _) in enumerate(scene.objects)}
    ids, counts = np.unique(seg[seg >= 0], return_counts=True)
    area = dict(zip(ids.tolist(), counts.tolist()))
    for body, spec in scene.objects:  # label order = drop order
        a = area.get(body, 0)
        if a < cfg.min_area:
            continue
        lab = len(objects) + 1
        labels[seg == body] = lab
        objects.append({"label": lab, "object": body_to_index[body], "name": spec.name, "kind": spec.kind,
                        "area": int(a), "texture": spec.texture})
    return rgb, depth, labels, objects


def generate_default_scene(cfg: SynthConfig, index: int, out: Path) -> dict[str, Any]:
    """Simulate and render default-style scene ``index`` into ``out/scene_XXXXXX``; returns a summary.
    (``rice_engine.data.scenes.generate_scene`` runs the scene of any style.)"""
    import pybullet as p
    from pybullet_utils import bullet_client

    rng = scene_rng(cfg.seed, cfg.split, index)
    intr = tiny_intrinsics(cfg.width, cfg.height, cfg.fov_deg)
    sdir = scene_dir(out, index)
    t0 = time.perf_counter()
    with _quiet_stdout():
        pb = bullet_client.BulletClient(connection_mode=p.DIRECT)
    try:
        with tempfile.TemporaryDirectory(prefix="rice_synth_") as tmp:
            scene = build_scene(pb, cfg, rng, Path(tmp))
            az0 = float(rng.uniform(0, 2 * np.pi))
            n_labels = []
            for v in range(cfg.views):
                view, wfc, cam = sample_camera(pb, cfg, rng, scene, v, az0, intr)
                rgb, depth, labels, objs = render_view(pb, cfg, scene, view, rng)
                extra = {
                    "synth": {"generator_version": GENERATOR_VERSION, "split": cfg.split, "seed": cfg.seed,
                              "scene": index, "view": v, "num_scene_objects": len(scene.objects)},
                    "camera": cam,
                    "table": {"height": 0.0, "size": list(scene.table_size)},
                    "lighting": scene.light,
                    "objects": objs,
                    "assets": default_style_assets(cfg.split),
                }
                write_frame(sdir / f"view_{v}", Frame(rgb=rgb, depth=depth, intrinsics=intr), labels=labels,
                            extra_meta=extra)
                n_labels.append(len(objs))
    finally:
        pb.disconnect()
    return {"scene": index, "objects": len(scene.objects), "labels_per_view": n_labels,
            "seconds": time.perf_counter() - t0}
