"""SGS-Net: scores a segmentation graph in [0, 1] (paper section 3.4 and appendix).

Node features v⁰ and edge features e⁰ come from the Node Encoder streams (own
MLP heads and a fusion MLP). L Residual GraphNet Layers:

    e_ij ← ReLU(e_ij + φ_e([v_i, v_j, e_ij]))
    v_i  ← ReLU(v_i + φ_v2([mean_{(i,j)∈E} φ_v1([e_ij, v_j]), v_i]))

then s_G = σ(φ_o([mean_i v_i, mean_ij e_ij])) (with ``cfg.sgs_max`` + φ_m([max_i v_i, max_ij e_ij]), a
head that starts at zero: a mean over many masks barely moves when one of them is wrong, a maximum
of a feature can). Graphs are batched by
concatenating nodes and edges with ``node_graph`` / ``edge_index`` tensors
(plain ``index_add_`` on CPU, a membership matmul on CUDA; no graph library).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
import torch.nn as nn

from .config import NetConfig, gn
from .node_encoder import mlp


def gn_mlp(sizes: list[int], groups: int, last_plain: bool = True) -> nn.Sequential:
    """Linear → GroupNorm → ReLU per hidden layer; the last layer is plain Linear if last_plain."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or not last_plain:
            layers += [gn(sizes[i + 1], groups), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


def segment_mean(x: torch.Tensor, index: torch.Tensor, n: int, dense: Optional[bool] = None) -> torch.Tensor:
    """Mean of rows of x [M, D] grouped by index [M] into n groups (0 for empty groups).

    ``dense`` (default: on CUDA) multiplies x by an n×M 0/1 membership matrix instead of
    ``index_add_``, which sums with atomics on CUDA and so is not reproducible from run to run
    there (a score that moves in its last bits can flip an acceptance, and cached and uncached
    runs would no longer agree). On CPU ``index_add_`` sums in order: reproducible and cheaper.
    """
    if x.shape[0] == 0:
        return x.new_zeros((n, x.shape[1]))
    if dense if dense is not None else x.is_cuda:
        member = x.new_zeros((n, x.shape[0]))
        member[index, torch.arange(x.shape[0], device=x.device)] = 1.0  # one 1 per column
        return (member @ x) / member.sum(1).clamp(min=1).unsqueeze(1)
    out = x.new_zeros((n, x.shape[1]))
    out.index_add_(0, index, x)
    cnt = x.new_zeros((n,)).index_add_(0, index, x.new_ones((x.shape[0],)))
    return out / cnt.clamp(min=1).unsqueeze(1)


def segment_max(x: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """Per-group maximum of the rows of x [M, D] (non-negative: ReLU outputs) grouped by index [M]
    into n groups, 0 for empty groups. A maximum does not depend on the order of the rows, so it is
    the same from run to run on any device."""
    out = x.new_zeros((n, x.shape[1]))
    if x.shape[0]:
        out = out.scatter_reduce(0, index[:, None].expand(-1, x.shape[1]), x, reduce="amax", include_self=True)
    return out


class ResidualGraphLayer(nn.Module):
    def __init__(self, d: int, groups: int):
        super().__init__()
        self.phi_e = gn_mlp([3 * d, 2 * d, 2 * d, d], groups)
        self.phi_v1 = gn_mlp([2 * d, 2 * d, 2 * d], groups, last_plain=False)
        self.phi_v2 = gn_mlp([3 * d, 2 * d, d], groups)

    def forward(self, v: torch.Tensor, e: torch.Tensor, edge_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if e.shape[0] == 0:
            agg = v.new_zeros((v.shape[0], self.phi_v1[-2].num_channels))
            return torch.relu(v + self.phi_v2(torch.cat([agg, v], 1))), e
        src, dst = edge_index
        e = torch.relu(e + self.phi_e(torch.cat([v[src], v[dst], e], 1)))
        msg = self.phi_v1(torch.cat([e, v[dst]], 1))
        agg = segment_mean(msg, src, v.shape[0])
        v = torch.relu(v + self.phi_v2(torch.cat([agg, v], 1)))
        return v, e


def geo_inputs(evidence, graphs, device) -> dict[str, torch.Tensor]:
    """SGS-Net's ``v_geo`` / ``e_geo`` keyword arguments for ``graphs`` (SegGraphs), on ``device``: the
    boundary evidence in SGS-Net's row order, per graph the background node (zeros and the flag), then
    its masks; per edge (i, j) two rows (both directions). ``evidence``: the frame's
    ``boundary_evidence.BoundaryEvidence``."""
    from ..boundary_evidence import EDGE_DIM, NODE_DIM

    v_rows: list[np.ndarray] = []
    e_rows: list[np.ndarray] = []
    bg = np.zeros(NODE_DIM + 1, np.float32)
    bg[-1] = 1.0
    for g in graphs:
        v_rows.append(bg)
        v_rows.extend(np.append(evidence.node(m), np.float32(0)) for m in g.masks)
        for i, j in g.edges:
            f = evidence.pair(g.masks[i], g.masks[j])
            e_rows += [f, f]
    v = np.stack(v_rows).astype(np.float32)
    e = np.stack(e_rows).astype(np.float32) if e_rows else np.zeros((0, EDGE_DIM), np.float32)
    return {"v_geo": torch.from_numpy(v).to(device), "e_geo": torch.from_numpy(e).to(device)}


class SGSNet(nn.Module):
    def __init__(self, cfg: NetConfig, pooled_dims: list[int]):
        super().__init__()
        from .node_encoder import EmbeddingHead

        d = cfg.sgs_dim
        self.heads = EmbeddingHead(cfg, pooled_dims)
        self.fuse = mlp([self.heads.out_dim, 2 * d, d])
        self.layers = nn.ModuleList([ResidualGraphLayer(d, cfg.sgs_groups) for _ in range(cfg.sgs_layers)])
        self.out = gn_mlp([2 * d, 2 * d, d, 1], cfg.sgs_groups)
        self.use_max = cfg.sgs_max
        if self.use_max:  # per-graph maxima → an addition to the logit, zero at the start
            self.max_out = mlp([2 * d, d, 1], last_relu=False)
            nn.init.zeros_(self.max_out[-1].weight)
            nn.init.zeros_(self.max_out[-1].bias)
        self.geo = cfg.sgs_geo
        if self.geo:  # boundary evidence → an addition to the initial node / edge features
            from ..boundary_evidence import EDGE_DIM, NODE_DIM

            self.geo_v = mlp([NODE_DIM + 1, 64, d], last_relu=False)  # + 1: the background node's flag
            self.geo_e = mlp([EDGE_DIM, 64, d], last_relu=False)
            for head in (self.geo_v, self.geo_e):  # zero at the start: the networks score as without it
                nn.init.zeros_(head[-1].weight)
                nn.init.zeros_(head[-1].bias)

    def embed(self, pooled_feats: list[torch.Tensor]) -> torch.Tensor:
        """Stream features of masks (nodes or union masks) → [B, d] SGS features (cacheable)."""
        return self.fuse(self.heads(pooled_feats))

    def forward(self, v: torch.Tensor, e: torch.Tensor, edge_index: torch.Tensor,
                node_graph: torch.Tensor, num_graphs: int, v_geo: Optional[torch.Tensor] = None,
                e_geo: Optional[torch.Tensor] = None) -> torch.Tensor:
        """v [Nn, d], e [Ne, d] (one row per directed edge), edge_index [2, Ne] into v,
        node_graph [Nn] → logits [num_graphs]. With ``cfg.sgs_geo``: v_geo [Nn, NODE_DIM + 1] and
        e_geo [Ne, EDGE_DIM], the boundary evidence of each node and edge (``geo_inputs``)."""
        if self.geo:
            if v_geo is None or e_geo is None:
                raise ValueError("these SGS-Net weights weigh boundary evidence: pass v_geo and e_geo")
            v = v + self.geo_v(v_geo)
            if e.shape[0]:
                e = e + self.geo_e(e_geo)
        for layer in self.layers:
            v, e = layer(v, e, edge_index)
        vm = segment_mean(v, node_graph, num_graphs)
        if e.shape[0]:
            em = segment_mean(e, node_graph[edge_index[0]], num_graphs)
        else:
            em = v.new_zeros((num_graphs, v.shape[1]))
        logit = self.out(torch.cat([vm, em], 1)).squeeze(1)
        if self.use_max:
            vx = segment_max(v, node_graph, num_graphs)
            ex = segment_max(e, node_graph[edge_index[0]], num_graphs)
            logit = logit + self.max_out(torch.cat([vx, ex], 1)).squeeze(1)
        return logit
