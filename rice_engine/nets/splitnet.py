"""SplitNet: a multi-stream U-Net decoder over the Node Encoder streams → boundary logits.

The three bottlenecks are concatenated and fused by a 1×1 conv; each decoder
stage upsamples ×2, concatenates the skips of all three streams at that
resolution and applies two 3×3 convs. Output: [B, 1, s, s] logits of
"split-able object boundary" inside the mask.

With ``cfg.split_geo`` a small head also reads the crop of the frame's geometric boundary map
(``rice_engine.boundary_evidence``: depth jumps and concave creases) beside the last decoder stage
and adds to the logits; its last layer starts at zero, so weights trained without it predict
exactly as before until they are trained with it.
"""

from __future__ import annotations

from typing import Optional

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
        self.geo = None
        if cfg.split_geo:
            self.geo = nn.Sequential(conv_gn_relu(d1 + 1, 8), nn.Conv2d(8, 1, 3, padding=1))
            nn.init.zeros_(self.geo[-1].weight)
            nn.init.zeros_(self.geo[-1].bias)

    def forward(self, streams: list[list[torch.Tensor]], boundary: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Stream features → [B, 1, s, s] logits; ``boundary`` [B, 1, s, s]: the boundary map's crops
        (read only with ``cfg.split_geo``; zeros if not given)."""
        x = self.fuse(torch.cat([s[3] for s in streams], dim=1))
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        x = self.up3(torch.cat([x] + [s[2] for s in streams], dim=1))
        x = F.interpolate(self.red3(x), scale_factor=2, mode="bilinear", align_corners=False)
        x = self.up2(torch.cat([x] + [s[1] for s in streams], dim=1))
        x = F.interpolate(self.red2(x), scale_factor=2, mode="bilinear", align_corners=False)
        x = self.up1(torch.cat([x] + [s[0] for s in streams], dim=1))
        if self.geo is None:
            return self.out(x)
        if boundary is None:
            boundary = x.new_zeros((x.shape[0], 1) + x.shape[2:])
        return self.out(x) + self.geo(torch.cat([x, boundary.to(x.dtype)], dim=1))
