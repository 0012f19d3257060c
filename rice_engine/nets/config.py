"""Network configuration: widths and sizes are settings (CPU inference wants them small)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


STREAMS = ("rgb", "xyz", "mask")


@dataclass(frozen=True)
class NetConfig:
    # Sizes are chosen for CPU inference (``rice bench`` counts FLOPs): one crop through the three
    # streams + SplitNet costs 118 MFLOPs here vs 502 M with crop 64 and twice these widths.
    crop: int = 48  # h = w of node crops (paper: 64); a multiple of 16
    feat_channels: int = 32  # backbone adapter width: channels of the RGB-feature stream input
    # per stream: widths of block1, block2, block3 (two 3×3 convs each, then 2×2 max-pool) and the 7th conv
    # (paper/reference: 32, 64, 128, 256 for RGB and XYZ; 8, 16, 32, 64 for the mask)
    rgb_widths: tuple[int, int, int, int] = (16, 24, 48, 64)
    xyz_widths: tuple[int, int, int, int] = (8, 16, 32, 32)
    mask_widths: tuple[int, int, int, int] = (8, 8, 16, 16)
    stream_hidden: tuple[int, int] = (256, 128)  # stream MLP hidden sizes (paper: 1024, 512)
    embed: int = 128  # per-stream embedding (paper: 128)
    decoder_widths: tuple[int, int, int] = (32, 16, 8)  # SplitNet decoder stages at s/4, s/2, s (reference: 128, 64, 32)
    delete_hidden: tuple[int, int] = (256, 256)  # paper: 512, 512
    sgs_dim: int = 128
    sgs_layers: int = 4
    sgs_groups: int = 8
    padding: float = 0.25  # crop padding, fraction of the square side on each side
    edge_distance: int = 10  # px, graph edges (set distance)
    modality_tune_blocks: int = 1  # stem + this many MBConv blocks are tuned during training
    # streams fed zeros (an ablation: "rgb", "xyz", "mask"); kept in the checkpoint so that inference
    # runs the networks the way they were trained
    streams_off: tuple[str, ...] = ()
    # SGS-Net also weighs geometric boundary evidence (rice_engine.boundary_evidence) of every node and edge
    sgs_geo: bool = False
    # SGS-Net's readout also takes the per-graph maximum of the node and edge features (beside the
    # paper's means), through a head that starts at zero: one bad mask among many can move the score
    sgs_max: bool = False
    # SplitNet also sees the crop of the boundary map (a depth jump or a concave crease under each pixel)
    split_geo: bool = False

    def __post_init__(self) -> None:
        bad = [s for s in self.streams_off if s not in STREAMS]
        if bad:
            raise ValueError(f"streams_off: unknown stream(s) {bad}; known: {', '.join(STREAMS)}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NetConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known}
        return cls(**kw)


def gn(channels: int, max_groups: int = 8):
    """GroupNorm with the largest group count ≤ max_groups that divides ``channels``."""
    import torch.nn as nn

    g = min(max_groups, channels)
    while channels % g:
        g -= 1
    return nn.GroupNorm(g, channels)
