"""Node Encoder: three CNN streams (RGB features, XYZ, mask) and their embeddings.

Each stream (paper appendix): 3 blocks of two 3×3 conv + 2×2 max-pool, then a 7th
conv; GroupNorm + ReLU after every conv. SplitNet consumes the convolutional
outputs (with skips); DeleteNet and SGS-Net consume 2×2-average-pooled,
flattened features through an MLP (one head per consumer, as in the reference
code, so the shared part is the convolutional streams).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import STREAMS, NetConfig, gn


def conv_gn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), gn(cout), nn.ReLU(inplace=True))


class StreamCNN(nn.Module):
    """[B, cin, s, s] → skips at s, s/2, s/4 and the bottleneck at s/8."""

    def __init__(self, cin: int, widths: tuple[int, int, int, int]):
        super().__init__()
        w1, w2, w3, w4 = widths
        self.block1 = nn.Sequential(conv_gn_relu(cin, w1), conv_gn_relu(w1, w1))
        self.block2 = nn.Sequential(conv_gn_relu(w1, w2), conv_gn_relu(w2, w2))
        self.block3 = nn.Sequential(conv_gn_relu(w2, w3), conv_gn_relu(w3, w3))
        self.conv7 = conv_gn_relu(w3, w4)
        self.widths = widths

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x1 = self.block1(x)  # s
        x2 = self.block2(F.max_pool2d(x1, 2))  # s/2
        x3 = self.block3(F.max_pool2d(x2, 2))  # s/4
        x4 = self.conv7(F.max_pool2d(x3, 2))  # s/8
        return [x1, x2, x3, x4]


class StreamEncoder(nn.Module):
    """The three streams. Input: rgb_feat [B,C,s,s], xyz [B,3,s,s], mask [B,1,s,s]."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        self.rgb = StreamCNN(cfg.feat_channels, cfg.rgb_widths)
        self.xyz = StreamCNN(3, cfg.xyz_widths)
        self.mask = StreamCNN(1, cfg.mask_widths)

    def forward(self, rgb_feat: torch.Tensor, xyz: torch.Tensor, mask: torch.Tensor) -> list[list[torch.Tensor]]:
        ins = [rgb_feat, xyz, mask]
        for name in self.cfg.streams_off:  # ablation: the stream sees nothing
            k = STREAMS.index(name)
            ins[k] = torch.zeros_like(ins[k])
        return [self.rgb(ins[0]), self.xyz(ins[1]), self.mask(ins[2])]

    def pooled_dims(self) -> list[int]:
        q = self.cfg.crop // 16  # s/8 then 2×2 average pool
        return [w[3] * q * q for w in (self.cfg.rgb_widths, self.cfg.xyz_widths, self.cfg.mask_widths)]


def pooled(streams: list[list[torch.Tensor]]) -> list[torch.Tensor]:
    """Bottleneck of each stream, 2×2 average-pooled and flattened: list of [B, D_k]."""
    return [F.avg_pool2d(s[3], 2).flatten(1) for s in streams]


def mlp(sizes: list[int], last_relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_relu:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class EmbeddingHead(nn.Module):
    """Per-stream MLPs (D_k → hidden → embed), concatenated: [B, 3·embed]."""

    def __init__(self, cfg: NetConfig, pooled_dims: list[int]):
        super().__init__()
        h1, h2 = cfg.stream_hidden
        self.heads = nn.ModuleList([mlp([d, h1, h2, cfg.embed]) for d in pooled_dims])
        self.out_dim = 3 * cfg.embed

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat([h(f) for h, f in zip(self.heads, feats)], dim=1)
