"""Every child the search weighs, by op: SGS-Net's gap over its parent and whether it truly helps.

    python examples/op_audit.py --data ~/.cache/rice/synth/rvalc2 --format frames --foreground labels
    python examples/op_audit.py --data ../shared/data/ycbv --format ycbv --foreground estimate

For each frame and initial method (the sota experiment's initials and foregrounds, one seed), RICE
runs with the checkpoint's rules (``--margin``, ``--merge-margin``, ``--delete-margin`` override them); every child —
kept or turned down — is compared with its parent twice: SGS-Net's gap (child − parent score) and
the true change of 0.8·F + 0.2·F@.75 (what SGS-Net estimates). A child *helps* when the true score
rises, *harms* when it falls. The tables give, per op and margin, how many helping and harming
children would pass (gap above the margin): the trade a margin makes, before the search's later
choices. The tree itself follows the rules it ran with, so the sota experiment (``rice eval
--experiment sota --margin M --merge-margin M2 --delete-margin D``) remains the measure of what a margin costs.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
from tqdm import tqdm

from rice_engine.experiments.frames import engine_view, frame_foreground, initial_segmentation, load_frames
from rice_engine.metrics import graph_score_target
from rice_engine.refiner import Refiner
from rice_engine.types import RefineParams

METHODS = "truth,uoisnet3d,ucn,maskrcnn,pointgroup"
MARGINS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3)


def children(tree) -> list[tuple[object, object]]:
    """(parent node, child node) for every child, kept or turned down."""
    nodes = list(tree.nodes) + list(tree.rejected)
    return [(tree.nodes[n.parent], n) for n in nodes if n.parent is not None]


Row = tuple[str, str, str, float, float, bool]  # op, method, frame, SGS-Net gap, true change, kept


def audit(refiner: Refiner, frames: list, methods: list[str], foreground: str, params: RefineParams) -> list[Row]:
    """One RICE run (seed 0) per frame and method; a row for every child of its tree."""
    rows: list[Row] = []
    with tqdm(total=len(frames) * len(methods), desc="op audit", unit="run") as bar:
        for i, (name, frame, gt) in enumerate(frames):
            for method in methods:
                init = engine_view(initial_segmentation(method, frame, gt, i), params.min_size)
                res = refiner.refine(frame, init, foreground=frame_foreground(foreground, gt),
                                     params=replace(params, seed=0), keep_tree=True)
                kept_ids = {id(n) for n in res.tree.nodes}
                target: dict[int, float] = {}  # per node: a parent has several children

                def true_score(node) -> float:
                    if id(node) not in target:
                        target[id(node)] = graph_score_target(node.graph.labels, gt)
                    return target[id(node)]

                for parent, child in children(res.tree):
                    change = true_score(child) - true_score(parent)
                    rows.append((child.op, method, name, child.score - parent.score, change, id(child) in kept_ids))
                bar.update(1)
    return rows


def report(rows: list[Row]) -> None:
    for op in sorted({r[0] for r in rows}):
        sel = [r for r in rows if r[0] == op]
        gap = np.array([r[3] for r in sel])
        change = np.array([r[4] for r in sel])
        helps, harms = change > 1e-9, change < -1e-9
        print(f"\n{op}: {len(sel)} children, {int(helps.sum())} help, {int(harms.sum())} harm")
        print("| margin | helping passing | harming passing | neutral passing |")
        print("|---|---|---|---|")
        for m in MARGINS:
            passing = gap > m
            print(f"| {m:.2f} | {int((passing & helps).sum())} | {int((passing & harms).sum())} | "
                  f"{int((passing & ~helps & ~harms).sum())} |")
    print("\nharming children the search kept:")
    for op, method, name, g, c, kept in rows:
        if kept and c < -1e-9:
            print(f"  {op:6s} {method:10s} {name}: SGS-Net gap {g:+.3f}, true change {c:+.3f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--format", default="auto")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--methods", default=METHODS)
    ap.add_argument("--foreground", choices=("estimate", "labels"), default="labels")
    ap.add_argument("--margin", type=float, default=None)
    ap.add_argument("--merge-margin", type=float, default=None)
    ap.add_argument("--delete-margin", type=float, default=None)
    a = ap.parse_args()
    refiner = Refiner.load(a.weights, device="cpu")
    params = RefineParams(margin=a.margin, merge_margin=a.merge_margin, delete_margin=a.delete_margin)
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    rows = audit(refiner, load_frames(a.data, a.format, a.limit), methods, a.foreground, params)
    rp = refiner.resolve_params(params, estimated_foreground=a.foreground == "estimate")
    print(f"{len(rows)} children ({a.data}, methods {a.methods}, foreground {a.foreground}; margins: split "
          f"{rp.margin:g}, merge {rp.merge_margin:g}, delete {rp.delete_margin:g}, add {rp.add_margin:g})")
    report(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
