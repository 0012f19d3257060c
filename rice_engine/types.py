"""Data types that cross every boundary: frames, refinement parameters, results.

Conventions (DESIGN.md): RGB uint8 H×W×3 in RGB order; depth float32 metres
H×W with 0 or NaN invalid; point cloud float32 H×W×3 metres in the camera frame
(x right, y down, z forward); labels uint16 H×W, 0 = background.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

ALL_OPS: tuple[str, ...] = ("split", "merge", "delete", "add")


class InputError(ValueError):
    """A client-side input problem; ``field`` names the offending input."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


def _describe(a: Any) -> str:
    if isinstance(a, np.ndarray):
        return f"array of shape {a.shape} and dtype {a.dtype}"
    return f"{type(a).__name__}"


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera intrinsics in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise InputError(f"intrinsics.{name}", f"expected a number, got {v!r}") from None
            if not np.isfinite(fv):
                raise InputError(f"intrinsics.{name}", f"expected a finite number, got {v!r}")
            object.__setattr__(self, name, fv)
        if self.fx <= 0 or self.fy <= 0:
            raise InputError("intrinsics", f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    def to_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Intrinsics":
        if not isinstance(d, dict):
            raise InputError("intrinsics", f"expected an object with fx, fy, cx, cy, got {type(d).__name__}")
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise InputError("intrinsics", f"missing {', '.join(missing)}")
        return cls(d["fx"], d["fy"], d["cx"], d["cy"])

    @classmethod
    def from_fov(cls, width: int, height: int, vertical_fov_deg: float) -> "Intrinsics":
        """Square pixels, principal point at the image centre."""
        f = (height / 2.0) / np.tan(np.deg2rad(vertical_fov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


@dataclass
class Frame:
    """One RGB-D observation: RGB plus depth (with intrinsics) or a point cloud.

    ``depth`` is float32 metres (0/NaN invalid); ``xyz`` an organized point
    cloud. If only depth is given, ``intrinsics`` are required and the point
    cloud is computed on first use (``Frame.point_cloud()``).
    """

    rgb: np.ndarray
    depth: Optional[np.ndarray] = None
    xyz: Optional[np.ndarray] = None
    intrinsics: Optional[Intrinsics] = None

    def __post_init__(self) -> None:
        rgb = self.rgb
        if not isinstance(rgb, np.ndarray):
            raise InputError("rgb", f"expected a uint8 H×W×3 array, got {_describe(rgb)}")
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise InputError("rgb", f"expected shape H×W×3, got {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise InputError("rgb", f"expected dtype uint8, got {rgb.dtype}")
        if rgb.shape[0] < 8 or rgb.shape[1] < 8:
            raise InputError("rgb", f"image too small: {rgb.shape[1]}×{rgb.shape[0]} (minimum 8×8)")
        h, w = rgb.shape[:2]
        if self.intrinsics is not None and not isinstance(self.intrinsics, Intrinsics):
            if isinstance(self.intrinsics, dict):
                self.intrinsics = Intrinsics.from_dict(self.intrinsics)
            else:
                raise InputError("intrinsics", f"expected Intrinsics, got {type(self.intrinsics).__name__}")
        if self.depth is None and self.xyz is None:
            raise InputError("depth", "a frame needs depth (with intrinsics) or xyz")
        if self.depth is not None:
            d = self.depth
            if not isinstance(d, np.ndarray):
                raise InputError("depth", f"expected a float32 H×W array, got {_describe(d)}")
            if d.ndim == 3 and d.shape[2] == 1:
                d = d[..., 0]
            if d.shape != (h, w):
                raise InputError("depth", f"expected shape {(h, w)} to match rgb, got {d.shape}")
            if not np.issubdtype(d.dtype, np.floating):
                raise InputError("depth", f"expected float metres, got dtype {d.dtype} (decode PNG millimetres with rice_engine.io)")
            self.depth = np.ascontiguousarray(d, dtype=np.float32)
            if self.xyz is None and self.intrinsics is None:
                raise InputError("intrinsics", "required with a depth image (to back-project it)")
        if self.xyz is not None:
            x = self.xyz
            if not isinstance(x, np.ndarray):
                raise InputError("xyz", f"expected a float32 H×W×3 array, got {_describe(x)}")
            if x.shape != (h, w, 3):
                raise InputError("xyz", f"expected shape {(h, w, 3)} to match rgb, got {x.shape}")
            if not np.issubdtype(x.dtype, np.floating):
                raise InputError("xyz", f"expected float metres, got dtype {x.dtype}")
            self.xyz = np.ascontiguousarray(x, dtype=np.float32)

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    def point_cloud(self) -> np.ndarray:
        """float32 H×W×3, invalid points are 0. Computed once from depth if needed."""
        if self.xyz is None:
            from .geometry import depth_to_xyz

            assert self.depth is not None and self.intrinsics is not None
            self.xyz = depth_to_xyz(self.depth, self.intrinsics)
        return self.xyz

    def valid_depth(self) -> np.ndarray:
        """bool H×W: pixels with a usable 3-D point."""
        xyz = self.point_cloud()
        return np.isfinite(xyz).all(axis=2) & (xyz[..., 2] > 0)


def validate_labels(labels: Any, shape: tuple[int, int], field: str = "initial") -> np.ndarray:
    """Check an instance label image against the frame; returns it as uint16 H×W."""
    if not isinstance(labels, np.ndarray):
        raise InputError(field, f"expected an integer H×W array, got {_describe(labels)}")
    if labels.ndim == 3 and labels.shape[2] == 1:
        labels = labels[..., 0]
    if labels.ndim != 2:
        raise InputError(field, f"expected a single-channel H×W label image, got shape {labels.shape}")
    if labels.shape != tuple(shape):
        raise InputError(field, f"expected shape {tuple(shape)} to match rgb, got {labels.shape}")
    if labels.dtype == bool or not np.issubdtype(labels.dtype, np.integer):
        raise InputError(field, f"expected integer labels, got dtype {labels.dtype}")
    if labels.size and (labels.min() < 0 or labels.max() > 65535):
        raise InputError(field, "label ids must lie in 0..65535")
    return labels.astype(np.uint16, copy=False)


def relabel_sequential(labels: np.ndarray) -> np.ndarray:
    """uint16 H×W with ids 1..N in order of first appearance in sorted id order; 0 kept."""
    ids = np.unique(labels)
    ids = ids[ids != 0]
    lut = np.zeros(int(labels.max()) + 1 if labels.size else 1, dtype=np.uint16)
    lut[ids] = np.arange(1, len(ids) + 1, dtype=np.uint16)
    return lut[labels]


@dataclass
class RefineParams:
    """Sample-tree parameters (paper appendix defaults)."""

    iterations: int = 3  # K
    branch: int = 3  # B
    perturbations: int = 3
    threshold: Optional[float] = None  # None: the checkpoint's calibrated value (paper: 0.7)
    max_nodes: int = 350
    max_edges: int = 1750
    deadline_ms: Optional[float] = None
    seed: int = 0
    cache: bool = True
    ops: tuple[str, ...] = ALL_OPS
    min_size: int = 250  # pixels; smaller pieces are dropped
    use_sgs: bool = True  # False: the ablation "SO-Nets only" (every child kept)
    # a child is kept only if SGS-Net scores it more than ``margin`` above its parent;
    # None: the checkpoint's calibrated value (0 for checkpoints that carry none: the paper's rule)
    margin: Optional[float] = None
    # the same for children made by the Add op (SGS-Net scores added masks too high on real
    # frames: fragments of objects, unlabelled clutter); None: the checkpoint's (else ``margin``)
    add_margin: Optional[float] = None
    # the same for children made by the Merge and Delete ops; None: the checkpoint's (else ``margin``)
    merge_margin: Optional[float] = None
    delete_margin: Optional[float] = None
    # a split is proposed only where the surfaces on the two sides of its cut lie at least this far
    # apart (metres: a depth step or a crease; a printed edge has none); None: the checkpoint's
    # calibrated value (0 = no check, for checkpoints that carry none)
    min_cut_step: Optional[float] = None
    # alternative cuts kept per mask (1: SplitNet's best cut only, the paper); with more, each
    # split child draws one of the mask's cuts, so leaves can disagree about how to cut it
    split_pool: int = 1
    # with a foreground from the caller: an initial mask with less than this share of its pixels
    # inside it is background and dropped before the search (0 = off); the caller's foreground
    # says where the objects are, as a segmenter's own foreground bounds its instances
    foreground_gate: float = 0.5

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> "RefineParams":
        def _int(name: str, lo: int, hi: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise InputError(f"params.{name}", f"expected an integer, got {v!r}")
            if not lo <= v <= hi:
                raise InputError(f"params.{name}", f"must lie in [{lo}, {hi}], got {v}")
            setattr(self, name, int(v))

        _int("iterations", 0, 1000)
        _int("branch", 1, 1000)
        _int("perturbations", 1, 1000)
        _int("max_nodes", 1, 10**7)
        _int("max_edges", 0, 10**8)
        _int("seed", 0, 2**63 - 1)
        _int("min_size", 1, 10**7)
        _int("split_pool", 1, 5)
        def _num(name: str, lo: float, hi: float, unit: str = "") -> None:  # optional number in [lo, hi]
            v = getattr(self, name)
            if v is None:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)):
                raise InputError(f"params.{name}", f"expected a number{unit}, got {v!r}")
            if not lo <= float(v) <= hi:
                raise InputError(f"params.{name}", f"must lie in [{lo:g}, {hi:g}]{unit}, got {v}")
            setattr(self, name, float(v))

        _num("threshold", 0.0, 1.0)
        _num("margin", -1.0, 1.0)
        _num("add_margin", -1.0, 1.0)
        _num("merge_margin", -1.0, 1.0)
        _num("delete_margin", -1.0, 1.0)
        _num("min_cut_step", 0.0, 1.0, " (metres)")
        if self.foreground_gate is None:
            raise InputError("params.foreground_gate", "expected a share in [0, 1] (0 = off), got None")
        _num("foreground_gate", 0.0, 1.0)
        if self.deadline_ms is not None:
            if isinstance(self.deadline_ms, bool) or not isinstance(self.deadline_ms, (int, float, np.floating)):
                raise InputError("params.deadline_ms", f"expected a number of milliseconds, got {self.deadline_ms!r}")
            if not np.isfinite(self.deadline_ms) or self.deadline_ms <= 0:
                raise InputError("params.deadline_ms", f"must be positive, got {self.deadline_ms}")
            self.deadline_ms = float(self.deadline_ms)
        if isinstance(self.ops, str):
            self.ops = (self.ops,)
        if not isinstance(self.ops, (tuple, list, set, frozenset)):
            raise InputError("params.ops", f"expected a list of operations from {list(ALL_OPS)}, got {self.ops!r}")
        ops = tuple(self.ops)
        bad = [o for o in ops if o not in ALL_OPS]
        if bad or not ops:
            raise InputError("params.ops", f"expected a non-empty subset of {list(ALL_OPS)}, got {list(ops)}")
        self.ops = tuple(o for o in ALL_OPS if o in ops)
        self.cache = bool(self.cache)
        self.use_sgs = bool(self.use_sgs)
        return self

    def margin_for(self, op: str) -> float:
        """How far SGS-Net must score a child made by ``op`` above its parent: the op's own margin
        (``add_margin``, ``merge_margin``, ``delete_margin``) if set, else ``margin`` (unset: 0, the
        paper's strict comparison)."""
        own = getattr(self, f"{op}_margin", None) if op in ("add", "merge", "delete") else None
        return float(own if own is not None else (self.margin or 0.0))

    def clamped(self, *, max_nodes: int, max_edges: int, max_deadline_ms: Optional[float],
                max_iterations: int = 10, max_branch: int = 10, max_perturbations: int = 10) -> tuple["RefineParams", list[str]]:
        """A copy within server limits, and a note for every field that was lowered."""
        p = dataclasses.replace(self)
        notes: list[str] = []
        for name, lim in (("max_nodes", max_nodes), ("max_edges", max_edges), ("iterations", max_iterations),
                          ("branch", max_branch), ("perturbations", max_perturbations)):
            if getattr(p, name) > lim:
                notes.append(f"params.{name} clamped from {getattr(p, name)} to the server maximum {lim}")
                setattr(p, name, lim)
        if max_deadline_ms is not None and (p.deadline_ms is None or p.deadline_ms > max_deadline_ms):
            if p.deadline_ms is not None:
                notes.append(f"params.deadline_ms clamped from {p.deadline_ms:g} to the server maximum {max_deadline_ms:g}")
            p.deadline_ms = float(max_deadline_ms)
        return p, notes

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["ops"] = list(self.ops)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RefineParams":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError("params", f"unknown field(s) {unknown}; known: {sorted(names)}")
        return cls(**d)


@dataclass
class ObjectInfo:
    id: int
    area: int
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive)
    # (weighted) share of the graphs the uncertainty is taken over that hold this mask (IoU ≥ 0.9):
    # the tree's leaves (paper) or every graph SGS-Net weighed (see Refiner._uncertainty_graphs)
    confidence: float
    op: str  # "initial", "split", "merge", "add"
    uncertain: bool = False  # on the "look here" list: confidence below the checkpoint's threshold
    # the SO-Nets' doubts, each a probability that this op would fix the mask: "delete" (DeleteNet:
    # not an object), "split" (SplitNet's best cut: two objects or more), "merge" (part of a
    # touching mask); empty when not computed
    doubts: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "area": self.area, "bbox": list(self.bbox), "confidence": self.confidence,
                "op": self.op, "uncertain": self.uncertain, "doubts": dict(self.doubts)}


@dataclass
class ScoredObject:
    """One mask of a scored segmentation, under its input id."""

    id: int  # the label id in the input image
    area: int
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive)
    keep: Optional[float]  # 1 − DeleteNet's delete probability; None: smaller than min_size, not scored

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "area": self.area, "bbox": list(self.bbox), "keep": self.keep}


@dataclass
class MissedRegion:
    """A candidate of the Add operation: foreground that no mask covers."""

    id: int  # its value in ``ScoreResult.missed_labels`` (1..M)
    area: int
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive)
    keep: float  # DeleteNet's probability that it is an object (1 − delete probability)

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "area": self.area, "bbox": list(self.bbox), "keep": self.keep}


@dataclass
class ScoreResult:
    """``Refiner.assess``: SGS-Net's estimate of a segmentation's quality, with per-object detail.

    ``score`` estimates 0.8·F + 0.2·F@.75 of the segmentation against the unknown ground truth
    (what SGS-Net regresses), in [0, 1]. ``objects`` lists every input id in increasing order;
    masks smaller than ``min_size`` carry ``keep=None`` and are left out of the scored graph (their
    pixels count as background). ``missed`` are the Add op's candidates (only with a given or
    estimated foreground), painted 1..M in ``missed_labels`` (uint16 H×W, 0 elsewhere).
    """

    score: float
    objects: list[ScoredObject] = field(default_factory=list)
    missed: list[MissedRegion] = field(default_factory=list)
    missed_labels: Optional[np.ndarray] = None  # uint16 H×W
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    model_version: str = ""

    def summary(self) -> dict[str, Any]:
        """Everything but the arrays, JSON-ready."""
        return {
            "score": self.score,
            "num_objects": len(self.objects),
            "objects": [o.to_dict() for o in self.objects],
            "missed": [m.to_dict() for m in self.missed],
            "notes": self.notes,
            "timings": self.timings,
            "model_version": self.model_version,
        }


@dataclass
class TreeStats:
    graphs: int = 0
    nodes: int = 0
    edges: int = 0
    expansions: int = 0
    accepted: int = 0
    rejected: int = 0
    failed: int = 0
    leaves: int = 0
    depth: int = 0
    budget_exhausted: bool = False
    cache_hits: int = 0
    cache_misses: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class RefineResult:
    labels: np.ndarray  # uint16 H×W, ids 1..N
    uncertainty: np.ndarray  # float32 H×W in [0, 1]
    contour_mean: np.ndarray  # float32 H×W in [0, 1]
    objects: list[ObjectInfo] = field(default_factory=list)
    score: float = 0.0
    stats: TreeStats = field(default_factory=TreeStats)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    partial: bool = False
    notes: list[str] = field(default_factory=list)
    model_version: str = ""
    tree: Any = field(default=None, repr=False, compare=False)  # the SampleTree, with keep_tree=True
    # float32 H×W, where the SO-Nets doubt the result: SplitNet's boundary probability inside each
    # refined mask, DeleteNet's p(object) on the foreground no mask covers (the Add op's candidates)
    doubt_map: Optional[np.ndarray] = field(default=None, repr=False, compare=False)

    def summary(self) -> dict[str, Any]:
        """Everything but the arrays, JSON-ready."""
        return {
            "num_objects": len(self.objects),
            "objects": [o.to_dict() for o in self.objects],
            "score": self.score,
            "stats": self.stats.to_dict(),
            "timings": self.timings,
            "partial": self.partial,
            "notes": self.notes,
            "model_version": self.model_version,
        }
