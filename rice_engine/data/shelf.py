"""The ``shelf`` synth style: objects in shelf bins and totes, seen from in front (a second domain).

``rice data synth --style shelf`` builds each scene around one storage container:

- ``bin``: a cubby of a shelf unit (floor, back wall, two side walls and a ceiling board; 35–70 cm wide,
  22–45 cm high, 30–50 cm deep), sometimes with a low front lip;
- ``open``: the top cubby of a unit, no ceiling;
- ``tote``: a plastic tote (four low walls, 8–20 cm) standing in an open cubby.

The shelf unit around it has neighbouring cubbies (empty), boards and panels of wood, laminate,
metal or cardboard-like colours, and stands in a room. 4–12 objects (``--min/--max-objects``) are put
in: packed in a row of upright items along the back wall, leaning against the back or a side wall,
and piled / stacked on top of each other; physics settles them (PyBullet). Objects are drawn as in
the realistic style (``rice_engine.data.realistic``): scanned assets from ``rice data assets`` when the
cache exists, generated packaging (``packaging.py``) and default-style primitives and meshes, with the
same train / held-out split (``--split test`` uses the held-out assets, fonts, clip art and meshes).

Camera: one sensor per scene (``rice_engine.data.sensors``), in front of the opening, 0.35–1.0 m from
the objects, 3–35° looking down (25–60° for totes), yawed up to ±25°, lowered until the ceiling board
does not hide the objects and pulled back until most of them are in view. Depth: the sensor's model
(holes at depth edges, occlusion shadows, dark / specular / grazing / thin surfaces, speckle, noise,
quantisation, working range) at a higher hole strength than the realistic style, plus missing returns
typical of a shelf: textureless surfaces for stereo sensors, clustered dropouts, and a few pixels of
invalid depth around every visible box edge (``sparse_returns``).

Labels: 0 = shelf, tote, room (everything that is not an object); 1..N = visible objects
(≥ ``min_area`` px). ``meta.json`` is the realistic style's plus ``container`` (kind, inner size, wall
height, lip) and ``synth.style == "shelf"``; ``table`` is the container's floor (world z = 0).
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import cv2
import numpy as np

from ..types import Frame
from .frame_format import write_frame
from .realistic import (SceneObject, _Builder, _choose, _textured_box, choose_sensor, object_meta, pick_surface,
                        scene_assets)
from .sensors import Sensor, _smooth_field, projection_matrix, sensor_depth, sensor_rgb

if TYPE_CHECKING:
    from .packaging import LabelResources

STYLE_VERSION = 1
CONTAINERS = {"bin": 0.5, "open": 0.2, "tote": 0.3}
BOARD_CATEGORIES = {"wood": 0.4, "laminate": 0.3, "metal": 0.2, "plaster": 0.1}
PLACEMENTS = ("row", "lean", "pile")


@dataclass
class ShelfScene:
    objects: list[SceneObject]
    container: dict[str, Any]
    centre: np.ndarray  # world xyz the camera aims at
    light: dict[str, Any]
    surfaces: dict[str, Any]
    distractors: list[dict[str, Any]]
    inner: tuple[float, float, float]  # (width, depth, height) of the space objects are in; floor at z = 0, front y = 0
    labels: Optional["LabelResources"] = None  # what its printed labels were drawn from


def _plastic(rng: np.random.Generator, s: int = 128) -> np.ndarray:
    """uint8 s×s×3: a tote's moulded plastic, a flat colour with faint mottling."""
    from .synth import _hsv_colour

    c = _hsv_colour(rng) if rng.random() < 0.7 else np.full(3, rng.uniform(0.1, 0.6))
    n = _smooth_field(rng, s, s, 8.0)[..., None]
    return np.clip((c * (0.94 + 0.03 * n)) * 255, 0, 255).astype(np.uint8)


class _ShelfBuilder(_Builder):
    """One shelf scene in ``pb``: the container's floor at z = 0, its opening at y = 0 facing −y."""

    def board(self, lo: list[float], hi: list[float], tex: int, reps: float, collide: bool = True) -> int:
        half = [(b - a) / 2 for a, b in zip(lo, hi)]
        pos = [(a + b) / 2 for a, b in zip(lo, hi)]
        return _textured_box(self.pb, half, pos, tex, reps, collide)

    def shelf_unit(self, kind: str) -> tuple[tuple[float, float, float], dict[str, Any], dict[str, Any]]:
        """Room and shelf unit around the target cubby; returns (inner w, d, h), container info, surfaces."""
        rng, pb = self.rng, self.pb
        w = float(rng.uniform(0.35, 0.70))
        d = float(rng.uniform(0.30, 0.50))
        h = float(rng.uniform(0.22, 0.45)) if kind == "bin" else float(rng.uniform(0.35, 0.6))
        t = float(rng.uniform(0.012, 0.03))
        below = float(rng.uniform(0.25, 1.1))  # room floor this far below the cubby's floor
        wn = [float(rng.uniform(0.3, 0.7)) for _ in range(2)]  # neighbouring cubbies' widths (left, right)
        top_row = kind != "bin"
        h_above = 0.0 if top_row else float(rng.uniform(0.25, 0.45))
        mat = pick_surface(rng, self.textures, BOARD_CATEGORIES)
        tex = self.load_texture(mat.image)
        reps = float(rng.uniform(1.0, 3.0))
        back = pick_surface(rng, self.textures, {"wood": 0.3, "laminate": 0.3, "plaster": 0.2, "metal": 0.2})
        back_tex = self.load_texture(back.image) if rng.random() < 0.5 else tex
        # room
        floor = pick_surface(rng, self.textures, {"wood": 0.4, "tile": 0.35, "stone": 0.15, "cloth": 0.1})
        wall = pick_surface(rng, self.textures, {"plaster": 0.5, "brick": 0.1, "tile": 0.2, "wood": 0.2})
        fz = -below - t
        _textured_box(pb, [4, 4, 0.01], [0, 0, fz - 0.01], self.load_texture(floor.image), float(rng.uniform(0.5, 1.5)), True)
        wall_tex = self.load_texture(wall.image)
        for pos, half in (([0, d + t + 0.02 + 0.01, fz + 1.5], [4, 0.01, 1.5]), ([-4, 0, fz + 1.5], [0.01, 4, 1.5]),
                          ([4, 0, fz + 1.5], [0.01, 4, 1.5]), ([0, -4, fz + 1.5], [4, 0.01, 1.5])):
            _textured_box(pb, half, pos, wall_tex, float(rng.uniform(0.3, 1.0)), False)
        # unit extent in x, z
        x0, x1 = -w / 2 - t - wn[0] - t, w / 2 + t + wn[1] + t
        z_top = (h + t + h_above + (t if h_above else 0.0)) if not top_row else h + (t if kind == "bin" else 0.0)
        # back panel, side panels (target cubby's walls and the unit's outer sides)
        self.board([x0, d, fz], [x1, d + t, z_top + (t if top_row else 0)], back_tex, reps)
        for xa in (-w / 2 - t, w / 2, x0, x1 - t):
            self.board([xa, 0, fz], [xa + t, d, z_top], tex, reps)
        # horizontal boards: the cubby's floor, its ceiling (bin), the unit's top and lower shelves
        self.board([x0, 0, -t], [x1, d, 0], tex, reps)
        if not top_row:
            self.board([x0, 0, h], [x1, d, h + t], tex, reps)
            self.board([x0, 0, h + t + h_above], [x1, d, h + 2 * t + h_above], tex, reps)
        z = -t
        while z - 0.3 > fz + 0.1:  # lower shelves down to the plinth
            z -= float(rng.uniform(0.28, 0.42))
            self.board([x0, 0, max(z, fz) - t], [x1, d, max(z, fz)], tex, reps)
        self.board([x0, 0.01, fz], [x1, 0.01 + t, min(z, -t) - t], tex, reps, collide=False)  # plinth front
        lip = 0.0
        if kind == "bin" and rng.random() < 0.4:
            lip = float(rng.uniform(0.015, 0.06))
            self.board([-w / 2, -t, 0], [w / 2, 0, lip], tex, reps)
        info = {"kind": kind, "inner_size": [round(w, 3), round(d, 3), round(h, 3)], "board_thickness": round(t, 4),
                "lip_height": round(lip, 3), "ceiling": not top_row, "floor_below": round(below, 3)}
        surfaces = {"boards": mat.info, "back": back.info if back_tex != tex else mat.info, "floor": floor.info,
                    "wall": wall.info}
        return (w, d, h), info, surfaces

    def tote(self, w: float, d: float) -> tuple[tuple[float, float, float], dict[str, Any], dict[str, Any]]:
        """A plastic tote standing in the cubby (its floor raised by the tote's base); returns its inner space."""
        rng = self.rng
        tw = float(rng.uniform(0.28, min(0.6, w - 0.04)))
        td = float(rng.uniform(0.24, min(0.45, d - 0.03)))
        th = float(rng.uniform(0.08, 0.20))
        tt = float(rng.uniform(0.005, 0.012))
        base = float(rng.uniform(0.005, 0.015))
        cx = float(rng.uniform(-(w - tw) / 2 + 0.01, (w - tw) / 2 - 0.01)) if w - tw > 0.03 else 0.0
        y0 = float(rng.uniform(0.0, max(d - td - 0.01, 0.0)))
        img = _plastic(rng)
        tex = self.load_texture(img)
        x0, x1, y1 = cx - tw / 2 - tt, cx + tw / 2 + tt, y0 + td + 2 * tt
        self.board([x0, y0, 0], [x1, y1, base], tex, 4.0)
        self.board([x0, y0, base], [x1, y0 + tt, base + th], tex, 4.0)  # front
        self.board([x0, y1 - tt, base], [x1, y1, base + th], tex, 4.0)  # back
        self.board([x0, y0, base], [x0 + tt, y1, base + th], tex, 4.0)
        self.board([x1 - tt, y0, base], [x1, y1, base + th], tex, 4.0)
        info = {"tote_inner_size": [round(tw, 3), round(td, 3), round(th, 3)], "tote_wall": round(tt, 4),
                "tote_origin": [round(cx, 3), round(y0 + tt, 3), round(base, 4)]}
        self._tote = (cx, y0 + tt, base, tw, td, th)
        return (tw, td, th), info, {"tote": {"category": "plastic", "texture": "procedural/plastic",
                                             "source": "procedural", "licence": "generated (rice_engine)"}}

    # -- objects
    def _fit(self, body: int, height: float) -> bool:
        """Lay ``body`` down (90° about x) when it is taller than ``height``; False if it still does not fit."""
        pb = self.pb
        lo, hi = pb.getAABB(body)
        if hi[2] - lo[2] <= height:
            return True
        pos, q = pb.getBasePositionAndOrientation(body)
        _, q2 = pb.multiplyTransforms([0, 0, 0], pb.getQuaternionFromEuler([math.pi / 2, 0, 0]), [0, 0, 0], q)
        pb.resetBasePositionAndOrientation(body, pos, q2)
        lo, hi = pb.getAABB(body)
        return hi[2] - lo[2] <= height

    def fill(self, space: tuple[float, float, float, float, float, float]) -> list[SceneObject]:
        """Put objects in the box ``(x centre, y front, z floor, width, depth, height)``: a packed row along the
        back, some leaning on the walls, the rest piled on top; settle; drop what left the space."""
        rng, pb, cfg = self.rng, self.pb, self.cfg
        cx, y0, z0, w, d, h = space
        n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
        share = rng.dirichlet([1.2, 0.8, 1.5])
        modes = [PLACEMENTS[int(rng.choice(3, p=share))] for _ in range(n)]
        modes.sort(key=PLACEMENTS.index)  # rows first, then leaning, then the pile on top
        fence = []  # an invisible front wall while objects settle
        import pybullet as p

        cs = pb.createCollisionShape(p.GEOM_BOX, halfExtents=[w / 2 + 0.05, 0.01, 0.5])
        fence.append(pb.createMultiBody(0, cs, -1, [cx, y0 - 0.011, z0 + 0.5]))
        objects: list[SceneObject] = []
        row_x = cx - w / 2 + 0.005
        room = h - 0.01 if h < 0.5 else 1.0
        for mode in modes:
            upright = mode in ("row", "lean") or rng.random() < 0.4
            body, obj, _ = self.make_object([cx, y0 + d / 2, z0 + 2.0], upright)
            if not self._fit(body, room):
                pb.removeBody(body)
                self.forget()  # PyBullet reuses the id: no copy of an object that is not in the scene
                continue
            pos, q = pb.getBasePositionAndOrientation(body)
            lo, hi = pb.getAABB(body)
            ex = [hi[i] - lo[i] for i in range(3)]
            off = [pos[i] - (lo[i] + hi[i]) / 2 for i in range(2)] + [pos[2] - lo[2]]
            if mode == "row" and row_x + ex[0] <= cx + w / 2 - 0.005:
                x = row_x + ex[0] / 2
                row_x += ex[0] + float(rng.uniform(0.0, 0.015))
                y = y0 + d - ex[1] / 2 - 0.004
                zb = z0 + 0.003
            elif mode == "lean":
                side = rng.random()
                ang = math.radians(float(rng.uniform(12, 30)))
                if side < 0.6:  # against the back wall, top towards it
                    tilt = pb.getQuaternionFromEuler([-ang, 0, 0])
                else:  # against a side wall
                    tilt = pb.getQuaternionFromEuler([0, ang if side < 0.8 else -ang, 0])
                _, q = pb.multiplyTransforms([0, 0, 0], tilt, [0, 0, 0], q)
                pb.resetBasePositionAndOrientation(body, pos, q)
                lo, hi = pb.getAABB(body)
                ex = [hi[i] - lo[i] for i in range(3)]
                off = [pos[i] - (lo[i] + hi[i]) / 2 for i in range(2)] + [pos[2] - lo[2]]
                if side < 0.6:
                    x = float(rng.uniform(cx - w / 2 + ex[0] / 2, cx + w / 2 - ex[0] / 2)) if w > ex[0] else cx
                    y = y0 + d - ex[1] / 2 - 0.02
                else:
                    sgn = -1 if side < 0.8 else 1
                    x = cx + sgn * (w / 2 - ex[0] / 2 - 0.01)
                    y = float(rng.uniform(y0 + ex[1] / 2, y0 + d - ex[1] / 2)) if d > ex[1] else y0 + d / 2
                zb = z0 + 0.005
            else:
                x = float(rng.uniform(cx - w / 2 + ex[0] / 2, cx + w / 2 - ex[0] / 2)) if w > ex[0] else cx
                y = float(rng.uniform(y0 + ex[1] / 2, y0 + d - ex[1] / 2)) if d > ex[1] else y0 + d / 2
                zb = z0 + 0.003
                for o in objects:  # on top of whatever is under the footprint
                    a, b = pb.getAABB(o.body)
                    if a[0] < x + ex[0] / 2 and b[0] > x - ex[0] / 2 and a[1] < y + ex[1] / 2 and b[1] > y - ex[1] / 2:
                        zb = max(zb, b[2] + 0.004)
                if zb + ex[2] > z0 + room:
                    zb = z0 + room - ex[2]
            pb.resetBasePositionAndOrientation(body, [x + off[0], y + off[1], zb + off[2]], q)
            pb.changeDynamics(body, -1, lateralFriction=float(rng.uniform(0.5, 1.0)), rollingFriction=0.002,
                              spinningFriction=0.002, linearDamping=0.1, angularDamping=0.2)
            objects.append(obj)
            for _ in range(25):
                pb.stepSimulation()
        for _ in range(cfg.settle_steps // 2):
            pb.stepSimulation()
        for f in fence:
            pb.removeBody(f)
        for _ in range(cfg.settle_steps // 2):
            pb.stepSimulation()
        kept = []
        for o in objects:
            pos, _ = pb.getBasePositionAndOrientation(o.body)
            inside = (abs(pos[0] - cx) < w / 2 + 0.02 and y0 - 0.03 < pos[1] < y0 + d + 0.02 and z0 - 0.02 < pos[2] < z0 + room + 0.05)
            if inside:
                kept.append(o)
            else:
                pb.removeBody(o.body)
        return kept


def build_shelf_scene(pb: Any, cfg: Any, rng: np.random.Generator, tmp: Path, library: Any) -> ShelfScene:
    pb.resetSimulation()
    pb.setGravity(0, 0, -9.81)
    pb.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
    b = _ShelfBuilder(pb, cfg, rng, tmp, library)
    kind = _choose(rng, CONTAINERS)
    (w, d, h), info, surfaces = b.shelf_unit("bin" if kind == "bin" else "open")
    info["kind"] = kind
    if kind == "tote":
        (tw, td, th), tinfo, tsurf = b.tote(w, d)
        info.update(tinfo)
        surfaces.update(tsurf)
        cx, y0, z0, _, _, _ = b._tote
        space = (cx, y0, z0, tw, td, 1.0)
        inner = (tw, td, th)
    else:
        space = (0.0, 0.0, 0.0, w, d, h)
        inner = (w, d, h)
    objects = b.fill(space)
    if objects:
        c = np.mean([pb.getBasePositionAndOrientation(o.body)[0] for o in objects], axis=0)
    else:
        c = np.array([space[0], space[1] + space[4] / 2, space[2] + 0.05])
    return ShelfScene(objects, info, np.asarray(c, float), b.lighting(), surfaces, [], inner, b.res)


# --------------------------------------------------------------------------- camera
def shelf_camera(pb: Any, rng: np.random.Generator, scene: ShelfScene, sensor: Sensor, intr: Any, width: int,
                 height: int, view_index: int, views: int) -> tuple[list[float], np.ndarray, dict[str, Any]]:
    """A view into the container from in front: see the module docstring."""
    from .synth import look_at, project

    tote = scene.container["kind"] == "tote"
    w, d, h = scene.inner
    target = scene.centre + np.r_[rng.normal(0, 0.02, 2), rng.uniform(-0.02, 0.03)]
    az = math.radians(float(rng.uniform(-25, 25)) if views == 1 else
                      -25 + 50 * (view_index + rng.uniform(0.2, 0.8)) / views)
    el = math.radians(float(rng.uniform(25, 60)) if tote else float(rng.uniform(3, 35)))
    dmin = max(sensor.min_range + 0.2, 0.4)
    dmax = max(dmin + 0.4, 1.2)
    dist = float(dmin + (dmax - dmin) * rng.beta(1.3, 2.5))
    roll = float(rng.normal(0, 1.5))
    ceiling = scene.container.get("ceiling") and not tote
    centres = np.array([pb.getBasePositionAndOrientation(o.body)[0] for o in scene.objects]).reshape(-1, 3)
    corners = np.array([[(lo[0], hi[0])[i & 1], (lo[1], hi[1])[(i >> 1) & 1], (lo[2], hi[2])[i >> 2]]
                        for lo, hi in (pb.getAABB(o.body) for o in scene.objects) for i in range(8)]).reshape(-1, 3)

    def inside(pts: np.ndarray, wfc: np.ndarray, margin: float) -> np.ndarray:
        uv, z = project(pts, wfc, intr)
        mx, my = margin * width, margin * height
        return (z > 0) & (uv[:, 0] > mx) & (uv[:, 0] < width - mx) & (uv[:, 1] > my) & (uv[:, 1] < height - my)

    def eye_at(dist: float, el: float) -> np.ndarray:
        return target + dist * np.array([math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az), math.sin(el)])

    while True:
        eye = eye_at(dist, el)
        if ceiling:  # the sight line to the target passes under the ceiling board's front edge
            s = (0.0 - eye[1]) / max(target[1] - eye[1], 1e-6)
            while eye[2] + s * (target[2] - eye[2]) > h - 0.03 and el > math.radians(1):
                el -= math.radians(2)
                eye = eye_at(dist, el)
                s = (0.0 - eye[1]) / max(target[1] - eye[1], 1e-6)
        view, wfc = look_at(pb, eye, target, roll)
        if len(centres) == 0 or dist >= dmax:
            break
        if inside(centres, wfc, 0.06).mean() >= 0.95 and inside(corners, wfc, 0.02).mean() >= 0.9 and eye[1] < -0.05:
            break
        dist = min(dist * 1.06, dmax)
    info = {"eye": eye.tolist(), "target": target.tolist(), "distance": dist, "elevation_deg": math.degrees(el),
            "tilt_deg": math.degrees(el), "azimuth_deg": math.degrees(az), "roll_deg": roll,
            "height_above_floor": float(eye[2]), "world_from_camera": wfc.tolist()}
    return view, wfc, info


# --------------------------------------------------------------------------- depth
def sparse_returns(depth: np.ndarray, rgb: np.ndarray, sensor: Sensor, rng: np.random.Generator
                   ) -> tuple[np.ndarray, dict[str, float]]:
    """Shelf-specific missing returns on top of ``sensor_depth``: float32 H×W depth (0 = hole) → (depth, stats).

    Stereo sensors fail on textureless surfaces (plain boards, plastic: low local contrast); every sensor
    drops clustered patches (IR absorbed or scattered inside the cubby); and the band of invalid depth at
    depth edges is a little wider where the background is far behind (the back of a cubby).
    """
    h, w = depth.shape
    valid = depth > 0
    out = depth.copy()
    stats: dict[str, float] = {}
    if sensor.kind == "stereo":
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        mu = cv2.blur(g, (9, 9))
        sd = np.sqrt(np.maximum(cv2.blur(g * g, (9, 9)) - mu * mu, 0))
        flat = (sd < rng.uniform(2.0, 5.0)) & (_smooth_field(rng, h, w, 12.0) > rng.uniform(-0.5, 0.8))
        stats["textureless"] = float((flat & valid).mean())
        out[flat] = 0
    patch = _smooth_field(rng, h, w, float(rng.uniform(10, 25))) > rng.uniform(1.3, 2.2)
    stats["patches"] = float((patch & valid & (out > 0)).mean())
    out[patch] = 0
    z = np.where(out > 0, out, 0).astype(np.float32)
    zmax = cv2.dilate(z, np.ones((3, 3), np.uint8))
    step = (out > 0) & (zmax - z > 0.05 + 0.05 * z)  # the far side of a large step
    if step.any():
        grow = cv2.dilate(step.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        stats["far_edges"] = float((grow & (out > 0)).mean())
        out[grow] = 0
    return out, stats


def render_shelf_view(pb: Any, cfg: Any, scene: ShelfScene, sensor: Sensor, intr: Any, view: list[float],
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]], dict[str, Any]]:
    """(rgb uint8 H×W×3, sparse depth float32 m H×W, labels uint16 H×W, per-label info, sensor effects)."""
    import pybullet as p

    from .synth import depth_buffer_to_z

    w, h = cfg.width, cfg.height
    proj = projection_matrix(intr, w, h, cfg.near, cfg.far)
    _, _, rgba, dbuf, seg = pb.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER, **scene.light)
    clean = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3])
    seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
    z = depth_buffer_to_z(np.asarray(dbuf).reshape(h, w), cfg.near, cfg.far)
    z[seg < 0] = 0.0
    bodies = [o.body for o in scene.objects]
    shiny = np.isin(seg, [o.body for o in scene.objects if o.shiny])
    obj_seg = np.where(np.isin(seg, bodies), seg, -1)
    strength = float(rng.uniform(0.6, 1.0))
    depth, holes = sensor_depth(z, sensor, intr, rng, seg=obj_seg, rgb=clean, shiny_mask=shiny, strength=strength)
    depth, extra = sparse_returns(depth, clean, sensor, rng)
    holes.update(extra)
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
    valid = float((depth > 0).mean())
    return rgb, depth, labels, objects, {"hole_strength": round(strength, 3), "valid_fraction": round(valid, 4),
                                         "holes": {k: round(v, 5) for k, v in holes.items()}, "rgb": effects}


def generate_shelf_scene(cfg: Any, index: int, out: Path) -> dict[str, Any]:
    """Simulate and render shelf scene ``index`` into ``out/scene_XXXXXX``; returns a summary."""
    import pybullet as p
    from pybullet_utils import bullet_client

    from .assets import AssetLibrary
    from .synth import GENERATOR_VERSION, SPLITS, _quiet_stdout, scene_dir

    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), SPLITS[cfg.split], int(index), 2]))
    library = AssetLibrary.load(cfg.assets, cfg.commercial_only) if cfg.assets != "none" else None
    sensor = choose_sensor(rng, cfg.sensors)
    intr = sensor.intrinsics(cfg.width, cfg.height, rng)
    sdir = scene_dir(out, index)
    t0 = time.perf_counter()
    with _quiet_stdout():
        pb = bullet_client.BulletClient(connection_mode=p.DIRECT)
    try:
        with tempfile.TemporaryDirectory(prefix="rice_shelf_") as tmp:
            with _quiet_stdout():
                scene = build_shelf_scene(pb, cfg, rng, Path(tmp), library)
            assets = scene_assets(scene)  # type: ignore[arg-type]  (a RealisticScene's fields)
            n_labels = []
            for v in range(cfg.views):
                view, _, cam = shelf_camera(pb, rng, scene, sensor, intr, cfg.width, cfg.height, v, cfg.views)
                rgb, depth, labels, objs, effects = render_shelf_view(pb, cfg, scene, sensor, intr, view, rng)
                extra = {
                    "synth": {"generator_version": GENERATOR_VERSION, "style": "shelf", "style_version": STYLE_VERSION,
                              "split": cfg.split, "asset_split": "train" if cfg.split == "train" else "heldout",
                              "seed": cfg.seed, "scene": index, "view": v, "num_scene_objects": len(scene.objects),
                              "asset_manifest": str(library.root / "manifest.json") if library else None},
                    "camera": {**cam, "sensor": sensor.name},
                    "sensor": {"name": sensor.name, "kind": sensor.kind, "intrinsics": intr.to_dict(),
                               "min_range": sensor.min_range, "max_range": sensor.max_range,
                               "depth_unit": sensor.depth_unit, **effects},
                    "table": {"height": 0.0, "size": [scene.inner[0], scene.inner[1]]},
                    "container": scene.container,
                    "surfaces": scene.surfaces,
                    "lighting": scene.light,
                    "distractors": [],
                    "assets": assets,
                    "objects": objs,
                }
                write_frame(sdir / f"view_{v}", Frame(rgb=rgb, depth=depth, intrinsics=intr), labels=labels,
                            depth_scale=max(sensor.depth_unit, 0.0001), extra_meta=extra)
                n_labels.append(len(objs))
    finally:
        pb.disconnect()
    return {"scene": index, "objects": len(scene.objects), "labels_per_view": n_labels, "sensor": sensor.name,
            "container": scene.container["kind"], "seconds": time.perf_counter() - t0}
