from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Output(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    OUTPUT_UNSPECIFIED: _ClassVar[Output]
    LABELS: _ClassVar[Output]
    UNCERTAINTY: _ClassVar[Output]
    CONTOUR_MEAN: _ClassVar[Output]
OUTPUT_UNSPECIFIED: Output
LABELS: Output
UNCERTAINTY: Output
CONTOUR_MEAN: Output

class Image(_message.Message):
    __slots__ = ("encoding", "data", "dtype", "shape")
    class Encoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        ENCODING_UNSPECIFIED: _ClassVar[Image.Encoding]
        PNG: _ClassVar[Image.Encoding]
        JPEG: _ClassVar[Image.Encoding]
        RAW: _ClassVar[Image.Encoding]
    ENCODING_UNSPECIFIED: Image.Encoding
    PNG: Image.Encoding
    JPEG: Image.Encoding
    RAW: Image.Encoding
    class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        DTYPE_UNSPECIFIED: _ClassVar[Image.DType]
        UINT8: _ClassVar[Image.DType]
        UINT16: _ClassVar[Image.DType]
        FLOAT32: _ClassVar[Image.DType]
    DTYPE_UNSPECIFIED: Image.DType
    UINT8: Image.DType
    UINT16: Image.DType
    FLOAT32: Image.DType
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    encoding: Image.Encoding
    data: bytes
    dtype: Image.DType
    shape: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, encoding: _Optional[_Union[Image.Encoding, str]] = ..., data: _Optional[bytes] = ..., dtype: _Optional[_Union[Image.DType, str]] = ..., shape: _Optional[_Iterable[int]] = ...) -> None: ...

class Intrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ...) -> None: ...

class TreeParams(_message.Message):
    __slots__ = ("iterations", "branch", "perturbations", "threshold", "ops", "min_size", "use_sgs", "margin", "add_margin", "min_cut_step", "split_pool", "foreground_gate", "merge_margin", "delete_margin", "seam_weight", "add_min_seen", "outline_weight")
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    BRANCH_FIELD_NUMBER: _ClassVar[int]
    PERTURBATIONS_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    OPS_FIELD_NUMBER: _ClassVar[int]
    MIN_SIZE_FIELD_NUMBER: _ClassVar[int]
    USE_SGS_FIELD_NUMBER: _ClassVar[int]
    MARGIN_FIELD_NUMBER: _ClassVar[int]
    ADD_MARGIN_FIELD_NUMBER: _ClassVar[int]
    MIN_CUT_STEP_FIELD_NUMBER: _ClassVar[int]
    SPLIT_POOL_FIELD_NUMBER: _ClassVar[int]
    FOREGROUND_GATE_FIELD_NUMBER: _ClassVar[int]
    MERGE_MARGIN_FIELD_NUMBER: _ClassVar[int]
    DELETE_MARGIN_FIELD_NUMBER: _ClassVar[int]
    SEAM_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    ADD_MIN_SEEN_FIELD_NUMBER: _ClassVar[int]
    OUTLINE_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    iterations: int
    branch: int
    perturbations: int
    threshold: float
    ops: _containers.RepeatedScalarFieldContainer[str]
    min_size: int
    use_sgs: bool
    margin: float
    add_margin: float
    min_cut_step: float
    split_pool: int
    foreground_gate: float
    merge_margin: float
    delete_margin: float
    seam_weight: float
    add_min_seen: float
    outline_weight: float
    def __init__(self, iterations: _Optional[int] = ..., branch: _Optional[int] = ..., perturbations: _Optional[int] = ..., threshold: _Optional[float] = ..., ops: _Optional[_Iterable[str]] = ..., min_size: _Optional[int] = ..., use_sgs: _Optional[bool] = ..., margin: _Optional[float] = ..., add_margin: _Optional[float] = ..., min_cut_step: _Optional[float] = ..., split_pool: _Optional[int] = ..., foreground_gate: _Optional[float] = ..., merge_margin: _Optional[float] = ..., delete_margin: _Optional[float] = ..., seam_weight: _Optional[float] = ..., add_min_seen: _Optional[float] = ..., outline_weight: _Optional[float] = ...) -> None: ...

class Budget(_message.Message):
    __slots__ = ("max_nodes", "max_edges", "deadline_ms")
    MAX_NODES_FIELD_NUMBER: _ClassVar[int]
    MAX_EDGES_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_MS_FIELD_NUMBER: _ClassVar[int]
    max_nodes: int
    max_edges: int
    deadline_ms: float
    def __init__(self, max_nodes: _Optional[int] = ..., max_edges: _Optional[int] = ..., deadline_ms: _Optional[float] = ...) -> None: ...

class OutputOptions(_message.Message):
    __slots__ = ("include", "float_encoding")
    INCLUDE_FIELD_NUMBER: _ClassVar[int]
    FLOAT_ENCODING_FIELD_NUMBER: _ClassVar[int]
    include: _containers.RepeatedScalarFieldContainer[Output]
    float_encoding: Image.Encoding
    def __init__(self, include: _Optional[_Iterable[_Union[Output, str]]] = ..., float_encoding: _Optional[_Union[Image.Encoding, str]] = ...) -> None: ...

class RefineRequest(_message.Message):
    __slots__ = ("request_id", "rgb", "depth", "xyz", "initial", "foreground", "intrinsics", "depth_scale", "tree", "budget", "seed", "outputs")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    RGB_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    XYZ_FIELD_NUMBER: _ClassVar[int]
    INITIAL_FIELD_NUMBER: _ClassVar[int]
    FOREGROUND_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SCALE_FIELD_NUMBER: _ClassVar[int]
    TREE_FIELD_NUMBER: _ClassVar[int]
    BUDGET_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    OUTPUTS_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    rgb: Image
    depth: Image
    xyz: Image
    initial: Image
    foreground: Image
    intrinsics: Intrinsics
    depth_scale: float
    tree: TreeParams
    budget: Budget
    seed: int
    outputs: OutputOptions
    def __init__(self, request_id: _Optional[str] = ..., rgb: _Optional[_Union[Image, _Mapping]] = ..., depth: _Optional[_Union[Image, _Mapping]] = ..., xyz: _Optional[_Union[Image, _Mapping]] = ..., initial: _Optional[_Union[Image, _Mapping]] = ..., foreground: _Optional[_Union[Image, _Mapping]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., depth_scale: _Optional[float] = ..., tree: _Optional[_Union[TreeParams, _Mapping]] = ..., budget: _Optional[_Union[Budget, _Mapping]] = ..., seed: _Optional[int] = ..., outputs: _Optional[_Union[OutputOptions, _Mapping]] = ...) -> None: ...

class ObjectInfo(_message.Message):
    __slots__ = ("id", "area", "bbox", "confidence", "op", "uncertain", "doubts")
    class DoubtsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    ID_FIELD_NUMBER: _ClassVar[int]
    AREA_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    OP_FIELD_NUMBER: _ClassVar[int]
    UNCERTAIN_FIELD_NUMBER: _ClassVar[int]
    DOUBTS_FIELD_NUMBER: _ClassVar[int]
    id: int
    area: int
    bbox: _containers.RepeatedScalarFieldContainer[int]
    confidence: float
    op: str
    uncertain: bool
    doubts: _containers.ScalarMap[str, float]
    def __init__(self, id: _Optional[int] = ..., area: _Optional[int] = ..., bbox: _Optional[_Iterable[int]] = ..., confidence: _Optional[float] = ..., op: _Optional[str] = ..., uncertain: _Optional[bool] = ..., doubts: _Optional[_Mapping[str, float]] = ...) -> None: ...

class TreeStats(_message.Message):
    __slots__ = ("graphs", "nodes", "edges", "expansions", "accepted", "rejected", "failed", "leaves", "depth", "budget_exhausted", "cache_hits", "cache_misses")
    GRAPHS_FIELD_NUMBER: _ClassVar[int]
    NODES_FIELD_NUMBER: _ClassVar[int]
    EDGES_FIELD_NUMBER: _ClassVar[int]
    EXPANSIONS_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    FAILED_FIELD_NUMBER: _ClassVar[int]
    LEAVES_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    BUDGET_EXHAUSTED_FIELD_NUMBER: _ClassVar[int]
    CACHE_HITS_FIELD_NUMBER: _ClassVar[int]
    CACHE_MISSES_FIELD_NUMBER: _ClassVar[int]
    graphs: int
    nodes: int
    edges: int
    expansions: int
    accepted: int
    rejected: int
    failed: int
    leaves: int
    depth: int
    budget_exhausted: bool
    cache_hits: int
    cache_misses: int
    def __init__(self, graphs: _Optional[int] = ..., nodes: _Optional[int] = ..., edges: _Optional[int] = ..., expansions: _Optional[int] = ..., accepted: _Optional[int] = ..., rejected: _Optional[int] = ..., failed: _Optional[int] = ..., leaves: _Optional[int] = ..., depth: _Optional[int] = ..., budget_exhausted: _Optional[bool] = ..., cache_hits: _Optional[int] = ..., cache_misses: _Optional[int] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message", "field", "retry_after_s", "type")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    RETRY_AFTER_S_FIELD_NUMBER: _ClassVar[int]
    TYPE_FIELD_NUMBER: _ClassVar[int]
    code: str
    message: str
    field: str
    retry_after_s: float
    type: str
    def __init__(self, code: _Optional[str] = ..., message: _Optional[str] = ..., field: _Optional[str] = ..., retry_after_s: _Optional[float] = ..., type: _Optional[str] = ...) -> None: ...

class RefineResponse(_message.Message):
    __slots__ = ("request_id", "labels", "uncertainty", "contour_mean", "objects", "score", "stats", "timings", "partial", "notes", "model_version", "width", "height", "num_objects", "error")
    class TimingsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    UNCERTAINTY_FIELD_NUMBER: _ClassVar[int]
    CONTOUR_MEAN_FIELD_NUMBER: _ClassVar[int]
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    STATS_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    PARTIAL_FIELD_NUMBER: _ClassVar[int]
    NOTES_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    NUM_OBJECTS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    labels: Image
    uncertainty: Image
    contour_mean: Image
    objects: _containers.RepeatedCompositeFieldContainer[ObjectInfo]
    score: float
    stats: TreeStats
    timings: _containers.ScalarMap[str, float]
    partial: bool
    notes: _containers.RepeatedScalarFieldContainer[str]
    model_version: str
    width: int
    height: int
    num_objects: int
    error: Error
    def __init__(self, request_id: _Optional[str] = ..., labels: _Optional[_Union[Image, _Mapping]] = ..., uncertainty: _Optional[_Union[Image, _Mapping]] = ..., contour_mean: _Optional[_Union[Image, _Mapping]] = ..., objects: _Optional[_Iterable[_Union[ObjectInfo, _Mapping]]] = ..., score: _Optional[float] = ..., stats: _Optional[_Union[TreeStats, _Mapping]] = ..., timings: _Optional[_Mapping[str, float]] = ..., partial: _Optional[bool] = ..., notes: _Optional[_Iterable[str]] = ..., model_version: _Optional[str] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., num_objects: _Optional[int] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class ScoreRequest(_message.Message):
    __slots__ = ("request_id", "rgb", "depth", "xyz", "labels", "foreground", "intrinsics", "depth_scale", "min_size", "deadline_ms")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    RGB_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    XYZ_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    FOREGROUND_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SCALE_FIELD_NUMBER: _ClassVar[int]
    MIN_SIZE_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_MS_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    rgb: Image
    depth: Image
    xyz: Image
    labels: Image
    foreground: Image
    intrinsics: Intrinsics
    depth_scale: float
    min_size: int
    deadline_ms: float
    def __init__(self, request_id: _Optional[str] = ..., rgb: _Optional[_Union[Image, _Mapping]] = ..., depth: _Optional[_Union[Image, _Mapping]] = ..., xyz: _Optional[_Union[Image, _Mapping]] = ..., labels: _Optional[_Union[Image, _Mapping]] = ..., foreground: _Optional[_Union[Image, _Mapping]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., depth_scale: _Optional[float] = ..., min_size: _Optional[int] = ..., deadline_ms: _Optional[float] = ...) -> None: ...

class ScoredObject(_message.Message):
    __slots__ = ("id", "area", "bbox", "keep")
    ID_FIELD_NUMBER: _ClassVar[int]
    AREA_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    KEEP_FIELD_NUMBER: _ClassVar[int]
    id: int
    area: int
    bbox: _containers.RepeatedScalarFieldContainer[int]
    keep: float
    def __init__(self, id: _Optional[int] = ..., area: _Optional[int] = ..., bbox: _Optional[_Iterable[int]] = ..., keep: _Optional[float] = ...) -> None: ...

class MissedRegion(_message.Message):
    __slots__ = ("id", "area", "bbox", "keep")
    ID_FIELD_NUMBER: _ClassVar[int]
    AREA_FIELD_NUMBER: _ClassVar[int]
    BBOX_FIELD_NUMBER: _ClassVar[int]
    KEEP_FIELD_NUMBER: _ClassVar[int]
    id: int
    area: int
    bbox: _containers.RepeatedScalarFieldContainer[int]
    keep: float
    def __init__(self, id: _Optional[int] = ..., area: _Optional[int] = ..., bbox: _Optional[_Iterable[int]] = ..., keep: _Optional[float] = ...) -> None: ...

class ScoreResponse(_message.Message):
    __slots__ = ("request_id", "score", "objects", "missed", "missed_labels", "notes", "timings", "model_version", "width", "height")
    class TimingsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    MISSED_FIELD_NUMBER: _ClassVar[int]
    MISSED_LABELS_FIELD_NUMBER: _ClassVar[int]
    NOTES_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    score: float
    objects: _containers.RepeatedCompositeFieldContainer[ScoredObject]
    missed: _containers.RepeatedCompositeFieldContainer[MissedRegion]
    missed_labels: Image
    notes: _containers.RepeatedScalarFieldContainer[str]
    timings: _containers.ScalarMap[str, float]
    model_version: str
    width: int
    height: int
    def __init__(self, request_id: _Optional[str] = ..., score: _Optional[float] = ..., objects: _Optional[_Iterable[_Union[ScoredObject, _Mapping]]] = ..., missed: _Optional[_Iterable[_Union[MissedRegion, _Mapping]]] = ..., missed_labels: _Optional[_Union[Image, _Mapping]] = ..., notes: _Optional[_Iterable[str]] = ..., timings: _Optional[_Mapping[str, float]] = ..., model_version: _Optional[str] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...
