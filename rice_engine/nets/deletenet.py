"""DeleteNet: MLP on v_i − v_bg → logit of "this mask is not an object"."""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import NetConfig
from .node_encoder import mlp


class DeleteNet(nn.Module):
    def __init__(self, cfg: NetConfig, in_dim: int):
        super().__init__()
        h1, h2 = cfg.delete_hidden
        self.mlp = mlp([in_dim, h1, h2, 1], last_relu=False)

    def forward(self, v: torch.Tensor, v_bg: torch.Tensor) -> torch.Tensor:
        """v [N, D], v_bg [N, D] or [1, D] → logits [N]."""
        return self.mlp(v - v_bg).squeeze(1)
