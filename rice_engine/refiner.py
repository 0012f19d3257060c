"""``Refiner``: load the networks once, refine segmentations of frames.

    from rice_engine import Frame, Intrinsics, Refiner, RefineParams
    r = Refiner.load()                       # shipped weights, GPU if present
    res = r.refine(frame, initial_labels)    # RefineResult
    q = r.assess(frame, labels)              # ScoreResult: SGS-Net's quality estimate, keep per mask
"""

from __future__ import annotations

import collections
import hashlib
import logging
import time
import warnings
from pathlib import Path
from typing import Callable, Optional, Union

import numpy as np
import torch

from .blas import single_threaded_blas
from .encoding import FrameEncoder
from .graph import SegGraph
from .licences import licence_of, shipped_checkpoints
from .nets.config import NetConfig
from .nets.model import RiceNets, load_checkpoint
from .ops.graph_ops import DOUBT_KINDS, OpContext
from .tree import DEADLINE_SAFETY, build_tree, unscored_root
from .types import (THRESHOLD_FALLBACK, Frame, InputError, MissedRegion, ObjectInfo, RefineParams, RefineResult,
                    ScoredObject, ScoreResult, validate_labels)
from .uncertainty import (contour_statistics, doubted_confidence, doubted_uncertainty, estimator_graphs,
                          object_confidence)

log = logging.getLogger(__name__)

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "rice_v1.pt"


def resolve_device(device: str = "auto") -> torch.device:
    if device in (None, "", "auto"):
        return torch.device("cuda:0" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    return dev


def full_fp32_precision() -> None:
    """Float32 matrix products and convolutions in full IEEE fp32 on every device: no TF32.

    cuDNN convolutions default to TF32 on Ampere and newer GPUs (a 10-bit mantissa); the
    shipped thresholds and margins were calibrated on CPU fp32 scores, and a tree decision
    flips when a score moves across one, so the GPU must compute what the CPU computes.
    """
    cuda_mm = torch.backends.cuda.matmul
    conv = getattr(torch.backends.cudnn, "conv", None)
    if hasattr(cuda_mm, "fp32_precision") and conv is not None and hasattr(conv, "fp32_precision"):
        cuda_mm.fp32_precision = "ieee"  # torch ≥ 2.9: the per-backend precision API
        conv.fp32_precision = "ieee"
    else:  # older torch: the legacy switches
        cuda_mm.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    torch.set_float32_matmul_precision("highest")


def warm_up_frame(h: int = 96, w: int = 128) -> tuple[Frame, np.ndarray]:
    """A small tabletop for the warm-up: a tilted table, four boxes, two of them under one initial
    mask (so the search has a split to try), ``(frame, initial uint16 H×W)``."""
    from .types import Intrinsics

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w]
    depth = (0.9 + 0.3 * (1.0 - yy / h)).astype(np.float32)
    rgb = np.full((h, w, 3), 128, np.uint8)
    initial = np.zeros((h, w), np.uint16)
    for k, (y0, x0) in enumerate(((10, 8), (10, 44), (52, 20), (52, 70)), start=1):
        box = (slice(y0, y0 + 30), slice(x0, x0 + 34))
        depth[box] -= 0.08
        rgb[box] = rng.integers(30, 230, 3)
        initial[box] = (1, 1, 2, 3)[k - 1]  # boxes 1 and 2 under one mask
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-6, 7, rgb.shape), 0, 255).astype(np.uint8)
    return Frame(rgb, depth=depth, intrinsics=Intrinsics.from_fov(w, h, 45.0)), initial


def gate_by_foreground(graph: SegGraph, foreground: np.ndarray, share: float) -> tuple[SegGraph, int]:
    """``graph`` without the masks that have less than ``share`` of their pixels in ``foreground``
    (bool H×W), and how many were dropped."""
    kept = []
    for m in graph.masks:
        y0, x0, y1, x1 = m.box
        if np.count_nonzero(m.bits & foreground[y0:y1, x0:x1]) >= share * m.area:
            kept.append(m)
    gone = len(graph.masks) - len(kept)
    return (graph.replace(kept) if gone else graph), gone


class Refiner:
    def __init__(self, nets: RiceNets, device: torch.device, version: str, meta: Optional[dict] = None):
        full_fp32_precision()
        self.nets = nets.to(device).eval()
        # channels-last crops on the CPU (RiceNets.set_crop_layout: measured faster there); a GPU keeps NCHW
        self.nets.set_crop_layout(device.type == "cpu")
        # True: every stage timer waits for the device's queued kernels before it reads the clock
        # (rice bench on a GPU); False: timers cost no synchronisation (a served request)
        self.sync_timers = False
        self.nets.backbone.modality_tuning = False  # inference uses the pretrained backbone (paper)
        self._device = device
        self.version = version
        self.meta = meta or {}
        self.chunk = 8 if device.type == "cpu" else 32  # crops per network call (fixed: see encoding.py)
        # what the work after the search cost on the last requests (seconds; doubts, then the uncertainty
        # and the objects): under a deadline the search stops early enough to leave that much
        self._doubt_costs: collections.deque[float] = collections.deque(maxlen=16)  # the doubts, s
        self._after_costs: collections.deque[float] = collections.deque(maxlen=16)  # uncertainty + objects, s per graph
        self._root_costs: collections.deque[float] = collections.deque(maxlen=16)  # root scoring, s per node
        self._expansion_costs: collections.deque[float] = collections.deque(maxlen=16)  # a search's median expansion, s
        self._backbone_costs: collections.deque[float] = collections.deque(maxlen=16)  # backbone, s per pixel
        # SO-Net score threshold used when a request leaves it unset: calibrated per checkpoint
        # on a validation split (model card); the paper's 0.7 for checkpoints that carry none
        self.default_threshold = float(self.meta.get("threshold", THRESHOLD_FALLBACK))
        # how far a child must score above its parent to be kept: calibrated per checkpoint on
        # validation frames (model card); 0 (the paper's strict "better than the parent") otherwise
        self.default_margin = float(self.meta.get("margin", 0.0))
        self.default_add_margin = self.meta.get("add_margin")  # None: the margin
        # the Add op's margin when the foreground is the engine's own table-plane estimate (it
        # holds unlabelled clutter: monitors, cables, the far table edge), if the checkpoint has one
        self.default_add_margin_estimated = self.meta.get("add_margin_estimated_foreground")
        self.default_merge_margin = self.meta.get("merge_margin")  # None: the margin
        self.default_delete_margin = self.meta.get("delete_margin")  # None: the margin
        # the smallest surface step (m) along a split's cut: calibrated per checkpoint; 0 = no check
        self.default_min_cut_step = float(self.meta.get("min_cut_step", 0.0))
        # how much a segmentation's unsupported seams take from SGS-Net's score: per checkpoint; 0 = none
        self.default_seam_weight = float(self.meta.get("seam_weight", 0.0))
        # … and their outlines against the background (boundary_evidence.unsupported_outlines); 0 = none
        self.default_outline_weight = float(self.meta.get("outline_weight", 0.0))
        # how the tree becomes uncertainty: "leaves" (the paper: contours over the leaves),
        # "scored" (every graph SGS-Net weighed, softmax(score / temperature)) or "evidence"
        # (scored, times the SO-Nets' doubts about each mask; their doubt map in the pixel map);
        # an object is on the "look here" list when its confidence is below
        # ``uncertain_below`` (model card)
        unc = dict(self.meta.get("uncertainty") or {})
        self.uncertainty_estimator = str(unc.get("estimator", "leaves"))
        self.uncertainty_temperature = float(unc.get("temperature", 0.03))
        self.uncertain_below = float(unc.get("uncertain_below", 0.5))
        cal = unc.get("calibration")  # "evidence": (a, b) of sigmoid(a · ln p + b), fitted on validation
        self.uncertainty_calibration = tuple(float(v) for v in cal) if cal else None

    @property
    def device(self) -> str:
        return str(self._device)

    @property
    def config(self) -> NetConfig:
        return self.nets.cfg

    @property
    def licence(self) -> dict:
        """What these weights' licence allows: ``{"commercial_use": bool | None, "terms": str}``."""
        return licence_of(self.meta)

    @staticmethod
    def shipped_weights() -> list[dict]:
        """The checkpoints shipped with the package (the names ``load`` takes), each with its licence."""
        return shipped_checkpoints(WEIGHTS_DIR, DEFAULT_WEIGHTS)

    @classmethod
    def load(cls, weights: Union[str, Path, None] = None, device: str = "auto",
             threads: Optional[int] = None) -> "Refiner":
        """The shipped checkpoint by default (random initialisation, with a warning, if none is
        shipped); a checkpoint path, or the name of a checkpoint shipped beside it (``"rice_v1_geo"``:
        ``weights/rice_v1_geo.pt``), otherwise. ``threads`` sets torch's intra-op thread count."""
        if threads:
            torch.set_num_threads(int(threads))
        dev = resolve_device(device)
        path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
        if weights is not None and not path.exists() and path.name == str(weights) and path.suffix in ("", ".pt"):
            shipped = WEIGHTS_DIR / path.with_suffix(".pt").name
            path = shipped if shipped.is_file() else path
        if path.is_file():
            nets, meta = load_checkpoint(path)
            digest = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
            version = f"{meta.get('name', path.stem)}@{digest}"
        elif weights is not None:
            raise FileNotFoundError(f"weights not found: {path}")
        else:
            warnings.warn(f"no shipped weights at {path}: using randomly initialised networks", RuntimeWarning)
            torch.manual_seed(0)
            nets, meta = RiceNets(NetConfig()), {}
            version = "random-init"
        return cls(nets, dev, version, meta)

    # ------------------------------------------------------------------ the worker's GPU hooks
    @staticmethod
    def bind_device(device: str) -> Optional[str]:
        """Make ``device`` this process's current CUDA device (``torch.cuda.set_device``), so that
        every implicit-device call (a ``torch.cuda.*`` call without a device, a library's scratch
        buffers, the caching allocator) lands on this worker's GPU and no context is made on
        GPU 0 by accident. The service's worker calls it before :meth:`load`. Returns a description
        (None for the CPU)."""
        if device in (None, "", "auto", "cpu"):
            return None
        dev = resolve_device(device)
        if dev.type != "cuda":
            return None
        index = 0 if dev.index is None else dev.index
        torch.cuda.set_device(index)
        return f"cuda:{index} ({torch.cuda.get_device_name(index)})"

    def warm_up(self) -> float:
        """One real inference on a small built-in frame (every network, every kernel shape family
        once), so that cuDNN / cuBLAS set-up and the allocator's first blocks are paid before the
        first request. Seconds spent."""
        t = time.perf_counter()
        frame, initial = warm_up_frame()
        self.refine(frame, initial, params=RefineParams(seed=0, iterations=1, branch=2))
        self.assess(frame, initial)
        self._synchronize()
        # the deadline's cost estimates are learned per request: the warm-up (a tiny frame, one-off
        # set-up costs) is no request
        for costs in (self._doubt_costs, self._after_costs, self._root_costs, self._expansion_costs,
                      self._backbone_costs):
            costs.clear()
        return time.perf_counter() - t

    def release_memory(self) -> None:
        """After an out-of-memory error (the failed request's tensors already freed by the caller):
        return the CUDA caching allocator's unused blocks to the driver."""
        import gc

        gc.collect()
        if self._device.type == "cuda":
            torch.cuda.synchronize(self._device)
            torch.cuda.empty_cache()

    def _synchronize(self) -> None:
        if self._device.type == "cuda":
            torch.cuda.synchronize(self._device)

    def _uncertainty_graphs(self, tree) -> tuple[list, Optional[np.ndarray]]:
        """The graphs (and weights) the uncertainty map and object confidences are taken over."""
        return estimator_graphs(tree, self.uncertainty_estimator, self.uncertainty_temperature)

    # ------------------------------------------------------------------ refine
    def refine(self, frame: Frame, initial_labels: np.ndarray, foreground: Optional[np.ndarray] = None,
               params: Optional[RefineParams] = None,
               should_stop: Optional[Callable[[], bool]] = None, keep_tree: bool = False) -> RefineResult:
        """Refine ``initial_labels`` (integer H×W, 0 = background) of ``frame``.

        ``foreground`` (bool H×W) feeds the Add operation; without it the table-plane
        foreground is estimated from the point cloud. An all-zero ``initial_labels`` is valid:
        the search starts from the background-only graph and only Add can find objects.
        ``should_stop()`` is polled before every expansion: when it returns True the search ends
        and the best graph so far is returned, flagged partial (as when ``params.deadline_ms`` passes). numpy's BLAS runs
        single-threaded meanwhile (see ``rice_engine.blas``).
        """
        with single_threaded_blas():
            return self._refine(frame, initial_labels, foreground, params, should_stop, keep_tree)

    def _refine(self, frame: Frame, initial_labels: np.ndarray, foreground: Optional[np.ndarray],
                params: Optional[RefineParams], should_stop: Optional[Callable[[], bool]],
                keep_tree: bool) -> RefineResult:
        t0 = time.perf_counter()
        params = self.resolve_params(params, estimated_foreground=foreground is None)
        initial, foreground, xyz, valid = self._check_inputs(frame, initial_labels, foreground, "initial")
        hw = initial.shape
        deadline = t0 + params.deadline_ms / 1000.0 if params.deadline_ms is not None else None
        timings: dict[str, float] = {}

        t = time.perf_counter()
        given_foreground = foreground is not None
        # the Add op's regions, and where the outline term measures (off the foreground: Score does the same)
        if foreground is None and ("add" in params.ops or params.outline_weight > 0):
            foreground = self._estimate_foreground(xyz, valid)
        timings["foreground"] = time.perf_counter() - t

        t = time.perf_counter()
        root = SegGraph.from_labels(initial, params.min_size, self.config.edge_distance)
        notes: list[str] = []
        n_in = int(np.count_nonzero(np.unique(initial)))
        if len(root.masks) < n_in:
            notes.append(f"{n_in - len(root.masks)} of {n_in} initial masks are smaller than "
                         f"params.min_size={params.min_size} px and were dropped")
        if given_foreground and params.foreground_gate > 0:
            root, gated = gate_by_foreground(root, foreground, params.foreground_gate)
            if gated:
                notes.append(f"{gated} of {n_in} initial masks have less than {params.foreground_gate:.0%} of their "
                             f"pixels in the given foreground (params.foreground_gate) and were dropped as background")
        timings["graph"] = time.perf_counter() - t

        doubts_s, after_per_graph = self.post_search_estimate()
        # the doubts' time off the search's deadline; the uncertainty's grows with the tree, so the search
        # counts it per graph as the tree grows
        search_deadline = deadline - doubts_s if deadline is not None else None
        # what the backbone (per pixel), the root's scoring (per graph node) and an expansion cost on recent
        # frames: under a deadline none of them starts when it would end late. The backbone and the root's
        # scoring are skipped only when even their fastest recent run would not fit (skipping teaches
        # nothing new, so each skip also lowers the estimate: a machine that got faster is tried again)
        root_estimate = min(self._root_costs, default=0.0) * root.num_nodes if params.use_sgs else 0.0
        backbone_estimate = min(self._backbone_costs, default=0.0) * initial.size
        if (search_deadline is not None
                and time.perf_counter() + DEADLINE_SAFETY * (backbone_estimate + root_estimate) >= search_deadline):
            enc, tree = None, unscored_root(root)  # no time for the networks: the initial as it is, partial
            timings["backbone"] = timings["tree"] = 0.0
            if self._backbone_costs:
                self._backbone_costs.append(0.9 * min(self._backbone_costs))
            if self._root_costs:
                self._root_costs.append(0.9 * min(self._root_costs))
        else:
            enc = FrameEncoder(self.nets, frame.rgb, xyz, device=self._device, cache=params.cache,
                               chunk=self.chunk, sync_timers=self.sync_timers)
            timings["backbone"] = enc.backbone_time
            self._backbone_costs.append(enc.backbone_time / initial.size)
            ctx = OpContext(enc, params, foreground)
            t = time.perf_counter()
            tree = build_tree(ctx, root, np.random.default_rng(params.seed), search_deadline,
                              should_stop=should_stop, root_estimate_s=root_estimate,
                              expansion_estimate_s=_median(self._expansion_costs),
                              post_s_per_graph=after_per_graph)
            if tree.root_s > 0:
                self._root_costs.append(tree.root_s / root.num_nodes)
            if tree.expansion_s > 0:
                self._expansion_costs.append(tree.expansion_s)
            timings["tree"] = time.perf_counter() - t
            timings["encoder"] = enc.net_time  # Node Encoder streams + heads + SplitNet decoder, all crops
            timings.update(enc.timers)

        t = time.perf_counter()
        best = tree.nodes[tree.best(params.use_sgs)]
        n_graphs = len(tree.nodes) + len(tree.rejected)
        late = deadline is not None and time.perf_counter() + doubts_s + after_per_graph * n_graphs >= deadline
        if tree.partial or late:  # no time left for the doubts: the estimator falls back to "scored"
            doubts, doubt_map = None, None
        else:
            doubts, doubt_map = ctx.mask_doubts(best.graph)
        timings["doubts"] = time.perf_counter() - t
        t = time.perf_counter()
        graphs, weights = self._uncertainty_graphs(tree)
        contour_mean, uncertainty = contour_statistics(graphs, weights)
        evidence = self.uncertainty_estimator == "evidence" and doubts is not None
        if evidence:
            uncertainty = doubted_uncertainty(uncertainty, doubt_map)
        labels = np.zeros(hw, dtype=np.uint16)
        objects: list[ObjectInfo] = []
        for i, m in enumerate(best.graph.masks, start=1):
            d = doubts[i - 1] if doubts is not None else ()
            m.paint(labels, i)
            y0, x0, y1, x1 = m.box
            conf = object_confidence(m, graphs, weights=weights)
            if evidence:
                conf = doubted_confidence(conf, d, self.uncertainty_calibration)
            objects.append(ObjectInfo(i, m.area, (x0, y0, x1, y1), conf, m.origin,
                                      uncertain=conf < self.uncertain_below,
                                      doubts={k: float(v) for k, v in zip(DOUBT_KINDS, d)}))
        timings["uncertainty"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t0
        if doubts is not None:
            self._doubt_costs.append(timings["doubts"])
        self._after_costs.append(timings["uncertainty"] / max(1, n_graphs))
        if tree.partial and tree.root_s == 0 and params.use_sgs:
            notes.append("no time left to score the initial segmentation before the deadline: it is returned "
                         "as it was (score 0)")
        elif tree.partial:
            notes.append("stopped early (deadline or cancellation): best graph found so far")
        if doubts is None and self.uncertainty_estimator == "evidence":
            notes.append("no time left for the SO-Nets' doubts: confidences and uncertainty are the search's "
                         "alone (estimator 'scored'), objects carry no doubts")
        if n_in == 0:
            notes.append("the initial segmentation was empty (every pixel 0) and nothing was added"
                         if not objects else f"the initial segmentation was empty; {len(objects)} objects "
                                             "were added from the foreground")
        return RefineResult(labels=labels, uncertainty=uncertainty, contour_mean=contour_mean, objects=objects,
                            score=best.score, stats=tree.stats, timings=timings, partial=tree.partial,
                            notes=notes, model_version=self.version, tree=tree if keep_tree else None,
                            doubt_map=doubt_map)

    def post_search_estimate(self) -> tuple[float, float]:
        """What the work after the search is expected to take: the doubts (seconds) and the uncertainty
        map with the objects (seconds per graph of the tree), the largest of the last requests'
        (0 before the first)."""
        return max(self._doubt_costs, default=0.0), max(self._after_costs, default=0.0)

    # ------------------------------------------------------------------ score
    def score(self, frame: Frame, labels: np.ndarray, foreground: Optional[np.ndarray] = None) -> float:
        """SGS-Net's estimate in [0, 1] of the quality of ``labels`` (see :meth:`assess`)."""
        return self.assess(frame, labels, foreground).score

    def assess(self, frame: Frame, labels: np.ndarray, foreground: Optional[np.ndarray] = None,
               min_size: Optional[int] = None) -> ScoreResult:
        """Score a segmentation without refining it.

        ``labels``: integer H×W, 0 = background, any other id = one object (all 0 is valid: the
        background-only graph is scored). Returns SGS-Net's estimate of the quality of ``labels``
        against the unknown ground truth (its training target, ``meta.score_target``: 0.5·Fn + 0.5·Fn@.75
        for the shipped weights, the paper's 0.8·F + 0.2·F@.75 otherwise), less the checkpoint's seam and outline
        terms (``RefineParams.seam_weight``, ``outline_weight``: the score the search compares); DeleteNet's keep probability per mask (under
        its input id) and the Add op's candidates: foreground regions no mask covers, from
        ``foreground`` (bool H×W) or, without it, the table-plane estimate. Masks under
        ``min_size`` px (default ``RefineParams().min_size``) are left out of the scored graph and
        listed with ``keep=None``.
        """
        with single_threaded_blas():
            return self._assess(frame, labels, foreground, min_size)

    def _assess(self, frame: Frame, labels: np.ndarray, foreground: Optional[np.ndarray],
                min_size: Optional[int]) -> ScoreResult:
        from scipy import ndimage

        from .tree import score_graphs

        t0 = time.perf_counter()
        params = self.resolve_params(RefineParams(min_size=RefineParams.min_size if min_size is None else min_size))
        labels, foreground, xyz, valid = self._check_inputs(frame, labels, foreground, "labels")
        hw = labels.shape
        timings: dict[str, float] = {}
        notes: list[str] = []

        t = time.perf_counter()
        if foreground is None:
            foreground = self._estimate_foreground(xyz, valid)
            if foreground is None:
                notes.append("no foreground given and no table plane found: missed regions were not searched")
        timings["foreground"] = time.perf_counter() - t

        t = time.perf_counter()
        graph = SegGraph.from_labels(labels, params.min_size, self.config.edge_distance)
        # the input ids, in increasing order, with area and box (x0, y0, x1, y1); from_labels keeps
        # those with area ≥ min_size in this order, so graph.masks[k] belongs to the k-th kept id
        ids = np.unique(labels)
        ids = ids[ids != 0]
        inputs: list[tuple[int, int, tuple[int, int, int, int]]] = []
        if ids.size:
            lut = np.zeros(int(ids.max()) + 1, dtype=np.int32)
            lut[ids] = np.arange(1, ids.size + 1)
            dense = lut[labels]
            areas = np.bincount(dense.ravel(), minlength=ids.size + 1)
            for k, sl in enumerate(ndimage.find_objects(dense, max_label=ids.size), start=1):
                inputs.append((int(ids[k - 1]), int(areas[k]),
                               (int(sl[1].start), int(sl[0].start), int(sl[1].stop), int(sl[0].stop))))
        kept = [i for i, (_, area, _) in enumerate(inputs) if area >= params.min_size]
        assert len(kept) == len(graph.masks)
        timings["graph"] = time.perf_counter() - t

        enc = FrameEncoder(self.nets, frame.rgb, xyz, device=self._device, cache=True, chunk=self.chunk,
                           sync_timers=self.sync_timers)
        timings["backbone"] = enc.backbone_time
        ctx = OpContext(enc, params, foreground)
        score = score_graphs(ctx, [graph], [enc.new_scope()], expandable=False)[0]
        keep = 1.0 - ctx.delete_proposals(graph, None).scores
        add = ctx.add_proposals(graph, None)
        timings["encoder"] = enc.net_time
        timings.update(enc.timers)

        keep_of = {i: float(p) for i, p in zip(kept, keep)}
        objects = [ScoredObject(oid, area, bbox, keep_of.get(i)) for i, (oid, area, bbox) in enumerate(inputs)]
        small = len(inputs) - len(kept)
        if small:
            notes.append(f"{small} of {len(inputs)} masks are smaller than min_size={params.min_size} px: not scored "
                         "(keep is null) and left out of the scored graph (their pixels count as background)")
        missed_labels = np.zeros(hw, dtype=np.uint16)
        missed: list[MissedRegion] = []
        for j, (m, p) in enumerate(zip(add.payloads, add.scores), start=1):
            m.paint(missed_labels, j)
            y0, x0, y1, x1 = m.box
            missed.append(MissedRegion(j, m.area, (x0, y0, x1, y1), float(p)))
        timings["total"] = time.perf_counter() - t0
        return ScoreResult(score=float(score), objects=objects, missed=missed, missed_labels=missed_labels,
                           notes=notes, timings=timings, model_version=self.version)

    @staticmethod
    def _check_inputs(frame: Frame, labels: np.ndarray, foreground: Optional[np.ndarray], field: str
                      ) -> tuple[np.ndarray, Optional[np.ndarray], np.ndarray, np.ndarray]:
        """(labels uint16 H×W, foreground bool H×W or None, xyz float32 H×W×3, valid bool H×W);
        raises InputError naming the field."""
        if not isinstance(frame, Frame):
            raise InputError("frame", f"expected rice_engine.Frame, got {type(frame).__name__}")
        hw = (frame.height, frame.width)
        labels = validate_labels(labels, hw, field)
        if foreground is not None:
            if not isinstance(foreground, np.ndarray) or foreground.ndim != 2 or foreground.shape != hw:
                got = foreground.shape if isinstance(foreground, np.ndarray) else type(foreground).__name__
                raise InputError("foreground", f"expected a bool array of shape {hw}, got {got}")
            foreground = np.asarray(foreground).reshape(hw).astype(bool)
        xyz = frame.point_cloud()
        valid = np.isfinite(xyz).all(axis=2) & (xyz[..., 2] > 0)
        if not valid.any():
            raise InputError("depth", "no valid depth in the frame (all zero, NaN or out of range)")
        return labels, foreground, xyz, valid

    def resolve_params(self, params: Optional[RefineParams] = None, estimated_foreground: bool = False) -> RefineParams:
        """Validated params with the model's defaults filled in (threshold, margins, cut step).
        ``estimated_foreground``: the Add op will use the engine's table-plane estimate (no
        foreground given), which takes the checkpoint's stricter add margin if it has one."""
        import dataclasses

        params = (params or RefineParams()).validate()
        if params.threshold is None:
            params = dataclasses.replace(params, threshold=self.default_threshold)
        if params.margin is None:
            params = dataclasses.replace(params, margin=self.default_margin)
        if params.add_margin is None:
            add = self.default_add_margin
            if estimated_foreground and self.default_add_margin_estimated is not None:
                add = self.default_add_margin_estimated
            params = dataclasses.replace(params, add_margin=float(params.margin if add is None else add))
        for name in ("merge_margin", "delete_margin"):
            if getattr(params, name) is None:
                own = getattr(self, f"default_{name}")
                params = dataclasses.replace(params, **{name: float(params.margin if own is None else own)})
        if params.min_cut_step is None:
            params = dataclasses.replace(params, min_cut_step=self.default_min_cut_step)
        if params.seam_weight is None:
            params = dataclasses.replace(params, seam_weight=self.default_seam_weight)
        if params.outline_weight is None:
            params = dataclasses.replace(params, outline_weight=self.default_outline_weight)
        return params

    @staticmethod
    def _estimate_foreground(xyz: np.ndarray, valid: np.ndarray) -> Optional[np.ndarray]:
        from .geometry import fit_table_plane, foreground_mask

        plane = fit_table_plane(xyz, valid, max_points=8000)  # refined on all points afterwards
        if plane is None:
            return None
        return foreground_mask(xyz, plane, valid=valid)


def _median(xs) -> float:
    """The median of ``xs`` (0 when empty)."""
    return float(np.median(list(xs))) if len(xs) else 0.0
