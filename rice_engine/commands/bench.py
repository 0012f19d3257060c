"""``rice bench``: engine latency per frame, per stage, cached vs uncached, and how cost scales.

Prints tables and writes JSON. Not a timed test: run it on an idle machine.

The reference case is the paper's: a 640×480 frame with 20 objects, K=3, B=3,
budget 350 nodes / 1750 edges. Frames are procedural tabletop scenes (boxes and
cylinders on a tilted table, touching in clusters) with a merge-heavy simulated
initial segmentation, so the tree has real work to do.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import resource
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Optional

import cv2
import numpy as np

from ..types import Frame, Intrinsics, RefineParams

STAGES = ("backbone", "foreground", "graph", "encoder", "split_sampling", "deletenet", "sgsnet", "evidence",
          "uncertainty")


def bench_scene(n_objects: int = 20, seed: int = 0, h: int = 480, w: int = 640) -> tuple[Frame, np.ndarray]:
    """A procedural cluttered tabletop: (frame, ground-truth labels 1..n)."""
    rng = np.random.default_rng(seed)
    intr = Intrinsics.from_fov(w, h, 45.0)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    depth = 0.9 + 0.5 * (1 - yy / h) * 0.6  # a table receding upwards in the image
    rgb = np.empty((h, w, 3), np.uint8)
    rgb[:] = rng.integers(90, 160, 3)
    rgb = np.clip(rgb + rng.normal(0, 6, rgb.shape), 0, 255).astype(np.uint8)
    labels = np.zeros((h, w), np.uint16)
    # object sizes shrink with the count so that n objects fit the table
    side = np.sqrt(0.45 * h * w / max(n_objects, 1))
    k = 0
    tries = 0
    while k < n_objects and tries < 50 * n_objects:
        tries += 1
        s = side * rng.uniform(0.6, 1.1)
        ar = rng.uniform(0.6, 1.6)
        bw, bh = int(max(8, s * ar ** 0.5)), int(max(8, s / ar ** 0.5))
        if k and rng.random() < 0.7:  # touch an existing object
            ys, xs = np.nonzero(labels)
            j = int(rng.integers(len(ys)))
            cy, cx = ys[j] + rng.integers(-bh, bh + 1) // 2, xs[j] + rng.integers(-bw, bw + 1) // 2
        else:
            cy, cx = rng.integers(bh, h - bh), rng.integers(bw, w - bw)
        y0, x0 = int(np.clip(cy - bh // 2, 0, h - bh)), int(np.clip(cx - bw // 2, 0, w - bw))
        region = labels[y0:y0 + bh, x0:x0 + bw]
        shape = np.zeros((bh, bw), bool)
        if rng.random() < 0.5:
            shape[:] = True
        else:
            cv2.ellipse(shape.view(np.uint8), (bw // 2, bh // 2), (bw // 2, bh // 2), 0, 0, 360, 1, -1)
        free = shape & (region == 0)
        if free.sum() < 0.6 * shape.sum():
            continue
        k += 1
        region[free] = k
        colour = rng.integers(20, 235, 3)
        rgb[y0:y0 + bh, x0:x0 + bw][free] = colour
        dsub = depth[y0:y0 + bh, x0:x0 + bw]
        dsub[free] -= rng.uniform(0.04, 0.15)
    depth = depth.astype(np.float32)
    return Frame(rgb, depth=depth, intrinsics=intr), labels


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def time_modes(refiner, frame: Frame, initial: np.ndarray, modes: dict[str, RefineParams],
               repeats: int) -> dict[str, dict[str, Any]]:
    """Time each parameter set ``repeats`` (≥ 1) times, the modes taking turns (round r runs every
    mode once), so that a slow spell of a shared machine falls on all of them alike."""
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")
    for params in modes.values():
        refiner.refine(frame, initial, params=params)  # warm-up (allocations, kernel selection)
    runs: dict[str, list] = {name: [] for name in modes}
    for _ in range(repeats):
        for name, params in modes.items():
            runs[name].append(refiner.refine(frame, initial, params=params))
    return {name: _summary(results) for name, results in runs.items()}


def time_case(refiner, frame: Frame, initial: np.ndarray, params: RefineParams, repeats: int) -> dict[str, Any]:
    return time_modes(refiner, frame, initial, {"case": params}, repeats)["case"]


def _summary(results: list) -> dict[str, Any]:
    totals = [r.timings["total"] for r in results]
    stages = {s: [r.timings.get(s, 0.0) for r in results] for s in STAGES}
    other = [t - sum(stages[s][i] for s in STAGES) for i, t in enumerate(totals)]
    res = results[-1]
    return {"p50": _pct(totals, 50), "p90": _pct(totals, 90), "totals": totals,
            "stages_p50": {**{s: _pct(v, 50) for s, v in stages.items()}, "bookkeeping": _pct(other, 50)},
            "graphs": int(np.median([r.stats.graphs for r in results])), "nodes": res.stats.nodes,
            "edges": res.stats.edges, "crops_encoded": int(res.stats.cache_misses),
            "accepted": res.stats.accepted, "labels": res.labels, "score": res.score,
            "labels_sha1": hashlib.sha1(np.ascontiguousarray(res.labels).tobytes()).hexdigest()}


def _fp32_precision() -> dict[str, str]:
    """How float32 matrix products and convolutions run on CUDA: "ieee" (full fp32) or "tf32"."""
    import torch

    conv = getattr(torch.backends.cudnn, "conv", None)
    if hasattr(torch.backends.cuda.matmul, "fp32_precision") and conv is not None:
        return {"matmul": str(torch.backends.cuda.matmul.fp32_precision), "cudnn_conv": str(conv.fp32_precision)}
    return {"matmul": "tf32" if torch.backends.cuda.matmul.allow_tf32 else "ieee",
            "cudnn_conv": "tf32" if torch.backends.cudnn.allow_tf32 else "ieee"}


def _sync(device) -> None:
    import torch

    dev = torch.device(device)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def count_flops(refiner, frame: Frame, crops: int) -> dict[str, float]:
    """FLOPs of the backbone on the frame and of one crop through the encoder + SplitNet, and the
    floor they set at the GEMM rate measured on the refiner's device (synchronised on a GPU)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    nets = refiner.nets
    s = nets.cfg.crop
    dev = torch.device(refiner.device)
    with torch.inference_mode():
        x = torch.from_numpy(np.ascontiguousarray(frame.rgb.transpose(2, 0, 1))).to(dev, torch.float32)[None]
        with FlopCounterMode(display=False) as fc:
            nets.frame_features(x)
        bb = fc.get_total_flops()
        with FlopCounterMode(display=False) as fc:
            nets.encode(torch.zeros(1, nets.cfg.feat_channels, s, s, device=dev), torch.zeros(1, 3, s, s, device=dev),
                        torch.zeros(1, 1, s, s, device=dev), need_split=True)
        crop = fc.get_total_flops()
        n = 1024 if dev.type == "cpu" else 4096  # a GPU needs a larger product to reach its rate
        reps = 20
        a = torch.randn(n, n, device=dev)
        torch.mm(a, a)
        _sync(dev)
        t = time.perf_counter()
        for _ in range(reps):
            torch.mm(a, a)
        _sync(dev)
        gemm = reps * 2 * n ** 3 / (time.perf_counter() - t)
    total = bb + crops * crop
    return {"backbone_flops": float(bb), "crop_flops": float(crop), "crops": crops, "total_flops": float(total),
            "gemm_flops_per_s": float(gemm), "gemm_size": n, "gemm_device": str(dev), "floor_s": float(total / gemm)}


def run_bench(weights: Optional[str] = None, objects: int = 20, repeats: int = 5, sweep: bool = True,
              threads: Optional[int] = None, device: str = "cpu", threshold: Optional[float] = None,
              size: tuple[int, int] = (640, 480)) -> dict[str, Any]:
    """``size``: (width, height) of the reference frame."""
    from ..data.perturb import simulate_initial
    from ..refiner import Refiner

    refiner = Refiner.load(weights, device=device, threads=threads)
    refiner.sync_timers = True  # each stage's GPU time is charged to that stage
    import torch

    w, h = size
    frame, gt = bench_scene(objects, 0, h, w)
    initial = simulate_initial(gt, "uoisnet3d", seed=0)
    # the paper's acceptance rule (any improvement, no surface check): the search the reference
    # implementation runs, whatever a checkpoint's calibrated margins would keep of it (with the
    # shipped ones the tree on this box scene keeps no child, and a one-graph "search" times nothing)
    ref = refiner.resolve_params(RefineParams(threshold=threshold, margin=0.0, add_margin=0.0, merge_margin=0.0,
                                                delete_margin=0.0, min_cut_step=0.0, seam_weight=0.0,
                                                outline_weight=0.0))
    out: dict[str, Any] = {"threshold": ref.threshold, "rules": "paper (every margin 0, no surface check, SGS-Net alone; the engine's own rules, such as Add candidates needing depth, apply)", "machine": {"platform": platform.platform(), "processor": platform.processor(),
                                       "torch": torch.__version__, "threads": torch.get_num_threads(),
                                       "device": refiner.device, "torch_cuda": torch.version.cuda,
                                       "gpu": (torch.cuda.get_device_name(torch.device(refiner.device))
                                               if torch.device(refiner.device).type == "cuda" else None),
                                       "fp32_precision": _fp32_precision()},
                           "model_version": refiner.version, "objects": objects, "size": [w, h],
                           "initial_objects": int(len(np.unique(initial)) - 1)}
    modes = {"cached": ref, "uncached": replace(ref, cache=False)}
    if refiner.default_seam_weight > 0 or refiner.default_outline_weight > 0:  # the checkpoint's boundary terms: their cost
        modes["seams"] = replace(ref, seam_weight=refiner.default_seam_weight,
                                 outline_weight=refiner.default_outline_weight)
    modes = time_modes(refiner, frame, initial, modes, repeats)
    cached, uncached = modes["cached"], modes["uncached"]
    seams = modes.get("seams")
    identical = bool(np.array_equal(cached.pop("labels"), uncached.pop("labels")))
    # per round: the two runs of one round are seconds apart, so their ratio is the least noisy
    rounds = [u / c for c, u in zip(cached["totals"], uncached["totals"])]
    out["reference"] = {"cached": cached, "uncached": uncached, "identical_labels": identical,
                        "speedup": uncached["p50"] / cached["p50"],
                        "speedup_rounds": {"min": min(rounds), "median": _pct(rounds, 50), "max": max(rounds)}}
    if seams is not None:
        seams.pop("labels")
        out["reference"]["seams"] = {**seams, "seam_weight": refiner.default_seam_weight,
                                     "outline_weight": refiner.default_outline_weight}
    out["flops"] = count_flops(refiner, frame, cached["crops_encoded"])
    out["flops"]["measured_s"] = cached["p50"]
    out["flops"]["times_floor"] = cached["p50"] / out["flops"]["floor_s"]
    if sweep:
        rows = []
        for n in (5, 10, 20, 40, 80):
            f, g = bench_scene(n, n)
            init = simulate_initial(g, "uoisnet3d", seed=n)
            r = time_case(refiner, f, init, ref, max(1, repeats // 2))
            r.pop("labels")
            rows.append({"objects": n, **r})
        out["sweep_objects"] = rows
        # Tree growth: on the reference frame SGS-Net accepts only ~5 graphs whatever the budget, so
        # the budget sweep uses a frame where many perturbations improve: 40 objects, heavily
        # under-segmented (the pointgroup profile), K=6, so the budget decides the tree size.
        gf, gg = bench_scene(40, 1)
        ginit = simulate_initial(gg, "pointgroup", seed=1)
        brows = []
        for nodes in (100, 200, 350, 1000, 3000):
            r = time_case(refiner, gf, ginit, replace(ref, max_nodes=nodes, max_edges=5 * nodes,
                                                      iterations=6, branch=3), max(1, repeats // 2))
            r.pop("labels")
            brows.append({"max_nodes": nodes, "max_edges": 5 * nodes, **r})
        out["sweep_budget"] = brows
        g = np.array([r["graphs"] for r in brows], float)
        t = np.array([r["p50"] for r in brows], float)
        ok = g > 1
        if ok.sum() >= 2 and len(np.unique(g[ok])) >= 2:
            out["graphs_exponent"] = float(np.polyfit(np.log(g[ok]), np.log(t[ok]), 1)[0])
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def format_report(r: dict[str, Any]) -> str:
    ref = r["reference"]
    lines = [f"engine benchmark — {r['machine']['platform']}, torch {r['machine']['torch']}, "
             f"{r['machine']['threads']} threads, {r['machine']['device']}, weights {r['model_version']}",
             f"reference case: {'×'.join(str(v) for v in r.get('size', (640, 480)))}, {r['objects']} objects ({r['initial_objects']} initial masks), K=3 B=3, 350/1750, "
             f"threshold {r['threshold']}, acceptance: {r.get('rules', 'checkpoint')}",
             "", f"{'mode':<10}{'p50 s':>8}{'p90 s':>8}{'graphs':>8}{'crops':>7}  " + " ".join(f"{s[:10]:>10}" for s in STAGES + ('bookkeeping',))]
    for mode in ("cached", "uncached", "seams"):
        if mode not in ref:
            continue
        c = ref[mode]
        lines.append(f"{mode:<10}{c['p50']:>8.3f}{c['p90']:>8.3f}{c['graphs']:>8}{c['crops_encoded']:>7}  "
                     + " ".join(f"{c['stages_p50'][s]:>10.3f}" for s in STAGES + ("bookkeeping",)))
    sr = ref["speedup_rounds"]
    lines.append(f"cached is {ref['speedup']:.1f}× faster (p50 over p50; per round {sr['min']:.1f}–{sr['max']:.1f}×, "
                 f"median {sr['median']:.1f}×); identical labels: {ref['identical_labels']}")
    if "seams" in ref:
        lines.append(f"seams: cached, with the checkpoint's seam term (weight {ref['seams']['seam_weight']:g}) and "
                     f"outline term (weight {ref['seams'].get('outline_weight', 0):g}): "
                     f"{ref['seams']['p50'] / ref['cached']['p50']:.2f}× the cached p50")
    f = r["flops"]
    lines.append(f"FLOPs: backbone {f['backbone_flops'] / 1e9:.2f} G + {f['crops']} crops × {f['crop_flops'] / 1e6:.0f} M "
                 f"= {f['total_flops'] / 1e9:.2f} G; at the measured GEMM rate {f['gemm_flops_per_s'] / 1e9:.0f} GFLOP/s "
                 f"the floor is {f['floor_s']:.3f} s; measured {f['measured_s']:.3f} s = {f['times_floor']:.1f}× the floor")
    if "sweep_objects" in r:
        lines += ["", "objects   p50 s  graphs  crops"]
        lines += [f"{x['objects']:>7}{x['p50']:>8.3f}{x['graphs']:>8}{x['crops_encoded']:>7}" for x in r["sweep_objects"]]
        lines += ["", "budget sweep (40 objects, pointgroup profile, K=6)", "max_nodes  p50 s  graphs  crops"]
        lines += [f"{x['max_nodes']:>9}{x['p50']:>7.3f}{x['graphs']:>8}{x['crops_encoded']:>7}" for x in r["sweep_budget"]]
        if "graphs_exponent" in r:
            lines.append(f"time ∝ graphs^{r['graphs_exponent']:.2f} (log-log fit over the budget sweep: 40 objects, "
                         "pointgroup-profile initial segmentation, K=6)")
    lines.append(f"peak RSS {r['peak_rss_mb']:.0f} MB")
    return "\n".join(lines)


def run_devices(devices: list[str], **kw: Any) -> dict[str, Any]:
    """:func:`run_bench` on each device in turn (same frame, seed and parameters), and whether the
    devices agree: the same labels in both modes on every device."""
    runs: dict[str, Any] = {}
    for d in devices:  # a device named twice (cpu,cpu: the dry run) keeps both runs
        runs[d if d not in runs else f"{d}#{sum(1 for k in runs if k.split('#')[0] == d) + 1}"] = \
            run_bench(device=d, **kw)
    shas = {d: {m: r["reference"][m]["labels_sha1"] for m in ("cached", "uncached")} for d, r in runs.items()}
    every = {sha for per in shas.values() for sha in per.values()}
    return {"devices": list(runs), "runs": runs, "labels_sha1": shas,
            "same_labels_everywhere": len(every) == 1,
            "same_labels_across_devices": {m: len({per[m] for per in shas.values()}) == 1
                                           for m in ("cached", "uncached")}}


def format_devices_report(r: dict[str, Any]) -> str:
    parts = [format_report(x) for x in r["runs"].values()]
    agree = r["same_labels_across_devices"]
    parts.append(f"same labels on {' and '.join(r['devices'])}: cached {agree['cached']}, uncached {agree['uncached']}; "
                 f"in every device and mode: {r['same_labels_everywhere']}")
    return "\n\n".join(parts)


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {s!r}") from None
    if w < 32 or h < 32:
        raise argparse.ArgumentTypeError(f"at least 32x32, got {s!r}")
    return w, h


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="engine latency benchmark (prints a table, writes JSON)")
    p.add_argument("--weights", default=None)
    p.add_argument("--objects", type=int, default=20)
    p.add_argument("--repeats", type=_at_least_one, default=5)
    p.add_argument("--no-sweep", action="store_true", help="only the reference case")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--device", default="cpu",
                   help="cpu, cuda:0, auto, or a comma list (cuda:0,cpu: each in turn, labels compared)")
    p.add_argument("--size", type=_size, default=(640, 480), help="reference frame WIDTHxHEIGHT (default 640x480)")
    p.add_argument("--threshold", type=float, default=None, help="SO-Net threshold (default: the model's)")
    p.add_argument("--json", type=Path, default=Path("bench_engine.json"))
    p.set_defaults(func=_run)


def _at_least_one(s: str) -> int:
    try:
        n = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def _run(args: argparse.Namespace) -> int:
    devices = [d.strip() for d in args.device.split(",") if d.strip()]
    kw = dict(weights=args.weights, objects=args.objects, repeats=args.repeats, sweep=not args.no_sweep,
              threads=args.threads, threshold=args.threshold, size=args.size)
    if len(devices) > 1:
        r = run_devices(devices, **kw)
        print(format_devices_report(r))
    else:
        r = run_bench(device=devices[0] if devices else "cpu", **kw)
        print(format_report(r))
    args.json.write_text(json.dumps(r, indent=1) + "\n")
    print(f"wrote {args.json}")
    return 0
