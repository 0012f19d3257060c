"""``prefers-truth``: does SGS-Net rank the ground truth above segmentations with one mistake?

Per frame, the ground truth (its masks of at least ``min_size`` px, as the engine would hold
them) is scored beside

* single-mistake copies of it (``rice_engine.data.mistakes``): a split along a random line
  through an object's centroid (both parts ≥ 20 %), a merge of two touching objects, one
  object deleted, a false-positive blob on the background;
* the ground truth with each proposal of the SO-Nets applied alone, as the search would meet
  them from this root: every SplitNet split and merge, DeleteNet deletion and Add candidate
  whose SO-Net score reaches the threshold.

The truth *wins* a pair when the search would keep it: the candidate does not score more than
``margin`` (``add_margin`` / ``merge_margin`` / ``delete_margin`` for those ops) above it (the tree's acceptance rule).
It wins *strictly* when the judge scores it above the candidate (no margin: the judge, not the rule;
the judge is SGS-Net, its score taken down by the unsupported seams when ``seam_weight`` > 0 and the
unsupported outlines when ``outline_weight`` > 0);
both are reported, overall, per kind and per group of frames (a video). SplitNet's
proposals are those that pass the surface-step check (``min_cut_step``); the line splits face no
surface-step check. Proposals that truly improve on the kept
truth (it can lack an object under ``min_size`` px, which Add may restore) are counted apart and
left out of the win shares. Over all candidates and the truths, the Spearman correlation
between the judge's score and the true 0.8·F + 0.2·F@.75 is reported too.

**Labels that omit objects** (``complete=True``). A dataset may label only some of the objects in view:
YCB-Video labels its 21 objects, not the keyboard, monitor, mouse or cable beside them. Against such
labels an unseen-object judge is right to score an Add of the keyboard above the "truth", and a
truth that leaves real objects in the background scores low, which compresses every other pair.
With ``complete`` each frame's truth is also *completed*: the regions of the Add proposals that
DeleteNet scores at the threshold or above (the Add op's candidates that reach the search; whether it
accepts one is the add margin's business, 1.0 on the estimated foreground for the shipped weights) are
added to it, and
every candidate is scored a second time with the same regions added, against the completed truth.
The completion is a proposal that a person must check: ``completion_figure`` draws every frame's
added regions. Both figures are reported; the candidates are the same for both (the labels' figures
are those of a run without ``complete``, but for float rounding: the completed graphs join the
encodings' batches, which can move a score by about 1e-7). Two kinds of pair have no completed twin and are counted
apart: an Add proposal, whose region is part of the completion, and a random blob that lies on a
completed region. Do not use it where the labels are complete (the synthetic
splits): there the added regions are mistakes.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Optional

import numpy as np
from tqdm import tqdm

from ..data.mistakes import KINDS, one_mistake
from ..metrics import graph_score_target
from ..types import RefineParams
from .frames import frame_foreground

PROPOSAL_KINDS = ("splitnet", "merge-splitnet", "deletenet", "add-deletenet")
_OP_OF = dict(zip(PROPOSAL_KINDS, ("split", "merge", "delete", "add")))


def _proposal_children(ctx, g, threshold: float) -> list[tuple[str, Any]]:

    out = []
    for kind in PROPOSAL_KINDS:
        op = _OP_OF[kind]
        if op == "add" and ctx.foreground is None:
            continue
        props = ctx.proposals(op, g, None)
        for i in np.flatnonzero(props.scores >= threshold):
            child = ctx.make_child(g, props.only(i), np.random.default_rng(int(i)))
            if child is not None:
                out.append((kind, child))
    return out


def _completion(proposals: list[tuple[str, Any]], truth) -> list:
    """The masks that the truth's Add proposals (``add-deletenet`` children) add, in order: one each, and
    disjoint (``add_candidates`` are)."""
    keys = {m.key for m in truth.masks}
    return [m for kind, child in proposals if kind == "add-deletenet" for m in child.masks if m.key not in keys]


REPEATS = 3  # single mistakes of each kind per frame, unless the caller says (rice eval --repeats)


def run_prefers_truth(refiner, frames, params: Optional[RefineParams] = None, repeats: int = REPEATS,
                      foreground: str = "estimate", seed: int = 0, complete: bool = False,
                      completion_figure: Optional[Path] = None) -> dict[str, Any]:
    """``repeats`` single mistakes of each kind per frame, plus every SO-Net proposal; with ``complete``
    also each pair against the truth completed with the regions it lacks (see the module's docstring),
    and the completed regions drawn on every frame that has some into ``completion_figure`` (a JPEG)."""
    from ..encoding import FrameEncoder
    from ..graph import SegGraph
    from ..ops.graph_ops import OpContext
    from ..tree import score_graphs

    p = refiner.resolve_params(params, estimated_foreground=foreground == "estimate")
    rng = np.random.default_rng(seed)
    wins: dict[str, list[bool]] = {k: [] for k in KINDS + PROPOSAL_KINDS}
    strict: dict[str, list[bool]] = {k: [] for k in KINDS + PROPOSAL_KINDS}
    strict_c: dict[str, list[bool]] = {k: [] for k in KINDS + PROPOSAL_KINDS}  # against the completed truth
    in_completion: dict[str, int] = {}  # kind → Add proposals / random blobs on a completed region
    sheet: list[tuple[str, np.ndarray, tuple[int, int], list]] = []
    by_group_c: dict[str, dict[str, list[bool]]] = {}  # group → kind → strict win, completed
    by_group: dict[str, dict[str, list[tuple[bool, bool]]]] = {}  # group → kind → (win, strict win)
    improving: dict[str, int] = dict.fromkeys(PROPOSAL_KINDS, 0)
    gaps: dict[str, list[float]] = {k: [] for k in KINDS + PROPOSAL_KINDS}  # candidate − truth, SGS-Net
    all_sgs: list[float] = []
    all_true: list[float] = []
    per_frame = []
    for name, frame, gt in tqdm(frames, desc="prefers-truth", unit="frame"):
        truth = SegGraph.from_labels(gt, p.min_size, refiner.config.edge_distance)
        if not truth.masks:
            continue
        xyz = frame.point_cloud()
        valid = np.isfinite(xyz).all(axis=2) & (xyz[..., 2] > 0)
        fg = frame_foreground(foreground, gt)
        if fg is None:
            fg = refiner._estimate_foreground(xyz, valid)
        enc = FrameEncoder(refiner.nets, frame.rgb, xyz, device=refiner._device, chunk=refiner.chunk)
        ctx = OpContext(enc, replace(p, seed=seed), fg)
        proposals = _proposal_children(ctx, truth, p.threshold)
        extra = _completion(proposals, truth) if complete else []
        cands: list[tuple[str, Any]] = []
        for kind in KINDS:
            for _ in range(repeats):
                kw = {"allowed": gt == 0} if kind == "add" else {}
                c = one_mistake(truth, kind, rng, **kw)
                if c is not None:
                    cands.append((kind, c))
        cands += proposals
        graphs = [truth] + [c for _, c in cands]
        completed: list[Optional[int]] = [None] * len(cands)  # index of a candidate's completed graph
        if extra:
            graphs.append(truth.replace(list(truth.masks) + extra))
            added = np.zeros(truth.hw, bool)
            for m in extra:
                added |= m.full(truth.hw)
            for ci, (kind, c) in enumerate(cands):
                if kind == "add-deletenet" or (kind == "add" and (c.labels.astype(bool) & added).any()):
                    continue  # truth + one completion region, or a blob on one: no pair against the completion
                completed[ci] = len(graphs)
                graphs.append(c.replace(list(c.masks) + extra))
        sgs_all = np.array(score_graphs(ctx, graphs, [None] * len(graphs), expandable=False))
        sgs = sgs_all[:len(cands) + 1]
        true = np.array([graph_score_target(g.labels, gt) for g in graphs[:len(cands) + 1]])
        all_sgs += sgs.tolist()
        all_true += true.tolist()
        row = {"frame": name, "truth_sgs": float(sgs[0]), "truth_true": float(true[0]), "candidates": []}
        if extra:  # empty without complete
            if completion_figure is not None:
                sheet.append((name, frame.rgb, truth.hw, extra))
            row["completion"] = {"regions": len(extra), "pixels": int(sum(m.area for m in extra)),
                                 "truth_sgs": float(sgs_all[len(cands) + 1])}
        group = name.split("/")[0]
        for ci, ((kind, _), s, t) in enumerate(zip(cands, sgs[1:], true[1:])):
            row["candidates"].append({"kind": kind, "sgs": float(s), "true": float(t)})
            if kind in improving and t > true[0]:
                improving[kind] += 1
                continue
            won, won_strictly = bool(s <= sgs[0] + p.margin_for(_OP_OF.get(kind, kind))), bool(s < sgs[0])
            wins[kind].append(won)
            strict[kind].append(won_strictly)
            by_group.setdefault(group, {}).setdefault(kind, []).append((won, won_strictly))
            gaps[kind].append(float(s - sgs[0]))
            if complete:
                if extra and completed[ci] is None:
                    in_completion[kind] = in_completion.get(kind, 0) + 1
                    continue
                # no region to add: the completed truth is the truth
                wc = bool(sgs_all[completed[ci]] < sgs_all[len(cands) + 1]) if extra else won_strictly
                strict_c[kind].append(wc)
                by_group_c.setdefault(group, {}).setdefault(kind, []).append(wc)
        per_frame.append(row)
    if complete and completion_figure is not None:
        _draw_completion(sheet, Path(completion_figure))
    from scipy.stats import spearmanr

    rho = spearmanr(all_sgs, all_true).statistic if len(all_sgs) > 2 else float("nan")
    flat = [w for k in wins for w in wins[k]]
    flat_strict = [w for k in strict for w in strict[k]]
    mistakes = [w for k in KINDS for w in wins[k]]
    flat_c = [w for k in strict_c for w in strict_c[k]]
    groups = {g: {"kinds": {k: {"pairs": len(v), "truth_wins": share([a for a, _ in v]),
                                "truth_wins_strict": share([b for _, b in v])} for k, v in kinds.items()},
                  "overall": {"pairs": sum(len(v) for v in kinds.values()),
                              "truth_wins": share([a for v in kinds.values() for a, _ in v]),
                              "truth_wins_strict": share([b for v in kinds.values() for _, b in v])}}
              for g, kinds in sorted(by_group.items())}
    if complete:
        for g, v in groups.items():
            cg = by_group_c.get(g, {})
            for k, kv in v["kinds"].items():
                kv["truth_wins_strict_completed"] = share(cg.get(k, []))
            v["overall"]["truth_wins_strict_completed"] = share([w for ws in cg.values() for w in ws])
    return {"margin": p.margin_for("split"), "add_margin": p.margin_for("add"), "merge_margin": p.margin_for("merge"),
            "delete_margin": p.margin_for("delete"), "min_cut_step": p.min_cut_step, "seam_weight": p.seam_weight,
            "outline_weight": p.outline_weight,
            "threshold": p.threshold, "foreground": foreground, "frames": len(per_frame),
            "repeats": repeats,
            "kinds": {k: {"pairs": len(v), "truth_wins": share(v),
                          "truth_wins_strict": share(strict[k]),
                          "median_gap": float(np.median(gaps[k])) if gaps[k] else float("nan"),
                          **({"completed_pairs": len(strict_c[k]),
                              "truth_wins_strict_completed": share(strict_c[k])} if complete else {})}
                      for k, v in wins.items()},
            "improving_proposals": improving,
            "overall": {"pairs": len(flat), "truth_wins": share(flat),
                        "truth_wins_strict": share(flat_strict),
                        **({"completed_pairs": len(flat_c), "truth_wins_strict_completed": share(flat_c)}
                           if complete else {})},
            "complete": complete,
            **({"completion": {"figure": str(completion_figure) if completion_figure is not None else None,
                               "frames": sum(1 for r in per_frame if "completion" in r),
                               "regions": sum(r.get("completion", {}).get("regions", 0) for r in per_frame),
                               "on_it": in_completion}} if complete else {}),
            "groups": groups,
            "mistakes_overall": {"pairs": len(mistakes), "truth_wins": share(mistakes)},
            "spearman": float(rho), "per_frame": per_frame}


def _draw_completion(sheet, path: Path, per_row: int = 6, width: int = 200) -> None:
    """The frames' completed regions over their images, ``per_row`` titled panels a row (a white
    page when no frame has one)."""
    from ..image_io import encode_rgb
    from ..viz import overlay, panels

    def save(img: np.ndarray) -> None:  # a photo sheet: JPEG (a PNG of 33 frames is 6 MB)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(encode_rgb(img, ".jpg", quality=85))

    if not sheet:
        save(np.full((48, width, 3), 255, np.uint8))
        return
    ims, titles = [], []
    for name, rgb, hw, masks in sheet:
        lab = np.zeros(hw, np.uint16)
        for i, m in enumerate(masks):
            lab[m.full(hw)] = i + 1
        ims.append(overlay(rgb, lab))
        titles.append(f"{name}: {len(masks)} added")
    rows = [panels(ims[i:i + per_row], titles[i:i + per_row], width=width) for i in range(0, len(ims), per_row)]
    wmax = max(r.shape[1] for r in rows)
    rows = [np.hstack([r, np.full((r.shape[0], wmax - r.shape[1], 3), 255, np.uint8)]) for r in rows]
    save(np.vstack(rows))


def share(xs: list) -> float:
    """The share of true values (nan for none)."""
    return float(np.mean(xs)) if xs else float("nan")


def markdown_prefers_truth(r: dict[str, Any]) -> list[str]:
    done = bool(r.get("complete"))
    lines = [f"### Prefers the truth ({r['frames']} frames, foreground: {r['foreground']}, "
             f"margin {r['margin']:.3f}, add margin {r.get('add_margin', r['margin']):.3f}, "
             f"merge margin {r.get('merge_margin', r['margin']):.3f}, delete margin "
             f"{r.get('delete_margin', r['margin']):.3f}, surface step "
             f"{1000 * (r.get('min_cut_step') or 0):.0f} mm, seam weight {r.get('seam_weight') or 0:g}, "
             f"outline weight {r.get('outline_weight') or 0:g}, "
             f"threshold {r['threshold']:.2f})", "",
             "| candidate | pairs | truth wins (the rule: within the margin) | strictly (the judge scores the truth "
             "higher: SGS-Net, less the seam and outline terms when weighed) "
             + ("| strictly, against the completed truth (pairs) " if done else "")
             + "| median gap of the judge's scores (candidate − truth) |", "|---|---|---|---|" + "---|" * (1 + done)]

    def pct(v: dict, key: str) -> str:
        x = v.get(key, float("nan"))
        return "–" if v["pairs"] == 0 or x != x else f"{100 * x:.1f} %"

    def completed(v: dict, bold: bool = False) -> str:
        if not done:
            return ""
        n, x = v.get("completed_pairs", 0), v.get("truth_wins_strict_completed", float("nan"))
        cell = "–" if n == 0 or x != x else (f"**{100 * x:.1f} %**" if bold else f"{100 * x:.1f} %") + f" ({n})"
        return f" {cell} |"

    for k, v in r["kinds"].items():
        gap = "–" if v["pairs"] == 0 else f"{v['median_gap']:+.3f}"
        lines.append(f"| {k} | {v['pairs']} | {pct(v, 'truth_wins')} | {pct(v, 'truth_wins_strict')} |"
                     f"{completed(v)} {gap} |")
    m, o = r["mistakes_overall"], r["overall"]
    blank = " |" if done else ""
    lines += [f"| single mistakes | {m['pairs']} | {100 * m['truth_wins']:.1f} % | |{blank} |",
              f"| **all** | {o['pairs']} | **{pct(o, 'truth_wins')}** | **{pct(o, 'truth_wins_strict')}** |"
              f"{completed(o, True)} |", ""]
    if done:
        c = r["completion"]
        where = f"`{c['figure']}`" if c.get("figure") else "no figure was written: give a figures folder"
        lines += [f"The completed truth: {c['regions']} regions in {c['frames']} frames, added to the truth because "
                  f"DeleteNet would add them (check that they are objects the labels lack: {where}). "
                  f"Not pairs against it: {c['on_it'].get('add-deletenet', 0)} Add proposals, which are such "
                  f"regions (the completed truth's own parts), and {c['on_it'].get('add', 0)} random blobs that lie "
                  f"on one.", ""]
    groups = r.get("groups") or {}
    if len(groups) > 1:
        kinds = [k for k in r["kinds"] if r["kinds"][k]["pairs"]]
        how = "strictly / within the margin" + (" / strictly against the completed truth" if done else "")

        def cell(v: dict) -> str:
            out = f"{pct(v, 'truth_wins_strict')} / {pct(v, 'truth_wins')}"
            return out + (f" / {pct(v, 'truth_wins_strict_completed')}" if done else "")

        lines += [f"Per group (video): {how}", "",
                  "| group | " + " | ".join(kinds) + " | all |", "|---" * (len(kinds) + 2) + "|"]
        for g, v in groups.items():
            cells = [cell(v["kinds"][k]) if k in v["kinds"] else "–" for k in kinds]
            lines.append(f"| {g} | " + " | ".join(cells) + f" | {cell(v['overall'])} |")
        lines.append("")
    lines += ["",
              f"Spearman (the judge's score vs true 0.8·F + 0.2·F@.75, all candidates and truths): {r['spearman']:.3f}. "
              f"Proposals that truly improve on the kept truth (left out): "
              + ", ".join(f"{k} {n}" for k, n in r["improving_proposals"].items()) + "", ""]
    return lines


def auroc(positive: list[float], negative: list[float]) -> float:
    """P(a positive scores above a negative), ties counting half (the Mann–Whitney U statistic)."""
    if not positive or not negative:
        return float("nan")
    from scipy.stats import mannwhitneyu

    return float(mannwhitneyu(positive, negative).statistic / (len(positive) * len(negative)))


def run_cut_depth(refiner, frames, params: Optional[RefineParams] = None,
                  methods: tuple[str, ...] = ("truth", "uoisnet3d", "pointgroup")) -> dict[str, Any]:
    """Does the surface along a proposed cut tell right splits from wrong ones?

    Every SplitNet proposal (score ≥ threshold) from the ground truth and from simulated initial
    segmentations is applied alone; it is *right* if it raises the true 0.8·F + 0.2·F@.75.
    Feature: ``geometry.cut_discontinuity`` between its two largest pieces."""
    from ..encoding import FrameEncoder
    from ..geometry import cut_discontinuity
    from ..graph import SegGraph
    from ..ops.graph_ops import OpContext
    from ..tree import score_graphs
    from .frames import engine_view, initial_segmentation

    p = refiner.resolve_params(params)
    right: list[float] = []
    wrong: list[float] = []
    rows = []
    for idx, (name, frame, gt) in enumerate(tqdm(frames, desc="cut-depth", unit="frame")):
        xyz = frame.point_cloud()
        enc = FrameEncoder(refiner.nets, frame.rgb, xyz, device=refiner._device, chunk=refiner.chunk)
        ctx = OpContext(enc, p, None)
        for method in methods:
            init = engine_view(initial_segmentation(method, frame, gt, idx), p.min_size)
            g = SegGraph.from_labels(init, p.min_size, refiner.config.edge_distance)
            base = graph_score_target(g.labels, gt)
            props = ctx.proposals("split", g, None)
            picks = np.flatnonzero(props.scores >= p.threshold)
            children = []
            for i in picks:
                masks = list(g.masks)
                masks[i:i + 1] = props.payloads[i]
                children.append(g.replace(masks))
            sgs = score_graphs(ctx, [g] + children, [None] * (len(children) + 1), expandable=False)
            for i, child, s in zip(picks, children, sgs[1:]):
                pieces = sorted(props.payloads[i], key=lambda m: -m.area)[:2]
                d = cut_discontinuity(xyz, pieces[0].full(g.hw), pieces[1].full(g.hw))
                gain = graph_score_target(child.labels, gt) - base
                rows.append({"frame": name, "method": method, "score": float(props.scores[i]),
                             "discontinuity_m": d, "gain": float(gain), "sgs_gap": float(s - sgs[0]),
                             "parent_masks": len(g.masks)})
                if d is not None and abs(gain) > 0.005:
                    (right if gain > 0 else wrong).append(d)
    taus = (0.002, 0.004, 0.006, 0.01, 0.02)
    return {"right": len(right), "wrong": len(wrong), "auroc": auroc(right, wrong),
            "median_right_m": float(np.median(right)) if right else float("nan"),
            "median_wrong_m": float(np.median(wrong)) if wrong else float("nan"),
            "keep_rates": {str(t): {"right_kept": float(np.mean(np.array(right) >= t)) if right else float("nan"),
                                    "wrong_kept": float(np.mean(np.array(wrong) >= t)) if wrong else float("nan")}
                           for t in taus},
            "proposals": rows}


def markdown_cut_depth(r: dict[str, Any]) -> list[str]:
    lines = [f"### Surface discontinuity along SplitNet's cuts ({r['right']} right, {r['wrong']} wrong splits)", "",
             f"AUROC (discontinuity separates right from wrong): {r['auroc']:.3f}; median right "
             f"{1000 * r['median_right_m']:.1f} mm, wrong {1000 * r['median_wrong_m']:.1f} mm.", "",
             "| keep a split if ≥ | right kept | wrong kept |", "|---|---|---|"]
    for t, v in r["keep_rates"].items():
        lines.append(f"| {1000 * float(t):.0f} mm | {100 * v['right_kept']:.0f} % | {100 * v['wrong_kept']:.0f} % |")
    return lines + [""]
