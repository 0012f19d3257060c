"""``rice refine``: refine one frame from files; write labels, uncertainty and an overlay picture."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..types import add_param_flags, param_specs, params_from_flags


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("refine", help="refine the initial segmentation of one RGB-D frame",
                       description="Writes labels.png (uint16 ids 1..N), uncertainty.png (uint8, ×255), "
                                   "result.json and, with --viz, overlay.png (initial | refined | uncertainty).")
    p.add_argument("--rgb", required=True, help="colour image (PNG/JPEG)")
    p.add_argument("--depth", required=True, help="depth: uint16 PNG (× --depth-scale metres) or float32 .npy metres")
    p.add_argument("--intrinsics", required=True, help="JSON with fx, fy, cx, cy")
    p.add_argument("--initial", help="initial segmentation label PNG (default: the classical segmenter)")
    p.add_argument("--foreground", help="optional foreground mask PNG for the Add operation")
    p.add_argument("--depth-scale", type=float, default=0.001, help="metres per depth PNG unit (default 0.001)")
    p.add_argument("--weights", help="checkpoint (default: the shipped weights)")
    p.add_argument("--device", default="auto")
    p.add_argument("--out", default="rice_out", help="output folder (default ./rice_out)")
    p.add_argument("--viz", action="store_true", help="also write overlay.png")
    p.add_argument("--gt", help="ground-truth labels: print the paper metrics before and after")
    t = p.add_argument_group("refinement (RefineParams; unset: its default)")
    add_param_flags(t, [s.name for s in param_specs()])  # every field, from its schema (--cache / --no-cache too)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import image_io as io
    from ..refiner import Refiner
    from ..types import Frame, InputError, RefineParams

    try:
        rgb = io.read_rgb(args.rgb)
        depth = io.read_depth(args.depth, args.depth_scale)
        frame = Frame(rgb, depth=depth, intrinsics=io.read_intrinsics(args.intrinsics))
        if args.initial:
            initial = io.read_labels(args.initial)
        else:
            from ..initial import segment

            initial = segment(frame)
        fg = io.read_labels(args.foreground) > 0 if args.foreground else None
        params = RefineParams(**params_from_flags(args, [s.name for s in param_specs()]))
        refiner = Refiner.load(args.weights, device=args.device)
        res = refiner.refine(frame, initial, foreground=fg, params=params)
    except InputError as e:
        print(f"rice refine: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    io.write_labels(out / "labels.png", res.labels)
    (out / "uncertainty.png").write_bytes(io.encode_uncertainty(res.uncertainty))
    summary = res.summary()
    if args.gt:
        from ..metrics import frame_metrics

        gt = io.read_labels(args.gt)
        summary["metrics"] = {"initial": frame_metrics(initial, gt), "refined": frame_metrics(res.labels, gt)}
    (out / "result.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.viz:
        from ..viz import refinement_figure, save_rgb

        gt = io.read_labels(args.gt) if args.gt else None
        save_rgb(out / "overlay.png", refinement_figure(rgb, initial, res.labels, res.uncertainty, gt,
                                               contour_mean=res.contour_mean, uncertain_ids=[o.id for o in res.objects if o.uncertain]))
    s = res.stats
    print(f"{len(res.objects)} objects (initial {len(set(initial.ravel()) - {0})}), score {res.score:.3f}, "
          f"{s.graphs} graphs, {s.accepted} accepted / {s.rejected} rejected, "
          f"{res.timings['total'] * 1000:.0f} ms{' (partial)' if res.partial else ''} → {out}")
    if args.gt:
        a, b = summary["metrics"]["initial"], summary["metrics"]["refined"]
        print(f"F_n@.75 {a['Fn@.75']:.3f} → {b['Fn@.75']:.3f}   overlap F_n {a['overlap_Fn']:.3f} → {b['overlap_Fn']:.3f}")
    return 0
