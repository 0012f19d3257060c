"""Sample-tree search (paper Algorithm 1, CEM-style), with budgets and a deadline.

K expansion iterations over a snapshot of the current leaves; each leaf gets up
to B candidate children, one random operation each (drawn uniformly among the
enabled operations that have a perturbation scoring ≥ threshold); a child is
kept only if SGS-Net scores it more than ``params.margin`` (``add_margin`` / ``merge_margin`` /
``delete_margin`` for those ops; calibrated per checkpoint; 0 = the paper's rule) above its parent. The search stops as
soon as the total number of graph nodes or edges in the tree would exceed the
budget (that child is not kept), or when the deadline passes or would pass
during the next leaf expansion (checked before every leaf expansion, against
the longest expansion so far, so the answer is not late by one expansion: the
result is then flagged partial).

All children of one leaf are encoded and scored in one batched call.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import torch

from .encoding import DeadlineReached
from .graph import SegGraph
from .nets.sgsnet import geo_inputs
from .ops.graph_ops import OpContext, Proposals
from .types import RefineParams, TreeStats


@dataclass
class TreeNode:
    graph: SegGraph
    score: float
    parent: Optional[int]
    op: str
    depth: int
    children: list[int] = field(default_factory=list)


@dataclass
class SampleTree:
    nodes: list[TreeNode]
    stats: TreeStats
    partial: bool = False
    # children SGS-Net scored and turned down (not part of the tree; their parent is set, they
    # are nobody's child): the alternatives the search weighed, used by the uncertainty estimates
    rejected: list[TreeNode] = field(default_factory=list)
    root_s: float = 0.0  # seconds the root's encoding and scoring took (0: not scored)
    expansion_s: float = 0.0  # the median leaf expansion of this search, seconds (0: none measured)

    def leaves(self) -> list[int]:
        return [i for i, n in enumerate(self.nodes) if not n.children]

    def best(self, use_sgs: bool = True) -> int:
        """Index of the highest-scoring graph; without SGS-Net (the ablation) the last graph drawn."""
        if not use_sgs:
            return len(self.nodes) - 1
        return int(max(range(len(self.nodes)), key=lambda i: (self.nodes[i].score, -i)))


# an expansion's cost varies by ±50 % between two of a search (measured with another CPU-heavy process
# beside the engine): under a deadline one starts only when 1.5 × its estimate still fits
DEADLINE_SAFETY = 1.5


def score_graphs(ctx: OpContext, graphs: list[SegGraph], scopes: list[Optional[dict]],
                 expandable: bool = True) -> list[float]:
    """SGS-Net scores in [0, 1] for graphs (each encoded in its own scope in uncached mode). With
    ``params.seam_weight`` w > 0 each score is σ(logit(s) − w · u), u the graph's unsupported seams per
    mask (``BoundaryEvidence.unsupported_seams``): surface evidence weighed beside SGS-Net; with
    ``params.outline_weight`` w' > 0 it also loses w' · the unsupported outlines per mask
    (``BoundaryEvidence.unsupported_outlines``: the outline more than ``BAND_PX`` off ``ctx.foreground``).
    ``expandable=False``: the search will never expand these graphs (they come from its last
    iteration), so nothing is prepared for their operations."""
    enc = ctx.enc
    v_rows: list[torch.Tensor] = []
    e_rows: list[torch.Tensor] = []
    src: list[int] = []
    dst: list[int] = []
    node_graph: list[int] = []
    # Cached mode: nodes (and touching pairs' unions) get their SplitNet maps now, in the same
    # batch, so that expanding the graph later encodes nothing again. Uncached mode re-encodes
    # for every op anyway, so computing maps here would only add work to the baseline.
    cached = enc.cache_enabled
    prepare = cached and expandable
    need = dict(need_split=prepare and "split" in ctx.params.ops, merge_split=prepare and "merge" in ctx.params.ops)
    per_graph = [enc.graph_items(g, **need) for g in graphs]
    # Cached mode: one batched encoding for all the graphs, one shared store; the Add op's crops
    # for these graphs fill the last chunk's padding. Uncached: each graph in its own scope.
    spare = (lambda: (ctx.add_items(g) for g in graphs)) if prepare else None
    shared = enc.ensure([it for items in per_graph for it in items], spare=spare) if cached else None
    for gi, (g, scope, items) in enumerate(zip(graphs, scopes, per_graph)):
        store = shared if shared is not None else enc.ensure(items, scope)
        base = len(v_rows)
        v_rows.append(store[enc.bg_key(g)].sgs)  # background node first
        v_rows.extend(store[m.key].sgs for m in g.masks)
        node_graph.extend([gi] * (len(g.masks) + 1))
        for i, j in g.edges:
            e = store[enc.pair_key(g.masks[i], g.masks[j])].sgs
            a, b = base + 1 + i, base + 1 + j
            e_rows += [e, e]
            src += [a, b]
            dst += [b, a]
    dev = enc.device
    d = enc.cfg.sgs_dim
    geo = {}
    if enc.cfg.sgs_geo:  # the weights weigh boundary evidence too
        t = time.perf_counter()
        geo = geo_inputs(enc.evidence, graphs, dev)
        enc.add_time("evidence", time.perf_counter() - t)
    t = time.perf_counter()
    with torch.inference_mode():
        v = torch.stack(v_rows).to(dev)
        e = torch.stack(e_rows).to(dev) if e_rows else torch.zeros((0, d), device=dev)
        ei = torch.tensor([src, dst], dtype=torch.int64, device=dev).reshape(2, -1)
        ng = torch.tensor(node_graph, dtype=torch.int64, device=dev)
        logit = enc.nets.sgs(v, e, ei, ng, len(graphs), **geo).cpu()
    enc.add_time("sgsnet", time.perf_counter() - t)
    w, wo = ctx.params.seam_weight or 0.0, ctx.params.outline_weight or 0.0
    if w > 0 or wo > 0:
        t = time.perf_counter()
        ev, fg = enc.evidence, ctx.foreground
        logit = logit - torch.tensor([(w * ev.unsupported_seams(g) if w > 0 else 0.0)
                                      + (wo * ev.unsupported_outlines(g, fg) if wo > 0 else 0.0) for g in graphs],
                                     dtype=logit.dtype)
        enc.add_time("evidence", time.perf_counter() - t)
    return [float(x) for x in torch.sigmoid(logit).numpy()]


def build_tree(ctx: OpContext, root: SegGraph, rng: np.random.Generator,
               deadline: Optional[float] = None, clock: Callable[[], float] = time.perf_counter,
               should_stop: Optional[Callable[[], bool]] = None, root_estimate_s: float = 0.0,
               expansion_estimate_s: float = 0.0, post_s_per_graph: float = 0.0) -> SampleTree:
    """Run the search. ``deadline`` is an absolute ``clock()`` time (None: no deadline);
    ``should_stop()`` (e.g. "the client went away") is polled at the same points. When not even
    the root's scoring (expected to take ``root_estimate_s``) fits before the deadline, nothing is
    scored: the tree is the unscored root (score 0), flagged partial. No leaf expansion starts that
    would end past the deadline, judged by the longest one so far (before the first: the larger of
    the root's scoring, work of the same kind, and ``expansion_estimate_s``, the caller's history),
    with ``post_s_per_graph`` × the graphs the tree then holds left for the work after the search.
    Within an expansion the encoder stops before a chunk of crops that would end past that point
    (``FrameEncoder.stop_at``): the expansion is dropped, as if it had not started."""
    enc = ctx.enc
    try:
        return _search(ctx, root, rng, deadline, clock, should_stop, root_estimate_s, expansion_estimate_s,
                       post_s_per_graph)
    finally:
        enc.stop_at = None


def _search(ctx: OpContext, root: SegGraph, rng: np.random.Generator, deadline: Optional[float],
            clock: Callable[[], float], should_stop: Optional[Callable[[], bool]], root_estimate_s: float,
            expansion_estimate_s: float, post_s_per_graph: float) -> SampleTree:
    p: RefineParams = ctx.params
    enc = ctx.enc
    stats = TreeStats()
    use_sgs = p.use_sgs
    # Uncached mode reproduces the reference implementation's work pattern as the baseline: every
    # graph built and encoded from scratch, all SO-Nets run on each expanded leaf, the parent
    # re-scored in each comparison. The results are the same as in cached mode (asserted by the tests).
    paper_style = not enc.cache_enabled
    t_root = clock()
    if use_sgs and deadline is not None and t_root + DEADLINE_SAFETY * root_estimate_s >= deadline:
        return unscored_root(root, enc.hits, enc.misses)
    guard = deadline is not None and clock is time.perf_counter  # the encoder's clock: only then comparable
    if guard:
        enc.stop_at = deadline - post_s_per_graph
    try:
        root_score = score_graphs(ctx, [root], [enc.new_scope()])[0] if use_sgs else 0.0
    except DeadlineReached:
        return unscored_root(root, enc.hits, enc.misses)
    t_root = clock() - t_root
    tree = SampleTree([TreeNode(root, root_score, None, "root", 0)], stats, root_s=t_root if use_sgs else 0.0)
    total_nodes, total_edges = root.num_nodes, root.num_edges
    ops = [o for o in p.ops if o != "add" or ctx.foreground is not None]
    stop = total_nodes > p.max_nodes or total_edges > p.max_edges
    stats.budget_exhausted = stop
    rejected: set[frozenset] = set()  # keysets SGS-Net already turned down (not scored again)
    # the leaf expansions timed so far (seconds, nodes of the leaf's graph), when the last one started
    # (clock s) and its leaf's nodes
    measured: list[tuple[float, int]] = []
    started, last_nodes = None, 1

    for _k in range(p.iterations):
        if stop:
            break
        for leaf_id in tree.leaves():
            now = clock()
            if started is not None:
                measured.append((now - started, last_nodes))
            leaf = tree.nodes[leaf_id]
            started, last_nodes = now, leaf.graph.num_nodes
            # the costliest expansion so far, scaled up to this leaf's size (leaves grow as the search
            # splits masks; never scaled down: an expansion's fixed costs stay). Before the first: the
            # root's scoring or the caller's history
            longest = (max(t * max(1.0, last_nodes / n) for t, n in measured) if measured else
                       max(t_root, expansion_estimate_s))
            after = post_s_per_graph * (len(tree.nodes) + len(tree.rejected) + p.branch)
            if ((deadline is not None and now + DEADLINE_SAFETY * longest + after >= deadline)
                    or (should_stop is not None and should_stop())):
                tree.partial = True
                stop = True
                break
            if guard:
                enc.stop_at = deadline - after
            try:
                children = _expand(ctx, tree, leaf, ops, rejected, rng, _k, paper_style)
            except DeadlineReached:  # part-way: this leaf's children are dropped, the tree is as before it
                tree.partial = True
                stop = True
                break
            if children is None:
                continue
            for (op, child), s in children:
                if use_sgs and not s > leaf.score + p.margin_for(op):
                    stats.rejected += 1
                    rejected.add(child.keyset)
                    tree.rejected.append(TreeNode(child, s, leaf_id, op, leaf.depth + 1))
                    continue
                if total_nodes + child.num_nodes > p.max_nodes or total_edges + child.num_edges > p.max_edges:
                    stop = True
                    stats.budget_exhausted = True
                    break
                total_nodes += child.num_nodes
                total_edges += child.num_edges
                tree.nodes.append(TreeNode(child, s, leaf_id, op, leaf.depth + 1))
                leaf.children.append(len(tree.nodes) - 1)
                stats.accepted += 1
            if stop:
                break

    if started is not None and not tree.partial:  # the last leaf visited counts too
        measured.append((clock() - started, last_nodes))
    tree.expansion_s = float(np.median([t for t, _ in measured])) if measured else 0.0
    _finish_stats(tree, total_nodes, total_edges, enc)
    return tree


def _expand(ctx: OpContext, tree: SampleTree, leaf: TreeNode, ops: list[str], rejected: set[frozenset],
            rng: np.random.Generator, k: int, paper_style: bool) -> Optional[list[tuple[tuple[str, SegGraph], float]]]:
    """One leaf's expansion: up to B children, one random op each, and their SGS-Net scores
    (``((op, child), score)``); None when no op made a new child. Raises DeadlineReached (from the encoder)."""
    p: RefineParams = ctx.params
    enc = ctx.enc
    stats = tree.stats
    use_sgs = p.use_sgs
    g = leaf.graph
    scope = enc.new_scope()
    props: dict[str, Proposals] = {}
    available = list(ops)
    if paper_style:  # the reference runs every SO-Net on every expanded leaf
        props = {op: ctx.proposals(op, g, scope) for op in available}
    children: list[tuple[str, SegGraph]] = []
    seen = {g.keyset}
    for _b in range(p.branch):
        child = None
        while available and child is None:
            op = available[int(rng.integers(len(available)))]
            if op not in props:
                props[op] = ctx.proposals(op, g, scope)
            if not props[op].available(p.threshold):
                available.remove(op)
                continue
            child = ctx.make_child(g, props[op], rng)
            if child is None:
                available.remove(op)
        if child is None:
            break
        if paper_style:  # the reference rebuilds every child from scratch, neighbour search included
            child = SegGraph(child.masks, child.hw, child.edge_distance)
        if child.keyset in seen or child.keyset in rejected:  # parent, sibling, or known reject
            stats.failed += 1
            continue
        seen.add(child.keyset)
        children.append((op, child))
    if not children:
        return None
    if use_sgs:
        graphs = [c for _, c in children]
        if paper_style:  # ... and scores the parent again in each comparison (the same score).
            # A call of its own: the children's batch has the same make-up in both modes, so
            # their scores are the same bit for bit (a GEMM's rounding depends on its rows)
            score_graphs(ctx, [g], [enc.new_scope()], expandable=False)
        # children of the last iteration are never expanded: nothing to prepare for them
        scores = score_graphs(ctx, graphs, [enc.new_scope() for _ in graphs], expandable=k < p.iterations - 1)
    else:
        scores = [0.0] * len(children)  # ablation: every child kept, the last one is returned
    stats.expansions += 1
    return list(zip(children, scores))


def unscored_root(root: SegGraph, cache_hits: int = 0, cache_misses: int = 0) -> SampleTree:
    """The tree of a search that had no time to score anything: the root alone, score 0, partial."""
    tree = SampleTree([TreeNode(root, 0.0, None, "root", 0)], TreeStats(), partial=True)
    _finish_stats(tree, root.num_nodes, root.num_edges, None)
    tree.stats.cache_hits, tree.stats.cache_misses = cache_hits, cache_misses
    return tree


def _finish_stats(tree: SampleTree, total_nodes: int, total_edges: int, enc) -> None:
    stats = tree.stats
    stats.graphs = len(tree.nodes)
    stats.nodes = total_nodes
    stats.edges = total_edges
    stats.leaves = len(tree.leaves())
    stats.depth = max(n.depth for n in tree.nodes)
    if enc is not None:
        stats.cache_hits = enc.hits
        stats.cache_misses = enc.misses
