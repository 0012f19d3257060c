"""The ``realistic`` synth style: tabletop scenes as robots see them.

``rice data synth --style realistic`` builds each scene from scanned products and models from the
asset cache (``rice data assets``; held-out assets for ``--split test``), procedurally generated
packaging covered in printed labels (``rice_engine.data.packaging``) and some of the default style's
objects, on tables and in rooms with photo textures (wood, laminate, tile, cloth, paper), with flat
distractors on the table (paper sheets, place mats, magazines: background) and furniture-like
distractors around it, varied lighting, cameras at the heights, tilts and intrinsics of common sensors
and the sensors' depth and colour defects (``rice_engine.data.sensors``).

Without an asset cache the style still runs, from generated packaging, procedural surfaces and the
default style's objects (``meta.json`` then lists no asset sources).

Output is the default style's frame folders; ``meta.json`` adds ``sensor`` (name, intrinsics, depth
model, hole statistics, colour effects), ``assets`` (the sources and licences used in the scene),
``distractors`` and, per object, ``source`` / ``licence`` / ``asset``. Labels: 0 = table, room and
distractors; 1..N = visible objects. Depth has holes (0) like a real sensor's, also on objects.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional

import cv2
import numpy as np

from ..types import Frame
from .frame_format import write_frame
from .sensors import SENSOR_WEIGHTS, SENSORS, Sensor, projection_matrix, sensor_depth, sensor_rgb

if TYPE_CHECKING:
    from .packaging import LabelResources

STYLE_VERSION = 1
# what each scene object is drawn from, with and without an asset cache
SOURCE_WEIGHTS = {"scanned": 0.35, "packaging": 0.45, "primitive": 0.20}
SOURCE_WEIGHTS_NO_ASSETS = {"packaging": 0.7, "primitive": 0.3}
TABLE_CATEGORIES = {"wood": 0.35, "tile": 0.1, "stone": 0.1, "cloth": 0.15, "laminate": 0.15, "paper": 0.05,
                    "metal": 0.05, "plaster": 0.05}
ROOM_CATEGORIES = {"plaster": 0.4, "brick": 0.1, "tile": 0.2, "wood": 0.2, "stone": 0.1}
SHINY_WORDS = ("metal", "steel", "pot", "pan", "glass", "bottle", "porcelain", "ceramic", "ramekin", "plate", "can")
PROCEDURAL_LICENCE = "generated (rice_engine)"


def _choose(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    p = np.array([weights[n] for n in names], float)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


# --------------------------------------------------------------------------- surfaces
def _tex_cloth(rng: np.random.Generator, s: int) -> np.ndarray:
    from .packaging import palette

    base = palette(rng, 3)[0] * rng.uniform(0.6, 1.0)
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)
    period = rng.uniform(3, 8)
    weave = 0.5 + 0.25 * np.sin(2 * np.pi * xx / period) * np.sign(np.sin(2 * np.pi * yy / period))
    img = base * (0.8 + 0.3 * weave[..., None]) * (0.93 + 0.07 * rng.random((s, s, 1)))
    if rng.random() < 0.4:  # checked / striped table cloth
        a = rng.uniform(20, 80)
        m = ((xx // a + (yy // a if rng.random() < 0.6 else 0)) % 2).astype(bool)
        img = np.where(m[..., None], img, img * rng.uniform(0.3, 0.7) + 0.3 * palette(rng, 3)[1])
    return np.clip(img, 0, 1)


def _tex_paper(rng: np.random.Generator, s: int) -> np.ndarray:
    v = rng.uniform(0.8, 0.97)
    tint = np.array([1.0, rng.uniform(0.96, 1.0), rng.uniform(0.88, 1.0)])
    fibres = cv2.GaussianBlur(rng.random((s, s)).astype(np.float32), (0, 0), rng.uniform(0.6, 1.5))
    return np.clip(v * tint * (0.95 + 0.08 * fibres[..., None]), 0, 1)


def procedural_surface(rng: np.random.Generator, category: str, s: int = 512) -> np.ndarray:
    """uint8 s×s×3 RGB: a generated surface of ``category`` (wood, laminate, cloth, paper, …)."""
    from .synth import make_texture

    if category == "cloth":
        return (_tex_cloth(rng, s) * 255).astype(np.uint8)
    if category == "paper":
        return (_tex_paper(rng, s) * 255).astype(np.uint8)
    kind = {"wood": "wood", "laminate": "plain", "plaster": "plain", "metal": "noise", "tile": "plain",
            "stone": "noise", "brick": "surface_photo"}.get(category, "plain")
    img = make_texture(rng, kind, s)
    if category == "tile":  # grout lines
        step = int(rng.integers(s // 8, s // 3))
        g = tuple(int(x) for x in (img.mean(axis=(0, 1)) * rng.uniform(0.5, 0.8)))
        for k in range(0, s, step):
            cv2.line(img, (k, 0), (k, s), g, 2)
            cv2.line(img, (0, k), (s, k), g, 2)
    return img


@dataclass
class SurfacePick:
    image: np.ndarray  # uint8 RGB
    info: dict[str, Any]


def pick_surface(rng: np.random.Generator, textures: list[dict[str, Any]], weights: dict[str, float],
                 size: int = 512) -> SurfacePick:
    """A photo texture of a category drawn from ``weights`` (a random crop, rotation and tint), or a
    procedural one when the cache has none of that category (laminate is always procedural)."""
    cat = _choose(rng, weights)
    pool = [t for t in textures if t.get("category") == cat]
    if pool and rng.random() < 0.85:
        t = pool[int(rng.integers(len(pool)))]
        img = cv2.imread(t["path"], cv2.IMREAD_COLOR)
        if img is not None:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            h, w = img.shape[:2]
            c = int(rng.integers(max(16, min(h, w) // 2), min(h, w) + 1))
            y0, x0 = int(rng.integers(0, h - c + 1)), int(rng.integers(0, w - c + 1))
            img = cv2.resize(img[y0:y0 + c, x0:x0 + c], (size, size), interpolation=cv2.INTER_AREA)
            img = np.ascontiguousarray(np.rot90(img, int(rng.integers(4))))
            img = np.clip(img.astype(np.float32) * rng.uniform(0.8, 1.15, 3), 0, 255).astype(np.uint8)
            return SurfacePick(img, {"category": cat, "texture": t["id"], "source": t["source"], "licence": t["licence"]})
    return SurfacePick(procedural_surface(rng, cat, size), {"category": cat, "texture": f"procedural/{cat}",
                                                            "source": "procedural", "licence": PROCEDURAL_LICENCE})


# --------------------------------------------------------------------------- bodies
def _box_arrays(half: np.ndarray, repeats_per_m: float) -> tuple[list, list, list, list]:
    """A box mesh (vertices, indices, uvs, normals) whose UVs repeat the texture every 1/repeats_per_m m."""
    hx, hy, hz = (float(x) for x in half)
    faces = [  # (normal axis, sign, corners)
        ((0, 0, 1), [(-hx, -hy, hz), (hx, -hy, hz), (hx, hy, hz), (-hx, hy, hz)], (2 * hx, 2 * hy)),
        ((0, 0, -1), [(-hx, hy, -hz), (hx, hy, -hz), (hx, -hy, -hz), (-hx, -hy, -hz)], (2 * hx, 2 * hy)),
        ((0, -1, 0), [(-hx, -hy, -hz), (hx, -hy, -hz), (hx, -hy, hz), (-hx, -hy, hz)], (2 * hx, 2 * hz)),
        ((0, 1, 0), [(hx, hy, -hz), (-hx, hy, -hz), (-hx, hy, hz), (hx, hy, hz)], (2 * hx, 2 * hz)),
        ((1, 0, 0), [(hx, -hy, -hz), (hx, hy, -hz), (hx, hy, hz), (hx, -hy, hz)], (2 * hy, 2 * hz)),
        ((-1, 0, 0), [(-hx, hy, -hz), (-hx, -hy, -hz), (-hx, -hy, hz), (-hx, hy, hz)], (2 * hy, 2 * hz)),
    ]
    verts, idx, uvs, normals = [], [], [], []
    for n, corners, (a, b) in faces:
        base = len(verts)
        ua, vb = max(a * repeats_per_m, 1e-3), max(b * repeats_per_m, 1e-3)
        verts += corners
        uvs += [(0, 0), (ua, 0), (ua, vb), (0, vb)]
        normals += [n] * 4
        idx += [base, base + 1, base + 2, base, base + 2, base + 3]
    return verts, idx, uvs, normals


def _textured_box(pb: Any, half: list[float], pos: list[float], tex_id: int, repeats_per_m: float, collide: bool,
                  orn: Optional[list[float]] = None, colour: Optional[list[float]] = None) -> int:
    import pybullet as p

    v, i, uv, n = _box_arrays(np.asarray(half), repeats_per_m)
    vs = pb.createVisualShape(p.GEOM_MESH, vertices=v, indices=i, uvs=uv, normals=n,
                              rgbaColor=(colour or [1, 1, 1]) + [1])
    cs = pb.createCollisionShape(p.GEOM_BOX, halfExtents=half) if collide else -1
    b = pb.createMultiBody(0, cs, vs, basePosition=pos, baseOrientation=orn or [0, 0, 0, 1])
    if tex_id >= 0:
        pb.changeVisualShape(b, -1, textureUniqueId=tex_id)
    return b


@dataclass
class SceneObject:
    body: int
    name: str
    kind: str  # scanned | packaging:<box|can|…> | <default-style kind>
    source: str
    licence: str
    asset: Optional[str] = None
    shiny: bool = False
    texture: Optional[str] = None
    far: bool = False  # placed away from the main clutter
    twin_of: Optional[int] = None  # body of the object this one is an identical copy of (SynthConfig.twins)


@dataclass
class RealisticScene:
    objects: list[SceneObject]
    table_size: tuple[float, float]
    centre: np.ndarray
    light: dict[str, Any]
    surfaces: dict[str, Any]
    distractors: list[dict[str, Any]] = field(default_factory=list)
    labels: Optional["LabelResources"] = None  # what its printed labels were drawn from


def label_resources(cfg: Any, library: Any) -> "LabelResources":
    """What printed labels are drawn from: the asset library's fonts, clip art and photos of the scene's
    asset split, or (no library) the machine's fonts and scikit-image's photos."""
    from .packaging import LabelResources

    return library.label_resources("train" if cfg.split == "train" else "heldout") if library else \
        LabelResources.default()


class _Builder:
    """Builds one realistic scene in the connected client ``pb`` (table top at z = 0)."""

    def __init__(self, pb: Any, cfg: Any, rng: np.random.Generator, tmp: Path, library: Any):
        self.pb, self.cfg, self.rng, self.tmp, self.lib = pb, cfg, rng, tmp, library
        self.split = "train" if cfg.split == "train" else "heldout"
        self.textures = library.textures(self.split) if library else []
        self.scanned = library.objects(self.split) if library else []
        self.res = label_resources(cfg, library)
        self._n = 0
        self.table_top: Optional[SurfacePick] = None  # set by room_and_table (camouflage copies its texture)
        # the last object made: how to make it again (twins) and its own texture image (stickers)
        self._remake: Optional[Callable[[list[float], Any], tuple[int, SceneObject, float]]] = None
        self._remake_texture: Optional[tuple[int, Optional[str]]] = None  # (texture id, SceneObject.texture)
        self._last_body: Optional[int] = None
        self._base_texture: Optional[np.ndarray | str] = None  # its texture image, or the file of a scan's

    def load_texture(self, img: np.ndarray) -> int:
        path = self.tmp / f"t{self._n:03d}.png"
        self._n += 1
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        return self.pb.loadTexture(str(path))

    # -- room, table, distractors
    def room_and_table(self) -> tuple[tuple[float, float], dict[str, Any], list[dict[str, Any]]]:
        rng, pb = self.rng, self.pb
        floor_z = -float(rng.uniform(0.70, 0.80))
        room = float(rng.uniform(2.0, 4.0))
        floor = pick_surface(rng, self.textures, {"wood": 0.4, "tile": 0.35, "stone": 0.15, "cloth": 0.1})
        wall = pick_surface(rng, self.textures, ROOM_CATEGORIES)
        _textured_box(pb, [room, room, 0.01], [0, 0, floor_z - 0.01], self.load_texture(floor.image),
                      float(rng.uniform(0.5, 1.5)), collide=True)
        wall_tex = self.load_texture(wall.image)
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            half = [0.01, room, 1.5] if sx else [room, 0.01, 1.5]
            _textured_box(pb, half, [sx * room, sy * room, floor_z + 1.5], wall_tex, float(rng.uniform(0.3, 1.0)), False)
        tx, ty = float(rng.uniform(0.8, 1.8)), float(rng.uniform(0.6, 1.2))
        thick = float(rng.uniform(0.02, 0.05))
        top = pick_surface(rng, self.textures, TABLE_CATEGORIES)
        reps = float(rng.uniform(0.6, 2.5)) if top.info["category"] != "cloth" else float(rng.uniform(1.5, 4.0))
        _textured_box(pb, [tx / 2, ty / 2, thick / 2], [0, 0, -thick / 2], self.load_texture(top.image), reps, True)
        self.table_top = top
        leg = pick_surface(rng, self.textures, {"wood": 0.5, "metal": 0.5}, 128)
        leg_tex = self.load_texture(leg.image)
        for sx in (-1, 1):
            for sy in (-1, 1):
                h = -floor_z - thick
                _textured_box(pb, [0.025, 0.025, h / 2], [sx * (tx / 2 - 0.06), sy * (ty / 2 - 0.06), floor_z + h / 2],
                              leg_tex, 4.0, False)
        distractors = self._around(tx, ty, floor_z, room)
        return (tx, ty), {"floor": floor.info, "wall": wall.info, "table": top.info, "table_legs": leg.info}, distractors

    def _around(self, tx: float, ty: float, floor_z: float, room: float) -> list[dict[str, Any]]:
        """Furniture-like boxes around the table (chairs, cabinets, cartons, a monitor): background."""
        from .packaging import label_texture

        rng, out = self.rng, []
        for _ in range(int(rng.integers(2, 7))):
            w, d, h = rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.7), rng.uniform(0.3, 1.4)
            ang = rng.uniform(0, 2 * np.pi)
            r = rng.uniform(max(tx, ty) / 2 + 0.4, room * 0.9)
            x, y = r * math.cos(ang), r * math.sin(ang)
            if rng.random() < 0.4:
                img, info = label_texture(rng, 384, 384, self.res, "front"), {"category": "carton", "source": "procedural",
                                                                              "licence": PROCEDURAL_LICENCE}
            else:
                s = pick_surface(rng, self.textures, {"wood": 0.5, "plaster": 0.2, "metal": 0.15, "cloth": 0.15}, 256)
                img, info = s.image, s.info
            _textured_box(self.pb, [w / 2, d / 2, h / 2], [x, y, floor_z + h / 2], self.load_texture(img),
                          float(rng.uniform(0.8, 2.0)), False, self.pb.getQuaternionFromEuler([0, 0, float(rng.uniform(0, np.pi))]))
            out.append({"kind": "furniture", "size": [round(w, 3), round(d, 3), round(h, 3)], **info})
        return out

    def flat_distractors(self, tx: float, ty: float) -> list[dict[str, Any]]:
        """Paper sheets, magazines and place mats lying on the table: printed edges that are not objects."""
        from .packaging import label_texture

        rng, out = self.rng, []
        for _ in range(int(rng.integers(0, 4))):
            kind = _choose(rng, {"paper": 0.4, "magazine": 0.3, "placemat": 0.3})
            if kind == "paper":
                w, d = 0.21, 0.297
                img = label_texture(rng, 297, 420, self.res, "back", pal=[np.array([0.97, 0.97, 0.95])] * 3 +
                                    [np.array([0.1, 0.1, 0.1]), np.array([0.2, 0.2, 0.5])])
            elif kind == "magazine":
                w, d = rng.uniform(0.18, 0.24), rng.uniform(0.25, 0.31)
                img = label_texture(rng, 300, 400, self.res, "front")
            else:
                w, d = rng.uniform(0.3, 0.45), rng.uniform(0.25, 0.35)
                mat = pick_surface(rng, self.textures, {"cloth": 0.6, "wood": 0.2, "paper": 0.2}, 256)
                img = mat.image
            t = float(rng.uniform(0.0008, 0.003))
            x = float(rng.uniform(-tx / 2 + w / 2, tx / 2 - w / 2))
            y = float(rng.uniform(-ty / 2 + d / 2, ty / 2 - d / 2))
            orn = self.pb.getQuaternionFromEuler([0, 0, float(rng.uniform(0, np.pi))])
            # UVs 0..1 over the top face: the printed sheet once
            _textured_box(self.pb, [w / 2, d / 2, t / 2], [x, y, t / 2], self.load_texture(img), 1.0 / max(w, d), True, orn)
            src = mat.info if kind == "placemat" else {"source": "procedural", "licence": PROCEDURAL_LICENCE}
            out.append({"kind": kind, "size": [round(w, 3), round(d, 3), round(t, 4)], "source": src["source"],
                        "licence": src["licence"], **({"texture": src["texture"]} if "texture" in src else {})})
        return out

    # -- objects
    def make_object(self, pos: list[float], upright: bool) -> tuple[int, SceneObject, float]:
        """(body, description, bounding radius) of one object drawn from the scene's sources.

        A share ``cfg.twins`` of the objects are identical copies of the object made just before (the same
        product twice, side by side: only geometry tells them apart). Of the others, a share
        ``cfg.camouflage`` wears the table top's texture (see :meth:`camouflage`) and a share
        ``cfg.two_tone`` gets strong colour edges of its own (see :meth:`mislead`); a share ``cfg.open_containers``
        of the new objects are open containers (a cup or bowl from ``packaging``). A share of 0 draws
        nothing, so splits made before an option existed regenerate unchanged."""
        cfg, rng = self.cfg, self.rng
        if cfg.twins > 0 and self._remake is not None and rng.random() < cfg.twins:
            return self._twin(upright, pos)
        body, obj, radius = self._make_object(pos, upright)
        self._remake_texture = None
        if cfg.camouflage > 0 and rng.random() < cfg.camouflage:
            self.camouflage(body, obj)
        elif cfg.two_tone > 0 and rng.random() < cfg.two_tone:
            self.mislead(body, obj)
        self._last_body = body
        return body, obj, radius

    def forget(self) -> None:
        """The last object made was removed from the scene: nothing to make a copy of."""
        self._remake = self._remake_texture = self._last_body = self._base_texture = None

    def _orientation(self, upright: bool) -> Any:
        rng = self.rng
        yaw = float(rng.uniform(-np.pi, np.pi))
        if upright:
            return self.pb.getQuaternionFromEuler([0.0, 0.0, yaw])
        return self.pb.getQuaternionFromEuler(rng.uniform(-np.pi, np.pi, 3).tolist())

    def _twin(self, upright: bool, pos: list[float]) -> tuple[int, SceneObject, float]:
        """Another copy of the last object made (its mesh, size and texture), in an orientation of its own."""
        assert self._remake is not None and self._last_body is not None
        body, obj, radius = self._remake(pos, self._orientation(upright))
        if self._remake_texture is not None:
            tid, name = self._remake_texture
            self.pb.changeVisualShape(body, -1, textureUniqueId=tid, rgbaColor=[1, 1, 1, 1])
            obj.texture = name
        obj.twin_of = self._last_body
        return body, obj, radius

    def mislead(self, body: int, obj: SceneObject) -> None:
        """Colour edges inside one object: a default-style object becomes two-tone (two contrasting looks
        split by a line, or a band across it); a scanned product or a package gets stickers on its own
        texture."""
        from .lookalikes import add_sticker, two_tone_texture

        base = self._base_texture
        if isinstance(base, str):  # a scan's texture file, read only now (None: unreadable, so two-tone instead)
            bgr = cv2.imread(base, cv2.IMREAD_COLOR)
            base = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr is not None else None
        if base is None:
            img, how = two_tone_texture(self.rng, 256)
            name = f"two_tone:{how}"
        else:
            img, name = add_sticker(self.rng, base), "sticker"
        tid = self.load_texture(img)
        self.pb.changeVisualShape(body, -1, textureUniqueId=tid, rgbaColor=[1, 1, 1, 1])
        obj.texture = name
        self._remake_texture = (tid, name)

    def camouflage(self, body: int, obj: SceneObject) -> None:
        """Texture ``body`` with a random crop of the table top's image, slightly re-tinted: an object that
        looks like the table under it (a cardboard box on a wooden table, a white cup on a white cloth)."""
        top = self.table_top
        assert top is not None, "room_and_table() makes the table before any object"
        rng, img = self.rng, top.image
        h, w = img.shape[:2]
        s = int(rng.integers(max(16, min(h, w) // 4), min(h, w) + 1))
        y, x = int(rng.integers(0, h - s + 1)), int(rng.integers(0, w - s + 1))
        crop = cv2.resize(np.ascontiguousarray(img[y:y + s, x:x + s]), (256, 256), interpolation=cv2.INTER_AREA)
        crop = np.clip(crop.astype(np.float32) * rng.uniform(0.9, 1.1, 3), 0, 255).astype(np.uint8)
        tid = self.load_texture(crop)
        self.pb.changeVisualShape(body, -1, textureUniqueId=tid, rgbaColor=[1, 1, 1, 1])
        obj.texture = f"camouflage:{top.info['texture']}"
        self._remake_texture = (tid, obj.texture)

    def _make_object(self, pos: list[float], upright: bool) -> tuple[int, SceneObject, float]:
        import pybullet as p

        from .packaging import OPEN_KINDS, make_package
        from .synth import create_body, make_texture, sample_object

        rng, pb = self.rng, self.pb
        weights = SOURCE_WEIGHTS if self.scanned else SOURCE_WEIGHTS_NO_ASSETS
        share, open_kind = self.cfg.open_containers, None
        if share > 0 and rng.random() < share:  # an open container (no draw at 0: older splits regenerate as they were)
            src, open_kind = "packaging", OPEN_KINDS[int(rng.integers(len(OPEN_KINDS)))]
            upright = upright or bool(rng.random() < 0.7)  # mostly on its base (70 % of those the scene would not stand)
        else:
            src = _choose(rng, weights)
        orn = self._orientation(upright)
        if src == "scanned":
            e = self.scanned[int(rng.integers(len(self.scanned)))]
            s = float(rng.uniform(0.9, 1.1))
            ext = np.asarray(e["extent_m"]) * s
            mass = float(np.clip(250.0 * np.prod(ext), 0.03, 1.5))
            shiny = any(w in e["name"] for w in SHINY_WORDS) and rng.random() < 0.7

            def scanned(at: list[float], q: Any) -> tuple[int, SceneObject, float]:
                vs = pb.createVisualShape(p.GEOM_MESH, fileName=e["mesh"], meshScale=[s, s, s])
                cs = pb.createCollisionShape(p.GEOM_MESH, fileName=e["collision"], meshScale=[s, s, s])
                body = pb.createMultiBody(mass, cs, vs, basePosition=at, baseOrientation=q)
                obj = SceneObject(body, e["name"], "scanned", e["source"], e["licence"], e["id"], shiny)
                return body, obj, float(np.linalg.norm(ext) / 2)

            self._remake, self._base_texture = scanned, str(e["texture"]) if e.get("texture") else None
            return scanned(pos, orn)
        if src == "packaging":
            m = make_package(rng, open_kind, res=self.res, tex_px=int(rng.choice([384, 512, 768])))
            v, idx, uv, n = m.soup()
            hull = np.unique(np.round(m.vertices, 5), axis=0)
            mass = float(np.clip(400.0 * m.volume(), 0.02, 1.5))
            tid = self.load_texture(m.texture)

            def package(at: list[float], q: Any) -> tuple[int, SceneObject, float]:
                vs = pb.createVisualShape(p.GEOM_MESH, vertices=v.tolist(), indices=idx.tolist(), uvs=uv.tolist(),
                                          normals=n.tolist())
                cs = pb.createCollisionShape(p.GEOM_MESH, vertices=hull.tolist())
                body = pb.createMultiBody(mass, cs, vs, basePosition=at, baseOrientation=q)
                pb.changeVisualShape(body, -1, textureUniqueId=tid)
                obj = SceneObject(body, f"package_{m.kind}", f"packaging:{m.kind}", "procedural", PROCEDURAL_LICENCE,
                                  None, m.shiny, "label")
                return body, obj, float(np.linalg.norm(m.extent) / 2)

            self._remake, self._base_texture = package, m.texture
            return package(pos, orn)
        spec = sample_object(rng, self.cfg)
        tid = self.load_texture(make_texture(rng, spec.texture, 256)) if spec.texture else -1
        shiny = bool(rng.random() < 0.1)
        src_name = "pybullet_data" if spec.mesh else "procedural"

        def primitive(at: list[float], q: Any) -> tuple[int, SceneObject, float]:
            body, radius = create_body(pb, spec, at, q, tid)
            obj = SceneObject(body, spec.name, spec.kind, src_name,
                              "zlib (pybullet_data)" if spec.mesh else PROCEDURAL_LICENCE, None, shiny, spec.texture)
            return body, obj, radius

        self._remake, self._base_texture = primitive, None
        return primitive(pos, orn)

    def clutter(self, tx: float, ty: float) -> tuple[list[SceneObject], np.ndarray]:
        from .synth import drop_fence

        rng, pb, cfg = self.rng, self.pb, self.cfg
        side = float(rng.uniform(0.25, 0.6))
        cx, cy, fence = drop_fence(pb, rng, tx, ty, side)
        n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
        n_far = int(rng.binomial(n, 0.15)) if n > 3 else 0  # objects spread over the rest of the table
        objects: list[SceneObject] = []
        radii: dict[int, float] = {}
        top = 0.0
        upright_p = float(rng.uniform(0.4, 0.85))
        for k in range(n):
            far = k >= n - n_far
            margin = min(0.05, side / 4)
            if far:
                pos = [float(rng.uniform(-tx / 2 + 0.1, tx / 2 - 0.1)), float(rng.uniform(-ty / 2 + 0.1, ty / 2 - 0.1)), 0.0]
            else:
                pos = [cx + float(rng.uniform(-side / 2 + margin, side / 2 - margin)),
                       cy + float(rng.uniform(-side / 2 + margin, side / 2 - margin)), 0.0]
            body, obj, radius = self.make_object(pos, bool(rng.random() < upright_p))
            obj.far = far
            twin = next((o for o in objects if o.body == obj.twin_of), None)
            if twin is not None:  # an identical copy goes right beside its original, touching or nearly
                far = obj.far = twin.far
                at = np.asarray(pb.getBasePositionAndOrientation(twin.body)[0][:2])
                ang = float(rng.uniform(0, 2 * np.pi))
                step = (radii.get(twin.body, radius) + radius) * float(rng.uniform(0.6, 0.9))
                pos[:2] = (at + step * np.array([np.cos(ang), np.sin(ang)])).tolist()
            radii[body] = radius
            aabb = pb.getAABB(body)
            pos[2] = (top if not far else 0.0) + (pos[2] - aabb[0][2]) + 0.005
            q = pb.getBasePositionAndOrientation(body)[1]
            pb.resetBasePositionAndOrientation(body, pos, q)
            pb.changeDynamics(body, -1, lateralFriction=float(rng.uniform(0.5, 1.0)), rollingFriction=0.002,
                              spinningFriction=0.002, linearDamping=0.1, angularDamping=0.2)
            objects.append(obj)
            for _ in range(30):
                pb.stepSimulation()
            if not far:
                top = max(pb.getAABB(o.body)[1][2] for o in objects if not o.far)
        for _ in range(cfg.settle_steps // 2):
            pb.stepSimulation()
        for f in fence:
            pb.removeBody(f)
        for _ in range(cfg.settle_steps):
            pb.stepSimulation()
        kept = []
        for o in objects:
            pos, _ = pb.getBasePositionAndOrientation(o.body)
            if pos[2] < -0.02 or abs(pos[0]) > tx / 2 or abs(pos[1]) > ty / 2:
                pb.removeBody(o.body)
            else:
                kept.append(o)
        near = [o for o in kept if not o.far] or kept
        centre = (np.mean([pb.getBasePositionAndOrientation(o.body)[0][:2] for o in near], axis=0) if near
                  else np.array([cx, cy]))
        return kept, np.asarray(centre, float)

    def lighting(self) -> dict[str, Any]:
        rng = self.rng
        el = math.radians(rng.uniform(25, 88))
        az = rng.uniform(0, 2 * np.pi)
        warm = rng.uniform(-0.12, 0.12)  # colour temperature: warm (+) or cool (−)
        return {
            "lightDirection": [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)],
            "lightColor": np.clip([1.0 + warm, 1.0, 1.0 - warm], 0.75, 1.0).tolist(),
            "lightDistance": float(rng.uniform(1.5, 5.0)),
            "lightAmbientCoeff": float(rng.uniform(0.15, 0.7)),
            "lightDiffuseCoeff": float(rng.uniform(0.2, 0.9)),
            "lightSpecularCoeff": float(rng.uniform(0.0, 0.6)),
            "shadow": int(rng.random() < 0.75),
        }


def build_realistic_scene(pb: Any, cfg: Any, rng: np.random.Generator, tmp: Path, library: Any) -> RealisticScene:
    pb.resetSimulation()
    pb.setGravity(0, 0, -9.81)
    pb.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
    b = _Builder(pb, cfg, rng, tmp, library)
    (tx, ty), surfaces, around = b.room_and_table()
    flat = b.flat_distractors(tx, ty)
    objects, centre = b.clutter(tx, ty)
    return RealisticScene(objects, (tx, ty), centre, b.lighting(), surfaces, flat + around, b.res)


# --------------------------------------------------------------------------- cameras
def choose_sensor(rng: np.random.Generator, names: Optional[tuple[str, ...]] = None) -> Sensor:
    pool = {n: SENSOR_WEIGHTS.get(n, 1.0) for n in (names or tuple(SENSOR_WEIGHTS))}
    unknown = [n for n in pool if n not in SENSORS]
    if unknown:
        raise ValueError(f"unknown sensor(s) {unknown}; choose from {sorted(SENSORS)}")
    return SENSORS[_choose(rng, pool)]


def robot_camera(pb: Any, rng: np.random.Generator, scene: RealisticScene, sensor: Sensor, intr: Any, width: int,
                 height: int, view_index: int, views: int, az0: float) -> tuple[list[float], np.ndarray, dict[str, Any]]:
    """A head- or arm-mounted view: tilted 25–75° down, 0.3–1.0 m above the table, pulled back until most
    objects are in view (some may be cut by the border, as in real frames)."""
    from .synth import look_at, project

    target = np.array([scene.centre[0], scene.centre[1], 0.0]) + np.r_[rng.normal(0, 0.04, 2), rng.uniform(0, 0.05)]
    az = az0 + 2 * np.pi * view_index / max(views, 1) + rng.uniform(-0.5, 0.5)
    el = math.radians(rng.uniform(25, 75))
    hfov = 2 * math.atan(width / 2 / intr.fx)
    dmin = max(sensor.min_range + 0.15, 0.4)
    dmax = max(dmin + 0.4, min(1.8, 0.45 / math.tan(hfov / 2)))
    dist = float(dmin + (dmax - dmin) * rng.beta(1.3, 3.0))
    roll = float(rng.normal(0, 2.0))
    clutter = [o for o in scene.objects if not o.far] or scene.objects  # objects spread over the table may be cut
    centres = np.array([pb.getBasePositionAndOrientation(o.body)[0] for o in clutter]).reshape(-1, 3)
    while True:
        eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        view, wfc = look_at(pb, eye, target, roll)
        if len(centres) == 0 or dist >= dmax:
            break
        uv, z = project(centres, wfc, intr)
        inside = (z > 0) & (uv[:, 0] > 0.04 * width) & (uv[:, 0] < 0.96 * width) & (uv[:, 1] > 0.04 * height) & (uv[:, 1] < 0.96 * height)
        if inside.mean() >= 0.8:
            break
        dist = min(dist * 1.06, dmax)
    info = {"eye": eye.tolist(), "target": target.tolist(), "distance": dist, "elevation_deg": math.degrees(el),
            "tilt_deg": math.degrees(el), "height_above_table": float(eye[2]), "azimuth_deg": math.degrees(az) % 360,
            "roll_deg": roll, "world_from_camera": wfc.tolist()}
    return view, wfc, info


# --------------------------------------------------------------------------- rendering
def render_realistic_view(pb: Any, cfg: Any, scene: RealisticScene, sensor: Sensor, intr: Any, view: list[float],
                          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]], dict[str, Any]]:
    """(rgb uint8 H×W×3, depth float32 m H×W with holes, labels uint16 H×W, per-label info, sensor effects)."""
    import pybullet as p

    from .synth import depth_buffer_to_z

    w, h = cfg.width, cfg.height
    proj = projection_matrix(intr, w, h, cfg.near, cfg.far)
    _, _, rgba, dbuf, seg = pb.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER, **scene.light)
    clean = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3])
    seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
    z = depth_buffer_to_z(np.asarray(dbuf).reshape(h, w), cfg.near, cfg.far)
    z[seg < 0] = 0.0
    shiny = np.isin(seg, [o.body for o in scene.objects if o.shiny])
    obj_seg = np.where(np.isin(seg, [o.body for o in scene.objects]), seg, -1)
    strength = float(rng.uniform(0.4, 1.0))  # how badly this unit / this view drops pixels
    depth, holes = sensor_depth(z, sensor, intr, rng, seg=obj_seg, rgb=clean, shiny_mask=shiny, strength=strength)
    rgb, effects = sensor_rgb(clean, rng)
    labels = np.zeros((h, w), np.uint16)
    objects = []
    ids, counts = np.unique(seg[seg >= 0], return_counts=True)
    area = dict(zip(ids.tolist(), counts.tolist()))
    for i, o in enumerate(scene.objects):
        a = area.get(o.body, 0)
        if a < cfg.min_area:
            continue
        lab = len(objects) + 1
        m = seg == o.body
        labels[m] = lab
        objects.append(object_meta(scene.objects, i, lab, int(a), float((depth[m] > 0).mean())))
    return rgb, depth, labels, objects, {"hole_strength": round(strength, 3),
                                         "holes": {k: round(v, 5) for k, v in holes.items()}, "rgb": effects}


def object_meta(objects: list[SceneObject], i: int, label: int, area: int, valid_depth: float) -> dict[str, Any]:
    """meta.json's entry for scene object ``i`` seen as ``label``; ``twin_of`` (the index of the object it is an
    identical copy of) only for twins, so frames made before the option keep their meta."""
    o = objects[i]
    d = {"label": label, "object": i, "name": o.name, "kind": o.kind, "area": area, "texture": o.texture,
         "source": o.source, "licence": o.licence, "asset": o.asset, "shiny": o.shiny,
         "valid_depth": round(valid_depth, 4)}
    if o.twin_of is not None:
        d["twin_of"] = next((k for k, x in enumerate(objects) if x.body == o.twin_of and k != i), None)
    return d


def scene_assets(scene: RealisticScene) -> list[dict[str, Any]]:
    """The distinct sources and licences a scene draws on (objects, surfaces, distractors, and what its
    printed labels may be drawn from)."""
    seen: dict[tuple[str, str], dict[str, Any]] = {}
    items = [(o.source, o.licence, o.asset or o.name) for o in scene.objects]
    items += [(s["source"], s["licence"], s.get("texture", "")) for s in scene.surfaces.values()]
    items += [(d["source"], d["licence"], d.get("texture", d["kind"])) for d in scene.distractors]
    items += [(e["source"], e["licence"], w) for e in (scene.labels.provenance() if scene.labels else [])
              for w in e["items"]]
    for src, lic, what in items:
        e = seen.setdefault((src, lic), {"source": src, "licence": lic, "items": []})
        if what and what not in e["items"]:
            e["items"].append(what)
    return list(seen.values())


def generate_realistic_scene(cfg: Any, index: int, out: Path) -> dict[str, Any]:
    """Simulate and render realistic scene ``index`` into ``out/scene_XXXXXX``; returns a summary."""
    import pybullet as p
    from pybullet_utils import bullet_client

    from .assets import AssetLibrary
    from .synth import GENERATOR_VERSION, SPLITS, _quiet_stdout, scene_dir

    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), SPLITS[cfg.split], int(index), 1]))
    library = AssetLibrary.load(cfg.assets, cfg.commercial_only) if cfg.assets != "none" else None
    sensor = choose_sensor(rng, cfg.sensors)
    intr = sensor.intrinsics(cfg.width, cfg.height, rng)
    sdir = scene_dir(out, index)
    t0 = time.perf_counter()
    with _quiet_stdout():
        pb = bullet_client.BulletClient(connection_mode=p.DIRECT)
    try:
        with tempfile.TemporaryDirectory(prefix="rice_real_") as tmp:
            with _quiet_stdout():
                scene = build_realistic_scene(pb, cfg, rng, Path(tmp), library)
            az0 = float(rng.uniform(0, 2 * np.pi))
            assets = scene_assets(scene)
            n_labels = []
            for v in range(cfg.views):
                view, _, cam = robot_camera(pb, rng, scene, sensor, intr, cfg.width, cfg.height, v, cfg.views, az0)
                rgb, depth, labels, objs, effects = render_realistic_view(pb, cfg, scene, sensor, intr, view, rng)
                extra = {
                    "synth": {"generator_version": GENERATOR_VERSION, "style": "realistic", "style_version": STYLE_VERSION,
                              "split": cfg.split, "asset_split": "train" if cfg.split == "train" else "heldout",
                              "seed": cfg.seed, "scene": index, "view": v, "num_scene_objects": len(scene.objects),
                              "asset_manifest": str(library.root / "manifest.json") if library else None},
                    "camera": {**cam, "sensor": sensor.name},
                    "sensor": {"name": sensor.name, "kind": sensor.kind, "intrinsics": intr.to_dict(),
                               "min_range": sensor.min_range, "max_range": sensor.max_range,
                               "depth_unit": sensor.depth_unit, **effects},
                    "table": {"height": 0.0, "size": list(scene.table_size)},
                    "surfaces": scene.surfaces,
                    "lighting": scene.light,
                    "distractors": scene.distractors,
                    "assets": assets,
                    "objects": objs,
                }
                write_frame(sdir / f"view_{v}", Frame(rgb=rgb, depth=depth, intrinsics=intr), labels=labels,
                            depth_scale=max(sensor.depth_unit, 0.0001), extra_meta=extra)
                n_labels.append(len(objs))
    finally:
        pb.disconnect()
    return {"scene": index, "objects": len(scene.objects), "labels_per_view": n_labels, "sensor": sensor.name,
            "seconds": time.perf_counter() - t0}
