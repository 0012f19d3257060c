"""``rice data synth`` (generate synthetic scenes) and ``rice data preview`` (contact sheet)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _synth(args: argparse.Namespace) -> int:
    from .synth import SynthConfig, run_synth

    cfg = SynthConfig(split=args.split, seed=args.seed, width=args.width, height=args.height, views=args.views,
                      min_objects=args.min_objects, max_objects=args.max_objects, min_area=args.min_area)
    stats = run_synth(cfg, Path(args.out), args.scenes, workers=args.workers, start=args.start,
                      progress=not args.no_progress)
    print(json.dumps({"out": str(args.out), **stats}), file=sys.stderr)
    return 0


def _preview(args: argparse.Namespace) -> int:
    from .perturb import PROFILES
    from .preview import write_contact_sheet

    if args.profile not in PROFILES and args.profile != "all":
        print(f"unknown profile {args.profile!r}; choose from {sorted(PROFILES)}", file=sys.stderr)
        return 2
    out = write_contact_sheet(Path(args.dir), Path(args.out), frames=args.frames, profile=args.profile,
                              seed=args.seed, cell_width=args.cell_width)
    print(out)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("data", help="synthetic scenes and dataset previews")
    sub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    s = sub.add_parser("synth", help="generate synthetic cluttered tabletop scenes (PyBullet)")
    s.add_argument("--scenes", type=int, required=True, help="number of scenes")
    s.add_argument("--out", required=True, help="output folder (scene_XXXXXX/view_K frame folders)")
    s.add_argument("--workers", type=int, default=1, help="processes (results do not depend on it)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--split", choices=("train", "test"), default="train", help="disjoint object sets")
    s.add_argument("--views", type=int, default=5, help="views per scene")
    s.add_argument("--start", type=int, default=0, help="index of the first scene")
    s.add_argument("--width", type=int, default=640)
    s.add_argument("--height", type=int, default=480)
    s.add_argument("--min-objects", type=int, default=20)
    s.add_argument("--max-objects", type=int, default=30)
    s.add_argument("--min-area", type=int, default=200, help="px; smaller visible objects are unlabelled")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=_synth)

    v = sub.add_parser("preview", help="contact sheet: RGB, depth, labels, simulated initial segmentation")
    v.add_argument("dir", help="a frame folder or a folder of frames")
    v.add_argument("--out", required=True, help="sheet image (.png or .jpg)")
    v.add_argument("--frames", type=int, default=4)
    v.add_argument("--profile", default="uoisnet3d", help="initial-segmentation profile (rice_engine.data.perturb), or 'all' to compare them")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--cell-width", type=int, default=320)
    v.set_defaults(func=_preview)
