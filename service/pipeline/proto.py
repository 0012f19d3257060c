"""``rice.v1`` protobuf messages ↔ the typed request / result (the protobuf wire format).

Both front ends use it: gRPC for every call (:func:`parse_request_bytes` is its deserializer), REST
for a protobuf body and a protobuf reply. It sits in the pipeline, beside ``operations``, so that
neither front end imports the other."""

from __future__ import annotations

from typing import Any, Optional, Union

from google.protobuf.message import DecodeError
from rice_client.proto import refiner_pb2 as pb

from rice_engine.types import RefineResult, ScoreResult, param_specs

from ..errors import InvalidRequest, ServiceError
from .operations import (REFINE, SCORE, Blob, Decoded, Encoded, Operation, encode_arrays, operation_of,
                         parse_options, plain, timings)

_ENC = {pb.Image.PNG: "png", pb.Image.JPEG: "jpeg", pb.Image.RAW: "raw", pb.Image.ENCODING_UNSPECIFIED: None}
_DT = {pb.Image.UINT8: "uint8", pb.Image.UINT16: "uint16", pb.Image.FLOAT32: "float32"}
_DT_BACK = {v: k for k, v in _DT.items()}
# the scalar fields of TreeParams / Budget, from RefineParams's schema (ops, a repeated field, is read apart);
# tests/test_param_schema.py holds the proto to the same list
_TREE = tuple(s.name for s in param_specs() if s.wire == "tree" and s.kind != "ops")
_BUDGET = tuple(s.name for s in param_specs() if s.wire == "budget")
# an operation's request and response messages
REQUEST = {REFINE.name: pb.RefineRequest, SCORE.name: pb.ScoreRequest}
RESPONSE = {REFINE.name: pb.RefineResponse, SCORE.name: pb.ScoreResponse}


def parse_request_bytes(body: bytes, op: Operation = REFINE) -> Any:
    """``body`` parsed as ``op``'s request message (RefineRequest or ScoreRequest); raises InvalidRequest."""
    msg = REQUEST[op.name]()
    try:
        msg.ParseFromString(body)
    except (DecodeError, ValueError, RuntimeError) as e:
        raise InvalidRequest("body", f"not a valid {msg.DESCRIPTOR.full_name} protobuf message "
                                     f"({str(e) or type(e).__name__})") from None
    return msg


def _blobs(msg: Any, names: tuple[str, ...]) -> dict[str, Blob]:
    blobs: dict[str, Blob] = {}
    for name in names:
        if msg.HasField(name):
            img = getattr(msg, name)
            if img.encoding == pb.Image.RAW and img.dtype not in _DT:
                raise InvalidRequest(f"{name}.dtype", "RAW data needs dtype UINT8, UINT16 or FLOAT32")
            blobs[name] = Blob(data=img.data, encoding=_ENC.get(img.encoding),
                               dtype=_DT.get(img.dtype), shape=tuple(img.shape) or None)
    return blobs


def _refine_options(msg: pb.RefineRequest) -> dict[str, Any]:
    d: dict[str, Any] = {}
    tree = {f: getattr(msg.tree, f) for f in _TREE if msg.tree.HasField(f)}
    if msg.tree.ops:
        tree["ops"] = list(msg.tree.ops)
    d["tree"] = tree
    d["budget"] = {f: getattr(msg.budget, f) for f in _BUDGET if msg.budget.HasField(f)}
    if msg.HasField("seed"):
        d["seed"] = msg.seed
    if msg.outputs.include:
        names = []
        for x in msg.outputs.include:
            if x == pb.OUTPUT_UNSPECIFIED or x not in pb.Output.values():
                raise InvalidRequest("outputs.include", f"unknown output {x}; use LABELS, UNCERTAINTY, CONTOUR_MEAN")
            names.append(pb.Output.Name(x).lower())
        d["outputs"] = names
    fe = msg.outputs.float_encoding
    if fe not in (pb.Image.ENCODING_UNSPECIFIED, pb.Image.PNG, pb.Image.RAW):
        raise InvalidRequest("outputs.float_encoding", "use PNG or RAW")
    d["float_encoding"] = "raw" if fe == pb.Image.RAW else "png"
    return d


def _score_options(msg: pb.ScoreRequest) -> dict[str, Any]:
    return {f: getattr(msg, f) for f in ("min_size", "deadline_ms") if msg.HasField(f)}


_OPTIONS = {REFINE.name: _refine_options, SCORE.name: _score_options}


def request_parts(msg: Any) -> tuple[dict[str, Blob], Any]:
    """Split a RefineRequest or ScoreRequest into image blobs and the operation's validated options
    (field names are proto paths)."""
    op = REFINE if isinstance(msg, pb.RefineRequest) else SCORE
    blobs = _blobs(msg, op.image_fields)
    d: dict[str, Any] = {}
    if msg.request_id:
        d["request_id"] = msg.request_id
    if msg.HasField("intrinsics"):
        i = msg.intrinsics
        d["intrinsics"] = {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}
    if msg.HasField("depth_scale"):
        d["depth_scale"] = msg.depth_scale
    d.update(_OPTIONS[op.name](msg))
    return blobs, parse_options(d, prefix="", model=op.options_model)


def _image(e: Encoded) -> pb.Image:
    if e.encoding == "raw":
        return pb.Image(encoding=pb.Image.RAW, data=e.data, dtype=_DT_BACK[e.dtype], shape=e.shape)
    return pb.Image(encoding=pb.Image.PNG, data=e.data)


def _refine_fields(msg: pb.RefineResponse, result: RefineResult) -> None:
    msg.partial = bool(result.partial)
    msg.num_objects = len(result.objects)
    for o in result.objects:
        msg.objects.add(id=int(o.id), area=int(o.area), bbox=[int(v) for v in o.bbox], confidence=float(o.confidence),
                        op=str(o.op), uncertain=bool(o.uncertain),
                        doubts={str(k): float(v) for k, v in (o.doubts or {}).items()})
    for k, v in plain(result.stats.to_dict()).items():
        setattr(msg.stats, k, v)


def _score_fields(msg: pb.ScoreResponse, result: ScoreResult) -> None:
    for o in result.objects:
        obj = msg.objects.add(id=int(o.id), area=int(o.area), bbox=[int(v) for v in o.bbox])
        if o.keep is not None:
            obj.keep = float(o.keep)
    for m in result.missed:
        msg.missed.add(id=int(m.id), area=int(m.area), bbox=[int(v) for v in m.bbox], keep=float(m.keep))


_FIELDS = {REFINE.name: _refine_fields, SCORE.name: _score_fields}


def response_message(result: Union[RefineResult, ScoreResult], req: Decoded, extra_timings: dict[str, float],
                     started: Optional[float] = None) -> Any:
    """The operation's response message (RefineResponse or ScoreResponse), built from the typed result.
    CPU-bound (PNG encoding): run in a thread. ``started``: see :func:`operations.encode_arrays`."""
    arrays = encode_arrays(result, req, extra_timings, started)
    op = operation_of(req)
    msg = RESPONSE[op.name](request_id=req.request_id, score=float(result.score),
                            notes=list(req.notes) + list(result.notes), model_version=result.model_version,
                            width=req.frame.width, height=req.frame.height)
    _FIELDS[op.name](msg, result)
    for name, e in arrays.items():
        getattr(msg, name).CopyFrom(_image(e))
    for k, v in timings(result, extra_timings).items():
        msg.timings[k] = float(v)
    return msg


def error_message(err: ServiceError, request_id: Optional[str]) -> pb.RefineResponse:
    """A stream response that carries only an error."""
    return pb.RefineResponse(request_id=request_id or "", error=pb.Error(
        code=err.grpc_code.name, message=err.message, field=err.field or "", retry_after_s=err.retry_after_s or 0.0,
        type=err.type_uri))
