"""One live synthetic scene a simulated robot can act on: render, remove an object, let it settle, render again.

The RICE paper's interactive use (section 4.4): the robot refines its segmentation, grasps an object
whose contours are uncertain, and repeats until no uncertain object remains. ``InteractiveScene``
simulates the world side of that loop with the generator of ``rice data synth``:

    scene = InteractiveScene(seed=0, width=320, height=240, min_objects=6, max_objects=8)
    frame, gt = scene.frame, scene.labels            # Frame (rgb, depth, intrinsics), uint16 ground truth
    scene.remove_under(refined_labels == 3)          # the object a grasp of mask 3 would pick up
    frame, gt = scene.frame, scene.labels            # re-rendered after the rest settled

The scene is the one ``rice data synth`` writes for (``seed``, ``split``, ``index``) and the camera
that scene's ``view_0`` (same random stream: the first render equals that view's RGB and labels
byte for byte, and its depth before the PNG's millimetre rounding). The camera stays put; every
render reuses the random draws of the first one (auto-exposure target and blur for the default
style; sensor noise pattern for the realistic style), so what changes between renders is the scene.

Styles: ``"default"`` needs PyBullet only; ``"realistic"`` (``rice_engine.data.realistic``) reads the
asset cache of ``rice data assets`` when there is one (``assets=...``; ``"none"`` = no assets) and
falls back to generated packaging and the default style's objects otherwise.

Labels are renumbered 1..N in drop order on every render (as in the dataset); ``objects`` maps
each current label to the scene object (``object``: a stable index into the scene's objects) so
callers can follow an object across renders. Removing an object is ``pybullet.removeBody``; the
others then fall into the gap for ``settle_steps`` simulation steps (240 Hz), and any that end up
off the table are removed too (``fell``).
"""

from __future__ import annotations

import copy
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..types import Frame, InputError, Intrinsics

# smaller and emptier than the dataset's scenes (20–30 objects): a loop that re-renders and refines every round
DEFAULTS: dict[str, Any] = dict(split="test", width=640, height=480, min_objects=8, max_objects=12, min_area=200,
                                settle_steps=300)


@dataclass
class Removal:
    """What one ``remove`` / ``remove_under`` did."""

    label: int  # its label in the render it was removed from
    object: int  # stable scene object index
    name: str
    overlap: int = 0  # pixels of the acted-on mask on it (remove_under)
    fell: list[int] = field(default_factory=list)  # scene object indices that fell off the table meanwhile

    def to_dict(self) -> dict[str, Any]:
        return {"label": self.label, "object": self.object, "name": self.name, "overlap": self.overlap,
                "fell": list(self.fell)}


class InteractiveScene:
    """A settled synthetic tabletop scene in a PyBullet DIRECT client, seen from one fixed camera.

    ``seed``, ``split``, ``index`` pick the scene as ``rice data synth --seed --split`` numbers them;
    the other keywords are ``SynthConfig`` fields (``width``, ``height``, ``min_objects``,
    ``max_objects``, ``min_area``, ``settle_steps``, ``assets``, ``sensors``, ...; defaults in
    ``DEFAULTS``). ``settle_steps`` also sets how long the rest settles after each removal.
    Use as a context manager or call ``close()``.
    """

    def __init__(self, seed: int = 0, style: str = "default", *, index: int = 0, **config: Any):
        import pybullet as p
        from pybullet_utils import bullet_client

        from .synth import SynthConfig, _quiet_stdout, scene_rng, tiny_intrinsics

        self.cfg = SynthConfig(seed=int(seed), style=style, views=1, **{**DEFAULTS, **config})
        self.index = int(index)
        self.style = style
        self._tmp = tempfile.TemporaryDirectory(prefix="rice_interactive_")
        with _quiet_stdout():
            self._pb = bullet_client.BulletClient(connection_mode=p.DIRECT)
        try:
            if style == "realistic":
                from .assets import AssetLibrary
                from .realistic import build_realistic_scene, choose_sensor, robot_camera
                from .synth import SPLITS

                cfg = self.cfg
                rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, SPLITS[cfg.split], self.index, 1]))
                library = AssetLibrary.load(cfg.assets, cfg.commercial_only) if cfg.assets != "none" else None
                self._sensor = choose_sensor(rng, cfg.sensors)
                self.intrinsics: Intrinsics = self._sensor.intrinsics(cfg.width, cfg.height, rng)
                with _quiet_stdout():
                    self._scene: Any = build_realistic_scene(self._pb, cfg, rng, Path(self._tmp.name), library)
                az0 = float(rng.uniform(0, 2 * np.pi))
                self._view, self.world_from_camera, self.camera = robot_camera(
                    self._pb, rng, self._scene, self._sensor, self.intrinsics, cfg.width, cfg.height, 0, 1, az0)
                self._bodies = [o.body for o in self._scene.objects]
                self._names = [o.name for o in self._scene.objects]
            else:
                from .synth import build_scene, sample_camera

                rng = scene_rng(self.cfg.seed, self.cfg.split, self.index)
                self.intrinsics = tiny_intrinsics(self.cfg.width, self.cfg.height, self.cfg.fov_deg)
                self._scene = build_scene(self._pb, self.cfg, rng, Path(self._tmp.name))
                az0 = float(rng.uniform(0, 2 * np.pi))
                self._view, self.world_from_camera, self.camera = sample_camera(
                    self._pb, self.cfg, rng, self._scene, 0, az0, self.intrinsics)
                self._bodies = [b for b, _ in self._scene.objects]
                self._names = [s.name for _, s in self._scene.objects]
        except BaseException:
            self.close()
            raise
        self._render_rng = copy.deepcopy(rng)  # every render draws what the first one drew
        self._present = [True] * len(self._bodies)
        self.renders = 0
        self.render()

    # ------------------------------------------------------------------ state
    @property
    def num_objects(self) -> int:
        """Objects still on the table (visible or not)."""
        return sum(self._present)

    @property
    def num_visible(self) -> int:
        """Objects with a label in the current render (at least ``min_area`` px)."""
        return len(self.objects)

    def present(self) -> list[int]:
        """Scene object indices still on the table."""
        return [i for i, p in enumerate(self._present) if p]

    def render(self) -> Frame:
        """Render the current state from the fixed camera; updates ``frame``, ``labels``, ``objects``."""
        rng = copy.deepcopy(self._render_rng)
        if self.style == "realistic":
            from .realistic import render_realistic_view

            rgb, depth, labels, objs, _ = render_realistic_view(self._pb, self.cfg, self._scene, self._sensor,
                                                                self.intrinsics, self._view, rng)
        else:
            from .synth import render_view

            rgb, depth, labels, objs = render_view(self._pb, self.cfg, self._scene, self._view, rng)
        self.frame = Frame(rgb=rgb, depth=depth, intrinsics=self.intrinsics)
        self.labels: np.ndarray = labels
        self.objects: list[dict[str, Any]] = objs  # per label: label, object, name, kind, area, ...
        self.renders += 1
        return self.frame

    def object_of_label(self, label: int) -> int:
        """The scene object index behind ``label`` in the current render."""
        for o in self.objects:
            if o["label"] == int(label):
                return int(o["object"])
        raise InputError("label", f"no object with label {label} in the current render "
                                  f"(labels 1..{len(self.objects)})")

    # ------------------------------------------------------------------ acting
    def remove(self, label: int, settle: bool = True) -> Removal:
        """Take the object with ground-truth ``label`` (current render) off the table, let the rest
        settle and re-render. Returns what was removed (and what fell off the table meanwhile)."""
        obj = self.object_of_label(label)
        self._pb.removeBody(self._bodies[obj])
        self._present[obj] = False
        fell = self.settle() if settle else []
        self.render()
        return Removal(label=int(label), object=obj, name=self._names[obj], fell=fell)

    def remove_under(self, mask: np.ndarray, settle: bool = True) -> Optional[Removal]:
        """Remove the ground-truth object the bool H×W ``mask`` overlaps most (what grasping that
        mask would pick up); None, and the scene unchanged, when the mask covers no object."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != self.labels.shape:
            raise InputError("mask", f"expected shape {self.labels.shape}, got {mask.shape}")
        counts = np.bincount(self.labels[mask].astype(np.int64), minlength=len(self.objects) + 1)
        counts[0] = 0
        if not counts.any():
            return None
        label = int(np.argmax(counts))
        r = self.remove(label, settle=settle)
        r.overlap = int(counts[label])
        return r

    def settle(self, steps: Optional[int] = None) -> list[int]:
        """Step the simulation ``steps`` times (default ``settle_steps``); objects that end up off
        the table are removed. Returns their scene object indices."""
        for _ in range(self.cfg.settle_steps if steps is None else int(steps)):
            self._pb.stepSimulation()
        tx, ty = self._scene.table_size
        fell = []
        for i in self.present():
            pos, _ = self._pb.getBasePositionAndOrientation(self._bodies[i])
            if pos[2] < -0.02 or abs(pos[0]) > tx / 2 or abs(pos[1]) > ty / 2:
                self._pb.removeBody(self._bodies[i])
                self._present[i] = False
                fell.append(i)
        return fell

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        pb = getattr(self, "_pb", None)
        if pb is not None:
            try:
                pb.disconnect()
            except Exception:  # already gone
                pass
            self._pb = None
        tmp = getattr(self, "_tmp", None)
        if tmp is not None:
            tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> "InteractiveScene":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # best effort
        try:
            self.close()
        except Exception:
            pass
