"""Act on uncertainty: grasp the object RICE is least sure of, look again, until no uncertain object remains.

The interactive loop of the RICE paper (section 4.4), simulated. Each round the robot

1. looks: renders the RGB-D frame of a synthetic tabletop scene from a fixed camera
   (``rice_engine.data.interactive.InteractiveScene``, PyBullet);
2. segments it: the bundled classical segmenter (``--initial segment``, default) or a simulated
   initial method made from the ground truth (``--initial simulated --profile uoisnet3d``);
3. refines it with RICE (the shipped weights) and reads the "look here" list: the refined objects
   flagged ``uncertain`` (confidence below the checkpoint's threshold; ``--uncertain-below``
   overrides it; the confidence is the checkpoint's estimator's, see the model card);
4. acts: grasps the most uncertain object (lowest confidence), simulated by removing the ground-truth
   object under its mask from the scene; the rest settles, and the next round starts.

It stops when nothing is on the look-here list (every remaining mask is one the tree agrees on), when
the table is empty, or after ``--max-interactions``. A grasp of a mask over no object (a false
positive) removes nothing; the robot remembers the spot and does not probe a mask there again.

Each round prints the objects on the table, the look-here ids with their confidences and the F_n@.75
of the initial and the refined segmentation against the ground truth; the end compares the number of
interactions with the number of objects (what singulating every object would have cost).

    python examples/look_here_loop.py                                  # 640×480, 8–12 objects, seed 0
    python examples/look_here_loop.py --seed 3 --initial simulated --profile pointgroup --out look_here/
    python examples/look_here_loop.py --style realistic --assets ~/.cache/rice/assets
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from rice_engine.data.interactive import DEFAULTS, InteractiveScene
from rice_engine.metrics import frame_metrics
from rice_engine.types import ObjectInfo, RefineParams
from rice_engine.uncertainty import ESTIMATORS

PROBED_IOU = 0.5  # a look-here mask this close to a spot already probed empty is not probed again


def initial_segmentation(scene: InteractiveScene, method: str, profile: str, seed: int) -> np.ndarray:
    """The initial segmentation RICE refines: the classical segmenter, or a simulated method."""
    if method == "segment":
        from rice_engine.initial import segment

        return segment(scene.frame)
    from rice_engine.data.perturb import simulate_initial

    return simulate_initial(scene.labels, profile, seed=seed, depth=scene.frame.depth, rgb=scene.frame.rgb)


def look_here(objects: list[ObjectInfo], labels: np.ndarray, below: Optional[float],
              probed_empty: list[np.ndarray]) -> list[ObjectInfo]:
    """The uncertain objects, most uncertain first, minus masks over spots already probed empty."""
    out = []
    for o in objects:
        if not (o.uncertain if below is None else o.confidence < below):
            continue
        m = labels == o.id
        if any(_iou(m, p) >= PROBED_IOU for p in probed_empty):
            continue
        out.append(o)
    return sorted(out, key=lambda o: (o.confidence, o.id))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / u if u else 0.0


def _fn75(pred: np.ndarray, gt: np.ndarray) -> float:
    return float(frame_metrics(pred, gt)["Fn@.75"])


def round_figure(scene: InteractiveScene, initial: np.ndarray, res: Any, look: list[ObjectInfo],
                 width: int = 320) -> np.ndarray:
    """initial | refined | uncertainty with the look-here objects outlined | ground truth; the object
    acted on next is boxed in red on every panel."""
    import cv2

    from rice_engine.viz import refinement_figure

    rgb = scene.frame.rgb.copy()
    if look:
        x0, y0, x1, y1 = look[0].bbox
        cv2.rectangle(rgb, (x0, y0), (x1 - 1, y1 - 1), (255, 0, 0), max(1, rgb.shape[1] // 320))
    return refinement_figure(rgb, initial, res.labels, res.uncertainty, scene.labels, width=width,
                             contour_mean=res.contour_mean, uncertain_ids=[o.id for o in look])


def run(scene: InteractiveScene, refiner: Any, *, initial: str = "segment", profile: str = "uoisnet3d",
        max_interactions: int = 20, uncertain_below: Optional[float] = None,
        params: Optional[RefineParams] = None, out: Optional[Path] = None,
        log: Callable[[str], None] = print) -> dict[str, Any]:
    """The loop on ``scene`` with ``refiner``; returns a summary (per-round records included)."""
    params = params or RefineParams()
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
    start_objects, start_visible = scene.num_objects, scene.num_visible
    below = refiner.uncertain_below if uncertain_below is None else uncertain_below
    log(f"scene seed {scene.cfg.seed} ({scene.style}, {scene.cfg.split} split, {scene.cfg.width}×{scene.cfg.height}): "
        f"{start_objects} objects on the table, {start_visible} visible; "
        f"uncertain = confidence < {below:.2f}")
    rounds: list[dict[str, Any]] = []
    probed_empty: list[np.ndarray] = []
    grasps = empty = 0
    stop = "max interactions reached"
    t_loop, c_loop = time.perf_counter(), time.process_time()
    for rnd in range(max_interactions + 1):
        gt = scene.labels
        if scene.num_visible == 0:
            stop = "the table is empty"
            break
        t = time.perf_counter()
        init = initial_segmentation(scene, initial, profile, seed=params.seed + rnd)
        t_init = time.perf_counter() - t
        t, c = time.perf_counter(), time.process_time()
        res = refiner.refine(scene.frame, init, params=RefineParams(**{**params.to_dict(), "seed": params.seed + rnd}))
        t_refine, c_refine = time.perf_counter() - t, time.process_time() - c
        look = look_here(res.objects, res.labels, uncertain_below, probed_empty)
        rec: dict[str, Any] = {
            "round": rnd, "objects": scene.num_objects, "visible": scene.num_visible,
            "initial_masks": int(np.count_nonzero(np.unique(init))),
            "refined_masks": len(res.objects),
            "look_here": [{"id": o.id, "confidence": round(o.confidence, 3)} for o in look],
            "Fn@.75_initial": _fn75(init, gt), "Fn@.75_refined": _fn75(res.labels, gt),
            "seconds": {"initial": round(t_init, 3), "refine": round(t_refine, 3), "refine_cpu": round(c_refine, 3)},
        }
        lh = ", ".join(f"#{o.id} ({o.confidence:.2f})" for o in look) or "none"
        log(f"round {rnd}: {rec['objects']} objects ({rec['visible']} visible), {rec['initial_masks']} initial → "
            f"{rec['refined_masks']} refined masks; Fn@.75 {rec['Fn@.75_initial']:.3f} → {rec['Fn@.75_refined']:.3f}; "
            f"look here: {lh}  [initial {t_init:.2f} s, refine {t_refine:.2f} s ({c_refine:.1f} s CPU)"
            f"{', partial' if res.partial else ''}]")
        if out is not None:
            from rice_engine.viz import save_rgb

            save_rgb(out / f"round_{rnd:02d}.png", round_figure(scene, init, res, look))
        if not look:
            stop = "no uncertain object left"
            rounds.append(rec)
            break
        if rnd == max_interactions:
            rounds.append(rec)
            break
        target = look[0]
        mask = res.labels == target.id
        t = time.perf_counter()
        removed = scene.remove_under(mask)
        t_act = time.perf_counter() - t
        rec["seconds"]["act"] = round(t_act, 3)
        if removed is None:
            empty += 1
            probed_empty.append(mask)
            rec["acted"] = {"id": target.id, "confidence": target.confidence, "removed": None}
            log(f"  grasp #{target.id} (confidence {target.confidence:.2f}): nothing there (a false positive); "
                f"will not probe it again")
        else:
            grasps += 1
            rec["acted"] = {"id": target.id, "confidence": target.confidence, "removed": removed.to_dict()}
            fell = f", {len(removed.fell)} fell off the table" if removed.fell else ""
            log(f"  grasp #{target.id} (confidence {target.confidence:.2f}): picked up '{removed.name}' (ground-truth "
                f"#{removed.label}, {removed.overlap} of {int(mask.sum())} mask px on it){fell}; "
                f"{scene.num_objects} objects left  [act + settle + render {t_act:.2f} s]")
        rounds.append(rec)
    interactions = grasps + empty
    summary = {
        "stop": stop, "rounds": len(rounds), "interactions": interactions, "grasps": grasps, "empty_grasps": empty,
        "objects_start": start_objects, "visible_start": start_visible, "objects_left": scene.num_objects,
        "uncertain_below": below, "seconds": round(time.perf_counter() - t_loop, 2),
        "cpu_seconds": round(time.process_time() - c_loop, 2), "per_round": rounds,
    }
    log(f"done after {len(rounds)} rounds: {stop}")
    log(f"{interactions} interactions ({grasps} grasps, {empty} on nothing) for {start_objects} objects "
        f"({start_visible} visible at the start); singulating every object would have cost {start_objects}; "
        f"{scene.num_objects} left on the table; "
        + (f"refined Fn@.75 {rounds[0]['Fn@.75_refined']:.3f} in the first round, "
           f"{rounds[-1]['Fn@.75_refined']:.3f} in the last; " if rounds else "")
        + f"{summary['seconds']:.1f} s ({summary['cpu_seconds']:.1f} s CPU)")
    if out is not None:
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s = ap.add_argument_group("scene")
    s.add_argument("--seed", type=int, default=0, help="scene seed (as rice data synth --seed)")
    s.add_argument("--index", type=int, default=0, help="scene index within the seed")
    s.add_argument("--split", choices=("train", "test"), default=DEFAULTS["split"], help="object set (test: unseen)")
    s.add_argument("--style", choices=("default", "realistic"), default="default",
                   help="default: PyBullet only; realistic: asset cache, sensor defects")
    s.add_argument("--assets", default=None, help="realistic style: asset cache (None: the default cache; 'none': no assets)")
    s.add_argument("--width", type=int, default=DEFAULTS["width"], help="image width (px)")
    s.add_argument("--height", type=int, default=DEFAULTS["height"], help="image height (px)")
    s.add_argument("--min-objects", type=int, default=DEFAULTS["min_objects"], help="fewest objects dropped")
    s.add_argument("--max-objects", type=int, default=DEFAULTS["max_objects"], help="most objects dropped")
    s.add_argument("--min-area", type=int, default=DEFAULTS["min_area"], help="px; smaller visible objects are unlabelled")
    s.add_argument("--settle-steps", type=int, default=DEFAULTS["settle_steps"],
                   help="simulation steps (240 Hz) to settle, at the start and after each grasp")
    r = ap.add_argument_group("perception")
    r.add_argument("--initial", choices=("segment", "simulated"), default="segment",
                   help="initial segmentation: the classical segmenter or a simulated method (from the ground truth)")
    r.add_argument("--profile", default="uoisnet3d", help="simulated method (rice_engine.data.perturb.PROFILES)")
    r.add_argument("--weights", default=None, help="checkpoint (None: the shipped weights)")
    r.add_argument("--device", default="auto", help="auto, cpu or cuda:N")
    r.add_argument("--threads", type=int, default=None, help="torch threads (None: torch's default)")
    r.add_argument("--deadline-ms", type=float, default=None, help="refinement budget per round (None: none)")
    r.add_argument("--uncertain-below", type=float, default=None,
                   help="confidence under which an object is uncertain (None: the checkpoint's)")
    r.add_argument("--estimator", choices=ESTIMATORS, default=None,
                   help="how the tree becomes confidences: the paper's share of leaves, every graph SGS-Net "
                        "scored weighted by exp((s - s_max) / T), or that times the SO-Nets' doubts about "
                        "each mask (evidence) (None: the checkpoint's)")
    r.add_argument("--temperature", type=float, default=None,
                   help="T of --estimator scored/evidence (None: the checkpoint's)")
    ap.add_argument("--max-interactions", type=int, default=20, help="stop after this many grasps")
    ap.add_argument("--out", type=Path, default=None, help="folder for a PNG per round and summary.json")
    return ap


def main(argv: Optional[list[str]] = None) -> int:
    a = build_parser().parse_args(argv)
    from rice_engine.data.perturb import PROFILES
    from rice_engine.refiner import Refiner

    if a.initial == "simulated" and a.profile not in PROFILES:
        print(f"unknown --profile {a.profile!r}; choose from {sorted(PROFILES)}", file=sys.stderr)
        return 2
    t = time.perf_counter()
    refiner = Refiner.load(a.weights, device=a.device, threads=a.threads)
    for flag, attr in (("estimator", "uncertainty_estimator"), ("temperature", "uncertainty_temperature")):
        if getattr(a, flag) is not None:
            if not hasattr(refiner, attr):
                print(f"--{flag}: this Refiner has no {attr}", file=sys.stderr)
                return 2
            setattr(refiner, attr, getattr(a, flag))
    est = getattr(refiner, "uncertainty_estimator", "leaves")
    if est in ("scored", "evidence"):
        est += f"@{refiner.uncertainty_temperature:g}"
    print(f"loaded {refiner.version} on {refiner.device} in {time.perf_counter() - t:.1f} s "
          f"(confidence: {est})", flush=True)
    t = time.perf_counter()
    cfg = dict(split=a.split, width=a.width, height=a.height, min_objects=a.min_objects, max_objects=a.max_objects,
               min_area=a.min_area, settle_steps=a.settle_steps)
    if a.style == "realistic":
        cfg["assets"] = a.assets
    with InteractiveScene(a.seed, a.style, index=a.index, **cfg) as scene:
        print(f"built the scene in {time.perf_counter() - t:.1f} s", flush=True)
        run(scene, refiner, initial=a.initial, profile=a.profile, max_interactions=a.max_interactions,
            uncertain_below=a.uncertain_below, params=RefineParams(deadline_ms=a.deadline_ms), out=a.out,
            log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
