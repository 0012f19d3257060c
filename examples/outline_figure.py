"""The outline term's picture: what it measures of an Add region, over every uncovered pixel (its definition until
session 23) and more than ``BAND_PX`` off the search's foreground (now).

    python examples/outline_figure.py docs/outline_off_foreground.jpg --data ~/.cache/rice/ycbv60 \\
        --frame 0001/000007 --method uoisnet3d

The frame's simulated initial segmentation (seeded by the frame's index, as the experiments do) and the labelled
foreground (the objects grown by 7 px, ``labelled_foreground``) give the Add op's candidates; the largest is drawn
in blue, the foreground's edge in yellow, and the part of the candidate's outline band that the term measures in red
(no boundary evidence) and green (evidence above 0.5). Each panel prints the candidate's unsupported outline.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from rice_engine.boundary_evidence import BoundaryEvidence
from rice_engine.experiments.frames import engine_view, initial_segmentation, labelled_foreground, load_frames
from rice_engine.graph import Mask, SegGraph
from rice_engine.image_io import encode_rgb
from rice_engine.ops.add import add_candidates

MIN_SIZE = 50  # the engine's view of an initial segmentation, as the experiments have it


def panel(rgb: np.ndarray, ev: BoundaryEvidence, m: Mask, labels: np.ndarray, fg: np.ndarray,
          with_fg: bool, title: str) -> np.ndarray:
    """``m`` over the dimmed image, the foreground's edge, and the outline band the term measures (red: no
    evidence, green: evidence above 0.5), against ``fg`` (``with_fg``) or every uncovered pixel."""
    u = ev._outline(m, labels, ev._far(fg) if with_fg else None)  # the term's value for this one mask
    img = (rgb.astype(np.float32) * 0.45).astype(np.uint8)
    full = m.full(labels.shape)
    img[full] = (0.5 * img[full] + np.array([0, 60, 160])).clip(0, 255).astype(np.uint8)
    img[fg & ~cv2.erode(fg.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)] = (255, 220, 0)
    win, band = ev.outline_band(m, labels, fg if with_fg else None)  # the pixels the term measures
    sub, seen = img[win], ev.map[win] > 0.5
    sub[band & ~seen], sub[band & seen] = (255, 40, 40), (40, 255, 40)
    y0, x0, y1, x1 = m.box
    crop = img[max(0, y0 - 40):y1 + 40, max(0, x0 - 40):x1 + 40]
    crop = cv2.resize(crop, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    for k, text in enumerate((title, f"unsupported outline {u:.2f}")):
        cv2.putText(crop, text, (8, 22 + 24 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
    print(f"{title}: unsupported outline {u:.3f}")
    return crop


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="JPEG to write")
    ap.add_argument("--data", default=str(Path.home() / ".cache/rice/ycbv60"),
                    help="YCB-Video frames (default: the 60 labelled frames of videos 0000-0002, as "
                         "docs/generalisation.md fetches them)")
    ap.add_argument("--frame", default="0001/000007")
    ap.add_argument("--method", default="uoisnet3d")
    args = ap.parse_args()
    found = [(i, f, gt) for i, (name, f, gt) in enumerate(load_frames(args.data)) if name == args.frame]
    if not found:
        ap.error(f"no frame {args.frame} in {args.data} (the 60 labelled frames of videos 0000-0002 hold it: "
                 "docs/generalisation.md says where they come from)")
    i, frame, gt = found[0]
    xyz = frame.point_cloud()
    valid = np.isfinite(xyz).all(2) & (xyz[..., 2] > 0)
    ev = BoundaryEvidence(xyz, valid)
    fg = labelled_foreground(gt)
    g = SegGraph.from_labels(engine_view(initial_segmentation(args.method, frame, gt, i), MIN_SIZE), MIN_SIZE, 10)
    cands = [c for c in (Mask.from_full(c, "add") for c in add_candidates(fg, g.labels, 250, seen=valid)) if c]
    if not cands:
        ap.error("the foreground leaves no Add candidate in this frame")
    m = max(cands, key=lambda c: c.area)
    labels = g.replace(list(g.masks) + cands).labels
    panels = [panel(frame.rgb, ev, m, labels, fg, False, "before: every uncovered pixel"),
              panel(frame.rgb, ev, m, labels, fg, True, "now: > 3 px off the foreground")]
    h = max(p.shape[0] for p in panels)
    panels = [cv2.copyMakeBorder(p, 0, h - p.shape[0], 0, 6, cv2.BORDER_CONSTANT, value=(255, 255, 255)) for p in panels]
    with open(args.out, "wb") as f:
        f.write(encode_rgb(np.hstack(panels), ".jpg", 88))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
