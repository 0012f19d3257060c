"""``Refiner``: load the networks once, refine segmentations of frames.

    from rice_engine import Frame, Intrinsics, Refiner, RefineParams
    r = Refiner.load()                       # shipped weights, GPU if present
    res = r.refine(frame, initial_labels)    # RefineResult
"""

from __future__ import annotations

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
from .nets.config import NetConfig
from .nets.model import RiceNets, load_checkpoint
from .ops.graph_ops import OpContext
from .tree import build_tree
from .types import Frame, InputError, ObjectInfo, RefineParams, RefineResult, validate_labels
from .uncertainty import contour_statistics, object_confidence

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


class Refiner:
    def __init__(self, nets: RiceNets, device: torch.device, version: str, meta: Optional[dict] = None):
        self.nets = nets.to(device).eval()
        self.nets.backbone.modality_tuning = False  # inference uses the pretrained backbone (paper)
        self._device = device
        self.version = version
        self.meta = meta or {}
        self.chunk = 8 if device.type == "cpu" else 32  # crops per network call (fixed: see encoding.py)
        # SO-Net score threshold used when a request leaves it unset: calibrated per checkpoint
        # on a validation split (model card); the paper's 0.7 for checkpoints that carry none
        self.default_threshold = float(self.meta.get("threshold", 0.7))

    @property
    def device(self) -> str:
        return str(self._device)

    @property
    def config(self) -> NetConfig:
        return self.nets.cfg

    @classmethod
    def load(cls, weights: Union[str, Path, None] = None, device: str = "auto",
             threads: Optional[int] = None) -> "Refiner":
        """The shipped checkpoint by default (random initialisation, with a warning, if none is
        shipped); a checkpoint path otherwise. ``threads`` sets torch's intra-op thread count."""
        if threads:
            torch.set_num_threads(int(threads))
        dev = resolve_device(device)
        path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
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

    # ------------------------------------------------------------------ refine
    def refine(self, frame: Frame, initial_labels: np.ndarray, foreground: Optional[np.ndarray] = None,
               params: Optional[RefineParams] = None,
               should_stop: Optional[Callable[[], bool]] = None, keep_tree: bool = False) -> RefineResult:
        """Refine ``initial_labels`` (integer H×W, 0 = background) of ``frame``.

        ``foreground`` (bool H×W) feeds the Add operation; without it the table-plane
        foreground is estimated from the point cloud. ``should_stop()`` is polled before every
        expansion: when it returns True the search ends and the best graph so far is returned,
        flagged partial (as when ``params.deadline_ms`` passes). numpy's BLAS runs
        single-threaded meanwhile (see ``rice_engine.blas``).
        """
        with single_threaded_blas():
            return self._refine(frame, initial_labels, foreground, params, should_stop, keep_tree)

    def _refine(self, frame: Frame, initial_labels: np.ndarray, foreground: Optional[np.ndarray],
                params: Optional[RefineParams], should_stop: Optional[Callable[[], bool]],
                keep_tree: bool) -> RefineResult:
        t0 = time.perf_counter()
        params = self.resolve_params(params)
        if not isinstance(frame, Frame):
            raise InputError("frame", f"expected rice_engine.Frame, got {type(frame).__name__}")
        hw = (frame.height, frame.width)
        initial = validate_labels(initial_labels, hw, "initial")
        if not initial.any():
            raise InputError("initial", "contains no objects (every pixel is 0)")
        if foreground is not None:
            if not isinstance(foreground, np.ndarray) or foreground.ndim != 2 or foreground.shape != hw:
                got = foreground.shape if isinstance(foreground, np.ndarray) else type(foreground).__name__
                raise InputError("foreground", f"expected a bool array of shape {hw}, got {got}")
            foreground = np.asarray(foreground).reshape(hw).astype(bool)
        xyz = frame.point_cloud()
        valid = np.isfinite(xyz).all(axis=2) & (xyz[..., 2] > 0)
        if not valid.any():
            raise InputError("depth", "no valid depth in the frame (all zero, NaN or out of range)")
        deadline = t0 + params.deadline_ms / 1000.0 if params.deadline_ms is not None else None
        timings: dict[str, float] = {}

        t = time.perf_counter()
        if foreground is None and "add" in params.ops:
            foreground = self._estimate_foreground(xyz, valid)
        timings["foreground"] = time.perf_counter() - t

        t = time.perf_counter()
        root = SegGraph.from_labels(initial, params.min_size, self.config.edge_distance)
        timings["graph"] = time.perf_counter() - t
        notes: list[str] = []
        n_in = int(len(np.unique(initial)) - 1)
        if len(root.masks) < n_in:
            notes.append(f"{n_in - len(root.masks)} of {n_in} initial masks are smaller than "
                         f"params.min_size={params.min_size} px and were dropped")

        enc = FrameEncoder(self.nets, frame.rgb, xyz, device=self._device, cache=params.cache, chunk=self.chunk)
        timings["backbone"] = enc.backbone_time
        ctx = OpContext(enc, params, foreground)
        t = time.perf_counter()
        tree = build_tree(ctx, root, np.random.default_rng(params.seed), deadline, should_stop=should_stop)
        timings["tree"] = time.perf_counter() - t
        timings["encoder"] = enc.net_time  # Node Encoder streams + heads + SplitNet decoder, all crops
        timings.update(enc.timers)

        t = time.perf_counter()
        best = tree.nodes[tree.best(params.use_sgs)]
        leaves = [tree.nodes[i].graph for i in tree.leaves()]
        contour_mean, uncertainty = contour_statistics(leaves)
        labels = np.zeros(hw, dtype=np.uint16)
        objects: list[ObjectInfo] = []
        for i, m in enumerate(best.graph.masks, start=1):
            m.paint(labels, i)
            y0, x0, y1, x1 = m.box
            objects.append(ObjectInfo(i, m.area, (x0, y0, x1, y1), object_confidence(m, leaves), m.origin))
        timings["uncertainty"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t0
        if tree.partial:
            notes.append("stopped early (deadline or cancellation): best graph found so far")
        return RefineResult(labels=labels, uncertainty=uncertainty, contour_mean=contour_mean, objects=objects,
                            score=best.score, stats=tree.stats, timings=timings, partial=tree.partial,
                            notes=notes, model_version=self.version, tree=tree if keep_tree else None)

    def resolve_params(self, params: Optional[RefineParams] = None) -> RefineParams:
        """Validated params with the model's defaults filled in (the threshold)."""
        import dataclasses

        params = (params or RefineParams()).validate()
        if params.threshold is None:
            params = dataclasses.replace(params, threshold=self.default_threshold)
        return params

    @staticmethod
    def _estimate_foreground(xyz: np.ndarray, valid: np.ndarray) -> Optional[np.ndarray]:
        from .geometry import fit_table_plane, foreground_mask

        plane = fit_table_plane(xyz, valid, max_points=8000)  # refined on all points afterwards
        if plane is None:
            return None
        return foreground_mask(xyz, plane, valid=valid)
