"""The README picture: real validation frames refined from simulated initial segmentations.

    python examples/readme_figure.py docs/refine_example.png 0001/000001:uoisnet3d 0001/000005:maskrcnn

Each ``FRAME:METHOD`` is a frame of ``--data`` (YCB-Video layout, ``video/frame``) and a simulated
initial method (or ``classical``, ``truth``), refined with the shipped weights, the labelled
foreground and seed 0 (as ``rice eval --experiment sota --foreground labels`` does). One row per
pair: initial | refined | uncertainty (the "look here" objects outlined) | ground truth. Prints
F_n@.75 before and after, each object's confidence and doubts, and the result's notes.
"""

from __future__ import annotations

import argparse

import numpy as np

from rice_engine.experiments.frames import initial_segmentation, labelled_foreground, load_frames
from rice_engine.metrics import frame_metrics
from rice_engine.refiner import Refiner
from rice_engine.types import RefineParams
from rice_engine.viz import refinement_figure, save_rgb


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="PNG to write")
    ap.add_argument("pairs", nargs="+", metavar="FRAME:METHOD")
    ap.add_argument("--data", default="../shared/data/ycbv")
    ap.add_argument("--weights", default=None)
    a = ap.parse_args()
    refiner = Refiner.load(a.weights)
    frames = {name: (i, fr, gt) for i, (name, fr, gt) in enumerate(load_frames(a.data, "ycbv"))}
    rows = []
    for pair in a.pairs:
        name, _, method = pair.partition(":")
        if name not in frames:
            ap.error(f"{name}: not a frame of {a.data} (have {', '.join(sorted(frames))})")
        i, fr, gt = frames[name]
        init = initial_segmentation(method or "uoisnet3d", fr, gt, i)
        res = refiner.refine(fr, init, foreground=labelled_foreground(gt), params=RefineParams(seed=0))
        look = [o.id for o in res.objects if o.uncertain]
        print(f"{name} {method}: F_n@.75 {frame_metrics(init, gt)['Fn@.75']:.2f} -> "
              f"{frame_metrics(res.labels, gt)['Fn@.75']:.2f}; look here {look}")
        for o in res.objects:
            print(f"  #{o.id} {o.op:8s} confidence {o.confidence:.2f} doubts "
                  + " ".join(f"{k} {v:.2f}" for k, v in o.doubts.items()))
        for n in res.notes:
            print(f"  note: {n}")
        rows.append(refinement_figure(fr.rgb, init, res.labels, res.uncertainty, gt=gt, uncertain_ids=look))
    save_rgb(a.out, np.concatenate(rows, axis=0))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
