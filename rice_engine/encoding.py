"""Per-frame encoding of masks, union masks and background nodes, with a content cache.

The backbone runs once per frame. Every mask (a node), mask pair (an edge:
the union mask) and background node is encoded by the Node Encoder streams
and its heads; results are cached under the mask content key for the whole
frame, so a mask that a perturbation did not touch is never encoded twice.

``cache=False`` reproduces the reference behaviour (every graph encoded from
scratch). Both modes give bit-identical encodings: crops always go through
the networks in zero-padded chunks of one fixed size, and a sample's result
does not depend on the other samples of its chunk.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Optional, Sequence, Union

import numpy as np
import torch

from .graph import Mask, SegGraph, crop_image, crop_mask, sample_grid
from .nets.backbone import pick_level
from .nets.model import RiceNets
from .nets.roi import roi_crop_multilevel, to_device


# a chunk's cost varies between two of one search (measured with another CPU-heavy process beside the
# engine, like tree.DEADLINE_SAFETY): under a limit a chunk starts only when 1.5 × the longest so far fits
CHUNK_SAFETY = 1.5


class DeadlineReached(Exception):
    """The encoder's next chunk would end past its ``stop_at``: the call is abandoned and nothing of it is
    stored (the cache stays as it was before the call)."""


@dataclass
class Entry:
    delete: torch.Tensor  # [Dd] DeleteNet embedding, on the encoder's device
    sgs: torch.Tensor  # [d] SGS-Net embedding, on the encoder's device
    split: Optional[np.ndarray] = None  # float32 [s, s] boundary probability × mask crop
    box: Optional[tuple[float, float, float, float]] = None  # crop box (x0, y0, x1, y1)
    pooled: Optional[tuple[torch.Tensor, ...]] = None  # the streams' pooled features (keep_pooled: training)


@dataclass(frozen=True)
class Item:
    """Something to encode: a mask (node), a pair (edge / merge union) or a background node."""

    key: object
    box: tuple[float, float, float, float]
    mask: np.ndarray  # float32 [s, s]
    level: int
    need_split: bool


@dataclass(frozen=True)
class Request:
    """A lazily built ``Item``: crops are made only on a cache miss."""

    key: object
    need_split: bool
    build: Callable[[], Item]


def level_of(mask: Mask) -> int:
    y0, x0, y1, x1 = mask.box
    return int(pick_level(torch.tensor([[x1 - x0, y1 - y0]]))[0])


def mask_item(m: Mask, key: object, size: int, padding: float, need_split: bool) -> Item:
    box = m.crop_box(padding)
    return Item(key, box, crop_mask(m, box, size), level_of(m), need_split)


def bg_item(g: SegGraph, key: object, size: int) -> Item:
    """The background node: the whole frame, mask = pixels no object covers (coarsest level)."""
    h, w = g.hw
    box = (0.0, 0.0, float(w), float(h))
    bg = (g.labels == 0)[..., None].astype(np.float32)
    return Item(key, box, crop_image(bg, box, size)[..., 0], 3, False)


def xyz_crops(xyz: np.ndarray, boxes: Sequence[tuple[float, float, float, float]], masks: np.ndarray,
              size: int) -> np.ndarray:
    """[N, 3, s, s] nearest XYZ crops of ``boxes``, each centred on the median valid point under its
    mask crop (masks [N, s, s]; a crop with no valid point under its mask: the median of all its valid
    points; with none: no centring); invalid points → 0. Centring makes the XYZ stream see shape, not
    where the camera happened to stand.

    All crops in one pass, each value equal to the one-crop computation's: the samples of
    ``graph.crop_image``, the median as ``np.median`` takes it (the middle value, or the mean of the
    two middle ones in the points' precision)."""
    n = len(boxes)
    if n == 0:
        return np.zeros((0, 3, size, size), np.float32)
    h, w = xyz.shape[:2]
    grids = [sample_grid(b, size) for b in boxes]
    ys = np.stack([g[0] for g in grids])  # [N, s]
    xs = np.stack([g[1] for g in grids])
    vy, vx = (ys >= 0) & (ys < h), (xs >= 0) & (xs < w)
    crop = xyz[np.clip(ys, 0, h - 1)[:, :, None], np.clip(xs, 0, w - 1)[:, None, :]]  # [N, s, s, 3]
    crop[~(vy[:, :, None] & vx[:, None, :])] = 0.0  # outside the image: zeros, as crop_image gives
    ok = crop[..., 2] > 0
    sel = ok & (masks > 0.5)
    # each crop's centre from its valid points under the mask, else from all its valid points
    use = np.where(sel.reshape(n, -1).any(axis=1)[:, None, None], sel, ok).reshape(n, -1)
    count = use.sum(axis=1)
    vals = np.where(use[..., None], crop.reshape(n, -1, 3), np.float32(np.inf))
    vals.sort(axis=1)
    rows = np.arange(n)
    lo = vals[rows, np.maximum(count - 1, 0) // 2]  # [N, 3]
    hi = vals[rows, count // 2 - (count == 0)]
    centre = np.where((count % 2 == 1)[:, None], lo, (lo + hi) / np.float32(2.0))
    centre[count == 0] = 0.0
    out = np.where(ok[..., None], crop - centre[:, None, None, :], np.float32(0.0))
    return np.ascontiguousarray(out.astype(np.float32, copy=False).transpose(0, 3, 1, 2))


def crop_tensors(features: list[torch.Tensor], xyz: np.ndarray, items: Sequence[Item], hw: tuple[int, int],
                 size: int, offsets, pad_to: Optional[int] = None,
                 layout: torch.memory_format = torch.contiguous_format) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Network inputs for items: RGB-feature crops [N,C,s,s] (one batched ROI sampling per level,
    differentiable w.r.t. ``features``), XYZ crops [N,3,s,s] and mask crops [N,1,s,s];
    zero-padded to ``pad_to`` rows if given, in memory layout ``layout`` (``RiceNets.crop_layout``)."""
    dev = features[0].device
    # built on the host, sent without a host synchronisation (the levels stay on the host: the
    # crop groups boxes by level there); on the CPU these are the same tensors as before
    boxes = to_device(torch.tensor([it.box for it in items], dtype=torch.float32), dev)
    levels = torch.tensor([it.level for it in items], dtype=torch.int64)
    feat = roi_crop_multilevel(features, boxes, levels, hw, size, offsets=offsets)
    masks = np.stack([it.mask for it in items])
    xyz_t = to_device(torch.from_numpy(xyz_crops(xyz, [it.box for it in items], masks, size)), dev)
    msk = to_device(torch.from_numpy(masks)[:, None], dev)
    pad = (pad_to or 0) - len(items)
    if pad > 0:
        feat = torch.cat([feat, feat.new_zeros((pad,) + feat.shape[1:])])
        xyz_t = torch.cat([xyz_t, xyz_t.new_zeros((pad,) + xyz_t.shape[1:])])
        msk = torch.cat([msk, msk.new_zeros((pad,) + msk.shape[1:])])
    # One memory layout whatever the chunk: CPU GroupNorm reduces in a different order on
    # channels-last input than on NCHW input, so a layout that followed the chunk would break the
    # cached/uncached bit-equality; every chunk of a network gets that network's layout.
    return (feat.contiguous(memory_format=layout), xyz_t.contiguous(memory_format=layout),
            msk.contiguous(memory_format=layout))


class FrameEncoder:
    def __init__(self, nets: RiceNets, rgb: np.ndarray, xyz: np.ndarray, *, device: torch.device,
                 cache: bool = True, chunk: int = 16, keep_pooled: bool = False, sync_timers: bool = False):
        self.nets = nets
        # sync_timers: wait for the device at the end of each timed network call, so that its GPU
        # time is charged to it (benchmarks); the backbone's timer always waits (once per frame)
        self.sync_timers = sync_timers
        self.keep_pooled = keep_pooled  # SGS-Net training reads the frozen streams' features from here
        self.cfg = nets.cfg
        self.device = device
        self.cache_enabled = cache
        self.chunk = chunk
        self.hw = (int(rgb.shape[0]), int(rgb.shape[1]))
        self.xyz = np.ascontiguousarray(xyz, dtype=np.float32)
        self.valid = np.isfinite(self.xyz).all(axis=2) & (self.xyz[..., 2] > 0)
        self.xyz[~self.valid] = 0.0
        self.entries: dict[object, Entry] = {}
        self._unions: dict[tuple[bytes, bytes], Mask] = {}
        self._items: dict[bytes, Item] = {}
        self.hits = 0
        self.misses = 0
        self.net_time = 0.0
        self.timers: dict[str, float] = {}  # seconds per named stage (split sampling, SGS-Net, ...)
        self.crops_encoded = 0
        # stop_at: a time.perf_counter() no chunk may end past (None: no limit); the search sets it to its
        # deadline, so that a large expansion stops part-way instead of overrunning by its whole length
        self.stop_at: Optional[float] = None
        self._chunk_s = {False: 0.0, True: 0.0}  # the longest chunk so far: encoder only / with SplitNet
        t = time.perf_counter()
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).to(device=device, dtype=torch.float32)
            self.features = nets.frame_features(x[None])
        self._sync(always=True)  # else the backbone's GPU time would show up under the encoder
        self.backbone_time = time.perf_counter() - t
        self.offsets = nets.backbone.level_offsets(self.hw)

    # ------------------------------------------------------------------ keys and items
    def union(self, a: Mask, b: Mask) -> Mask:
        """The union mask of a pair, computed once per frame. Its content key is its cache key, so
        an edge's union encoding is reused when a merge makes that union a node, and vice versa."""
        k = (a.key, b.key) if a.key < b.key else (b.key, a.key)
        u = self._unions.get(k)
        if u is None:
            u = self._unions[k] = a.union(b)
        return u

    def pair_key(self, a: Mask, b: Mask) -> bytes:
        return self.union(a, b).key

    @staticmethod
    def bg_key(g: SegGraph) -> tuple:
        return ("bg", g.foreground_key)

    def mask_item(self, m: Mask, need_split: bool) -> Item:
        """The crop of a mask, built once per frame (every op and graph asks for the same masks)."""
        it = self._items.get(m.key)
        if it is None:
            it = self._items[m.key] = mask_item(m, m.key, self.cfg.crop, self.cfg.padding, False)
        return dataclasses.replace(it, need_split=True) if need_split else it

    def pair_item(self, a: Mask, b: Mask, need_split: bool) -> Item:
        return self.mask_item(self.union(a, b), need_split)

    def bg_item(self, g: SegGraph) -> Item:
        return bg_item(g, self.bg_key(g), self.cfg.crop)

    # ------------------------------------------------------------------ encoding
    def _run(self, items: Sequence[Item]) -> list[Entry]:
        """Encode items through the networks in fixed-size, zero-padded chunks."""
        out: list[Entry] = []
        if self.cfg.split_geo and any(it.need_split for it in items):
            t = time.perf_counter()  # the frame's boundary map (made once), outside the chunk timers
            _ = self.evidence
            self.add_time("evidence", time.perf_counter() - t)
        t = time.perf_counter()
        with torch.inference_mode():
            for start in range(0, len(items), self.chunk):
                part = list(items[start:start + self.chunk])
                need_split = any(it.need_split for it in part)
                t_chunk = time.perf_counter()
                if (self.stop_at is not None
                        and t_chunk + CHUNK_SAFETY * self._chunk_estimate(need_split) >= self.stop_at):
                    self.net_time += t_chunk - t
                    raise DeadlineReached(f"{len(items) - start} crops left at the deadline")
                feat, xyz, msk = crop_tensors(self.features, self.xyz, part, self.hw, self.cfg.crop,
                                              self.offsets, pad_to=self.chunk, layout=self.nets.crop_layout)
                bnd = self._boundary(part) if (need_split and self.cfg.split_geo) else None
                res = self.nets.encode(feat, xyz, msk, need_split=need_split, keep_pooled=self.keep_pooled,
                                       boundary=bnd)
                # the SplitNet maps go to the host (split sampling is numpy); the embeddings stay on
                # the device for DeleteNet and SGS-Net (on the CPU that is where they are anyway)
                prob = torch.sigmoid(res["split"][:, 0]).cpu().numpy() if need_split else None
                dele = res["delete"]
                sgs = res["sgs"]
                for i, it in enumerate(part):
                    split = (prob[i] * it.mask).astype(np.float32) if (prob is not None and it.need_split) else None
                    pooled = tuple(f[i] for f in res["pooled"]) if self.keep_pooled else None
                    out.append(Entry(dele[i], sgs[i], split, it.box, pooled))
                # (the device may still be working on it: on a GPU without sync_timers this is the launch)
                self._chunk_s[need_split] = max(self._chunk_s[need_split], time.perf_counter() - t_chunk)
            self._sync()
        self.net_time += time.perf_counter() - t
        self.crops_encoded += len(items)
        return out

    def _boundary(self, part: Sequence[Item]) -> torch.Tensor:
        """[chunk, 1, s, s]: the boundary map under the chunk's crops (zero rows for the padding)."""
        crops = np.zeros((self.chunk, 1, self.cfg.crop, self.cfg.crop), np.float32)
        crops[:len(part), 0] = self.evidence.crops([it.box for it in part], self.cfg.crop)
        return to_device(torch.from_numpy(crops), self.features[0].device).contiguous(
            memory_format=self.nets.crop_layout)

    def _chunk_estimate(self, need_split: bool) -> float:
        """The longest chunk of this kind so far (a decoder chunk: at least the longest encoder-only one)."""
        return max(self._chunk_s[need_split], self._chunk_s[False])

    def ensure(self, items: Sequence[Union[Item, Request]], scratch: Optional[dict] = None,
               spare: Optional[Callable[[], Iterable[Sequence[Union[Item, Request]]]]] = None) -> dict[object, Entry]:
        """Entries for ``items``. Cached mode: look up / fill the frame cache. Uncached mode: encode
        every item into ``scratch`` (a per-graph dictionary), as if the graph were new.

        ``spare()`` (cached mode only): groups of items that may be wanted later (an iterable,
        consumed only while free slots remain). A group is encoded only if it fits in the
        zero-padded slots of the last chunk, which the networks compute anyway, so it costs its
        crops and no network work; the others wait until asked for. Spare crops count as misses
        (they are encoded crops)."""
        store = self.entries if self.cache_enabled else (scratch if scratch is not None else {})
        todo = self._misses(items, store)
        slack = (-len(todo)) % self.chunk
        if spare is not None and self.cache_enabled and todo and slack:
            taken = {it.key for it in todo}
            for group in spare():  # whole groups only: a part of one would still need its own call
                if slack == 0:
                    break
                extra = [it for it in self._misses(group, store, count=False) if it.key not in taken]
                if len(extra) <= slack:
                    taken.update(it.key for it in extra)
                    todo.extend(extra)
                    self.misses += len(extra)
                    slack -= len(extra)
        # Items that need SplitNet maps first, so that as few chunks as possible run the decoder
        # (a crop's encoding does not depend on its chunk-mates: see _run).
        todo.sort(key=lambda it: not it.need_split)
        for it, e in zip(todo, self._run(todo)):
            store[it.key] = e
        return store

    def _misses(self, items: Sequence[Union[Item, Request]], store: dict, count: bool = True) -> list[Item]:
        """The items ``store`` lacks (or holds without the SplitNet map they need), built, once each."""
        todo: list[Item] = []
        seen: set = set()
        for it in items:
            e = store.get(it.key)
            if e is not None and (e.split is not None or not it.need_split):
                if count:
                    self.hits += 1
                continue
            if it.key in seen:
                continue
            seen.add(it.key)
            todo.append(it.build() if isinstance(it, Request) else it)
        if count:
            self.misses += len(todo)
        return todo

    # ------------------------------------------------------------------ graph-level helpers
    def graph_items(self, g: SegGraph, need_split: bool = False, merge_split: bool = False) -> list[Request]:
        """Every item SGS-Net needs for graph ``g``: its masks, its edges' union masks, its background
        (as lazy requests: nothing is cropped for what the cache already holds).

        ``need_split``: the masks get their SplitNet maps too (the split op will want them);
        ``merge_split``: so do the unions of touching pairs (the merge op's candidates), so that
        the merge op does not encode those unions a second time just for their maps."""
        items = [Request(m.key, need_split, lambda m=m: self.mask_item(m, need_split)) for m in g.masks]
        touching = set(g.touching) if merge_split else set()
        for i, j in g.edges:
            ns = (i, j) in touching
            items.append(Request(self.pair_key(g.masks[i], g.masks[j]), ns,
                                 lambda a=g.masks[i], b=g.masks[j], ns=ns: self.pair_item(a, b, ns)))
        items.append(Request(self.bg_key(g), False, lambda: self.bg_item(g)))
        return items

    def _sync(self, always: bool = False) -> None:
        """Wait for the device's queued work (CUDA only) when timers must be honest."""
        dev = torch.device(self.device)
        if dev.type == "cuda" and (always or self.sync_timers):
            torch.cuda.synchronize(dev)

    def add_time(self, name: str, seconds: float) -> None:
        self.timers[name] = self.timers.get(name, 0.0) + seconds

    @functools.cached_property
    def evidence(self):
        """The frame's geometric boundary evidence (``boundary_evidence.BoundaryEvidence``), made on
        first use: weights with ``cfg.sgs_geo`` or ``cfg.split_geo`` ask for it, and the search's seam and
        outline terms (``RefineParams.seam_weight``, ``outline_weight``)."""
        from .boundary_evidence import BoundaryEvidence

        return BoundaryEvidence(self.xyz, self.valid)

    def new_scope(self) -> Optional[dict]:
        """A scratch store for one graph in uncached mode (None in cached mode)."""
        return None if self.cache_enabled else {}

