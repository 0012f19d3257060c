"""The paper's experiments on our data (``rice eval --experiment …``).

* ``sota``: initial vs RICE for each initial method (simulated profiles and the
  classical segmenter), mean ± std over seeds (paper Fig. "SOTA improvements").
* ``ablation``: SO-Nets only (B=1, K=5, every child kept, last graph returned)
  vs SO-Nets + SGS-Net (paper Table 2).
* ``ranking``: nDCG of the ranking of the SO-Nets-only chain by SGS-Net vs by
  chain order (SO-Nets) vs the worst ranking, and SGS-Net's MAE against the
  ground-truth score 0.8·F + 0.2·F@.75 (paper Table 3).
* ``ops``: split only, merge only, delete/add only (appendix table).

Initial segmentations of a frame are fixed (seeded by the frame index), the
RICE seed varies, as in the paper's 5 runs.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
from tqdm import tqdm

from ..metrics import METRIC_KEYS, frame_metrics, graph_score_target, mean_metrics
from ..types import RefineParams
from .frames import DEFAULT_METHODS, engine_view, frame_foreground, initial_segmentation, load_frames

EXPERIMENTS = ("sota", "ablation", "ranking", "ops", "figures", "prefers-truth", "cut-depth", "uncertainty",
               "generalisation")
TABLE_KEYS = ("overlap_Pn", "overlap_Rn", "overlap_Fn", "boundary_Pn", "boundary_Rn", "boundary_Fn", "F@.75", "Fn@.75")


def _summary(per_seed: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    return {k: {"mean": float(np.mean([r[k] for r in per_seed])), "std": float(np.std([r[k] for r in per_seed]))}
            for k in METRIC_KEYS}


def refine_dataset(refiner, frames, initials, params: RefineParams, seeds: Sequence[int], bar=None,
                   foreground: str = "estimate") -> dict[str, Any]:
    per_seed = []
    times = []
    for seed in seeds:
        rows = []
        for (name, frame, gt), init in zip(frames, initials):
            res = refiner.refine(frame, init, foreground=frame_foreground(foreground, gt),
                                 params=replace(params, seed=seed))
            rows.append(frame_metrics(res.labels, gt))
            times.append(res.timings["total"])
            if bar is not None:
                bar.update(1)
        per_seed.append(mean_metrics(rows))
    return {"metrics": _summary(per_seed), "per_seed": per_seed, "sec_per_frame": float(np.mean(times))}


def run_sota(refiner, frames, methods, seeds, params, ops=None, label="sota", foreground: str = "estimate"
             ) -> dict[str, Any]:
    out: dict[str, Any] = {}
    bar = tqdm(total=len(methods) * len(seeds) * len(frames), desc=label, unit="frame")
    for method in methods:
        initials = [engine_view(initial_segmentation(method, f, gt, i), params.min_size)
                    for i, (_, f, gt) in enumerate(frames)]
        init_m = mean_metrics([frame_metrics(init, gt) for init, (_, _, gt) in zip(initials, frames)])
        p = params if ops is None else replace(params, ops=ops)
        rice = refine_dataset(refiner, frames, initials, p, seeds, bar, foreground)
        out[method] = {"initial": init_m, "rice": rice["metrics"], "per_seed": rice["per_seed"],
                       "sec_per_frame": rice["sec_per_frame"]}
    bar.close()
    return out


def run_ablation(refiner, frames, method, seeds, params) -> dict[str, Any]:
    initials = [engine_view(initial_segmentation(method, f, gt, i), params.min_size)
                for i, (_, f, gt) in enumerate(frames)]
    bar = tqdm(total=2 * len(seeds) * len(frames), desc="ablation", unit="frame")
    so_only = replace(params, branch=1, iterations=5, use_sgs=False)
    out = {"method": method,
           "initial": mean_metrics([frame_metrics(i, gt) for i, (_, _, gt) in zip(initials, frames)]),
           "so_nets": refine_dataset(refiner, frames, initials, so_only, seeds, bar)["metrics"],
           "so_nets+sgs_net": refine_dataset(refiner, frames, initials, params, seeds, bar)["metrics"]}
    bar.close()
    return out


def ndcg(relevance_in_ranked_order: Sequence[float]) -> float:
    """nDCG of a ranking given the relevance of its items in ranked order (paper: (2^rel − 1)/log2(i + 1))."""
    rel = np.asarray(relevance_in_ranked_order, dtype=np.float64)
    disc = 1.0 / np.log2(np.arange(2, rel.size + 2))
    dcg = float(((2.0 ** rel - 1.0) * disc).sum())
    ideal = float(((2.0 ** np.sort(rel)[::-1] - 1.0) * disc).sum())
    return dcg / ideal if ideal > 0 else 1.0


def run_ranking(refiner, frames, method, seeds, params) -> dict[str, Any]:
    """The SO-Nets-only chain of graphs (B=1, K=5) ranked three ways."""
    from ..encoding import FrameEncoder
    from ..graph import SegGraph
    from ..ops.graph_ops import OpContext
    from ..tree import build_tree, score_graphs

    p0 = replace(refiner.resolve_params(params), branch=1, iterations=5, use_sgs=False)
    res: dict[str, list[float]] = {"sgs": [], "so": [], "min": [], "mae": []}
    bar = tqdm(total=len(seeds) * len(frames), desc="ranking", unit="frame")
    for seed in seeds:
        for i, (name, frame, gt) in enumerate(frames):
            init = initial_segmentation(method, frame, gt, i)
            xyz = frame.point_cloud()
            enc = FrameEncoder(refiner.nets, frame.rgb, xyz, device=refiner._device)
            fg = refiner._estimate_foreground(xyz, np.isfinite(xyz).all(2) & (xyz[..., 2] > 0))
            ctx = OpContext(enc, replace(p0, seed=seed), fg)
            root = SegGraph.from_labels(init, p0.min_size, refiner.config.edge_distance)
            tree = build_tree(ctx, root, np.random.default_rng(seed))
            graphs = [n.graph for n in tree.nodes]  # chain order: root, child, grandchild, ...
            bar.update(1)
            if len(graphs) < 2:
                continue
            truth = np.array([graph_score_target(g.labels, gt) for g in graphs])
            sgs = np.array(score_graphs(ctx, graphs, [None] * len(graphs), expandable=False))  # scores only
            # relevance in {0..K}: rank of each graph by its true score (best = K)
            rel = np.empty(len(graphs))
            rel[np.argsort(truth, kind="stable")] = np.arange(len(graphs))
            res["sgs"].append(ndcg(rel[np.argsort(-sgs, kind="stable")]))
            res["so"].append(ndcg(rel[::-1]))  # later in the chain = ranked higher
            res["min"].append(ndcg(np.sort(rel)))
            res["mae"].append(float(np.abs(sgs - truth).mean()))
    bar.close()
    return {"method": method, "chains": len(res["sgs"]),
            **{k: {"mean": float(np.mean(v)) if v else float("nan"), "std": float(np.std(v)) if v else float("nan")}
               for k, v in res.items()}}


def run_ops(refiner, frames, methods, seeds, params, foreground: str = "estimate") -> dict[str, Any]:
    out = {}
    for label, ops in (("split", ("split",)), ("merge", ("merge",)), ("delete/add", ("delete", "add"))):
        out[label] = run_sota(refiner, frames, methods, seeds, params, ops=ops, label=f"ops:{label}",
                              foreground=foreground)
    return out


def make_figures(refiner, frames, out_dir: Path, method: str = "classical", n: int = 3,
                 params: Optional[RefineParams] = None) -> dict[str, Any]:
    """Paper-style figure (initial | refined | uncertainty | ground truth) for ``n`` frames spread
    over the set, and the sample tree (SGS-Net and true scores) of the one whose search kept the
    most graphs — the figure is there to show the search, and a root-only tree shows nothing."""
    from ..viz import refinement_figure, save_rgb, tree_figure

    params = params or RefineParams()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    picks = [frames[int(i)] for i in np.unique(np.linspace(0, len(frames) - 1, n).round().astype(int))]
    rows, trees, info = [], [], []
    for k, (name, frame, gt) in enumerate(picks):
        init = initial_segmentation(method, frame, gt, k)
        res = refiner.refine(frame, init, params=params, keep_tree=True)
        rows.append(refinement_figure(frame.rgb, init, res.labels, res.uncertainty, gt, width=300,
                                         contour_mean=res.contour_mean, uncertain_ids=[o.id for o in res.objects if o.uncertain]))
        a, b = frame_metrics(init, gt), frame_metrics(res.labels, gt)
        info.append({"frame": name, "initial_Fn@.75": a["Fn@.75"], "rice_Fn@.75": b["Fn@.75"]})
        trees.append((len(res.tree.nodes), -k, frame, res.tree, gt, name))
    w = max(r.shape[1] for r in rows)
    fig = np.vstack([np.hstack([r, np.full((r.shape[0], w - r.shape[1], 3), 255, np.uint8)]) for r in rows])
    save_rgb(out_dir / "refine_examples.png", fig)
    _, _, frame, tree, gt, tree_frame = max(trees, key=lambda t: t[:2])
    save_rgb(out_dir / "sample_tree.png", tree_figure(frame.rgb, tree, gt))
    return {"files": [str(out_dir / "refine_examples.png"), str(out_dir / "sample_tree.png")], "frames": info,
            "tree_frame": tree_frame}


# --------------------------------------------------------------------------------------- report
def _pct(v: float) -> str:
    return f"{100 * v:.1f}"


def markdown(results: dict[str, Any]) -> str:
    lines: list[str] = []
    hdr = "| method | " + " | ".join(["Overlap P_n", "R_n", "F_n", "Boundary P_n", "R_n", "F_n", "F@.75", "F_n@.75"]) + " |"
    sep = "|---" * (len(TABLE_KEYS) + 1) + "|"
    if "sota" in results:
        lines += [f"### SOTA improvement (initial → RICE, mean ± std over seeds; foreground: "
                  f"{results.get('foreground', 'estimate')})", "", hdr, sep]
        for method, r in results["sota"].items():
            lines.append(f"| {method} initial | " + " | ".join(_pct(r["initial"][k]) for k in TABLE_KEYS) + " |")
            lines.append(f"| {method} + RICE | " + " | ".join(
                f"{_pct(r['rice'][k]['mean'])} ± {_pct(r['rice'][k]['std'])}" for k in TABLE_KEYS) + " |")
        rel = [(r["rice"]["Fn@.75"]["mean"] - r["initial"]["Fn@.75"]) / max(r["initial"]["Fn@.75"], 1e-9)
               for r in results["sota"].values()]
        lines += ["", "Relative F_n@.75 gain per method: " + ", ".join(
            f"{m} {100 * g:+.1f} %" for m, g in zip(results["sota"], rel)) + f"; mean {100 * np.mean(rel):+.1f} %", ""]
    if "ablation" in results:
        a = results["ablation"]
        lines += [f"### Ablation (initial: {a['method']})", "", hdr, sep,
                  "| initial | " + " | ".join(_pct(a["initial"][k]) for k in TABLE_KEYS) + " |"]
        for name in ("so_nets", "so_nets+sgs_net"):
            lines.append(f"| {name} | " + " | ".join(
                f"{_pct(a[name][k]['mean'])} ({_pct(a[name][k]['std'])})" for k in TABLE_KEYS) + " |")
        lines.append("")
    if "ranking" in results:
        r = results["ranking"]
        lines += [f"### SGS-Net ranking (initial: {r['method']}, {r['chains']} chains)", "",
                  "| | MAE | nDCG |", "|---|---|---|",
                  f"| Minimum | – | {r['min']['mean']:.3f} ({r['min']['std']:.3f}) |",
                  f"| SO-Nets | – | {r['so']['mean']:.3f} ({r['so']['std']:.3f}) |",
                  f"| SGS-Net | {r['mae']['mean']:.3f} ({r['mae']['std']:.3f}) | {r['sgs']['mean']:.3f} ({r['sgs']['std']:.3f}) |", ""]
    if "ops" in results:
        lines += ["### Operation ablation (F@.75 / F_n@.75, mean over seeds)", "",
                  "| method | initial | split only | merge only | delete/add only |", "|---|---|---|---|---|"]
        methods = list(next(iter(results["ops"].values())))
        for m in methods:
            init = results["ops"]["split"][m]["initial"]
            cells = [f"{_pct(init['F@.75'])} / {_pct(init['Fn@.75'])}"]
            for label in ("split", "merge", "delete/add"):
                r = results["ops"][label][m]["rice"]
                cells.append(f"{_pct(r['F@.75']['mean'])} / {_pct(r['Fn@.75']['mean'])}")
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines.append("")
    if "uncertainty" in results:
        from .uncertainty import markdown_uncertainty

        lines += markdown_uncertainty(results["uncertainty"])
    if "prefers-truth" in results:
        from .judgement import markdown_prefers_truth

        lines += markdown_prefers_truth(results["prefers-truth"])
    if "cut-depth" in results:
        from .judgement import markdown_cut_depth

        lines += markdown_cut_depth(results["cut-depth"])
    if "figures" in results:
        f = results["figures"]
        lines += ["### Figures", ""] + [f"![]({Path(x).name})" for x in f["files"]] + [""]
        lines += [f"- {r['frame']}: F_n@.75 {_pct(r['initial_Fn@.75'])} → {_pct(r['rice_Fn@.75'])}" for r in f["frames"]]
        lines += ["", f"Sample tree: {f['tree_frame']}", ""]
    if "generalisation" in results:
        from .generalisation import markdown as markdown_generalisation

        lines += [markdown_generalisation(results["generalisation"]), ""]
    return "\n".join(lines)


def run_experiments(names: Sequence[str], data: str, fmt: str, *, weights: Optional[str] = None,
                    methods: Sequence[str] = DEFAULT_METHODS, seeds: int = 5, limit: Optional[int] = None,
                    device: str = "auto", params: Optional[RefineParams] = None,
                    ablation_method: str = "uoisnet3d", figures_dir: Optional[str] = None,
                    foreground: str = "estimate", holdouts: Sequence[str] = (), complete_truth: bool = False,
                    repeats: Optional[int] = None, cache: Optional[Path] = None, presets: Optional[Sequence[str]] = None,
                    holdout_limit: Optional[int] = None, report_only: bool = False) -> dict[str, Any]:
    from ..refiner import Refiner

    if "figures" in names and not figures_dir:  # before any work
        raise ValueError("the figures experiment needs figures_dir (docs/ holds the shipped weights' pictures)")
    refiner = Refiner.load(weights, device=device)
    frames = load_frames(data, fmt, limit)
    if not frames:
        raise FileNotFoundError(f"no labelled frames under {data}")
    params = params or RefineParams()
    seed_list = list(range(seeds))
    t0 = time.time()
    out: dict[str, Any] = {"data": str(data), "format": fmt, "frames": len(frames), "seeds": seed_list,
                           "model_version": refiner.version, "params": refiner.resolve_params(params).to_dict(),
                           "foreground": foreground}
    if "sota" in names:
        out["sota"] = run_sota(refiner, frames, methods, seed_list, params, foreground=foreground)
    if "prefers-truth" in names:
        from .judgement import REPEATS, run_prefers_truth

        repeats = REPEATS if repeats is None else repeats
        figure = Path(figures_dir) / "prefers_truth_completion.jpg" if complete_truth and figures_dir else None
        out["prefers-truth"] = run_prefers_truth(refiner, frames, params, repeats=repeats, foreground=foreground,
                                                 complete=complete_truth, completion_figure=figure)
    if "uncertainty" in names:
        from .uncertainty import reliability_figure, run_uncertainty

        unc_methods = [m for m in methods if m not in ("truth", "classical")] or list(methods)
        out["uncertainty"] = run_uncertainty(refiner, frames, unc_methods, params, foreground=foreground)
        if figures_dir:
            shipped = ("leaves" if refiner.uncertainty_estimator == "leaves"  # the checkpoint's own estimator
                       else f"{refiner.uncertainty_estimator}@{refiner.uncertainty_temperature:g}")
            out["uncertainty"]["figure"] = str(reliability_figure(
                out["uncertainty"], Path(figures_dir) / "uncertainty_reliability.png",
                shipped if shipped in out["uncertainty"]["variants"] else None))
    if "cut-depth" in names:
        from .judgement import run_cut_depth

        out["cut-depth"] = run_cut_depth(refiner, frames, params)
    if "ablation" in names:
        out["ablation"] = run_ablation(refiner, frames, ablation_method, seed_list, params)
    if "ranking" in names:
        out["ranking"] = run_ranking(refiner, frames, ablation_method, seed_list, params)
    if "ops" in names:
        out["ops"] = run_ops(refiner, frames, [m for m in methods if m != "classical"], seed_list[:2], params,
                             foreground)
    if "figures" in names:
        out["figures"] = make_figures(refiner, frames, Path(figures_dir), method=methods[-1])
    if "generalisation" in names:  # its own methods and both foregrounds: --methods/--foreground do not apply
        from .generalisation import DEFAULT_PRESETS, PRESETS, run_generalisation

        unknown = [p for p in presets or () if p not in PRESETS]
        if unknown:
            raise ValueError(f"unknown presets {unknown}; expected some of {list(PRESETS)}")
        held = [(Path(h).name, load_frames(h, "auto", holdout_limit)) for h in holdouts]
        out["generalisation"] = run_generalisation(refiner, frames, Path(data).name, params, holdouts=held,
                                                   cache=cache, presets=tuple(presets or DEFAULT_PRESETS),
                                                   run=not report_only)
    out["wall_s"] = time.time() - t0
    return out
