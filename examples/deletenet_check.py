"""DeleteNet and SGS-Net on deletes, object by object (the figures of docs/results.md, 2026-12-20).

    python examples/deletenet_check.py --data ~/.cache/rice/synth/rvalc --format frames --truth
    python examples/deletenet_check.py --data ../shared/data/ycbv --format ycbv --profiles
    python examples/deletenet_check.py ... --weights A.pt --deletenet-from B.pt   # B's DeleteNet in A

``--truth``: every ground-truth object of every frame, scored by ``Refiner.assess`` with the objects'
region as the foreground: the share DeleteNet would delete (keep < 0.5), split into camouflaged objects
(``rice data synth --camouflage``, read from meta.json) and the others; and for the first 6 objects
of a frame, the share of pairs in which SGS-Net scores the truth above the truth without that object.
``--profiles``: the masks of the four simulated initial methods (seeded by the frame index), no
foreground: the share of object masks (a majority of their pixels on one object) DeleteNet would
delete and of background masks (a majority on the background) it would keep.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from rice_engine.experiments.frames import initial_segmentation, load_frames
from rice_engine.refiner import Refiner

PROFILES = ("uoisnet3d", "ucn", "maskrcnn", "pointgroup")


def camouflaged_labels(root: Path, name: str) -> set[int]:
    meta = root / name / "meta.json"
    objects = json.loads(meta.read_text()).get("objects", []) if meta.is_file() else []
    return {o["label"] for o in objects if str(o.get("texture")).startswith("camouflage")}


def truth_check(refiner: Refiner, frames: list, root: Path) -> None:
    keep = {True: [], False: []}
    wins = {True: [], False: []}
    for name, frame, gt in frames:
        camo = camouflaged_labels(root, name)
        fg = gt > 0
        a = refiner.assess(frame, gt, fg)
        scored = [o for o in a.objects if o.keep is not None]
        for o in scored:
            keep[o.id in camo].append(o.keep)
        for o in scored[:6]:
            less = np.where(gt == o.id, 0, gt)
            wins[o.id in camo].append(a.score > refiner.score(frame, less, fg))
    for c in (True, False):
        k, w = np.array(keep[c]), np.array(wins[c])
        if len(k):
            print(f"{'camouflaged' if c else 'other'} objects: n={len(k)} deleted {np.mean(k < 0.5):.1%} | "
                  f"truth beats truth-less-it {np.mean(w):.1%} (n={len(w)})")


def profile_check(refiner: Refiner, frames: list) -> None:
    obj, bg = [], []
    for i, (_, frame, gt) in enumerate(frames):
        for method in PROFILES:
            init = initial_segmentation(method, frame, gt, i)
            for o in refiner.assess(frame, init, None).objects:
                if o.keep is None:
                    continue
                labels, counts = np.unique(gt[init == o.id], return_counts=True)
                if counts.max() * 2 <= counts.sum():
                    continue  # no majority: neither an object nor background
                (bg if labels[np.argmax(counts)] == 0 else obj).append(o.keep)
    o, b = np.array(obj), np.array(bg)
    print(f"object masks: n={len(o)} deleted {np.mean(o < 0.5):.1%} | background masks: n={len(b)} "
          f"kept {np.mean(b >= 0.5) if len(b) else float('nan'):.1%}")


def use_deletenet(refiner: Refiner, donor) -> None:
    """``refiner`` with ``donor``'s DeleteNet (its stream heads and MLP; the streams must be the same)."""
    refiner.nets.delete.load_state_dict(donor.delete.state_dict())
    refiner.nets.delete_head.load_state_dict(donor.delete_head.state_dict())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--format", default="auto")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--deletenet-from", default=None, metavar="CKPT",
                    help="use this checkpoint's DeleteNet (same streams) inside --weights")
    ap.add_argument("--truth", action="store_true")
    ap.add_argument("--profiles", action="store_true")
    a = ap.parse_args()
    if not (a.truth or a.profiles):
        ap.error("say --truth, --profiles or both")
    refiner = Refiner.load(a.weights, device="cpu")
    if a.deletenet_from:
        use_deletenet(refiner, Refiner.load(a.deletenet_from, device="cpu").nets)
    frames = load_frames(a.data, a.format, a.limit)
    if a.truth:
        truth_check(refiner, frames, Path(a.data))
    if a.profiles:
        profile_check(refiner, frames)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
