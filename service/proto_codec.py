"""``rice.v1`` protobuf messages ↔ the shared request/response representation."""

from __future__ import annotations

from typing import Any, Optional

from google.protobuf.message import DecodeError

from rice_engine.types import RefineResult

from ._proto.rice.v1 import refiner_pb2 as pb
from .codecs import Blob, DecodedRequest, Encoded, OptionsIn, encode_outputs, parse_options, summary
from .errors import InvalidRequest, ServiceError

_ENC = {pb.Image.PNG: "png", pb.Image.JPEG: "jpeg", pb.Image.RAW: "raw", pb.Image.ENCODING_UNSPECIFIED: None}
_DT = {pb.Image.UINT8: "uint8", pb.Image.UINT16: "uint16", pb.Image.FLOAT32: "float32"}
_DT_BACK = {v: k for k, v in _DT.items()}
_TREE = ("iterations", "branch", "perturbations", "threshold", "min_size", "use_sgs")
_BUDGET = ("max_nodes", "max_edges", "deadline_ms")


def parse_request_bytes(body: bytes) -> pb.RefineRequest:
    msg = pb.RefineRequest()
    try:
        msg.ParseFromString(body)
    except (DecodeError, ValueError, RuntimeError) as e:
        raise InvalidRequest("body", f"not a valid rice.v1.RefineRequest protobuf message ({e})") from None
    return msg


def request_parts(msg: pb.RefineRequest) -> tuple[dict[str, Blob], OptionsIn]:
    """Split a RefineRequest into image blobs and validated options (field names are proto paths)."""
    blobs: dict[str, Blob] = {}
    for name in ("rgb", "depth", "xyz", "initial", "foreground"):
        if msg.HasField(name):
            img = getattr(msg, name)
            if img.encoding == pb.Image.RAW and img.dtype not in _DT:
                raise InvalidRequest(f"{name}.dtype", "RAW data needs dtype UINT8, UINT16 or FLOAT32")
            blobs[name] = Blob(data=img.data, encoding=_ENC.get(img.encoding),
                               dtype=_DT.get(img.dtype), shape=tuple(img.shape) or None)
    d: dict[str, Any] = {}
    if msg.request_id:
        d["request_id"] = msg.request_id
    if msg.HasField("intrinsics"):
        i = msg.intrinsics
        d["intrinsics"] = {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}
    if msg.HasField("depth_scale"):
        d["depth_scale"] = msg.depth_scale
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
                        confidence=float(o["confidence"]), op=str(o["op"]))
    for k, v in s["stats"].items():
        setattr(msg.stats, k, v)
    for k, v in s["timings"].items():
        msg.timings[k] = float(v)
    return msg


def error_message(err: ServiceError, request_id: Optional[str]) -> pb.RefineResponse:
    """A stream response that carries only an error."""
    return pb.RefineResponse(request_id=request_id or "", error=pb.Error(
        code=err.grpc_code.name, message=err.message, field=err.field or "", retry_after_s=err.retry_after_s or 0.0,
        type=err.type_uri))
