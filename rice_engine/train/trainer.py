"""The two training stages of RICE (paper section 3.5, appendix "Implementation Details").

Stage 1 trains SplitNet and DeleteNet jointly on shared Node Encoder streams,
with modality tuning of the backbone's first layers (class-balanced BCE on
boundary maps; BCE on delete labels). Stage 2 freezes the streams, adapter and
backbone and trains SGS-Net's heads and graph layers to regress
0.8·F + 0.2·F@.75 of randomly perturbed candidate graphs (BCE).

Both stages are resumable (``<out>/stage{1,2}.ckpt`` every ``ckpt_every``
steps), log JSON lines to ``<out>/log.jsonl`` and draw ``<out>/loss.png``.
The final weights (fp16, small) go to ``<out>/rice.pt``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..boundary_evidence import BoundaryEvidence
from ..data.frame_format import list_frames, read_frame
from ..encoding import Item, bg_item, crop_tensors, mask_item
from ..graph import Mask, SegGraph
from ..nets.config import NetConfig
from ..nets.model import RiceNets, load_checkpoint, save_checkpoint
from ..nets.node_encoder import pooled
from ..nets.sgsnet import geo_inputs
from ..metrics import SCORE_TARGETS
from ..refiner import resolve_device
from .examples import (SPLIT_PROFILES, candidate_tree, crop_labels, majority_label, masks_of, random_blob,
                       split_target)
from .plot import plot_curves
from .provenance import data_licences, weights_licence


@dataclass
class TrainConfig:
    data: list[str]
    out: str
    steps1: int = 2000
    steps2: int = 1500
    lr: float = 1e-4  # paper: Adam, 1e-4
    seed: int = 0
    device: str = "auto"
    threads: Optional[int] = None
    ckpt_every: int = 100
    log_every: int = 10
    max_split_masks: int = 16
    max_delete_masks: int = 16
    max_graphs: int = 32
    min_size: int = 250
    depth_noise: bool = True
    modality_tuning: bool = True
    rank_weight: float = 1.0  # RankNet term on top of the paper's BCE (the tree only compares scores)
    so_net_children: bool = True  # stage 2 also scores children the SO-Nets propose (see proposer)
    pair_weight: float = 1.0  # parent-child ranking term, balanced by op and sign (parent_child_loss)
    gt_root_share: float = 0.35  # stage-2 roots that are the ground truth (the rest: simulated initials)
    streams_off: Optional[tuple[str, ...]] = None  # None: as the initial weights; else these streams get zeros
    classical_root_share: float = 0.0  # stage-2 roots from the bundled classical segmenter (rice_engine.initial)
    init: Optional[str] = None  # start from these weights (e.g. to retrain only stage 2)
    sgs_geo: bool = False  # with init: give SGS-Net the boundary-evidence heads (zero at the start) to train
    sgs_max: bool = False  # … and its readout the per-graph maxima (NetConfig.sgs_max; zero at the start)
    split_geo: bool = False  # … and SplitNet its boundary-map head (trained in stage 1)
    # SplitNet pixel loss: "balanced" (paper: BCE weighted by inverse class frequency) or "plain"
    # (mean BCE, as the reference code); see docs/method.md for the measured comparison.
    split_loss: str = "balanced"
    # SGS-Net's regression target: "paper" (0.8·F + 0.2·F@.75) or "objects" (0.5·Fn + 0.5·Fn@.75;
    # metrics.graph_score_target)
    score_target: str = "paper"
    split_only: bool = False  # stage 1 updates only the SplitNet decoder (streams, DeleteNet, SGS-Net kept)
    delete_only: bool = False  # stage 1 updates only DeleteNet (its stream heads + MLP; streams, SplitNet, SGS-Net kept)
    net: dict[str, Any] = field(default_factory=dict)


class FrameSource:
    """Random training frames (our frame format) with depth noise applied at load time."""

    def __init__(self, roots: list[str], rng: np.random.Generator, depth_noise: bool = True):
        self.roots = roots
        self.rng = rng
        self.depth_noise = depth_noise
        self.refresh()

    def refresh(self) -> None:
        frames: list[Path] = []
        for r in self.roots:
            frames += list_frames(r)
        if not frames:
            raise FileNotFoundError(f"no frames (folders with meta.json) under {self.roots}")
        self.frames = frames

    def sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb uint8 H×W×3, xyz float32 H×W×3, gt uint16 H×W)."""
        from ..geometry import depth_to_xyz

        for _ in range(20):
            folder = self.frames[int(self.rng.integers(len(self.frames)))]
            frame, labels, _ = read_frame(folder)
            if labels is None or labels.max() == 0:
                continue
            if self.depth_noise:
                from ..data.noise import noisy_point_cloud

                xyz = noisy_point_cloud(frame.depth, frame.intrinsics, self.rng)
            else:
                xyz = depth_to_xyz(frame.depth, frame.intrinsics)
            rgb = frame.rgb
            if self.depth_noise:
                from ..data.noise import jitter_rgb

                xyz = depth_holes(xyz, self.rng)
                if self.rng.random() < 0.5:
                    rgb = jitter_rgb(rgb, self.rng)
            return rgb, xyz, labels
        raise RuntimeError("no labelled frames found after 20 tries")


def depth_holes(xyz: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Real depth sensors lose pixels at depth edges and in blobs; simulated depth does not.

    With probability 0.7 drop a 1–3 px band along depth discontinuities (> 2 cm), then punch
    0–4 random elliptical holes. Dropped points become 0 (invalid), as real missing depth.
    """
    import cv2

    out = xyz.copy()
    z = out[..., 2]
    h, w = z.shape
    drop = np.zeros((h, w), np.uint8)
    if rng.random() < 0.7:
        gy, gx = np.abs(np.diff(z, axis=0, append=z[-1:])), np.abs(np.diff(z, axis=1, append=z[:, -1:]))
        edge = ((gy > 0.02) | (gx > 0.02)).astype(np.uint8)
        r = int(rng.integers(1, 4))
        edge = cv2.dilate(edge, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        keep = rng.random((h, w)) < rng.uniform(0.3, 1.0)
        drop |= (edge.astype(bool) & keep).astype(np.uint8)
    for _ in range(int(rng.integers(0, 5))):
        c = (int(rng.integers(w)), int(rng.integers(h)))
        ax = (int(rng.integers(3, 25)), int(rng.integers(3, 25)))
        cv2.ellipse(drop, c, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    out[drop.astype(bool)] = 0.0
    return out


# ------------------------------------------------------------------------------- stage 1 examples
def split_masks(gt: np.ndarray, init: np.ndarray, rng: np.random.Generator, cfg: TrainConfig) -> list[Mask]:
    """Under-segmented and clean masks: merged touching GT pairs, simulated initial masks."""
    from ..ops.merge import touching_pairs

    gt_masks = masks_of(gt, 50)
    out: list[Mask] = []
    pairs = touching_pairs(gt, 2)
    ids = {int(i): m for i, m in zip(np.unique(gt[gt > 0]), masks_of(gt, 1))}
    for k in rng.permutation(len(pairs))[:6]:
        a, b = pairs[k]
        if a in ids and b in ids:
            out.append(ids[a].union(ids[b]))
    pos, neg = [], []
    for m in masks_of(init, 100):
        lab, frac = majority_label(m, gt)
        (pos if frac < 0.95 else neg).append(m)
    out += pos
    rng.shuffle(neg)
    rng.shuffle(gt_masks)
    out += neg[:4] + gt_masks[:4]
    order = rng.permutation(len(out))[: cfg.max_split_masks]
    return [out[i] for i in order]


def delete_masks(gt: np.ndarray, init: np.ndarray, rng: np.random.Generator,
                 cfg: TrainConfig) -> tuple[list[Mask], list[float], SegGraph]:
    """Objects (label 0) and false positives (label 1: mostly background), and the graph they form."""

    objs = masks_of(gt, 50)
    rng.shuffle(objs)
    objs = objs[: cfg.max_delete_masks // 2]
    fps: list[Mask] = []
    free = gt == 0
    for _ in range(int(rng.integers(2, 6))):
        b = random_blob(gt.shape, rng, free)
        if b is not None:
            fps.append(b)
            free = free & ~b.full(gt.shape)
    keeps: list[Mask] = []
    for m in masks_of(init, 100):
        lab, frac = majority_label(m, gt)
        if lab == 0 and frac > 0.5 and len(fps) < cfg.max_delete_masks // 2:
            fps.append(m)
        elif lab != 0 and frac > 0.5 and len(keeps) < cfg.max_delete_masks // 4:
            keeps.append(m)  # imperfect but real objects: keep (not only perfect GT masks)
    objs = objs[: cfg.max_delete_masks // 2 - len(keeps)] + keeps
    # masks may overlap (simulated vs GT): paint later ones over earlier ones, keep what survives
    masks = objs + fps
    labels = [0.0] * len(objs) + [1.0] * len(fps)
    # the graph whose background node DeleteNet compares against: objects + blobs, disjoint
    canvas = np.zeros(gt.shape, np.uint16)
    for i, m in enumerate(masks, start=1):
        m.paint(canvas, i)
    return masks, labels, SegGraph.from_labels(canvas, 1)  # its background: what no scored mask covers


def balanced_bce(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """BCE with per-pixel weights inversely proportional to the count of the pixel's class."""
    v = valid > 0.5
    pos = (target > 0.5) & v
    neg = (target <= 0.5) & v
    npos, nneg = pos.sum().clamp(min=1), neg.sum().clamp(min=1)
    w = torch.zeros_like(target)
    w[pos] = 0.5 / npos
    w[neg] = 0.5 / nneg
    return F.binary_cross_entropy_with_logits(logits, target, weight=w, reduction="sum")


def plain_bce(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean BCE over the valid pixels (no class weights: calibrated probabilities)."""
    v = (valid > 0.5).float()
    raw = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return (raw * v).sum() / v.sum().clamp(min=1)


def split_loss(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "balanced":
        return balanced_bce(logits, target, valid)
    if kind == "plain":
        return plain_bce(logits, target, valid)
    raise ValueError(f"split_loss must be 'balanced' or 'plain', got {kind!r}")


# ------------------------------------------------------------------------------- trainer
class Trainer:
    def __init__(self, cfg: TrainConfig):
        shares = (cfg.gt_root_share, cfg.classical_root_share)
        if min(shares) < 0 or sum(shares) > 1:
            raise ValueError(f"gt_root_share {shares[0]} and classical_root_share {shares[1]} must be ≥ 0 "
                             "and sum to at most 1 (the rest of the trees are rooted in simulated initials)")
        if cfg.split_only and cfg.delete_only:
            raise ValueError("split_only and delete_only exclude each other (neither: stage 1 trains both)")
        if cfg.score_target not in SCORE_TARGETS:
            raise ValueError(f"score_target {cfg.score_target!r}: one of {', '.join(SCORE_TARGETS)}")
        self.cfg = cfg
        self.out = Path(cfg.out).expanduser()
        self.out.mkdir(parents=True, exist_ok=True)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.device = resolve_device(cfg.device)
        torch.manual_seed(cfg.seed)
        if cfg.init:
            add = {k: True for k in ("sgs_geo", "sgs_max", "split_geo") if getattr(cfg, k)}
            self.nets, init_meta = load_checkpoint(cfg.init, add=add or None)
            self.init_meta = init_meta or {}  # a start that states nothing: its licence is unknown, not free
        else:
            net = dict(cfg.net)
            for k in ("sgs_geo", "sgs_max", "split_geo"):
                if getattr(cfg, k):
                    net[k] = True
            self.nets = RiceNets(NetConfig.from_dict(net))
            self.init_meta: Optional[dict] = None  # from scratch: only the data decides the licence
        if cfg.streams_off is not None:  # an ablation (or undoing one): set on the loaded networks too
            ncfg = dataclasses.replace(self.nets.cfg, streams_off=tuple(cfg.streams_off))
            self.nets.cfg = self.nets.streams.cfg = ncfg
        self.nets.to(self.device)
        self.ncfg = self.nets.cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.source = FrameSource(cfg.data, self.rng, cfg.depth_noise)
        self.log_path = self.out / "log.jsonl"

    # -- bookkeeping -------------------------------------------------------------------
    def _log(self, row: dict[str, Any]) -> None:
        with self.log_path.open("a") as f:
            f.write(json.dumps(row) + "\n")

    def _save_state(self, stage: int, step: int, opt: torch.optim.Optimizer) -> None:
        path = self.out / f"stage{stage}.ckpt"
        tmp = path.with_suffix(".tmp")
        torch.save({"step": step, "nets": self.nets.state_dict(), "opt": opt.state_dict(),
                    "rng": self.rng.bit_generator.state, "config": self.ncfg.to_dict()}, tmp)
        tmp.replace(path)

    def _load_state(self, stage: int, opt: torch.optim.Optimizer) -> int:
        path = self.out / f"stage{stage}.ckpt"
        if not path.is_file():
            return 0
        st = torch.load(path, map_location=self.device, weights_only=False)
        self.nets.load_state_dict(st["nets"], strict=True)
        opt.load_state_dict(st["opt"])
        self.rng.bit_generator.state = st["rng"]
        return int(st["step"])

    def _tensors(self, rgb: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float()[None].to(self.device)

    def _padding(self) -> float:
        return float(self.rng.uniform(0.15, 0.35))  # jitter around the inference padding 0.25

    # -- stage 1 -----------------------------------------------------------------------
    def stage1_params(self) -> list[torch.nn.Parameter]:
        n = self.nets
        if self.cfg.split_only:
            return list(n.split.parameters())
        if self.cfg.delete_only:
            return list(n.delete_head.parameters()) + list(n.delete.parameters())
        mods = [n.adapter, n.streams, n.split, n.delete_head, n.delete]
        ps = [p for m in mods for p in m.parameters()]
        if self.cfg.modality_tuning:
            ps += list(n.backbone.tuned.parameters())
        return ps

    def stage1_step(self) -> dict[str, float]:
        cfg, n, s = self.cfg, self.nets, self.ncfg.crop
        rgb, xyz, gt = self.source.sample()
        hw = gt.shape
        n.train()
        n.backbone.modality_tuning = cfg.modality_tuning
        feats = n.frame_features(self._tensors(rgb))
        from ..data.perturb import simulate_initial

        # one simulated initial segmentation per step feeds both heads (it is the costly part)
        init = simulate_initial(gt, SPLIT_PROFILES[int(self.rng.integers(len(SPLIT_PROFILES)))], rng=self.rng,
                                depth=xyz[..., 2], rgb=rgb)
        sm = [] if cfg.delete_only else split_masks(gt, init, self.rng, cfg)
        dm, dl, dg = delete_masks(gt, init, self.rng, cfg)
        items: list[Item] = [mask_item(m, None, s, self._padding(), True) for m in sm]
        items += [mask_item(m, None, s, self._padding(), False) for m in dm]
        items.append(bg_item(dg, None, s))
        offsets = n.backbone.level_offsets(hw)
        feat, xyz_t, msk = crop_tensors(feats, xyz, items, hw, s, offsets)
        streams = n.streams(feat, xyz_t, msk)
        losses = {}
        ns = len(sm)
        total = torch.zeros((), device=self.device)
        if ns:
            bnd = None
            if self.ncfg.split_geo:  # the frame's boundary map under the SplitNet crops
                ev = BoundaryEvidence(xyz, xyz[..., 2] > 0)
                bnd = torch.from_numpy(ev.crops([it.box for it in items[:ns]], s))[:, None].to(self.device)
            logits = n.split([[t[:ns] for t in st] for st in streams], bnd)[:, 0]
            tgt = torch.from_numpy(np.stack([split_target(it.mask, crop_labels(gt, it.box, s)) for it in items[:ns]]))
            valid = msk[:ns, 0]
            valid = F.max_pool2d(valid[:, None], 3, 1, 1)[:, 0]  # the mask and a 1-px rim
            l_split = split_loss(logits, tgt.to(self.device), valid, cfg.split_loss)
            total = total + l_split
            losses["split"] = float(l_split.detach())
            with torch.no_grad():
                p = torch.sigmoid(logits) * msk[:ns, 0]
                t = tgt.to(self.device) > 0.5
                losses["split_recall"] = float(((p > 0.5) & t).sum() / t.sum().clamp(min=1))
                losses["split_precision"] = float(((p > 0.5) & t).sum() / (p > 0.5).sum().clamp(min=1))
        emb = n.delete_head(pooled([[t[ns:] for t in st] for st in streams]))
        if len(dm):
            dlog = n.delete(emb[:-1], emb[-1:])
            dt = torch.tensor(dl, device=self.device)
            l_del = F.binary_cross_entropy_with_logits(dlog, dt)
            total = total + l_del
            losses["delete"] = float(l_del.detach())
            losses["delete_acc"] = float(((dlog > 0) == (dt > 0.5)).float().mean())
        losses["loss"] = float(total.detach())
        if not total.requires_grad:  # nothing trainable in this step (e.g. split_only, no split masks)
            return losses
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        self.opt.step()
        return losses

    # -- stage 2 -----------------------------------------------------------------------
    def stage2_params(self) -> list[torch.nn.Parameter]:
        return list(self.nets.sgs.parameters())

    def proposer(self, enc, xyz: np.ndarray, gt: np.ndarray, k: int = 2):
        """``propose(graph, op)``: up to ``k`` single-perturbation children of a graph that the
        frozen SO-Nets propose with score ≥ 0.3 (lower than at inference, so borderline
        proposals are seen too), plus one child drawn as at inference (3 perturbations ≥ 0.5).

        SGS-Net decides between a graph and *these* at inference: SplitNet's cuts along a
        printed edge, DeleteNet's deletions, the Add op's candidates from a foreground that
        reaches a few pixels past the objects (as every learned foreground does) or from the
        table-plane estimate."""
        import cv2

        from ..ops.graph_ops import OpContext
        from ..refiner import Refiner
        from ..types import RefineParams

        if self.rng.random() < 0.5:
            r = int(self.rng.integers(1, 10))
            fg = cv2.dilate((gt > 0).astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)
        else:
            valid = np.isfinite(xyz).all(axis=2) & (xyz[..., 2] > 0)
            fg = Refiner._estimate_foreground(xyz, valid)
        seed = int(self.rng.integers(2**31))
        low = OpContext(enc, RefineParams(threshold=0.3, perturbations=1, min_size=self.cfg.min_size, seed=seed), fg)
        infer = OpContext(enc, RefineParams(threshold=0.5, perturbations=3, min_size=self.cfg.min_size, seed=seed), fg)

        def propose(g: SegGraph, op: str) -> list[SegGraph]:
            if op == "merge" and not g.touching:
                return []
            props = low.proposals(op, g, None)
            out: list[SegGraph] = []
            for i in self.rng.permutation(np.flatnonzero(props.scores >= 0.3))[:k]:
                child = low.make_child(g, props.only(i), self.rng)
                if child is not None:
                    out.append(child)
            child = infer.make_child(g, props, self.rng) if props.available(0.5) else None
            if child is not None:
                out.append(child)
            return out

        return propose

    def stage2_step(self) -> dict[str, float]:
        from ..data.perturb import random_profile, simulate_initial
        from ..encoding import FrameEncoder

        cfg, n = self.cfg, self.nets
        rgb, xyz, gt = self.source.sample()
        # roots: the ground truth (every child is worse), the simulated initial methods, and
        # random mixtures of every kind of error (so every op is sometimes better, sometimes worse)
        u = self.rng.random()
        sim = cfg.gt_root_share + cfg.classical_root_share  # below: the ground truth or the classical segmenter
        if u < cfg.gt_root_share:
            init = gt
        elif u < sim:
            from ..initial import segment
            from ..types import Frame

            init = segment(Frame(rgb=rgb, xyz=xyz))
        elif u < (1 + sim) / 2:
            init = simulate_initial(gt, SPLIT_PROFILES[int(self.rng.integers(len(SPLIT_PROFILES)))], rng=self.rng,
                                    depth=xyz[..., 2], rgb=rgb)
        else:
            init = simulate_initial(gt, random_profile(self.rng), rng=self.rng, depth=xyz[..., 2], rgb=rgb)
        root = SegGraph.from_labels(init, cfg.min_size, self.ncfg.edge_distance)
        if not root.masks:
            root = SegGraph.from_labels(gt, cfg.min_size, self.ncfg.edge_distance)
        # the frozen networks encode every crop once, for the SO-Nets' proposals and SGS-Net alike
        n.eval()
        n.backbone.modality_tuning = False  # inference runs the pretrained backbone
        enc = FrameEncoder(n, rgb, xyz, device=self.device, chunk=8, keep_pooled=True)
        propose = self.proposer(enc, xyz, gt) if cfg.so_net_children else None
        tree = candidate_tree(root, gt, self.rng, propose=propose, max_graphs=cfg.max_graphs, min_size=cfg.min_size,
                              target=cfg.score_target)
        graphs, targets = tree.graphs, tree.targets
        store = enc.ensure([r for g in graphs for r in enc.graph_items(g)])
        keys: dict[object, int] = {}
        vi, ei_rows, src, dst, ng = [], [], [], [], []

        def index(key: object) -> int:
            return keys.setdefault(key, len(keys))

        for gi, g in enumerate(graphs):
            base = len(vi)
            vi.append(index(enc.bg_key(g)))
            vi.extend(index(m.key) for m in g.masks)
            ng.extend([gi] * (len(g.masks) + 1))
            for i, j in g.edges:
                k = index(enc.pair_key(g.masks[i], g.masks[j]))
                ei_rows += [k, k]
                src += [base + 1 + i, base + 1 + j]
                dst += [base + 1 + j, base + 1 + i]
        dev = self.device
        pf = [torch.stack([store[key].pooled[p] for key in keys]).to(dev) for p in range(3)]
        n.sgs.train()
        emb = n.sgs.embed(pf)
        v = emb[torch.tensor(vi, device=dev)]
        e = emb[torch.tensor(ei_rows, device=dev, dtype=torch.int64)] if ei_rows else emb.new_zeros((0, emb.shape[1]))
        ei = torch.tensor([src, dst], dtype=torch.int64, device=dev).reshape(2, -1)
        geo = geo_inputs(enc.evidence, graphs, dev) if self.ncfg.sgs_geo else {}
        logits = n.sgs(v, e, ei, torch.tensor(ng, device=dev), len(graphs), **geo)
        tgt = torch.from_numpy(targets).to(dev)
        loss = F.binary_cross_entropy_with_logits(logits, tgt)
        if cfg.rank_weight > 0 and len(graphs) > 1:
            loss = loss + cfg.rank_weight * pairwise_rank_loss(logits, tgt)
        pairs = tree.pairs()
        if cfg.pair_weight > 0 and pairs:
            loss = loss + cfg.pair_weight * parent_child_loss(logits, tgt, pairs)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            pred = torch.sigmoid(logits).cpu().numpy()
        out = {"loss": float(loss.detach()), "mae": float(np.abs(pred - targets).mean()), "graphs": len(graphs)}
        if len(graphs) > 2 and np.std(targets) > 1e-6 and np.std(pred) > 1e-9:
            out["spearman"] = float(_spearman(pred, targets))
        decided = [(c, p) for c, p, _ in pairs if abs(targets[c] - targets[p]) > 0.005]
        if decided:  # the search's decisions: does SGS-Net order child and parent as the targets do?
            out["pair_acc"] = float(np.mean([(pred[c] > pred[p]) == (targets[c] > targets[p]) for c, p in decided]))
        return out

    # -- loops -------------------------------------------------------------------------
    def run_stage(self, stage: int, steps: int) -> None:
        params = self.stage1_params() if stage == 1 else self.stage2_params()
        if stage == 2 or self.cfg.split_only or self.cfg.delete_only:
            for p in self.nets.parameters():
                p.requires_grad_(False)
            for p in params:
                p.requires_grad_(True)
        self.opt = torch.optim.Adam(params, lr=self.cfg.lr)
        start = self._load_state(stage, self.opt)
        step_fn = self.stage1_step if stage == 1 else self.stage2_step
        bar = tqdm(total=steps, initial=start, desc=f"stage {stage}", unit="step", dynamic_ncols=True)
        acc: dict[str, list[float]] = {}
        failures: list[int] = []
        t0 = time.time()
        for step in range(start, steps):
            if step and step % 200 == 0:
                self.source.refresh()  # pick up frames a running generator added
            try:
                row = step_fn()
            except (ValueError, RuntimeError) as e:  # a degenerate frame: log and go on
                self._log({"stage": stage, "step": step, "error": str(e)[:200]})
                failures.append(step)
                if len([f for f in failures if f > step - 50]) > 10:
                    raise RuntimeError(f"more than 10 of the last 50 steps failed; last error: {e}") from e
                bar.update(1)
                continue
            for k, v in row.items():
                acc.setdefault(k, []).append(v)
            if (step + 1) % self.cfg.log_every == 0:
                mean = {k: float(np.mean(v)) for k, v in acc.items()}
                acc = {}
                self._log({"stage": stage, "step": step + 1, "time": time.time() - t0, **mean})
                bar.set_postfix({k: f"{v:.3f}" for k, v in mean.items() if k in ("loss", "mae", "spearman", "delete_acc")})
            if (step + 1) % self.cfg.ckpt_every == 0 or step + 1 == steps:
                self._save_state(stage, step + 1, self.opt)
                plot_curves(self.log_path, self.out / "loss.png")
            bar.update(1)
        bar.close()
        for p in self.nets.parameters():
            p.requires_grad_(True)
        for p in self.nets.backbone.frozen_parameters():
            p.requires_grad_(False)

    def run(self, stages: tuple[int, ...] = (1, 2)) -> Path:
        meta_path = self.out / "train_config.json"
        meta_path.write_text(json.dumps(asdict(self.cfg), indent=2))
        t0 = time.time()
        if 1 in stages:
            self.run_stage(1, self.cfg.steps1)
        if 2 in stages:
            if 1 not in stages and (self.out / "stage1.ckpt").is_file():
                st = torch.load(self.out / "stage1.ckpt", map_location=self.device, weights_only=False)
                self.nets.load_state_dict(st["nets"], strict=True)
            self.run_stage(2, self.cfg.steps2)
        final = self.out / "rice.pt"
        data = data_licences(self.cfg.data)  # what the frames were made of → what the weights may be used for
        meta = {"name": "rice", "steps1": self.cfg.steps1, "steps2": self.cfg.steps2, "data": self.cfg.data,
                "score_target": self.cfg.score_target,
                "frames": len(self.source.frames), "wall_s_this_run": time.time() - t0,
                "device": str(self.device), "params": self.nets.param_counts(), "data_licences": data,
                "licence": weights_licence(data, self.init_meta, Path(self.cfg.init).name if self.cfg.init else "")}
        save_checkpoint(self.nets, final, meta)
        plot_curves(self.log_path, self.out / "loss.png")
        return final


def pairwise_rank_loss(logits: torch.Tensor, target: torch.Tensor, min_gap: float = 0.005) -> torch.Tensor:
    """RankNet loss over all pairs of graphs whose targets differ by more than ``min_gap``:
    mean softplus(−(z_i − z_j)·sign(t_i − t_j)), weighted by |t_i − t_j|.

    The sample tree keeps a child only if SGS-Net scores it above its parent, so the order of
    scores is what matters (paper section 4.5); BCE to the target alone learned the level of the
    scores far better than their order in our runs.
    """
    dz = logits[:, None] - logits[None, :]
    dt = target[:, None] - target[None, :]
    mask = dt.abs() > min_gap
    if not mask.any():
        return logits.sum() * 0.0
    w = dt.abs()[mask]
    return (F.softplus(-dz[mask] * torch.sign(dt[mask])) * w).sum() / w.sum()


def parent_child_loss(logits: torch.Tensor, target: torch.Tensor, pairs: list[tuple[int, int, str]],
                      min_gap: float = 0.005) -> torch.Tensor:
    """RankNet loss on (child, parent) pairs — exactly the comparisons the search makes —
    balanced by operation and by the sign of the change: each (op, better/worse) group weighs
    the same, so that neither the op type nor "changes usually help" can stand in for judging
    the graph."""
    groups: dict[tuple[str, bool], list[torch.Tensor]] = {}
    for c, p, op in pairs:
        dt = float(target[c] - target[p])
        if abs(dt) <= min_gap:
            continue
        sign = 1.0 if dt > 0 else -1.0
        groups.setdefault((op, dt > 0), []).append(F.softplus(-(logits[c] - logits[p]) * sign))
    if not groups:
        return logits.sum() * 0.0
    return torch.stack([torch.stack(v).mean() for v in groups.values()]).mean()


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr

    r = spearmanr(a, b).statistic
    return 0.0 if r is None or not math.isfinite(r) else float(r)
