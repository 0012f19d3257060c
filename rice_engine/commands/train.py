"""``rice train DATA... --out DIR``: train SplitNet + DeleteNet, then SGS-Net (resumable)."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from ..metrics import SCORE_TARGETS  # (rice eval's module imports metrics at start-up already)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the networks on frames in our format (resumable)",
                       description="Stage 1: SplitNet + DeleteNet (shared streams, modality tuning); "
                                   "stage 2: SGS-Net (streams frozen). Re-running the same command resumes.")
    p.add_argument("data", nargs="+", help="folders holding frame folders (rgb.png, depth.png, labels.png, meta.json)")
    p.add_argument("--out", required=True, help="run folder: checkpoints, log.jsonl, loss.png, rice.pt")
    p.add_argument("--steps1", type=int, default=2000, help="stage-1 iterations (default 2000)")
    p.add_argument("--steps2", type=int, default=1500, help="stage-2 iterations (default 1500)")
    p.add_argument("--stages", default="1,2", help="which stages to run, e.g. 2 (default 1,2)")
    p.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (paper: 1e-4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto (CUDA if present), cpu, cuda:0, ...")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--init", default=None, help="start from these weights")
    p.add_argument("--no-depth-noise", action="store_true", help="train without the TOD-style depth noise")
    p.add_argument("--no-modality-tuning", action="store_true", help="keep the backbone's first layers frozen")
    p.add_argument("--split-loss", choices=("balanced", "plain"), default="balanced",
                   help="SplitNet loss: balanced = class-weighted BCE (paper), plain = mean BCE (reference code)")
    p.add_argument("--split-only", action="store_true",
                   help="stage 1 trains only the SplitNet decoder (e.g. to recalibrate shipped weights with --init)")
    p.add_argument("--delete-only", action="store_true",
                   help="stage 1 trains only DeleteNet (its stream heads and MLP; streams, SplitNet kept)")
    p.add_argument("--pair-weight", type=float, default=1.0,
                   help="stage 2: weight of the parent-child ranking term, balanced by op and sign (0 = off)")
    p.add_argument("--gt-root-share", type=float, default=0.35,
                   help="stage 2: share of candidate trees rooted in the ground truth (the rest in simulated initials)")
    p.add_argument("--classical-root-share", type=float, default=0.0,
                   help="stage 2: share of candidate trees rooted in the bundled classical segmenter's output")
    p.add_argument("--streams-off", default=None, metavar="LIST",
                   help="ablation: feed zeros to these Node Encoder streams (comma list of rgb, xyz, mask; '' = none), "
                        "in training and, through the checkpoint, at inference")
    p.add_argument("--sgs-geo", action="store_true",
                   help="SGS-Net also weighs geometric boundary evidence (depth steps, concave creases) of every node "
                        "and edge; with --init, its new heads start at zero (the networks score as before)")
    p.add_argument("--sgs-max", action="store_true",
                   help="SGS-Net's readout also takes the per-graph maximum of its node and edge features beside "
                        "the paper's means; with --init, the new head starts at zero (the networks score as before)")
    p.add_argument("--split-geo", action="store_true",
                   help="SplitNet also sees the crop of the geometric boundary map (depth steps, concave creases), "
                        "so its proposals and the merge scores follow the surfaces; with --init, its new head starts "
                        "at zero (SplitNet predicts as before)")
    p.add_argument("--score-target", choices=SCORE_TARGETS, default="paper",
                   help="stage 2: SGS-Net's regression target: paper = 0.8·F + 0.2·F@.75 (pixel-pooled F), objects = "
                        "0.5·Fn + 0.5·Fn@.75 (object-normalised: a cut, a merge or a false positive counts per object)")
    p.add_argument("--max-graphs", type=int, default=32, help="stage 2: candidate graphs per frame")
    p.add_argument("--ship", default=None, help="copy the final weights here (e.g. rice_engine/weights/rice_v1.pt)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..train.trainer import TrainConfig, Trainer

    cfg = TrainConfig(data=args.data, out=args.out, steps1=args.steps1, steps2=args.steps2, lr=args.lr,
                      seed=args.seed, device=args.device, threads=args.threads, init=args.init,
                      depth_noise=not args.no_depth_noise, modality_tuning=not args.no_modality_tuning,
                      split_loss=args.split_loss, split_only=args.split_only,
                      delete_only=args.delete_only, pair_weight=args.pair_weight,
                      gt_root_share=args.gt_root_share, classical_root_share=args.classical_root_share,
                      streams_off=None if args.streams_off is None else tuple(x for x in args.streams_off.split(',') if x.strip()), max_graphs=args.max_graphs,
                      sgs_geo=args.sgs_geo, sgs_max=args.sgs_max, split_geo=args.split_geo, score_target=args.score_target)
    stages = tuple(int(s) for s in args.stages.split(",") if s.strip())
    final = Trainer(cfg).run(stages)
    print(f"weights: {final}")
    if args.ship:
        Path(args.ship).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(final, args.ship)
        print(f"shipped: {args.ship}")
    return 0
