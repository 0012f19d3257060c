"""``rice.v1`` protobuf messages ↔ the shared request/response representation."""

from __future__ import annotations

from typing import Any, Optional

from google.protobuf.message import DecodeError
from rice_client._proto.rice.v1 import refiner_pb2 as pb

from rice_engine.types import RefineResult, ScoreResult

from .codecs import (Blob, DecodedRequest, DecodedScoreRequest, Encoded, OptionsIn, ScoreOptionsIn, encode_missed,
                     encode_outputs, parse_options, score_summary, summary)
from .errors import InvalidRequest, ServiceError

_ENC = {pb.Image.PNG: "png", pb.Image.JPEG: "jpeg", pb.Image.RAW: "raw", pb.Image.ENCODING_UNSPECIFIED: None}
_DT = {pb.Image.UINT8: "uint8", pb.Image.UINT16: "uint16", pb.Image.FLOAT32: "float32"}
_DT_BACK = {v: k for k, v in _DT.items()}
_TREE = ("iterations", "branch", "perturbations", "threshold", "min_size", "use_sgs", "margin", "add_margin",
         "merge_margin", "delete_margin", "min_cut_step", "split_pool", "foreground_gate")
_BUDGET = ("max_nodes", "max_edges", "deadline_ms")


def parse_request_bytes(body: bytes) -> pb.RefineRequest:
    msg = pb.RefineRequest()
    try:
        msg.ParseFromString(body)
    except (DecodeError, ValueError, RuntimeError) as e:
        raise InvalidRequest("body", f"not a valid rice.v1.RefineRequest protobuf message ({e})") from None
    return msg


def parse_score_request_bytes(body: bytes) -> pb.ScoreRequest:
    msg = pb.ScoreRequest()
    try:
        msg.ParseFromString(body)
    except (DecodeError, ValueError, RuntimeError) as e:
        raise InvalidRequest("body", f"not a valid rice.v1.ScoreRequest protobuf message ({e})") from None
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


def _frame_options(msg: Any) -> dict[str, Any]:
    d: dict[str, Any] = {}
    if msg.request_id:
        d["request_id"] = msg.request_id
    if msg.HasField("intrinsics"):
        i = msg.intrinsics
        d["intrinsics"] = {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}
    if msg.HasField("depth_scale"):
        d["depth_scale"] = msg.depth_scale
    return d


def score_request_parts(msg: pb.ScoreRequest) -> tuple[dict[str, Blob], ScoreOptionsIn]:
    """Split a ScoreRequest into image blobs and validated options (field names are proto paths)."""
    blobs = _blobs(msg, ("rgb", "depth", "xyz", "labels", "foreground"))
    d = _frame_options(msg)
    for f in ("min_size", "deadline_ms"):
        if msg.HasField(f):
            d[f] = getattr(msg, f)
    return blobs, parse_options(d, prefix="", model=ScoreOptionsIn)


def request_parts(msg: pb.RefineRequest) -> tuple[dict[str, Blob], OptionsIn]:
    """Split a RefineRequest into image blobs and validated options (field names are proto paths)."""
    blobs = _blobs(msg, ("rgb", "depth", "xyz", "initial", "foreground"))
    d = _frame_options(msg)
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
    return blobs, parse_options(d, prefix="")


def _image(e: Encoded) -> pb.Image:
    if e.encoding == "raw":
        return pb.Image(encoding=pb.Image.RAW, data=e.data, dtype=_DT_BACK[e.dtype], shape=e.shape)
    return pb.Image(encoding=pb.Image.PNG, data=e.data)


def response_message(result: RefineResult, req: DecodedRequest, extra_timings: dict[str, float]) -> pb.RefineResponse:
    """A RefineResponse with the requested outputs. CPU-bound (PNG encoding): run in a thread."""
    enc = encode_outputs(result, req.outputs, req.float_encoding)
    s = summary(result, req, extra_timings)
    msg = pb.RefineResponse(request_id=s["request_id"], score=float(s["score"]), partial=bool(s["partial"]),
                            notes=s["notes"], model_version=s["model_version"], width=s["width"],
                            height=s["height"], num_objects=s["num_objects"])
    for name, e in enc.items():
        getattr(msg, name).CopyFrom(_image(e))
    for o in s["objects"]:
        msg.objects.add(id=int(o["id"]), area=int(o["area"]), bbox=[int(v) for v in o["bbox"]],
                        confidence=float(o["confidence"]), op=str(o["op"]), uncertain=bool(o.get("uncertain", False)),
                        doubts={str(k): float(v) for k, v in (o.get("doubts") or {}).items()})
    for k, v in s["stats"].items():
        setattr(msg.stats, k, v)
    for k, v in s["timings"].items():
        msg.timings[k] = float(v)
    return msg


def score_response_message(result: ScoreResult, req: DecodedScoreRequest,
                           extra_timings: dict[str, float]) -> pb.ScoreResponse:
    """A ScoreResponse. CPU-bound (PNG encoding): run in a thread."""
    s = score_summary(result, req, extra_timings)
    msg = pb.ScoreResponse(request_id=s["request_id"], score=float(s["score"]), notes=s["notes"],
                           model_version=s["model_version"], width=s["width"], height=s["height"])
    for o in s["objects"]:
        obj = msg.objects.add(id=int(o["id"]), area=int(o["area"]), bbox=[int(v) for v in o["bbox"]])
        if o["keep"] is not None:
            obj.keep = float(o["keep"])
    for m in s["missed"]:
        msg.missed.add(id=int(m["id"]), area=int(m["area"]), bbox=[int(v) for v in m["bbox"]], keep=float(m["keep"]))
    msg.missed_labels.CopyFrom(_image(encode_missed(result, req)))
    for k, v in s["timings"].items():
        msg.timings[k] = float(v)
    return msg


def error_message(err: ServiceError, request_id: Optional[str]) -> pb.RefineResponse:
    """A stream response that carries only an error."""
    return pb.RefineResponse(request_id=request_id or "", error=pb.Error(
        code=err.grpc_code.name, message=err.message, field=err.field or "", retry_after_s=err.retry_after_s or 0.0,
        type=err.type_uri))
