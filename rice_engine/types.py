"""Data types that cross every boundary: frames, refinement parameters, results.

Conventions (DESIGN.md): RGB uint8 H×W×3 in RGB order; depth float32 metres
H×W with 0 or NaN invalid; point cloud float32 H×W×3 metres in the camera frame
(x right, y down, z forward); labels uint16 H×W, 0 = background.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Any, Iterable, Optional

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


# --------------------------------------------------------------------------- back-projection (geometry.py re-exports it)
def depth_to_xyz(depth: np.ndarray, intrinsics: Intrinsics, min_depth: float = 0.05,
                 max_depth: float = 20.0) -> np.ndarray:
    """float32 H×W depth (metres) → float32 H×W×3 organized point cloud.

    X = (u − cx)·Z/fx, Y = (v − cy)·Z/fy, Z = depth, with u the column and v the
    row of the pixel. Invalid depth (0, negative, NaN, ±inf, or outside
    [min_depth, max_depth]) gives the point (0, 0, 0).
    """
    d = np.asarray(depth)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise InputError("depth", f"expected an H×W depth image, got shape {d.shape}")
    if not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
        raise InputError("depth", f"expected float metres, got dtype {d.dtype}")
    z = d.astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(z) & (z >= min_depth) & (z <= max_depth)
    z = np.where(ok, z, np.float32(0.0))
    h, w = z.shape
    u = (np.arange(w, dtype=np.float32) - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx)
    v = (np.arange(h, dtype=np.float32) - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy)
    xyz = np.empty((h, w, 3), dtype=np.float32)
    xyz[..., 0] = z * u[None, :]
    xyz[..., 1] = z * v[:, None]
    xyz[..., 2] = z
    return xyz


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
                raise InputError("depth", f"expected float metres, got dtype {d.dtype} (decode PNG millimetres with rice_engine.image_io)")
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


# --------------------------------------------------------------------------- the parameter schema
@dataclass(frozen=True)
class ParamSpec:
    """One tree / budget parameter as every surface sees it: ``RefineParams``'s field metadata.

    The REST model, the protobuf mapping, the CLI flags and the checks of the client and the
    viewer's form are derived from these (tests/test_param_schema.py holds every surface to them).
    """

    name: str
    kind: str  # int | float | bool | ops (a subset of ALL_OPS)
    default: Any  # the dataclass default (None: resolved later, see ``source``)
    doc: str  # what it does, one phrase (REST descriptions, CLI help)
    lo: Optional[float] = None  # bounds, inclusive (None: unbounded)
    hi: Optional[float] = None
    lo_open: bool = False  # ``lo`` itself is refused (deadline_ms > 0)
    # where the default comes from: paper (its appendix), checkpoint (None = the checkpoint's calibrated
    # value, ``fallback`` for a checkpoint that carries none), engine (this implementation), server (its limit)
    source: str = "paper"
    fallback: Any = None
    unit: str = ""  # px | m | ms
    wire: Optional[str] = "tree"  # where requests carry it: tree | budget | top (the request itself) | None (engine only)
    clamped: bool = False  # the server lowers larger values to its limit, with a note
    operating_point: bool = False  # a calibrated acceptance rule: ``rice eval`` runs the experiments at any value

    @property
    def flag(self) -> str:
        """The command-line flag: ``--min-cut-step``."""
        return "--" + self.name.replace("_", "-")

    @property
    def optional(self) -> bool:
        """None is a value (unset: resolved by the engine or the server)."""
        return self.default is None

    def range_text(self) -> str:
        def num(x: float) -> str:
            return "2**63 - 1" if x == 2**63 - 1 else f"{x:g}"

        if self.kind == "ops":
            return "a non-empty subset of " + ", ".join(ALL_OPS)
        if self.lo is None and self.hi is None:
            return ""
        if self.hi is None:
            return f"{'>' if self.lo_open else '>='} {num(self.lo)}"
        return f"in [{num(self.lo)}, {num(self.hi)}]"

    def default_text(self) -> str:
        if self.source == "checkpoint":
            fb = "" if self.fallback is None else f"; {self.fallback:g} for a checkpoint without one"
            return f"the checkpoint's calibrated value, see its model card{fb}"
        if self.default is None:
            return "none; a server applies its limit" if self.source == "server" else "none"
        if self.kind == "ops":
            return "all"
        if self.kind == "bool":
            return "true" if self.default else "false"
        return f"{self.default:g}" if isinstance(self.default, float) else str(self.default)

    def describe(self) -> str:
        """doc, range and default in one line (REST descriptions, CLI help)."""
        rng = self.range_text()
        unit = f" {self.unit}" if self.unit and rng and self.kind != "ops" else ""
        extra = "; clamped to the server's limit" if self.clamped else ""
        return f"{self.doc}" + (f"; {rng}{unit}" if rng else "") + f" (default: {self.default_text()}{extra})"


def _param(default: Any, kind: str, doc: str, **meta: Any) -> Any:
    """A ``RefineParams`` field with its schema metadata (see :class:`ParamSpec`)."""
    return field(default=default, metadata={"param": dict(kind=kind, doc=doc, **meta)})


THRESHOLD_FALLBACK = 0.7  # the paper's SO-Net threshold: for a checkpoint that carries no calibrated one


@dataclass
class RefineParams:
    """Sample-tree parameters (paper appendix defaults).

    Every field is declared once, here, with its range, the source of its default and its doc
    (``param_specs()``); the service's REST model, protobuf mapping and CLI flags derive from it.
    """

    iterations: int = _param(3, "int", "K, expansion iterations", lo=0, hi=1000, clamped=True)
    branch: int = _param(3, "int", "B, children per leaf", lo=1, hi=1000, clamped=True)
    perturbations: int = _param(3, "int", "operations per child", lo=1, hi=1000, clamped=True)
    threshold: Optional[float] = _param(None, "float", "SO-Net score a perturbation needs", lo=0, hi=1,
                                        source="checkpoint", fallback=THRESHOLD_FALLBACK, operating_point=True)
    max_nodes: int = _param(350, "int", "tree node budget: total graph nodes in the tree", lo=1, hi=10**7,
                            wire="budget", clamped=True)
    max_edges: int = _param(1750, "int", "tree edge budget: total graph edges in the tree", lo=0, hi=10**8,
                            wire="budget", clamped=True)
    deadline_ms: Optional[float] = _param(None, "float", "wall-clock budget; a partial result (the best graph "
                                          "so far) when it ends", lo=0, lo_open=True, unit="ms", wire="budget",
                                          source="server")
    seed: int = _param(0, "int", "same seed, same result", lo=0, hi=2**63 - 1, wire="top", source="engine")
    cache: bool = _param(True, "bool", "false: build and encode every graph from scratch (the reference "
                         "implementation's work pattern; same result, slower)", wire=None, source="engine")
    ops: tuple[str, ...] = _param(ALL_OPS, "ops", "the operations the tree samples")
    min_size: int = _param(250, "int", "minimum mask area; smaller pieces are dropped", lo=1, hi=10**7, unit="px",
                           source="engine")
    use_sgs: bool = _param(True, "bool", "false: the SO-Nets only ablation (every child kept)")
    # the acceptance rules, calibrated per checkpoint (its model card)
    margin: Optional[float] = _param(None, "float", "a child is kept only if SGS-Net scores it this much above its "
                                     "parent (0 = the paper's strict rule)", lo=-1, hi=1, source="checkpoint",
                                     fallback=0.0, operating_point=True)
    # SGS-Net scores added masks too high on real frames (fragments of objects, unlabelled clutter)
    add_margin: Optional[float] = _param(None, "float", "the same for children made by the Add op (shipped: 0.1 "
                                         "with a foreground, 1.0 = no adds when the engine estimates the "
                                         "foreground; else margin)", lo=-1, hi=1, source="checkpoint",
                                         operating_point=True)
    merge_margin: Optional[float] = _param(None, "float", "the same for children made by the Merge op (else "
                                           "margin)", lo=-1, hi=1, source="checkpoint", operating_point=True)
    delete_margin: Optional[float] = _param(None, "float", "the same for children made by the Delete op (else "
                                            "margin)", lo=-1, hi=1, source="checkpoint", operating_point=True)
    # a depth step or a crease; a printed edge has none
    min_cut_step: Optional[float] = _param(None, "float", "a split is proposed only where the surfaces on the two "
                                           "sides of its cut lie at least this far apart (0 = no check)", lo=0, hi=1,
                                           unit="m", source="checkpoint", fallback=0.0, operating_point=True)
    # a segmentation whose seams no surface evidence supports scores lower (boundary_evidence.unsupported_seams)
    seam_weight: Optional[float] = _param(None, "float", "SGS-Net's score is taken down by this much (logit units) "
                                          "per unit of unsupported seams per mask: boundaries between touching "
                                          "masks with no depth step or crease along them (0 = SGS-Net alone)",
                                          lo=0, hi=100, source="checkpoint", fallback=0.0, operating_point=True)
    # a mask whose outline against the background no surface evidence supports scores lower
    # (boundary_evidence.unsupported_outlines)
    outline_weight: Optional[float] = _param(None, "float", "SGS-Net's score is taken down by this much (logit "
                                             "units) per unit of unsupported outline per mask: boundaries between "
                                             "a mask and the uncovered background (more than 3 px off the search's "
                                             "foreground, whose uncovered part is objects still to add) with no "
                                             "depth step or crease along them, as a blob on a textured table has "
                                             "(0 = off)",
                                             lo=0, hi=100, source="checkpoint", fallback=0.0, operating_point=True)
    # a hole in the depth image (a sensor's shadow beside an object) is no object (ops.add.MIN_SEEN)
    add_min_seen: float = _param(0.1, "float", "Add candidates need depth on at least this share of their pixels "
                                 "(0 = off: regions the depth sensor does not see, such as black or transparent "
                                 "objects, can be added too)", lo=0, hi=1, source="engine", operating_point=True)
    # with more than one, each split child draws one of the mask's cuts
    split_pool: int = _param(1, "int", "alternative cuts kept per mask (1: SplitNet's best cut only, the paper); "
                             "more lets the tree's leaves disagree about a cut", lo=1, hi=5, source="engine",
                             operating_point=True)
    # the caller's foreground says where the objects are, as a segmenter's own foreground bounds its instances
    foreground_gate: float = _param(0.5, "float", "with a foreground from the caller: initial masks with less "
                                    "than this share of their pixels in it are dropped as background before the "
                                    "search (0 = off)", lo=0, hi=1, source="engine", operating_point=True)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> "RefineParams":
        """Check every field against its schema range (``param_specs()``); coerce to the declared type."""
        for s in param_specs():
            v = getattr(self, s.name)
            where = f"params.{s.name}"
            if s.kind == "int":
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                    raise InputError(where, f"expected an integer, got {v!r}")
                if not s.lo <= v <= s.hi:
                    raise InputError(where, f"must lie in [{s.lo}, {s.hi}], got {v}")
                setattr(self, s.name, int(v))
            elif s.kind == "float":
                unit = {"m": " (metres)", "ms": " of milliseconds"}.get(s.unit, "")
                if v is None:
                    if s.optional:
                        continue
                    raise InputError(where, f"expected a number {s.range_text()} (default {s.default_text()}), "
                                            "got None")
                if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)):
                    raise InputError(where, f"expected a number{unit}, got {v!r}")
                if s.lo_open:
                    if not np.isfinite(v) or v <= s.lo:
                        raise InputError(where, f"must be positive, got {v}")
                elif not s.lo <= float(v) <= s.hi:
                    raise InputError(where, f"must lie in [{s.lo:g}, {s.hi:g}]{unit}, got {v}")
                setattr(self, s.name, float(v))
            elif s.kind == "bool":
                setattr(self, s.name, bool(v))
            elif s.kind == "ops":
                if isinstance(v, str):
                    v = (v,)
                if not isinstance(v, (tuple, list, set, frozenset)):
                    raise InputError(where, f"expected a list of operations from {list(ALL_OPS)}, got {v!r}")
                ops = tuple(v)
                bad = [o for o in ops if o not in ALL_OPS]
                if bad or not ops:
                    raise InputError(where, f"expected a non-empty subset of {list(ALL_OPS)}, got {list(ops)}")
                setattr(self, s.name, tuple(o for o in ALL_OPS if o in ops))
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


@functools.lru_cache(maxsize=None)
def param_specs() -> tuple[ParamSpec, ...]:
    """The schema of every ``RefineParams`` field, in declaration order."""
    return tuple(ParamSpec(name=f.name, default=f.default, **f.metadata["param"]) for f in dataclasses.fields(RefineParams))


def param_spec(name: str) -> ParamSpec:
    """One field's schema; KeyError for a name ``RefineParams`` lacks."""
    for s in param_specs():
        if s.name == name:
            return s
    raise KeyError(name)


def add_param_flags(parser: Any, names: Iterable[str]) -> None:
    """One command-line flag per named ``RefineParams`` field (``min_cut_step`` → ``--min-cut-step``), its help
    from the schema; every default None (unset: the engine's, or the server's, default). A bool field gives
    ``--use-sgs`` / ``--no-use-sgs``; ``ops`` takes a comma-separated list. Read back with :func:`params_from_flags`."""
    import argparse

    for name in names:
        s = param_spec(name)
        help_ = s.describe().replace("%", "%%")
        if s.kind == "bool":
            parser.add_argument(s.flag, action=argparse.BooleanOptionalAction, default=None, help=help_)
        elif s.kind == "ops":
            parser.add_argument(s.flag, default=None, metavar="OP[,OP...]", help=help_ + "; comma-separated")
        else:
            parser.add_argument(s.flag, type=int if s.kind == "int" else float, default=None, help=help_)


def params_from_flags(args: Any, names: Iterable[str]) -> dict[str, Any]:
    """The named ``RefineParams`` fields the command line set (see :func:`add_param_flags`)."""
    out: dict[str, Any] = {}
    for name in names:
        v = getattr(args, name, None)
        if v is None:
            continue
        if param_spec(name).kind == "ops":
            v = tuple(o.strip() for o in str(v).split(",") if o.strip())
        out[name] = v
    return out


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

    ``score`` estimates the segmentation's quality against the unknown ground truth (what SGS-Net
    regresses, ``meta.score_target``: 0.5·Fn + 0.5·Fn@.75 for the shipped weights, the paper's
    0.8·F + 0.2·F@.75 otherwise), in [0, 1]. ``objects`` lists every input id in increasing order;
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
