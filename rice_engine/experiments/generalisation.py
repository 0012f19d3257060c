"""Leave-one-video-out validation: ``rice eval --experiment generalisation``.

Every candidate operating point (a *preset*: a few acceptance rules over the checkpoint's) is run
once on every frame, from every initial method, with a labelled and an estimated foreground; the
per-frame results are kept (``--cache FILE``: a JSON-lines file, so an interrupted run resumes).
Then, for each video of the real set, the preset is *chosen on the other videos* by a rule fixed in
advance (:func:`choose`) and *reported on the held-out one*; the table gives each fold, the mean
and the worst fold. Held-out synthetic splits (``--holdout DIR[,DIR...]``) are run with the same
presets and reported beside, and a preset that costs the ground truth more than a point on one of
them is not chosen. Op audit: every Merge (Split) on the path from the root to the returned graph
is counted, and counted *right* when the masks it joined cover the same labelled object (the
masks it made cover different ones).

Few knobs on purpose: a preset is a whole operating point, a run takes a handful, and the only thing
fitted on real frames is which of them a fold takes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import numpy as np
from tqdm import tqdm

from ..data.perturb import OVER_SEGMENTING, UNDER_SEGMENTING
from ..metrics import frame_metrics
from ..types import THRESHOLD_FALLBACK, RefineParams
from .frames import engine_view, frame_foreground, initial_segmentation

# The paper's acceptance rule: SO-Net threshold 0.7, a child kept when SGS-Net scores it above its
# parent (no margins). The Add op keeps the checkpoint's margins (0.1 with a caller's foreground; 1.0,
# no adds, on the engine's table-plane estimate, which holds unlabelled clutter: with add margin 0 the
# truth lost 20 points there on the first 30 frames of this run, all to added clutter).
_PAPER = dict(threshold=THRESHOLD_FALLBACK, margin=0.0, merge_margin=0.0, delete_margin=0.0)
PRESETS: dict[str, dict[str, Any]] = {
    "shipped": {},  # the checkpoint's rules as they are
    "paper+surface": {**_PAPER, "min_cut_step": 0.01},  # the paper's rule + the surface check along a cut
    "shipped+surface": {"min_cut_step": 0.01},  # the checkpoint's rules with the surface check
    "shipped+merges": {"merge_margin": 0.05},  # the checkpoint's rules, merges judged like splits (not 0.2)
    "shipped+merges0.1": {"merge_margin": 0.1},  # ... merges at half the checkpoint's merge margin
    "shipped+merges0.2": {"merge_margin": 0.2},  # the merge margin of 2026-12-20 (before session 10) and of session 17
    # every margin of the shipped rules doubled (adds as the checkpoint's): for weights whose SGS-Net
    # regresses the object-normalised target (rice train --score-target objects), whose parent-child
    # differences are about twice the paper target's on synthetic candidate trees (median |Δ| 0.050
    # against 0.022); measured in session 15 at the merge margin of then (0.1 → 0.2), now 0.2 → 0.4
    "margins-x2": {"margin": 0.1, "merge_margin": 0.4, "delete_margin": 0.1},
    # SGS-Net's score taken down by the segmentation's unsupported seams (boundary_evidence.unsupported_seams):
    # 2, 4 and 8 logit units per unit of unsupported seam per mask (rice_v1 ships 4 since session 16;
    # no-seams: without the seam term, the rules before)
    "no-seams": {"seam_weight": 0.0},
    "shipped+seams2": {"seam_weight": 2.0},
    "shipped+seams4": {"seam_weight": 4.0},
    "shipped+seams8": {"seam_weight": 8.0},
    "shipped+surface+seams4": {"min_cut_step": 0.01, "seam_weight": 4.0},  # for weights whose folds take the check
    "shipped+merges0.2+seams4": {"merge_margin": 0.2, "seam_weight": 4.0},  # for weights whose folds take merge margin 0.2
    # the outline term (boundary_evidence.unsupported_outlines) at the seam term's weight: not a weight of its own
    "shipped+outlines4": {"outline_weight": 4.0},
    # a split must score this far above its parent (the checkpoint's 0.05 raised; merges, deletes and adds as they
    # are): false splits of a good segmentation are the harm unseen scenes showed (#25), and SGS-Net's gain for
    # a false split of the held-out shelf truth was +0.079 to +0.100 (session 21)
    "shipped+splits0.075": {"margin": 0.075, "delete_margin": 0.05},  # the delete margin follows margin otherwise
    "shipped+splits0.1": {"margin": 0.1, "delete_margin": 0.05},
    "paper": {**_PAPER, "min_cut_step": 0.0},  # the paper's rule, never fitted here
    "paper+surface+adds": {**_PAPER, "add_margin": 0.0, "min_cut_step": 0.01},  # ... with adds on the estimate
}
DEFAULT_PRESETS = ("shipped", "paper+surface", "shipped+surface", "shipped+merges", "shipped+merges0.1")
METHODS = ("truth", "classical", *UNDER_SEGMENTING, OVER_SEGMENTING[0])  # ucn-over left out: CPU time
HOLDOUT_METHODS = ("truth", "uoisnet3d", "pointgroup", "maskrcnn-over")  # on the synthetic splits (CPU time)
FOREGROUNDS = ("labels", "estimate")
TRUTH_LOSS_LIMIT = 1.0  # points of F_n@.75 the ground truth may lose in a preset's fit frames


@dataclass(frozen=True)
class Record:
    """One refinement: a frame from one initial method under one preset and foreground."""

    dataset: str
    group: str  # the video (real) or scene (synthetic) the frame belongs to
    frame: str
    preset: str
    method: str
    foreground: str
    initial: float  # F_n@.75 of the initial segmentation as the engine sees it (0-1)
    rice: float  # ... of RICE's result
    merges: int = 0  # Merge ops on the path to the returned graph
    merges_right: int = 0
    splits: int = 0
    splits_right: int = 0
    rules: str = ""  # the preset's overrides (JSON) when the record was made: a changed preset is run again
    # the checkpoint that made it and the engine's own rules (``model_key``: Refiner.version, name@content digest,
    # whose meta holds the shipped rules, and ENGINE_RULES), so that other weights, the same weights with
    # recalibrated rules, or another engine rule run again ("": made before 2026-12-24, session 16, never reused)
    model: str = ""
    # a simulated method's seed: the frame's place in the selection (``initial_segmentation``'s index), which
    # --limit / --holdout-limit change; None for the methods whose initial does not depend on it (the truth, the
    # classical segmenter). Records of simulated methods made before 2026-12-25, session 23, lack it and are not
    # reused: they were keyed by the frame's name alone, so a run with another limit read initials of other seeds
    initial_seed: Optional[int] = None

    def key(self) -> tuple:
        return (self.dataset, self.frame, self.preset, self.method, self.foreground, self.rules, self.model,
                self.initial_seed)


SEEDLESS_METHODS = ("truth", "classical")  # their initial segmentation does not depend on the frame's index


def seed_key(method: str, index: int) -> Optional[int]:
    """What a record of ``method`` on the selection's ``index``-th frame carries as its ``initial_seed``."""
    return None if method in SEEDLESS_METHODS else index


def in_selection(records: Iterable["Record"], frames) -> list["Record"]:
    """The records of the selection ``frames`` ((name, frame, labels), in order), each with the seed its place gives:
    a cache may hold more frames, or a frame under another seed (a run with another limit)."""
    place = {name: i for i, (name, *_rest) in enumerate(frames)}
    return [r for r in records if r.frame in place and r.initial_seed == seed_key(r.method, place[r.frame])]


# what the outline term measures, in the cache keys of records made with it on (a preset's rules or the base's):
# since session 23 only the outline more than BAND_PX off the search's foreground; records of the whole outline
# (sessions 18–22) carry no such key and are not reused
OUTLINE_MEASURE = "off-foreground"


def rules_of(preset: str) -> str:
    """The cache key of a preset's rules: the preset, and ``OUTLINE_MEASURE`` when it turns the outline term on."""
    rules = dict(PRESETS[preset])
    if rules.get("outline_weight"):
        rules["outline_measure"] = OUTLINE_MEASURE
    return json.dumps(rules, sort_keys=True)


def group_of(name: str) -> str:
    """``0001/000006`` → ``0001`` (a video); ``scene_000003/view_2`` → ``scene_000003``."""
    return name.split("/")[0]


def _majority(mask_full: np.ndarray, gt: np.ndarray) -> int:
    ids, counts = np.unique(gt[mask_full], return_counts=True)
    return int(ids[np.argmax(counts)]) if ids.size else 0


def _parts(whole, pieces, hw) -> list:
    """The masks of ``pieces`` lying (mostly) inside ``whole``."""
    w = whole.full(hw)
    return [m for m in pieces if w[m.full(hw)].mean() > 0.5]


def path_op_audit(tree, best: int, gt: np.ndarray) -> dict[str, int]:
    """Merges and splits on the root → ``best`` path, and how many were right (see module doc).
    One op may make several perturbations (up to ``perturbations``); each merged mask (each mask
    that was cut) counts once."""
    out = {"merges": 0, "merges_right": 0, "splits": 0, "splits_right": 0}
    hw = gt.shape
    i = best
    while tree.nodes[i].parent is not None:
        node, parent = tree.nodes[i], tree.nodes[tree.nodes[i].parent]
        if node.op in ("merge", "split"):
            before = {m.key: m for m in parent.graph.masks}
            after = {m.key: m for m in node.graph.masks}
            gone = [before[k] for k in before.keys() - after.keys()]
            made = [after[k] for k in after.keys() - before.keys()]
            if node.op == "merge":
                for whole in made:
                    ids = {_majority(m.full(hw), gt) for m in _parts(whole, gone, hw)}
                    out["merges"] += 1
                    out["merges_right"] += int(len(ids) == 1 and 0 not in ids)
            else:
                for whole in gone:
                    ids = [_majority(m.full(hw), gt) for m in _parts(whole, made, hw)]
                    out["splits"] += 1
                    out["splits_right"] += int(len(ids) >= 2 and len(set(ids)) == len(ids) and 0 not in ids)
        i = tree.nodes[i].parent
    return out


# rules whose defaults live in the engine, not in a preset or the checkpoint's meta; the model key of a record carries
# their values, so a record made under other ones is not reused (records of before 2026-12-25, session 17, lack them)
ENGINE_RULES = ("add_min_seen",)


def model_key(refiner, base: Optional[RefineParams] = None) -> str:
    """What a record's ``model`` holds: the checkpoint (``Refiner.version``), the values of ``ENGINE_RULES``
    in ``base`` (default: the engine's defaults), and every other field of ``base`` that is not the default
    (``rice eval --seam-weight 8``, ``--outline-weight 4``, …), so that a run under other base rules reuses
    nothing. The seed is the experiment's own."""
    base = RefineParams() if base is None else base
    default = RefineParams()
    other = [f"{f.name}={getattr(base, f.name)}" for f in fields(RefineParams)
             if f.name not in ENGINE_RULES and f.name != "seed" and getattr(base, f.name) != getattr(default, f.name)]
    if base.outline_weight:
        other.append(f"outline_measure={OUTLINE_MEASURE}")
    return "|".join([refiner.version, *(f"{k}={getattr(base, k)}" for k in ENGINE_RULES), *other])


def _current(r: Record, model: str) -> bool:
    """A cached record of the preset as it is now, made under ``model`` (``model_key``)."""
    return r.rules == rules_of(r.preset) and r.model == model


def _read_cache(cache: Optional[Path]) -> list[Record]:
    if cache is None or not cache.is_file():
        return []
    out = {}
    for line in cache.read_text().splitlines():
        if line.strip():
            r = Record(**json.loads(line))
            out[r.key()] = r
    return list(out.values())


def run_records(refiner, frames, dataset: str, presets: Sequence[str], methods: Sequence[str],
                foregrounds: Sequence[str], base: RefineParams, cache: Optional[Path] = None,
                seed: int = 0) -> list[Record]:
    """Every (preset, method, foreground, frame) once; records already in ``cache`` are reused."""
    done = {r.key(): r for r in _read_cache(cache)}
    model = model_key(refiner, base)
    sink = cache.open("a") if cache is not None else None
    # every other frame first, so that an interrupted run has all presets on the same half of the frames
    todo = [(p, m, f, i) for parity in (0, 1) for p in presets for m in methods for f in foregrounds
            for i in range(parity, len(frames), 2)
            if (dataset, frames[i][0], p, m, f, rules_of(p), model, seed_key(m, i)) not in done]
    initials: dict[tuple[str, int], np.ndarray] = {}
    out = in_selection([r for r in done.values() if r.dataset == dataset and r.preset in presets and r.method in methods
                        and r.foreground in foregrounds and _current(r, model)], frames)
    try:
        for p, m, f, i in tqdm(todo, desc=f"generalisation {dataset}", unit="refine", disable=not todo):
            name, frame, gt = frames[i]
            if (m, i) not in initials:
                initials[(m, i)] = engine_view(initial_segmentation(m, frame, gt, i), base.min_size)
            init = initials[(m, i)]
            params = replace(base, seed=seed, **PRESETS[p])
            res = refiner.refine(frame, init, foreground=frame_foreground(f, gt), params=params, keep_tree=True)
            best = res.tree.best(params.use_sgs)
            rec = Record(dataset, group_of(name), name, p, m, f, float(frame_metrics(init, gt)["Fn@.75"]),
                         float(frame_metrics(res.labels, gt)["Fn@.75"]), **path_op_audit(res.tree, best, gt),
                         rules=rules_of(p), model=model, initial_seed=seed_key(m, i))
            out.append(rec)
            if sink is not None:
                sink.write(json.dumps(rec.__dict__) + "\n")
                sink.flush()
    finally:
        if sink is not None:
            sink.close()
    return out


# --------------------------------------------------------------------------- summaries
def gain(records: Iterable[Record], method: str) -> float:
    """The truth: points of F_n@.75 after − before; any other method: the relative gain in percent."""
    rs = list(records)
    if not rs:
        return float("nan")
    a = float(np.mean([r.initial for r in rs]))
    b = float(np.mean([r.rice for r in rs]))
    if method == "truth":
        return 100.0 * (b - a)
    return 100.0 * (b - a) / a if a > 0 else float("nan")


def _select(records: Sequence[Record], **kw) -> list[Record]:
    return [r for r in records if all(getattr(r, k) == v if not isinstance(v, (set, frozenset, tuple, list))
                                      else getattr(r, k) in v for k, v in kw.items())]


def objective(records: Sequence[Record]) -> tuple[bool, float, float, float]:
    """How a preset is ranked on fit frames: (the truth loses at most TRUTH_LOSS_LIMIT points with
    either foreground; if it loses more, how much (the smaller loss first); the mean relative gain of every
    non-truth method over both foregrounds; the truth's worst change). Larger is better.

    A good segmentation stays good first: among presets that all cost the truth more than the limit, the
    one that costs it least is taken, not the one that gains most elsewhere (until 2026-12-24 the gain
    decided then, so a fold whose fit videos no preset kept within the limit took the one that split the
    most true objects)."""
    truth = [gain(_select(records, method="truth", foreground=f), "truth") for f in FOREGROUNDS]
    truth = [t for t in truth if np.isfinite(t)] or [0.0]
    gains = [gain(_select(records, method=m, foreground=f), m) for m in METHODS if m != "truth"
             for f in FOREGROUNDS]
    gains = [g for g in gains if np.isfinite(g)]
    ok = min(truth) >= -TRUTH_LOSS_LIMIT
    return (ok, 0.0 if ok else min(truth), float(np.mean(gains)) if gains else 0.0, min(truth))


def truth_violations(p: str, holdout: Sequence[Record]) -> int:
    """On how many held-out synthetic splits the truth loses more than TRUTH_LOSS_LIMIT points under
    preset ``p`` (with either foreground)."""
    bad = 0
    for ds in sorted({r.dataset for r in holdout}):
        losses = [gain(_select(holdout, dataset=ds, preset=p, method="truth", foreground=f), "truth")
                  for f in FOREGROUNDS]
        bad += any(np.isfinite(t) and t < -TRUTH_LOSS_LIMIT for t in losses)
    return bad


def choose(records: Sequence[Record], presets: Sequence[str], holdout: Sequence[Record] = ()) -> str:
    """The preset with the best :func:`objective` on ``records`` among those that cost the truth more than
    TRUTH_LOSS_LIMIT points on the fewest held-out synthetic splits (``holdout``): none when some preset
    manages that. (Until 2026-12-24, when every preset failed somewhere, all of them were allowed, so the
    fold could take the one that failed on most splits.)"""
    fails = {p: truth_violations(p, holdout) for p in presets}
    fewest = min(fails.values())
    allowed = [p for p in presets if fails[p] == fewest]
    return max(allowed, key=lambda p: objective(_select(records, preset=p)))


def lovo(records: Sequence[Record], presets: Sequence[str], holdout: Sequence[Record] = ()) -> dict[str, Any]:
    """Leave one group (video) out: the preset chosen on the others, its figures on the held-out one."""
    groups = sorted({r.group for r in records})
    folds = []
    for g in groups:
        fit = [r for r in records if r.group != g]
        test = [r for r in records if r.group == g]
        p = choose(fit, presets, holdout)
        folds.append({"held_out": g, "preset": p, "table": table(_select(test, preset=p))})
    return {"folds": folds, "groups": groups}


def table(records: Sequence[Record]) -> dict[str, dict[str, Any]]:
    """Per method and foreground: initial and RICE F_n@.75 (percent), the gain, the op audit."""
    out: dict[str, dict[str, Any]] = {}
    for m in METHODS:
        for f in FOREGROUNDS:
            rs = _select(records, method=m, foreground=f)
            if not rs:
                continue
            out[f"{m}/{f}"] = {
                "frames": len(rs), "initial": 100 * float(np.mean([r.initial for r in rs])),
                "rice": 100 * float(np.mean([r.rice for r in rs])), "gain": gain(rs, m),
                "merges": sum(r.merges for r in rs), "merges_right": sum(r.merges_right for r in rs),
                "splits": sum(r.splits for r in rs), "splits_right": sum(r.splits_right for r in rs)}
    return out


def headline(rows: dict[str, dict[str, Any]]) -> dict[str, float]:
    """The issue's figures from one table: mean gain of the under-segmenting profiles with a labelled
    foreground and without, the over-segmenting ones with one, the classical segmenter with and
    without one, and the truth's worst change (points)."""
    def mean(keys):
        v = [rows[k]["gain"] for k in keys if k in rows and np.isfinite(rows[k]["gain"])]
        return float(np.mean(v)) if v else float("nan")

    return {"under/labels": mean([f"{m}/labels" for m in UNDER_SEGMENTING]),
            "under/estimate": mean([f"{m}/estimate" for m in UNDER_SEGMENTING]),
            "over/labels": mean([f"{m}/labels" for m in OVER_SEGMENTING]),
            "classical/labels": mean(["classical/labels"]), "classical/estimate": mean(["classical/estimate"]),
            "truth": min((rows[k]["gain"] for k in ("truth/labels", "truth/estimate") if k in rows), default=float("nan"))}


def complete(records: Sequence[Record], presets: Sequence[str]) -> list[Record]:
    """Only the (frame, method, foreground) runs that every preset has (a fair comparison when a
    resumed run is read before it finished)."""
    have: dict[tuple, set] = {}
    for r in records:
        have.setdefault((r.dataset, r.frame, r.method, r.foreground), set()).add(r.preset)
    need = set(presets)
    return [r for r in records if need <= have[(r.dataset, r.frame, r.method, r.foreground)]]


def _mean_and_worst(values: Sequence[float]) -> dict[str, float]:
    v = [x for x in values if np.isfinite(x)]
    return {"mean": float(np.mean(v)) if v else float("nan"), "worst": float(np.min(v)) if v else float("nan")}


def run_generalisation(refiner, frames, dataset: str, base: RefineParams, *, holdouts: Sequence[tuple[str, list]] = (),
                       presets: Sequence[str] = DEFAULT_PRESETS, methods: Sequence[str] = METHODS,
                       cache: Optional[Path] = None, run: bool = True) -> dict[str, Any]:
    """The whole experiment: records for the real set and every held-out split, the folds, and every
    preset's figures on each held-out split. ``run=False``: only what ``cache`` holds (a report of a
    run in progress), restricted to the runs every preset has."""
    if run:
        recs = run_records(refiner, frames, dataset, presets, methods, FOREGROUNDS, base, cache)
    else:  # the cache read once, its current records of every dataset
        model = model_key(refiner, base)
        cached = [r for r in _read_cache(cache) if _current(r, model)]
        recs = in_selection([r for r in cached if r.dataset == dataset], frames)
    recs = complete([r for r in recs if r.preset in presets and r.method in methods], presets)
    hold: list[Record] = []
    for name, fr in holdouts:
        got = (run_records(refiner, fr, name, presets, HOLDOUT_METHODS, FOREGROUNDS, base, cache) if run
               else in_selection([r for r in cached if r.dataset == name], fr))
        hold += complete([r for r in got if r.preset in presets and r.method in HOLDOUT_METHODS], presets)
    folds = lovo(recs, presets, hold)
    per_fold = [headline(f["table"]) for f in folds["folds"]]
    summary = {k: _mean_and_worst([h[k] for h in per_fold]) for k in per_fold[0]} if per_fold else {}
    chosen_all = choose(recs, presets, hold)
    return {"dataset": dataset, "folds": folds["folds"], "fold_headlines": per_fold, "summary": summary,
            "chosen_on_all": chosen_all,
            "presets_on_real": {p: headline(table(_select(recs, preset=p))) for p in presets},
            "holdouts": {name: {p: {"headline": headline(table(_select(hold, dataset=name, preset=p))),
                                    "table": table(_select(hold, dataset=name, preset=p))} for p in presets}
                         for name, _ in holdouts}}


def markdown(out: dict[str, Any]) -> str:
    keys = ("under/labels", "under/estimate", "over/labels", "classical/labels", "classical/estimate", "truth")

    def fmt(v: float, pts: bool = False) -> str:
        return "n/a" if not np.isfinite(v) else (f"{v:+.1f}" if pts else f"{v:+.1f} %")

    lines = [f"### Leave-one-video-out on {out['dataset']}", "",
             "| held out | preset chosen on the others | under-seg, labelled fg | under-seg, no fg | over-seg, labelled fg "
             "| classical, labelled fg | classical, no fg | truth (points) |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for f, h in zip(out["folds"], out["fold_headlines"]):
        lines.append(f"| {f['held_out']} | {f['preset']} | " + " | ".join(fmt(h[k], k == "truth") for k in keys) + " |")
    for agg in ("mean", "worst") if out["summary"] else ():
        lines.append(f"| **{agg}** | | " + " | ".join(fmt(out["summary"][k][agg], k == "truth") for k in keys) + " |")
    lines += ["", "Per method in each fold (F_n@.75 initial → RICE; merges and splits on the returned graph's path, right/all):", "",
              "| held out | method / foreground | initial | RICE | gain | merges | splits |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for f in out["folds"]:
        for k, r in f["table"].items():
            g = fmt(r["gain"], k.startswith("truth/"))
            lines.append(f"| {f['held_out']} | {k} | {r['initial']:.1f} | {r['rice']:.1f} | {g} | "
                         f"{r['merges_right']}/{r['merges']} | {r['splits_right']}/{r['splits']} |")
    lines += ["", f"Every preset on all real frames (not evidence: the frames the choice is made on); "
                  f"chosen on all of them: **{out['chosen_on_all']}**", "",
              "| preset | " + " | ".join(keys) + " |", "| --- | " + " | ".join("---" for _ in keys) + " |"]
    for p, h in out["presets_on_real"].items():
        lines.append(f"| {p} | " + " | ".join(fmt(h[k], k == "truth") for k in keys) + " |")
    for name, per in out["holdouts"].items():
        lines += ["", f"Held-out split {name}:", "", "| preset | " + " | ".join(keys) + " |",
                  "| --- | " + " | ".join("---" for _ in keys) + " |"]
        for p, d in per.items():
            lines.append(f"| {p} | " + " | ".join(fmt(d["headline"][k], k == "truth") for k in keys) + " |")
    return "\n".join(lines)
