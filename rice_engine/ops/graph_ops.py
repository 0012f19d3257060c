"""The four sampling operations on segmentation graphs (paper section 3.3).

Each ``*_proposals`` function scores every possible perturbation of a graph
with the SO-Nets (SplitNet, DeleteNet); ``make_child`` draws up to
``params.perturbations`` of them with score ≥ ``params.threshold`` and applies
them. Network outputs come from the frame's ``FrameEncoder`` (cached by mask
content).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Optional

import numpy as np
import torch
from scipy import ndimage

from ..graph import Mask, SegGraph, crop_mask
from ..types import THRESHOLD_FALLBACK, RefineParams
from .add import add_candidates
from .merge import merge_score
from .select import draw_valid_perturbations
from .split import sample_splits

if TYPE_CHECKING:
    from ..encoding import Item


@dataclass
class Proposals:
    op: str
    scores: np.ndarray  # float[n]
    payloads: list[Any] = field(default_factory=list)
    # split only: per mask, further cuts besides ``payloads[i]`` (RefineParams.split_pool > 1)
    alternatives: list[list[Any]] = field(default_factory=list)

    def available(self, threshold: float) -> bool:
        return bool(self.scores.size) and bool((self.scores >= threshold).any())

    def only(self, i: int) -> "Proposals":
        """These proposals with every score but the ``i``-th set to −inf (a child of that one alone, at any
        threshold: 0 would still pass a threshold of 0)."""
        return Proposals(self.op, np.where(np.arange(len(self.scores)) == i, self.scores, -np.inf), self.payloads,
                         self.alternatives)


# what ``OpContext.mask_doubts`` reports per mask, in its column order: the op that would change it
DOUBT_KINDS = ("delete", "split", "merge")


def _mask_seed(seed: int, key: bytes) -> np.random.Generator:
    return np.random.default_rng([seed & (2**63 - 1), int.from_bytes(key[:8], "little")])


def crop_to_mask(crop: np.ndarray, box: tuple[float, float, float, float], mask: Mask) -> np.ndarray:
    """A crop-resolution map (``[s, s]`` over ``box`` = x0, y0, x1, y1) read at every pixel of
    ``mask``'s box (nearest crop cell; the caller masks with ``mask.bits``)."""
    s = crop.shape[0]
    bx0, by0, bx1, by1 = box
    y0, x0, y1, x1 = mask.box
    ci = np.clip(np.floor((np.arange(y0, y1) + 0.5 - by0) * s / (by1 - by0)).astype(np.int64), 0, s - 1)
    cj = np.clip(np.floor((np.arange(x0, x1) + 0.5 - bx0) * s / (bx1 - bx0)).astype(np.int64), 0, s - 1)
    return crop[ci[:, None], cj[None, :]]


def upsample_pieces(crop_labels: np.ndarray, box: tuple[float, float, float, float], mask: Mask,
                    min_size: int) -> Optional[list[Mask]]:
    """Carry a crop-resolution split (int [s, s], 0 = cut/none) back onto ``mask``.

    Each mask pixel takes the crop label it falls in; pixels on the cut take the label of the
    nearest labelled pixel. Pieces under ``min_size`` px are dropped (the caller leaves their
    pixels as background). None unless ≥ 2 pieces survive.
    """
    lab = crop_to_mask(crop_labels, box, mask).astype(np.int32)
    lab[~mask.bits] = 0
    labelled = lab > 0
    if not labelled.any():
        return None
    holes = mask.bits & ~labelled
    if holes.any():
        _, (ir, ic) = ndimage.distance_transform_edt(~labelled, return_indices=True)
        lab[holes] = lab[ir[holes], ic[holes]]
    sizes = np.bincount(lab.ravel())
    pieces = []
    for k in range(1, sizes.size):
        if sizes[k] >= min_size:
            m = Mask.from_bits(mask.box, lab == k, "split")
            if m is not None:
                pieces.append(m)
    return pieces if len(pieces) >= 2 else None


class OpContext:
    """What the operations need besides the graph: encoder, params, foreground, caches."""

    def __init__(self, enc, params: RefineParams, foreground: Optional[np.ndarray]):
        self.enc = enc
        if params.threshold is None:  # unresolved (Refiner.resolve_params fills the model's value)
            import dataclasses

            params = dataclasses.replace(params, threshold=THRESHOLD_FALLBACK)
        self.params = params
        self.foreground = foreground
        # mask key → (score of the best cut, its pieces, the pieces of alternative cuts) or None
        self.split_cache: dict[bytes, Optional[tuple[float, list[Mask], list[list[Mask]]]]] = {}
        self.add_cache: dict[bytes, tuple[list[Mask], SegGraph]] = {}
        # mask key → the best SplitNet score of any cut sampled for it, before the surface check
        self.split_raw: dict[bytes, float] = {}
        self.delete_calls = 0

    # ----------------------------------------------------------------- split
    def split_proposals(self, g: SegGraph, scope: Optional[dict]) -> Proposals:
        enc = self.enc
        items = [enc.mask_item(m, True) for m in g.masks]
        store = enc.ensure(items, scope)
        scores = np.zeros(len(g.masks))
        payloads: list[Any] = [None] * len(g.masks)
        alternatives: list[list[Any]] = [[] for _ in g.masks]
        for i, (m, it) in enumerate(zip(g.masks, items)):
            if enc.cache_enabled and m.key in self.split_cache:
                cached = self.split_cache[m.key]
            else:
                e = store[it.key]
                t = time.perf_counter()
                cuts = []  # (score, pieces) of every cut that passes the checks, best first
                for prop in self._sample_cuts(m, it.mask, e.split):
                    pieces = upsample_pieces(prop.cut_labels, it.box, m, self.params.min_size)
                    if pieces and self.params.min_cut_step:
                        step = self.cut_step(m, pieces)
                        if step is not None and step < self.params.min_cut_step:
                            pieces = None  # one smooth surface across the cut: a printed edge, not two objects
                    if pieces:
                        cuts.append((prop.score, pieces))
                enc.add_time("split_sampling", time.perf_counter() - t)
                cached = (cuts[0][0], cuts[0][1], [c for _, c in cuts[1:]]) if cuts else None
                if enc.cache_enabled:
                    self.split_cache[m.key] = cached
            if cached is not None:
                scores[i], payloads[i], alternatives[i] = cached
        return Proposals("split", scores, payloads, alternatives)

    def _sample_cuts(self, m: Mask, crop: np.ndarray, split_map: np.ndarray) -> list:
        """``sample_splits`` for mask ``m`` (its crop and SplitNet map), seeded by its content; the
        best score of the cuts is remembered in ``split_raw`` (before any check)."""
        props = sample_splits(crop > 0.5, split_map, _mask_seed(self.params.seed, m.key),
                              pool=self.params.split_pool)
        self.split_raw[m.key] = max((prop.score for prop in props), default=0.0)
        return props

    def cut_step(self, m: Mask, pieces: list[Mask], band: int = 6) -> Optional[float]:
        """``geometry.cut_discontinuity`` between the two largest pieces of a split of ``m``."""
        from ..geometry import cut_discontinuity

        a, b = sorted(pieces, key=lambda p: -p.area)[:2]
        h, w = self.enc.hw
        y0, x0, y1, x1 = m.box
        r0, c0, r1, c1 = max(y0 - band, 0), max(x0 - band, 0), min(y1 + band, h), min(x1 + band, w)
        sa = np.zeros((r1 - r0, c1 - c0), bool)
        sb = np.zeros_like(sa)
        for piece, canvas in ((a, sa), (b, sb)):
            py0, px0, py1, px1 = piece.box
            canvas[py0 - r0:py1 - r0, px0 - c0:px1 - c0] |= piece.bits
        return cut_discontinuity(self.enc.xyz[r0:r1, c0:c1], sa, sb, band=band)

    # ----------------------------------------------------------------- doubts
    def mask_doubts(self, g: SegGraph) -> tuple[np.ndarray, np.ndarray]:
        """What the SO-Nets doubt about each mask of ``g``, and where they doubt the segmentation.

        Returns ``(doubts, doubt_map)``: ``doubts`` float[n, 3], per mask DeleteNet's
        p(not an object), the best SplitNet score of a cut through it (before the surface check:
        a cut the check turns down is still a doubt) and the highest merge score with a touching
        mask (``DOUBT_KINDS`` order); ``doubt_map`` float32 H×W, SplitNet's boundary probability
        inside each mask and, on each of the Add op's candidates (foreground no mask covers, wide
        enough to be an object), DeleteNet's p(object): a boundary or an object the result lacks.
        Mostly cache hits after a search in cached mode.
        """
        enc = self.enc
        n = len(g.masks)
        doubts = np.zeros((n, len(DOUBT_KINDS)))
        belief = np.zeros(enc.hw, np.float32)
        scope = enc.new_scope()
        if n:
            doubts[:, 0] = self._delete_probs(list(g.masks), g, scope)
            merge = self.merge_proposals(g, scope)
            for sc, (i, j) in zip(merge.scores, merge.payloads):
                doubts[i, 2] = max(doubts[i, 2], sc)
                doubts[j, 2] = max(doubts[j, 2], sc)
            items = [enc.mask_item(m, True) for m in g.masks]
            store = enc.ensure(items, scope)
            for k, (m, it) in enumerate(zip(g.masks, items)):
                e = store[it.key]
                if m.key not in self.split_raw:
                    self._sample_cuts(m, it.mask, e.split)
                doubts[k, 1] = self.split_raw[m.key]
                self._paint_max(belief, m, crop_to_mask(e.split, it.box, m))
        add = self.add_proposals(g, scope)  # empty without a foreground
        for cand, p_obj in zip(add.payloads, add.scores):
            self._paint_max(belief, cand, p_obj)
        return doubts, belief

    @staticmethod
    def _paint_max(canvas: np.ndarray, m: Mask, value) -> None:
        """canvas = max(canvas, value) on the pixels of ``m`` (``value``: a scalar or an array over its box)."""
        y0, x0, y1, x1 = m.box
        region = canvas[y0:y1, x0:x1]
        np.maximum(region, np.where(m.bits, np.asarray(value, np.float32), np.float32(0)), out=region)

    # ----------------------------------------------------------------- merge
    def merge_proposals(self, g: SegGraph, scope: Optional[dict]) -> Proposals:
        enc = self.enc
        pairs = g.touching
        if not pairs:
            return Proposals("merge", np.zeros(0))
        items = [enc.pair_item(g.masks[i], g.masks[j], True) for i, j in pairs]
        store = enc.ensure(items, scope)
        s = enc.cfg.crop
        scores = np.zeros(len(pairs))
        for k, ((i, j), it) in enumerate(zip(pairs, items)):
            mi = crop_mask(g.masks[i], it.box, s) > 0.5
            mj = crop_mask(g.masks[j], it.box, s) > 0.5
            scores[k] = merge_score(store[it.key].split, mi, mj)
        return Proposals("merge", scores, list(pairs))

    # ----------------------------------------------------------------- delete / add
    def _delete_probs(self, masks: list[Mask], g: SegGraph, scope: Optional[dict]) -> np.ndarray:
        """DeleteNet p(not an object) for ``masks`` against the background node of ``g`` (which, as in
        training, must not contain the scored masks)."""
        enc = self.enc
        if not masks:
            return np.zeros(0)
        items = [enc.mask_item(m, False) for m in masks] + [enc.bg_item(g)]
        store = enc.ensure(items, scope)
        v = torch.stack([store[it.key].delete for it in items[:-1]])
        v_bg = store[items[-1].key].delete[None]
        self.delete_calls += 1
        t = time.perf_counter()
        with torch.inference_mode():
            p = torch.sigmoid(enc.nets.delete(v.to(enc.device), v_bg.to(enc.device))).cpu().numpy()
        enc.add_time("deletenet", time.perf_counter() - t)
        return p.astype(np.float64)

    def delete_proposals(self, g: SegGraph, scope: Optional[dict]) -> Proposals:
        return Proposals("delete", self._delete_probs(list(g.masks), g, scope))

    def _add_candidates(self, g: SegGraph) -> tuple[list[Mask], SegGraph]:
        """The Add op's candidate masks for ``g`` (foreground no mask covers) and ``g`` with them
        added, whose background (all DeleteNet reads of it) is the same for every graph with
        the same mask union: both computed once per union."""
        key = g.foreground_key
        hit = self.add_cache.get(key)
        if hit is None:
            cands = [m for m in (Mask.from_full(c, "add") for c in
                                 add_candidates(self.foreground, g.labels, self.params.min_size,
                                                seen=self.enc.valid, min_seen=self.params.add_min_seen)) if m is not None]
            hit = self.add_cache[key] = (cands, g.replace(list(g.masks) + cands) if cands else g)
        return hit

    def add_items(self, g: SegGraph) -> list["Item"]:
        """What the Add op would encode for ``g``: its candidates and the background without them
        (offered to the encoder as spare work, see ``FrameEncoder.ensure``)."""
        if self.foreground is None or "add" not in self.params.ops:
            return []
        cands, with_cands = self._add_candidates(g)
        if not cands:
            return []
        return [self.enc.mask_item(m, False) for m in cands] + [self.enc.bg_item(with_cands)]

    def add_proposals(self, g: SegGraph, scope: Optional[dict]) -> Proposals:
        if self.foreground is None:
            return Proposals("add", np.zeros(0))
        cands, with_cands = self._add_candidates(g)  # background without the candidates
        if not cands:
            return Proposals("add", np.zeros(0))
        return Proposals("add", 1.0 - self._delete_probs(cands, with_cands, scope), list(cands))

    def proposals(self, op: str, g: SegGraph, scope: Optional[dict]) -> Proposals:
        return getattr(self, f"{op}_proposals")(g, scope)

    # ----------------------------------------------------------------- children
    def make_child(self, g: SegGraph, props: Proposals, rng: np.random.Generator) -> Optional[SegGraph]:
        p = self.params
        if props.op == "merge":
            used: set[int] = set()

            def ok_pair(k: int):
                i, j = props.payloads[k]
                if i in used or j in used:
                    return None
                used.update((i, j))
                return True

            drawn = draw_valid_perturbations(props.scores, p.threshold, p.perturbations, rng, ok_pair)
            if not drawn:
                return None
            masks = list(g.masks)
            gone: set[int] = set()
            for k, _ in drawn:
                i, j = props.payloads[k]
                masks[i] = g.masks[i].union(g.masks[j], "merge")
                gone.add(j)
            return g.replace(m for idx, m in enumerate(masks) if idx not in gone)

        # a mask with no valid split has score 0 and no pieces: never drawn, even at threshold 0
        valid = (lambda k: props.payloads[k] is not None) if props.op == "split" else (lambda k: True)
        drawn = draw_valid_perturbations(props.scores, p.threshold, p.perturbations, rng, valid)
        if not drawn:
            return None
        chosen = {k for k, _ in drawn}
        if props.op == "split":
            out: list[Mask] = []
            for idx, m in enumerate(g.masks):
                if idx not in chosen:
                    out.append(m)
                    continue
                alts = props.alternatives[idx] if props.alternatives else []
                pick = int(rng.integers(len(alts) + 1)) if alts else 0  # no draw with one cut: the paper's tree
                out.extend(props.payloads[idx] if pick == 0 else alts[pick - 1])
            return g.replace(out)
        if props.op == "delete":
            return g.replace(m for idx, m in enumerate(g.masks) if idx not in chosen)
        if props.op == "add":
            return g.replace(list(g.masks) + [props.payloads[k] for k in sorted(chosen)])
        raise ValueError(f"unknown op {props.op}")
