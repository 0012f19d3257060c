"""``rice segment``: the classical initial segmentation of one RGB-D frame (``rice_engine.initial``, no model)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .. import image_io as io
from .. import initial
from ..initial import segment
from ..viz import overlay
from ..types import Frame, InputError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "segment", help="classical initial instance segmentation of one RGB-D frame (no model)",
        description=initial.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rgb", type=Path, required=True, metavar="RGB.png", help="colour image (PNG/JPEG)")
    p.add_argument("--depth", type=Path, required=True, metavar="DEPTH.png",
                   help="uint16 depth PNG (× --depth-scale metres) or float32 .npy in metres")
    p.add_argument("--intrinsics", type=Path, required=True, metavar="K.json", help='JSON {"fx", "fy", "cx", "cy"}')
    p.add_argument("--depth-scale", type=float, default=io.DEFAULT_DEPTH_SCALE, metavar="S",
                   help=f"metres per depth PNG unit (default: {io.DEFAULT_DEPTH_SCALE})")
    p.add_argument("--foreground", type=Path, default=None, metavar="MASK.png",
                   help="optional foreground mask PNG (non-zero = may be an object); default: above the table plane")
    p.add_argument("--out", type=Path, default=Path("labels.png"), metavar="labels.png",
                   help="uint16 label PNG to write (default: labels.png)")
    p.add_argument("--viz", type=Path, default=None, metavar="overlay.png",
                   help="also write the RGB with the labels overlaid")
    p.add_argument("--min-size", type=int, default=250, help="smallest object in pixels (default: 250)")
    p.add_argument("--depth-jump", type=float, default=0.02, help="relative depth discontinuity (default: 0.02)")
    p.add_argument("--normal-angle", type=float, default=30.0, metavar="DEG",
                   help="smallest concave crease angle cut, degrees (default: 30)")
    p.add_argument("--min-peak", type=float, default=0.02, metavar="M",
                   help="height an object must reach above the table, metres (default: 0.02)")
    p.add_argument("--keep-border-cut", action="store_true",
                   help="keep segments cut by the top or a side image border (default: drop them)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    try:
        rgb = io.read_rgb(args.rgb)
        depth = io.read_depth(args.depth, args.depth_scale)
        frame = Frame(rgb=rgb, depth=depth, intrinsics=io.read_intrinsics(args.intrinsics))
        fg = None
        if args.foreground is not None:
            if not args.foreground.is_file():
                raise InputError("foreground", f"no such file: {args.foreground}")
            fg = io.decode_mask(args.foreground.read_bytes(), "foreground")
        t0 = time.perf_counter()
        labels = segment(frame, foreground=fg, min_size=args.min_size, depth_jump=args.depth_jump,
                         normal_angle_deg=args.normal_angle, min_peak=args.min_peak,
                         border_cut=not args.keep_border_cut)
        dt = time.perf_counter() - t0
    except InputError as e:
        print(f"rice segment: error: {e}", file=sys.stderr)
        return 2
    io.write_labels(args.out, labels)
    if args.viz is not None:
        io.write_rgb(args.viz, overlay(rgb, labels))
    print(f"rice segment: {int(labels.max())} objects in {dt:.3f} s → {args.out}"
          + (f", {args.viz}" if args.viz is not None else ""))
    return 0
