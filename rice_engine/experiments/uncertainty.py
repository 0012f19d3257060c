"""``rice eval --experiment uncertainty``: does the uncertainty point at the mistakes?

For each frame and initial method, RICE refines with the sample tree kept, and each estimator
(``VARIANTS``) turns the tree into a per-pixel contour uncertainty and per-object confidences:

* ``leaves``: the paper's — contour std over the tree's leaves, confidence = share of leaves
  that keep the mask;
* ``scored@T``: every graph SGS-Net scored (tree nodes and the children it turned down),
  weighted by ``exp((s − s_max) / T)`` — how close the alternatives the search weighed came;
* ``evidence@T``: ``scored@T`` times the SO-Nets' doubts about each refined mask (confidence ·
  Π(1 − doubt): DeleteNet, SplitNet's best cut, the best merge), and in the map the doubt map
  (SplitNet's boundary probability inside the masks, the Add op's object probability on the
  foreground no mask covers) where it exceeds the contour std.

Checked against the ground truth:

* **pixel AUROC** of the uncertainty for boundary errors: positives are pixels within ``TOL`` px
  of a refined or true boundary pixel that has no boundary of the other within ``TOL`` px;
  negatives are boundary pixels that both have (a refined boundary pixel with a true one within
  ``TOL`` px, or the reverse);
* **object AUROC** of 1 − confidence for wrong objects (no ground-truth object with IoU ≥ 0.75);
* a **reliability diagram** of object confidence (share of right objects per confidence bin).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Optional, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from ..types import RefineParams
from ..uncertainty import (contour_map, contour_statistics, doubted_confidence, doubted_uncertainty, estimator_graphs,
                           fit_calibration, object_confidence)

TOL = 3
RIGHT_IOU = 0.75
TEMPERATURES = (0.01, 0.03, 0.1)
EVIDENCE = "evidence@0.1"
VARIANTS = ("leaves",) + tuple(f"scored@{t:g}" for t in TEMPERATURES) + (EVIDENCE,)
BINS = 10


def boundary_error_pixels(refined: np.ndarray, gt: np.ndarray, tol: int = TOL) -> tuple[np.ndarray, np.ndarray]:
    """(positives, negatives), bool H×W: pixels near a boundary only one side has / boundary
    pixels both sides have (see the module docstring)."""
    br = contour_map(refined, 0)
    bt = contour_map(gt, 0)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * tol + 1, 2 * tol + 1))

    def near(b: np.ndarray) -> np.ndarray:
        return cv2.dilate(b.view(np.uint8), k).astype(bool)

    nr, nt = near(br), near(bt)
    err = (br & ~nt) | (bt & ~nr)
    both = (br & nt) | (bt & nr)
    pos = near(err) & ~both
    return pos, both


def object_rightness(masks, gt: np.ndarray) -> list[bool]:
    """Per mask: a ground-truth object overlaps it with IoU ≥ ``RIGHT_IOU``."""
    ids, areas = np.unique(gt[gt > 0], return_counts=True)
    gt_area = dict(zip(ids.tolist(), areas.tolist()))
    out = []
    for m in masks:
        y0, x0, y1, x1 = m.box
        vals, inter = np.unique(gt[y0:y1, x0:x1][m.bits], return_counts=True)
        best = 0.0
        for v, n in zip(vals.tolist(), inter.tolist()):
            if v:
                best = max(best, n / (m.area + gt_area[v] - n))
        out.append(best >= RIGHT_IOU)
    return out


def estimates(tree, variant: str, result=None) -> tuple[np.ndarray, list[float]]:
    """(pixel uncertainty H×W, confidence per mask of the best graph) for one estimator;
    ``evidence@T`` needs the ``RefineResult`` (its objects' doubts and its doubt map) and gives
    the uncalibrated product (``doubted_confidence(p, (), calibration)`` calibrates it)."""
    best = tree.nodes[tree.best()].graph
    name, _, t = variant.partition("@")
    graphs, w = estimator_graphs(tree, name, float(t or 0))
    _, unc = contour_statistics(graphs, w)
    conf = [object_confidence(m, graphs, weights=w) for m in best.masks]
    if name == "evidence":
        if result is None or result.doubt_map is None:
            raise ValueError("evidence needs the refine result with its doubts (no deadline cut)")
        unc = doubted_uncertainty(unc, result.doubt_map)
        conf = [doubted_confidence(c, list(o.doubts.values())) for c, o in zip(conf, result.objects)]
    return unc, conf


def reliability(conf: Sequence[float], right: Sequence[bool], bins: int = BINS) -> dict[str, Any]:
    c = np.asarray(conf, float)
    r = np.asarray(right, float)
    idx = np.minimum((c * bins).astype(int), bins - 1)
    rows = []
    ece = 0.0
    for b in range(bins):
        sel = idx == b
        n = int(sel.sum())
        if n:
            acc, mc = float(r[sel].mean()), float(c[sel].mean())
            ece += n / max(len(c), 1) * abs(acc - mc)
            rows.append({"bin": [b / bins, (b + 1) / bins], "n": n, "right": acc, "confidence": mc})
    return {"bins": rows, "ece": float(ece)}


def best_threshold(conf: Sequence[float], right: Sequence[bool]) -> dict[str, float]:
    """The confidence below which an object goes on the "look here" list that maximises Youden's
    J (share of wrong objects flagged − share of right objects flagged), with both shares."""
    c = np.asarray(conf, float)
    r = np.asarray(right, bool)
    best = {"below": 0.0, "j": 0.0, "wrong_flagged": 0.0, "right_flagged": 0.0}
    if not r.any() or r.all():
        return best
    for t in np.unique(np.concatenate([c, [1.0 + 1e-9]])):
        flag = c < t
        tpr, fpr = float(flag[~r].mean()), float(flag[r].mean())
        if tpr - fpr > best["j"] + 1e-12:
            best = {"below": float(t), "j": tpr - fpr, "wrong_flagged": tpr, "right_flagged": fpr}
    return best


def run_uncertainty(refiner, frames, methods: Sequence[str], params: RefineParams, foreground: str = "estimate",
                    seed: int = 0) -> dict[str, Any]:
    from ..experiments.judgement import auroc
    from .frames import engine_view, frame_foreground, initial_segmentation

    acc = {v: {"pix_pos": [], "pix_neg": [], "obj_conf": [], "obj_right": []} for v in VARIANTS}
    calibration = getattr(refiner, "uncertainty_calibration", None)  # the checkpoint's, for "evidence"
    raw_evidence: list[float] = []  # the uncalibrated products, to fit a calibration on this data
    per_method: dict[str, dict[str, Any]] = {}
    leaves, weighed, times = [], [], []
    bar = tqdm(total=len(methods) * len(frames), desc="uncertainty", unit="frame")
    for method in methods:
        m_acc = {v: {"pix_pos": [], "pix_neg": [], "obj_conf": [], "obj_right": []} for v in VARIANTS}
        for i, (_, frame, gt) in enumerate(frames):
            init = engine_view(initial_segmentation(method, frame, gt, i), params.min_size)
            res = refiner.refine(frame, init, foreground=frame_foreground(foreground, gt),
                                 params=replace(params, seed=seed), keep_tree=True)
            tree = res.tree
            times.append(res.timings["total"])
            leaves.append(len(tree.leaves()))
            weighed.append(len(tree.nodes) + len(tree.rejected))
            pos, neg = boundary_error_pixels(res.labels, gt)
            right = object_rightness(tree.nodes[tree.best()].graph.masks, gt)
            for v in VARIANTS:
                unc, conf = estimates(tree, v, res)
                if v == EVIDENCE:  # the raw products, then the checkpoint's calibration of them
                    raw_evidence += conf
                    conf = [doubted_confidence(p, (), calibration) for p in conf]
                for a in (acc[v], m_acc[v]):
                    a["pix_pos"].append(unc[pos])
                    a["pix_neg"].append(unc[neg])
                    a["obj_conf"] += conf
                    a["obj_right"] += right
            bar.update(1)
        per_method[method] = {v: _aurocs(m_acc[v], auroc) for v in VARIANTS}
    bar.close()
    pooled = {v: {**_aurocs(acc[v], auroc), "reliability": reliability(acc[v]["obj_conf"], acc[v]["obj_right"]),
                  "threshold": best_threshold(acc[v]["obj_conf"], acc[v]["obj_right"])}
              for v in VARIANTS}
    right = acc[EVIDENCE]["obj_right"]
    fit = fit_calibration(raw_evidence, right)
    pooled[EVIDENCE]["calibration"] = list(calibration) if calibration else None
    pooled[EVIDENCE]["calibration_fit"] = {
        "a_b": list(fit), "threshold": best_threshold([doubted_confidence(p, (), fit) for p in raw_evidence], right)}
    return {"variants": pooled, "per_method": per_method, "frames": len(frames), "methods": list(methods),
            "mean_leaves": float(np.mean(leaves)), "mean_weighed_graphs": float(np.mean(weighed)),
            "sec_per_frame": float(np.mean(times)), "seed": seed}


def _aurocs(a: dict[str, list], auroc) -> dict[str, Any]:
    pos = np.concatenate(a["pix_pos"]) if a["pix_pos"] else np.zeros(0)
    neg = np.concatenate(a["pix_neg"]) if a["pix_neg"] else np.zeros(0)
    conf = np.asarray(a["obj_conf"], float)
    right = np.asarray(a["obj_right"], bool)
    return {"pixel_auroc": auroc(pos.tolist(), neg.tolist()), "pixels": [int(pos.size), int(neg.size)],
            "object_auroc": auroc((1 - conf[~right]).tolist(), (1 - conf[right]).tolist()),
            "objects": [int((~right).sum()), int(right.sum())],
            "uncertain_pixels": float((pos > 0).mean()) if pos.size else float("nan")}


def markdown_uncertainty(r: dict[str, Any]) -> list[str]:
    lines = ["## Uncertainty (pixel AUROC for boundary errors, object AUROC for wrong objects)", "",
             f"{r['frames']} frames × {len(r['methods'])} initial methods ({', '.join(r['methods'])}); "
             f"mean leaves per tree {r['mean_leaves']:.2f}, graphs SGS-Net weighed {r['mean_weighed_graphs']:.1f}, "
             f"{r['sec_per_frame']:.2f} s a frame", "",
             "| estimator | pixel AUROC | object AUROC | wrong / right objects | ECE | best 'look here' threshold "
             "(wrong / right flagged) |", "| --- | --- | --- | --- | --- | --- |"]
    for v, x in r["variants"].items():
        t = x.get("threshold") or {}
        lines.append(f"| {v} | {x['pixel_auroc']:.3f} | {x['object_auroc']:.3f} | "
                     f"{x['objects'][0]} / {x['objects'][1]} | {x['reliability']['ece']:.3f} | "
                     f"< {t.get('below', 0):.2f} ({100 * t.get('wrong_flagged', 0):.0f} % / "
                     f"{100 * t.get('right_flagged', 0):.0f} %) |")
    ev = r["variants"].get(EVIDENCE, {})
    if ev.get("calibration_fit"):
        fit = ev["calibration_fit"]
        a, b = fit["a_b"]
        t = fit["threshold"]
        lines += ["", f"{EVIDENCE} confidence: calibration used {ev.get('calibration')}; fitted on these frames "
                      f"sigmoid({a:.3f} · ln p + {b:.3f}), with it the best 'look here' threshold < {t['below']:.2f} "
                      f"({100 * t['wrong_flagged']:.0f} % / {100 * t['right_flagged']:.0f} %)"]
    lines += ["", "Per initial method (pixel / object AUROC):", "",
              "| method | " + " | ".join(r["variants"]) + " |", "| --- |" + " --- |" * len(r["variants"])]
    for m, per in r["per_method"].items():
        lines.append(f"| {m} | " + " | ".join(f"{x['pixel_auroc']:.3f} / {x['object_auroc']:.3f}"
                                               for x in per.values()) + " |")
    return lines + [""]


def reliability_figure(r: dict[str, Any], path: Path, variant: Optional[str] = None) -> Path:
    """A reliability diagram (share of right objects per confidence bin, bar width ∝ count) as PNG."""
    variant = variant or max(r["variants"], key=lambda v: np.nan_to_num(r["variants"][v]["object_auroc"]))
    rel = r["variants"][variant]["reliability"]
    W, H, m = 420, 420, 50
    img = np.full((H, W, 3), 255, np.uint8)
    x0, y0, x1, y1 = m, m // 2, W - m // 2, H - m

    def px(c: float, a: float) -> tuple[int, int]:
        return int(x0 + c * (x1 - x0)), int(y1 - a * (y1 - y0))

    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    cv2.line(img, px(0, 0), px(1, 1), (160, 160, 160), 1, cv2.LINE_AA)
    nmax = max([b["n"] for b in rel["bins"]] + [1])
    for b in rel["bins"]:
        lo, hi = b["bin"]
        shade = int(220 - 160 * b["n"] / nmax)
        cv2.rectangle(img, px(lo + 0.005, 0), px(hi - 0.005, b["right"]), (shade, 120, 40), -1)
        cv2.putText(img, str(b["n"]), (px(lo, 0)[0] + 3, y1 - 4), cv2.FONT_HERSHEY_PLAIN, 0.8, (255, 255, 255), 1)
    for t in range(0, 11, 2):
        cv2.putText(img, f"{t / 10:.1f}", (px(t / 10, 0)[0] - 10, y1 + 16), cv2.FONT_HERSHEY_PLAIN, 0.9, (0, 0, 0), 1)
        cv2.putText(img, f"{t / 10:.1f}", (8, px(0, t / 10)[1] + 4), cv2.FONT_HERSHEY_PLAIN, 0.9, (0, 0, 0), 1)
    cv2.putText(img, f"object confidence ({variant})", (x0 + 40, H - 10), cv2.FONT_HERSHEY_PLAIN, 1.0, (0, 0, 0), 1)
    cv2.putText(img, f"share right; ECE {rel['ece']:.3f}", (x0 + 6, y0 + 16), cv2.FONT_HERSHEY_PLAIN, 1.0, (0, 0, 0), 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return path
