"""``rice eval``: score folders of predicted label PNGs against ground truth.

Matching rule. Every label PNG gets a *frame key*, its path relative to its
root folder without ``.png``, with two simplifications:

* in a frame folder (a folder holding ``meta.json`` or the designated file,
  ``labels.png`` for ground truth and ``--pred-name`` for predictions) only
  the designated file counts and its key is the folder's path, so
  ``<frame>/labels.png`` and ``<frame>.png`` both have key ``<frame>``;
* dataset layouts drop their naming: YCB-Video's ``<video>/<frame>-label.png``
  has key ``<video>/<frame>``, OCID's ``<scene>/label/<frame>.png`` has key
  ``<scene>/<frame>`` and OSD's ``<dir>/annotation/<frame>.png`` has key
  ``<dir>/<frame>`` (the same names as ``rice_engine.data.loaders`` gives).

A prediction matches the ground-truth file with the same key (the same rule
applies to both folders). A ground truth without a prediction is scored as an
empty prediction and reported; predictions without ground truth are counted
and ignored.

Ground-truth formats (``--gt-format``) map each dataset's label convention to
ours (0 = background, other ids = objects): ``labels`` (ours, as is),
``ycbv`` (``*-label.png``; class id = instance id, 0 = background: as is),
``ocid`` (``label/*.png``; 0 and 1 (floor) become background, and 2 (table)
too in a path with a ``table`` folder, as the UCN/UOAIS loaders do) and
``osd`` (``annotation/*.png``; 0 = background, objects ≥ 1: as is). ``auto``
picks the first that fits: any ``*-label.png`` → ycbv, any ``labels.png`` →
labels, a ``label`` folder → ocid, an ``annotation`` folder → osd, else labels.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..data.frame_format import META
from ..data.loaders import read_label_png
from ..types import RefineParams
from ..metrics import METRIC_KEYS, frame_metrics, mean_metrics
from ..types import InputError

GT_FORMATS: tuple[str, ...] = ("auto", "labels", "ycbv", "ocid", "osd")
GT_NAME = "labels.png"
_DATASET_DIR = {"ocid": "label", "osd": "annotation"}  # the folder holding a dataset's label PNGs


# --------------------------------------------------------------------------- label conventions
def to_our_labels(labels: np.ndarray, gt_format: str, path: Optional[Path] = None) -> np.ndarray:
    """A dataset's uint16 H×W label image → ours (0 = background/table, other ids = objects).

    ``path`` (the label file) decides OCID's table rule: label 2 is the table
    in scenes under a ``table`` folder.
    """
    if gt_format in ("labels", "ycbv", "osd"):
        return labels
    if gt_format == "ocid":
        table = path is not None and "table" in {p.lower() for p in Path(path).resolve().parts}
        out = labels.copy()
        out[out <= (2 if table else 1)] = 0
        return out
    raise InputError("gt_format", f"unknown ground-truth format {gt_format!r}; expected one of {list(GT_FORMATS)}")


# --------------------------------------------------------------------------- finding and matching files
def _pngs(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() == ".png")


def frame_key(rel: Path, designated: str = GT_NAME, in_frame_folder: bool = False) -> str:
    """The frame key (module docstring) of a label PNG at ``rel`` below its root."""
    if in_frame_folder and rel.name == designated:
        return rel.parent.as_posix()
    parts = list(rel.with_suffix("").parts)
    if len(parts) >= 2 and parts[-2] in _DATASET_DIR.values():
        del parts[-2]
    if parts[-1].endswith("-label") and len(parts[-1]) > len("-label"):
        parts[-1] = parts[-1][: -len("-label")]
    return "/".join(parts)


def label_files(root: Path, designated: str = GT_NAME, field: str = "pred_dir") -> dict[str, Path]:
    """Frame key → label PNG for every label PNG under ``root`` (recursively).

    In a frame folder (with ``meta.json`` or ``designated``) the other PNGs
    (rgb, depth, …) are skipped. Two files with one key are an error.
    """
    out: dict[str, Path] = {}
    folders: dict[Path, bool] = {}
    for p in _pngs(root):
        d = p.parent
        if d not in folders:
            folders[d] = (d / META).is_file() or (d / designated).is_file()
        if folders[d] and p.name != designated:
            continue
        key = frame_key(p.relative_to(root), designated, folders[d])
        if key in out:
            raise InputError(field, f"two label images for frame {key!r}: {out[key]} and {p}")
        out[key] = p
    return out


def detect_gt_format(gt_dir: Path) -> str:
    """The ``--gt-format auto`` choice for ``gt_dir`` (module docstring)."""
    pngs = _pngs(gt_dir)
    if any(p.name.endswith("-label.png") for p in pngs):
        return "ycbv"
    if any(p.name == GT_NAME for p in pngs):
        return "labels"
    for fmt, folder in _DATASET_DIR.items():
        if any(p.parent.name == folder for p in pngs):
            return fmt
    return "labels"


def ground_truth_files(gt_dir: Path, gt_format: str) -> dict[str, Path]:
    """Frame key → ground-truth PNG for ``gt_format`` (not ``auto``)."""
    files = label_files(gt_dir, GT_NAME, "gt_dir")
    if gt_format == "ycbv":
        return {k: p for k, p in files.items() if p.name.endswith("-label.png")}
    if gt_format in _DATASET_DIR:
        return {k: p for k, p in files.items() if p.parent.name == _DATASET_DIR[gt_format]}
    if gt_format == "labels":
        return files
    raise InputError("gt_format", f"unknown ground-truth format {gt_format!r}; expected one of {list(GT_FORMATS)}")


@dataclass(frozen=True)
class FramePair:
    key: str
    gt: Path
    pred: Optional[Path]  # None: no prediction (scored as empty)


def match_folders(pred_dir: Path, gt_dir: Path, gt_format: str = "auto",
                  pred_name: str = GT_NAME) -> tuple[str, list[FramePair], list[str]]:
    """(resolved gt format, one pair per ground-truth frame sorted by key, keys of predictions without GT)."""
    pred_dir, gt_dir = Path(pred_dir), Path(gt_dir)
    if not gt_dir.is_dir():
        raise InputError("gt_dir", f"not a folder: {gt_dir}")
    if not pred_dir.is_dir():
        raise InputError("pred_dir", f"not a folder: {pred_dir}")
    if gt_format not in GT_FORMATS:
        raise InputError("gt_format", f"unknown ground-truth format {gt_format!r}; expected one of {list(GT_FORMATS)}")
    fmt = detect_gt_format(gt_dir) if gt_format == "auto" else gt_format
    gts = ground_truth_files(gt_dir, fmt)
    if not gts:
        raise InputError("gt_dir", f"no ground-truth label PNGs ({fmt} format) under {gt_dir}")
    preds = label_files(pred_dir, pred_name, "pred_dir")
    pairs = [FramePair(k, gts[k], preds.get(k)) for k in sorted(gts)]
    extra = sorted(k for k in preds if k not in gts)
    return fmt, pairs, extra


# --------------------------------------------------------------------------- scoring
def score_pair(pair: FramePair, gt_format: str) -> dict[str, Any]:
    """Per-frame row: frame key, file paths, whether the prediction is missing, and every metric."""
    gt = to_our_labels(read_label_png(pair.gt), gt_format, pair.gt)
    if pair.pred is None:
        pred = np.zeros_like(gt)
    else:
        pred = read_label_png(pair.pred)
        if pred.shape != gt.shape:
            raise InputError("pred", f"{pair.pred}: shape {pred.shape} differs from the ground truth's {gt.shape} ({pair.gt})")
    row: dict[str, Any] = {"frame": pair.key, "gt": str(pair.gt),
                           "pred": None if pair.pred is None else str(pair.pred), "missing": pair.pred is None}
    row.update(frame_metrics(pred, gt))
    return row


def evaluate_folders(pred_dir: Path, gt_dir: Path, gt_format: str = "auto", pred_name: str = GT_NAME,
                     progress: bool = False) -> dict[str, Any]:
    """Score every ground-truth frame under ``gt_dir`` against its prediction under ``pred_dir``.

    Returns ``{"gt_format", "counts": {"frames", "matched", "missing_predictions",
    "unmatched_predictions"}, "mean": {metric: float}, "frames": [per-frame rows],
    "missing": [keys], "unmatched": [keys]}``; metric values are fractions in [0, 1].
    """
    fmt, pairs, extra = match_folders(pred_dir, gt_dir, gt_format, pred_name)
    it = pairs
    if progress:
        from tqdm import tqdm

        it = tqdm(pairs, desc="rice eval", unit="frame", disable=None, file=sys.stderr)
    rows = [score_pair(p, fmt) for p in it]
    missing = [p.key for p in pairs if p.pred is None]
    return {
        "gt_format": fmt,
        "counts": {"frames": len(pairs), "matched": len(pairs) - len(missing),
                   "missing_predictions": len(missing), "unmatched_predictions": len(extra)},
        "mean": mean_metrics(rows),
        "frames": rows,
        "missing": missing,
        "unmatched": extra,
    }


# --------------------------------------------------------------------------- table
_TABLE_COLUMNS = (("overlap_Pn", "P_n"), ("overlap_Rn", "R_n"), ("overlap_Fn", "F_n"),
                  ("boundary_Pn", "P_n"), ("boundary_Rn", "R_n"), ("boundary_Fn", "F_n"),
                  ("F@.75", "F@.75"), ("Fn@.75", "F_n@.75"))


def format_table(metrics_by_name: dict[str, dict[str, Any]]) -> str:
    """The paper's table: one row per method, OSN overlap and boundary, F@.75, F_n@.75, in % (1 decimal).

    Each value is a metrics dict (``METRIC_KEYS``) or an ``evaluate_folders`` result (its ``mean`` is used).
    """
    w = max([len("method")] + [len(n) for n in metrics_by_name])

    def row(name: str, cells: list[str]) -> str:
        return (f"{name:<{w}} | " + " ".join(f"{c:>6}" for c in cells[0:3]) + " | "
                + " ".join(f"{c:>6}" for c in cells[3:6]) + " | " + f"{cells[6]:>6} {cells[7]:>8}")

    lines = [f"{'':<{w}} | {'Overlap':^20} | {'Boundary':^20} |",
             row("method", [h for _, h in _TABLE_COLUMNS])]
    lines.append("-" * len(lines[1]))
    for name, m in metrics_by_name.items():
        m = m.get("mean", m)
        lines.append(row(name, [f"{100.0 * float(m[k]):.1f}" for k, _ in _TABLE_COLUMNS]))
    return "\n".join(lines)


def _counts_line(name: str, result: dict[str, Any]) -> str:
    c = result["counts"]
    line = (f"{name}: {c['frames']} frames ({result['gt_format']} ground truth), {c['matched']} with a prediction, "
            f"{c['missing_predictions']} predictions missing (scored as empty)")
    if c["unmatched_predictions"]:
        line += f", {c['unmatched_predictions']} predictions without ground truth (ignored)"
    return line


# --------------------------------------------------------------------------- command line
def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval", help="score predicted label PNGs against ground truth (paper metrics)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("pred_dir", type=Path, nargs="?", metavar="PRED_DIR", help="folder of predicted label PNGs (searched recursively)")
    p.add_argument("gt_dir", type=Path, nargs="?", metavar="GT_DIR", help="folder of ground-truth label PNGs (searched recursively)")
    p.add_argument("--gt-format", choices=GT_FORMATS, default="auto", help="ground-truth label convention (default: auto)")
    p.add_argument("--pred-name", default=GT_NAME, metavar="FILE",
                   help="a prediction's file name inside a frame folder (default: labels.png; e.g. initial.png)")
    p.add_argument("--name", default=None, help="the method's row name in the table (default: PRED_DIR's name)")
    p.add_argument("--json", type=Path, default=None, metavar="OUT.json", help="also write per-frame and mean metrics")
    g = p.add_argument_group("experiments (instead of PRED_DIR GT_DIR): the paper's experiments on a labelled dataset")
    g.add_argument("--experiment", default=None, metavar="NAMES",
                   help="comma-separated subset of sota,ablation,ranking,ops,figures,prefers-truth,cut-depth,uncertainty,"
                        "generalisation, or 'all'")
    g.add_argument("--data", default=None, help="labelled frames (our format, ycbv, ocid, osd)")
    g.add_argument("--format", default="auto", help="dataset format of --data (default: auto)")
    g.add_argument("--methods", default="uoisnet3d,ucn,maskrcnn,pointgroup,classical",
                   help="initial methods: simulated profiles, 'classical' and/or 'truth' (the labels themselves)")
    g.add_argument("--seeds", type=int, default=5, help="RICE runs per method (default 5)")
    g.add_argument("--limit", type=int, default=None, help="use at most this many frames (spread over the set)")
    g.add_argument("--weights", default=None, help="checkpoint (default: the shipped weights)")
    g.add_argument("--device", default="auto")
    g.add_argument("--md", type=Path, default=None, help="also write the tables as Markdown")
    g.add_argument("--figures-dir", default=None,
                   help="where --experiment figures / uncertainty write their pictures (default: docs/ for the "
                        "shipped weights; with --weights none unless given, so a candidate's pictures never "
                        "replace the documented ones)")
    g.add_argument("--foreground", choices=("estimate", "labels"), default="estimate",
                   help="the Add op's foreground: estimate = the engine's table-plane estimate (as with no "
                        "foreground given), labels = the labelled objects' region dilated by 7 px")
    g.add_argument("--threshold", type=float, default=None, help="SO-Net threshold (default: the checkpoint's)")
    g.add_argument("--margin", type=float, default=None,
                   help="how far a child must score above its parent (default: the checkpoint's)")
    g.add_argument("--add-margin", type=float, default=None,
                   help="the margin for children of the Add op (default: the checkpoint's)")
    g.add_argument("--merge-margin", type=float, default=None,
                   help="the margin for children of the Merge op (default: the checkpoint's)")
    g.add_argument("--delete-margin", type=float, default=None,
                   help="the margin for children of the Delete op (default: the checkpoint's)")
    g.add_argument("--min-cut-step", type=float, default=None,
                   help="metres: a split needs this surface step along its cut (default: the checkpoint's; 0 = off)")
    g.add_argument("--seam-weight", type=float, default=None,
                   help="logit units SGS-Net's score loses per unit of unsupported seams per mask (default: the "
                        "checkpoint's; 0 = SGS-Net alone)")
    g.add_argument("--outline-weight", type=float, default=None,
                   help="logit units SGS-Net's score loses per unit of unsupported outline per mask (default: the "
                        "checkpoint's; 0 = off)")
    g.add_argument("--foreground-gate", type=float, default=RefineParams.foreground_gate,
                   help="with --foreground labels: initial masks with less than this share in the foreground are "
                        f"dropped as background (default {RefineParams.foreground_gate}; 0 = off)")
    g.add_argument("--add-min-seen", type=float, default=RefineParams.add_min_seen,
                   help="Add candidates need depth on this share of their pixels (default "
                        f"{RefineParams.add_min_seen}; 0 = off)")
    g.add_argument("--holdout", default="", metavar="DIR[,DIR...]",
                   help="generalisation: held-out synthetic splits run with the same presets and reported beside")
    g.add_argument("--holdout-limit", type=int, default=None, metavar="N",
                   help="generalisation: use at most N frames of each --holdout split (spread over it)")
    g.add_argument("--presets", default=None, metavar="NAMES",
                   help="generalisation: the candidate operating points (default: all of "
                        "rice_engine.experiments.generalisation.PRESETS)")
    g.add_argument("--cache", type=Path, default=None, metavar="FILE.jsonl",
                   help="generalisation: keep every refinement's result here and reuse it (resumable)")
    g.add_argument("--report-only", action="store_true",
                   help="generalisation: refine nothing; report what --cache holds (the frames every preset has)")
    g.add_argument("--repeats", type=int, default=None, metavar="N",
                   help="prefers-truth: single mistakes of each kind per frame (default 3; more pairs, less noise "
                        "in the per-video shares)")
    g.add_argument("--complete-truth", action="store_true",
                   help="prefers-truth: also score every pair against the truth completed with the regions "
                        "DeleteNet would add, for labels that omit objects in view (YCB-Video labels 21 objects, "
                        "not the keyboard beside them); the regions are drawn into "
                        "prefers_truth_completion.jpg in the figures folder: check that they are objects. "
                        "Not for complete labels (synthetic)")
    g.add_argument("--split-pool", type=int, default=1,
                   help="alternative cuts kept per mask (default 1: SplitNet's best cut only)")
    p.set_defaults(func=_run)


def figures_dir_for(weights: Optional[str], figures_dir: Optional[str]) -> Optional[str]:
    """Where the experiments' pictures go: the caller's folder; else docs/ for the shipped weights and none for
    any other checkpoint (evaluating a candidate must not overwrite the documented figures)."""
    if figures_dir is not None:
        return figures_dir
    return "docs" if weights is None else None


def _run_experiments(args: argparse.Namespace) -> int:
    from ..experiments import EXPERIMENTS, markdown, run_experiments

    names = EXPERIMENTS if args.experiment == "all" else tuple(n.strip() for n in args.experiment.split(","))
    bad = [n for n in names if n not in EXPERIMENTS]
    if bad or not args.data:
        print(f"rice eval: error: --experiment takes {','.join(EXPERIMENTS)} or all, and needs --data"
              + (f" (unknown: {bad})" if bad else ""), file=sys.stderr)
        return 2
    if (args.complete_truth or args.repeats is not None) and "prefers-truth" not in names:
        print("rice eval: error: --complete-truth and --repeats apply to --experiment prefers-truth", file=sys.stderr)
        return 2
    if args.repeats is not None and args.repeats < 1:
        print(f"rice eval: error: --repeats must be at least 1, got {args.repeats}", file=sys.stderr)
        return 2
    figures_dir = figures_dir_for(args.weights, args.figures_dir)
    if "figures" in names and not figures_dir:
        if args.experiment != "all":
            print("rice eval: error: --experiment figures with --weights needs --figures-dir (docs/ holds the "
                  "shipped weights' pictures)", file=sys.stderr)
            return 2
        names = tuple(n for n in names if n != "figures")
        print("note: --experiment all with --weights and no --figures-dir: the figures experiment is left out",
              file=sys.stderr)
    out = run_experiments(names, args.data, args.format, weights=args.weights,
                          methods=[m.strip() for m in args.methods.split(",") if m.strip()],
                          seeds=args.seeds, limit=args.limit, device=args.device, figures_dir=figures_dir,
                          foreground=args.foreground, complete_truth=args.complete_truth,
                          repeats=args.repeats, holdouts=[h for h in args.holdout.split(",") if h.strip()],
                          cache=args.cache, holdout_limit=args.holdout_limit, report_only=args.report_only, presets=[p.strip() for p in args.presets.split(",")] if args.presets else None,
                          params=RefineParams(threshold=args.threshold, margin=args.margin, add_margin=args.add_margin,
                                              merge_margin=args.merge_margin, delete_margin=args.delete_margin,
                                              min_cut_step=args.min_cut_step, seam_weight=args.seam_weight,
                                              outline_weight=args.outline_weight,
                                              split_pool=args.split_pool,
                                              foreground_gate=args.foreground_gate,
                                              add_min_seen=args.add_min_seen))
    md = markdown(out)
    print(md)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.md is not None:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(md + "\n")
        print(f"wrote {args.md}")
    return 0


def _run(args: argparse.Namespace) -> int:
    if args.experiment:
        return _run_experiments(args)
    if args.pred_dir is None or args.gt_dir is None:
        print("rice eval: error: give PRED_DIR and GT_DIR, or --experiment with --data", file=sys.stderr)
        return 2
    results: dict[str, dict[str, Any]] = {}
    try:
        name = args.name or Path(args.pred_dir).resolve().name or str(args.pred_dir)
        results[name] = evaluate_folders(args.pred_dir, args.gt_dir, args.gt_format, args.pred_name, progress=True)
        # Experiments (several methods / seeds over one ground truth) add further entries to `results` here.
    except InputError as e:
        print(f"rice eval: error: {e}", file=sys.stderr)
        return 2
    print(format_table(results))
    for name, r in results.items():
        print(_counts_line(name, r))
        if r["missing"]:
            shown = ", ".join(r["missing"][:5]) + (" …" if len(r["missing"]) > 5 else "")
            print(f"rice eval: warning: {name}: no prediction for {shown}", file=sys.stderr)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"metrics": list(METRIC_KEYS), "methods": results}
        args.json.write_text(json.dumps(payload, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0
