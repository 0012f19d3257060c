"""SplitNet: a multi-stream U-Net decoder over the Node Encoder streams → boundary logits.

The three bottlenecks are concatenated and fused by a 1×1 conv; each decoder
stage upsamples ×2, concatenates the skips of all three streams at that
resolution and applies two 3×3 convs. Output: [B, 1, s, s] logits of
"split-able object boundary" inside the mask.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import NetConfig, gn
from .node_encoder import conv_gn_relu


class SplitNet(nn.Module):
    def __init__(self, cfg: NetConfig):
        super().__init__()
        ws = [cfg.rgb_widths, cfg.xyz_widths, cfg.mask_widths]
        d3, d2, d1 = cfg.decoder_widths
        bott = sum(w[3] for w in ws)
        self.fuse = nn.Sequential(nn.Conv2d(bott, d3, 1, bias=False), gn(d3), nn.ReLU(inplace=True))
        skip3 = sum(w[2] for w in ws)  # s/4
        skip2 = sum(w[1] for w in ws)  # s/2
        skip1 = sum(w[0] for w in ws)  # s
        self.up3 = nn.Sequential(conv_gn_relu(d3 + skip3, d3), conv_gn_relu(d3, d3))
        self.red3 = conv_gn_relu(d3, d2)
        self.up2 = nn.Sequential(conv_gn_relu(d2 + skip2, d2), conv_gn_relu(d2, d2))
        self.red2 = conv_gn_relu(d2, d1)
        self.up1 = nn.Sequential(conv_gn_relu(d1 + skip1, d1), conv_gn_relu(d1, d1))
        self.out = nn.Conv2d(d1, 1, 3, padding=1)

    def forward(self, streams: list[list[torch.Tensor]]) -> torch.Tensor:
        x = self.fuse(torch.cat([s[3] for s in streams], dim=1))
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        x = self.up3(torch.cat([x] + [s[2] for s in streams], dim=1))
        x = F.interpolate(self.red3(x), scale_factor=2, mode="bilinear", align_corners=False)
        x = self.up2(torch.cat([x] + [s[1] for s in streams], dim=1))
        x = F.interpolate(self.red2(x), scale_factor=2, mode="bilinear", align_corners=False)
        x = self.up1(torch.cat([x] + [s[0] for s in streams], dim=1))
        return self.out(x)
