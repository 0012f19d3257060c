"""Python client for the RICE service, REST and gRPC: numpy arrays or file paths in, numpy arrays out.

```python
from service.client import RestClient, GrpcClient
out = RestClient("http://127.0.0.1:8080").refine(rgb="rgb.png", depth="depth.png", initial="initial.png",
                                                 intrinsics=(1066.778, 1067.487, 312.9869, 241.3109),
                                                 depth_scale=0.0001, seed=0)
out.labels        # uint16 H×W, ids 1..N
out.uncertainty   # float32 H×W in [0, 1]
q = RestClient("http://127.0.0.1:8080").score(rgb="rgb.png", depth="depth.png", labels="initial.png",
                                              intrinsics=(1066.778, 1067.487, 312.9869, 241.3109),
                                              depth_scale=0.0001)
q.score           # SGS-Net's quality estimate in [0, 1]; q.objects[i]["keep"], q.missed, q.missed_labels
```

Inputs: ``rgb`` uint8 H×W×3 or a PNG/JPEG path; ``depth`` float32 metres H×W
(sent exactly: .npy / RAW float32), uint16 PNG units, or a PNG/.npy path;
``xyz`` float32 H×W×3; ``initial`` / ``labels`` integer H×W or a PNG path;
``foreground`` bool H×W or a PNG path. Failures raise :class:`RiceError` with the HTTP
status / gRPC code, the field and the retry hint.
"""

from __future__ import annotations

import base64
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Optional, Sequence, Union

import numpy as np

from rice_engine import io as rio
from rice_engine.types import Intrinsics, RefineParams

ImageInput = Union[np.ndarray, str, Path, bytes]
_TREE = ("iterations", "branch", "perturbations", "threshold", "ops", "min_size", "use_sgs")
_BUDGET = ("max_nodes", "max_edges", "deadline_ms")


class RiceError(Exception):
    """A refused or failed request."""

    def __init__(self, message: str, *, status: Optional[int] = None, code: Optional[str] = None,
                 field: Optional[str] = None, retry_after_s: Optional[float] = None, type: Optional[str] = None):
        super().__init__(message)
        self.message, self.status, self.code, self.field = message, status, code, field
        self.retry_after_s, self.type = retry_after_s, type

    def __repr__(self) -> str:
        return f"RiceError(status={self.status}, code={self.code}, field={self.field!r}, message={self.message!r})"


@dataclass
class RefineOutput:
    request_id: str
    labels: Optional[np.ndarray]  # uint16 H×W
    uncertainty: Optional[np.ndarray] = None  # float32 H×W
    contour_mean: Optional[np.ndarray] = None  # float32 H×W
    objects: list[dict[str, Any]] = field(default_factory=list)
    num_objects: int = 0
    score: float = 0.0
    stats: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    partial: bool = False
    notes: list[str] = field(default_factory=list)
    model_version: str = ""
    error: Optional[RiceError] = None  # RefineStream only: this frame failed


@dataclass
class ScoreOutput:
    """The answer of ``/v1/score`` / ``Score``."""

    request_id: str
    score: float  # SGS-Net's estimate of 0.8·F + 0.2·F@.75, in [0, 1]
    objects: list[dict[str, Any]] = field(default_factory=list)  # id, area, bbox, keep (None: not scored)
    missed: list[dict[str, Any]] = field(default_factory=list)  # id, area, bbox, keep
    missed_labels: Optional[np.ndarray] = None  # uint16 H×W, missed region i painted i
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    model_version: str = ""


# --------------------------------------------------------------------------- inputs
def _load(value: ImageInput, name: str) -> Union[bytes, np.ndarray]:
    """Encoded bytes (PNG/JPEG, untouched) or an array (from an array or a .npy file)."""
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    p = Path(value)
    if not p.is_file():
        raise FileNotFoundError(f"{name}: no such file: {p}")
    if p.suffix.lower() == ".npy":
        return np.load(p, allow_pickle=False)
    return p.read_bytes()


def _encode_array(name: str, a: np.ndarray, depth_scale: float) -> Union[bytes, np.ndarray]:
    """Arrays that PNG carries exactly become PNG bytes; float arrays stay arrays (sent raw)."""
    if name == "rgb":
        return rio.encode_rgb(a)
    if name in ("initial", "labels", "foreground"):
        if a.dtype == bool:
            a = a.astype(np.uint8)
        return rio.encode_png(np.ascontiguousarray(a, dtype=np.uint16 if a.max(initial=0) > 255 else np.uint8))
    if name == "depth" and a.dtype == np.uint16:
        return rio.encode_png(a)
    return np.ascontiguousarray(a, dtype=np.float32)


def prepare_images(depth_scale: float, **images: Optional[ImageInput]) -> dict[str, Union[bytes, np.ndarray]]:
    out = {}
    for name, v in images.items():
        if v is None:
            continue
        x = _load(v, name)
        out[name] = _encode_array(name, x, depth_scale) if isinstance(x, np.ndarray) else x
    return out


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def build_options(*, intrinsics: Any = None, depth_scale: Optional[float] = None,
                  params: Union[RefineParams, dict, None] = None, seed: Optional[int] = None,
                  deadline_ms: Optional[float] = None, outputs: Optional[Sequence[str]] = None,
                  float_encoding: str = "png", request_id: Optional[str] = None) -> dict[str, Any]:
    """The JSON ``params`` object (the same shape as the protobuf request's fields)."""
    d: dict[str, Any] = {}
    if request_id:
        d["request_id"] = request_id
    if intrinsics is not None:
        if isinstance(intrinsics, Intrinsics):
            d["intrinsics"] = intrinsics.to_dict()
        elif isinstance(intrinsics, dict):
            d["intrinsics"] = {k: float(intrinsics[k]) for k in ("fx", "fy", "cx", "cy")}
        else:
            fx, fy, cx, cy = intrinsics
            d["intrinsics"] = {"fx": float(fx), "fy": float(fy), "cx": float(cx), "cy": float(cy)}
    if depth_scale is not None:
        d["depth_scale"] = float(depth_scale)
    p = params.to_dict() if isinstance(params, RefineParams) else dict(params or {})
    if isinstance(params, RefineParams):
        p.pop("cache", None)
        if p.get("deadline_ms") is None:
            p.pop("deadline_ms", None)
        defaults = RefineParams().to_dict()  # engine-only fields the API does not carry: fine at their defaults
        for k in [k for k in p if k not in _TREE + _BUDGET + ("seed",) and p[k] == defaults.get(k)]:
            p.pop(k)
    tree = {k: p.pop(k) for k in _TREE if k in p}
    budget = {k: p.pop(k) for k in _BUDGET if k in p}
    if "seed" in p:
        d["seed"] = p.pop("seed")
    p.pop("cache", None)
    if p:
        raise ValueError(f"unknown params {sorted(p)}")
    if "ops" in tree:
        tree["ops"] = list(tree["ops"])
    if deadline_ms is not None:
        budget["deadline_ms"] = float(deadline_ms)
    if seed is not None:
        d["seed"] = int(seed)
    if tree:
        d["tree"] = tree
    if budget:
        d["budget"] = budget
    if outputs is not None:
        d["outputs"] = list(outputs)
    if float_encoding != "png":
        d["float_encoding"] = float_encoding
    return d


def _float_map(a: np.ndarray) -> np.ndarray:
    return a if a.dtype == np.float32 else a.astype(np.float32) / 255.0


# --------------------------------------------------------------------------- protobuf
def build_request(images: dict[str, Union[bytes, np.ndarray]], options: dict[str, Any]):
    """A ``rice.v1.RefineRequest`` from prepared images and an options dict."""
    from ._proto.rice.v1 import refiner_pb2 as pb

    req = pb.RefineRequest()
    _fill_images(req, images)
    if options.get("request_id"):
        req.request_id = options["request_id"]
    if "intrinsics" in options:
        req.intrinsics.CopyFrom(pb.Intrinsics(**options["intrinsics"]))
    if "depth_scale" in options:
        req.depth_scale = options["depth_scale"]
    for k, v in options.get("tree", {}).items():
        if k == "ops":
            req.tree.ops.extend(v)
        else:
            setattr(req.tree, k, v)
    for k, v in options.get("budget", {}).items():
        setattr(req.budget, k, v)
    if "seed" in options:
        req.seed = int(options["seed"])
    for name in options.get("outputs", []):
        req.outputs.include.append(pb.Output.Value(name.upper()))
    if options.get("float_encoding") == "raw":
        req.outputs.float_encoding = pb.Image.RAW
    return req


def _fill_images(req, images: dict[str, Union[bytes, np.ndarray]]) -> None:
    from ._proto.rice.v1 import refiner_pb2 as pb

    for name, v in images.items():
        img = getattr(req, name)
        if isinstance(v, np.ndarray):
            dt = {np.dtype(np.uint8): pb.Image.UINT8, np.dtype(np.uint16): pb.Image.UINT16,
                  np.dtype(np.float32): pb.Image.FLOAT32}[v.dtype]
            img.CopyFrom(pb.Image(encoding=pb.Image.RAW, data=np.ascontiguousarray(v).astype(v.dtype.newbyteorder("<"))
                                  .tobytes(), dtype=dt, shape=list(v.shape)))
        else:
            enc = pb.Image.JPEG if v[:3] == b"\xff\xd8\xff" else pb.Image.PNG if v[:4] == b"\x89PNG" else \
                pb.Image.ENCODING_UNSPECIFIED
            img.CopyFrom(pb.Image(encoding=enc, data=v))


def _pb_image(img) -> Optional[np.ndarray]:
    from ._proto.rice.v1 import refiner_pb2 as pb

    if not img.data:
        return None
    if img.encoding == pb.Image.RAW:
        dt = {pb.Image.UINT8: "<u1", pb.Image.UINT16: "<u2", pb.Image.FLOAT32: "<f4"}[img.dtype]
        return np.frombuffer(img.data, dtype=dt).reshape(tuple(img.shape)).astype(np.dtype(dt).newbyteorder("="))
    return rio.decode_labels(img.data, "output")


def build_score_request(images: dict[str, Union[bytes, np.ndarray]], options: dict[str, Any]):
    """A ``rice.v1.ScoreRequest`` from prepared images and a score options dict."""
    from ._proto.rice.v1 import refiner_pb2 as pb

    req = pb.ScoreRequest()
    _fill_images(req, images)
    if options.get("request_id"):
        req.request_id = options["request_id"]
    if "intrinsics" in options:
        req.intrinsics.CopyFrom(pb.Intrinsics(**options["intrinsics"]))
    for k in ("depth_scale", "min_size", "deadline_ms"):
        if k in options:
            setattr(req, k, options[k])
    return req


def build_score_options(*, intrinsics: Any = None, depth_scale: Optional[float] = None,
                        min_size: Optional[int] = None, deadline_ms: Optional[float] = None,
                        request_id: Optional[str] = None) -> dict[str, Any]:
    """The JSON ``params`` object of a score request."""
    d = build_options(intrinsics=intrinsics, depth_scale=depth_scale, request_id=request_id)
    if min_size is not None:
        d["min_size"] = int(min_size)
    if deadline_ms is not None:
        d["deadline_ms"] = float(deadline_ms)
    return d


def score_from_message(msg) -> ScoreOutput:
    missed = _pb_image(msg.missed_labels)
    return ScoreOutput(
        request_id=msg.request_id, score=msg.score,
        objects=[{"id": o.id, "area": o.area, "bbox": list(o.bbox), "keep": o.keep if o.HasField("keep") else None}
                 for o in msg.objects],
        missed=[{"id": m.id, "area": m.area, "bbox": list(m.bbox), "keep": m.keep} for m in msg.missed],
        missed_labels=missed.astype(np.uint16) if missed is not None else None,
        notes=list(msg.notes), timings=dict(msg.timings), model_version=msg.model_version)


def output_from_message(msg) -> RefineOutput:
    from google.protobuf.json_format import MessageToDict

    err = None
    if msg.HasField("error"):
        e = msg.error
        err = RiceError(e.message, code=e.code, field=e.field or None, retry_after_s=e.retry_after_s or None,
                        type=e.type or None)
    unc = _pb_image(msg.uncertainty)
    cm = _pb_image(msg.contour_mean)
    labels = _pb_image(msg.labels)
    return RefineOutput(
        request_id=msg.request_id, labels=labels.astype(np.uint16) if labels is not None else None,
        uncertainty=_float_map(unc) if unc is not None else None,
        contour_mean=_float_map(cm) if cm is not None else None,
        objects=[{"id": o.id, "area": o.area, "bbox": list(o.bbox), "confidence": o.confidence, "op": o.op}
                 for o in msg.objects],
        num_objects=msg.num_objects, score=msg.score,
        stats=MessageToDict(msg.stats, preserving_proto_field_name=True, always_print_fields_with_no_presence=True),
        timings=dict(msg.timings), partial=msg.partial, notes=list(msg.notes), model_version=msg.model_version,
        error=err)


# --------------------------------------------------------------------------- REST
class RestClient:
    """``POST /v1/refine`` and ``POST /v1/score`` over HTTP (httpx)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8080", *, api_key: Optional[str] = None,
                 timeout_s: float = 120.0, verify: Any = True):
        import httpx

        headers = {"X-API-Key": api_key} if api_key else {}
        if isinstance(verify, str):  # a CA bundle / self-signed certificate file
            import ssl

            verify = ssl.create_default_context(cafile=verify)
        self.http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout_s, verify=verify)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "RestClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def refine(self, rgb: ImageInput, initial: ImageInput, depth: Optional[ImageInput] = None,
               xyz: Optional[ImageInput] = None, foreground: Optional[ImageInput] = None, *,
               body: str = "multipart", accept: str = "json", request_id: Optional[str] = None,
               **options: Any) -> RefineOutput:
        """``options``: intrinsics, depth_scale, params (RefineParams or dict), seed, deadline_ms, outputs,
        float_encoding. ``body``: multipart | protobuf; ``accept``: json | protobuf | png."""
        scale = options.get("depth_scale") or rio.DEFAULT_DEPTH_SCALE
        images = prepare_images(scale, rgb=rgb, depth=depth, xyz=xyz, initial=initial, foreground=foreground)
        opts = build_options(request_id=request_id, **options)
        accept_h = {"json": "application/json", "protobuf": "application/x-protobuf", "png": "image/png"}[accept]
        headers = {"Accept": accept_h}
        r = self._post("/v1/refine", images, opts, lambda: build_request(images, opts), body, headers)
        return self._parse(r, accept)

    def score(self, rgb: ImageInput, labels: ImageInput, depth: Optional[ImageInput] = None,
              xyz: Optional[ImageInput] = None, foreground: Optional[ImageInput] = None, *,
              intrinsics: Any = None, depth_scale: Optional[float] = None, min_size: Optional[int] = None,
              deadline_ms: Optional[float] = None, body: str = "multipart", accept: str = "json",
              request_id: Optional[str] = None) -> ScoreOutput:
        """SGS-Net's quality estimate of ``labels`` (``POST /v1/score``). ``body``: multipart | protobuf;
        ``accept``: json | protobuf."""
        images = prepare_images(depth_scale or rio.DEFAULT_DEPTH_SCALE, rgb=rgb, depth=depth, xyz=xyz,
                                labels=labels, foreground=foreground)
        opts = build_score_options(intrinsics=intrinsics, depth_scale=depth_scale, min_size=min_size,
                                   deadline_ms=deadline_ms, request_id=request_id)
        accept_h = {"json": "application/json", "protobuf": "application/x-protobuf"}[accept]
        r = self._post("/v1/score", images, opts, lambda: build_score_request(images, opts), body,
                       {"Accept": accept_h})
        if r.status_code != 200:
            self._raise(r)
        if accept == "protobuf":
            from ._proto.rice.v1 import refiner_pb2 as pb

            return score_from_message(pb.ScoreResponse.FromString(r.content))
        d = r.json()
        missed = rio.decode_labels(base64.b64decode(d["missed_labels"]["data"]), "missed_labels")
        return ScoreOutput(request_id=d["request_id"], score=d["score"], objects=d["objects"], missed=d["missed"],
                           missed_labels=missed.astype(np.uint16), notes=d["notes"], timings=d["timings"],
                           model_version=d["model_version"])

    def _post(self, path: str, images: dict[str, Union[bytes, np.ndarray]], opts: dict[str, Any],
              message, body: str, headers: dict[str, str]):
        if body == "protobuf":
            return self.http.post(path, content=message().SerializeToString(),
                                  headers={**headers, "Content-Type": "application/x-protobuf"})
        files = []
        for name, v in images.items():
            if isinstance(v, np.ndarray):
                files.append((name, (f"{name}.npy", _npy_bytes(v), "application/octet-stream")))
            else:
                files.append((name, (f"{name}.png", v, "image/png")))
        files.append(("params", ("params.json", json.dumps(opts).encode(), "application/json")))
        return self.http.post(path, files=files, headers=headers)

    @staticmethod
    def _raise(r) -> None:
        try:
            p = r.json()
        except ValueError:
            p = {"detail": r.text}
        raise RiceError(p.get("detail", r.reason_phrase), status=r.status_code, code=p.get("grpc_code"),
                        field=p.get("field"), retry_after_s=p.get("retry_after_s"), type=p.get("type"))

    def _parse(self, r, accept: str) -> RefineOutput:
        if r.status_code != 200:
            self._raise(r)
        if accept == "protobuf":
            from ._proto.rice.v1 import refiner_pb2 as pb

            return output_from_message(pb.RefineResponse.FromString(r.content))
        if accept == "png":
            return RefineOutput(request_id=r.headers.get("x-request-id", ""),
                                labels=rio.decode_labels(r.content, "labels"),
                                num_objects=int(r.headers.get("x-rice-num-objects", 0)),
                                score=float(r.headers.get("x-rice-score", 0)),
                                partial=r.headers.get("x-rice-partial") == "true",
                                notes=json.loads(r.headers.get("x-rice-notes", "[]")),
                                model_version=r.headers.get("x-rice-model-version", ""))
        d = r.json()
        arrays = {}
        for name in ("labels", "uncertainty", "contour_mean"):
            if d.get(name):
                raw = base64.b64decode(d[name]["data"])
                if d[name]["encoding"] == "raw":
                    arrays[name] = np.frombuffer(raw, dtype="<f4").reshape(d[name]["shape"]).astype(np.float32)
                else:
                    a = rio.decode_labels(raw, name)
                    arrays[name] = a if name == "labels" else _float_map(a.astype(np.uint8))
        return RefineOutput(request_id=d["request_id"], labels=arrays.get("labels"),
                            uncertainty=arrays.get("uncertainty"), contour_mean=arrays.get("contour_mean"),
                            objects=d["objects"], num_objects=d["num_objects"], score=d["score"], stats=d["stats"],
                            timings=d["timings"], partial=d["partial"], notes=d["notes"],
                            model_version=d["model_version"])

    def health(self) -> bool:
        return self.http.get("/healthz").status_code == 200

    def ready(self) -> bool:
        return self.http.get("/readyz").status_code == 200

    def models(self) -> dict[str, Any]:
        r = self.http.get("/v1/models")
        if r.status_code != 200:
            self._raise(r)
        return r.json()


# --------------------------------------------------------------------------- gRPC
class GrpcClient:
    """``rice.v1.Refiner`` over gRPC (sync stubs): Refine, RefineStream, Score."""

    def __init__(self, target: str = "127.0.0.1:50051", *, api_key: Optional[str] = None,
                 root_certificates: Optional[bytes] = None, tls: bool = False, max_message_bytes: int = 256 << 20):
        import grpc

        from ._proto.rice.v1 import refiner_pb2_grpc as pb_grpc

        opts = [("grpc.max_receive_message_length", max_message_bytes),
                ("grpc.max_send_message_length", max_message_bytes)]
        if tls or root_certificates:
            self.channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates), options=opts)
        else:
            self.channel = grpc.insecure_channel(target, options=opts)
        self.stub = pb_grpc.RefinerStub(self.channel)
        self.metadata = (("x-api-key", api_key),) if api_key else ()

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> "GrpcClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @staticmethod
    def request(rgb: ImageInput, initial: ImageInput, depth: Optional[ImageInput] = None,
                xyz: Optional[ImageInput] = None, foreground: Optional[ImageInput] = None, *,
                request_id: Optional[str] = None, **options: Any):
        """A ``rice.v1.RefineRequest`` (same arguments as :meth:`refine`)."""
        scale = options.get("depth_scale") or rio.DEFAULT_DEPTH_SCALE
        images = prepare_images(scale, rgb=rgb, depth=depth, xyz=xyz, initial=initial, foreground=foreground)
        return build_request(images, build_options(request_id=request_id, **options))

    def refine(self, rgb: ImageInput, initial: ImageInput, depth: Optional[ImageInput] = None,
               xyz: Optional[ImageInput] = None, foreground: Optional[ImageInput] = None, *,
               timeout_s: Optional[float] = None, request_id: Optional[str] = None, **options: Any) -> RefineOutput:
        """``timeout_s`` is the gRPC deadline (the server returns a partial result within it)."""
        import grpc

        req = self.request(rgb, initial, depth, xyz, foreground, request_id=request_id, **options)
        try:
            return output_from_message(self.stub.Refine(req, timeout=timeout_s, metadata=self.metadata))
        except grpc.RpcError as e:
            raise _grpc_error(e) from None

    def score(self, rgb: ImageInput, labels: ImageInput, depth: Optional[ImageInput] = None,
              xyz: Optional[ImageInput] = None, foreground: Optional[ImageInput] = None, *,
              intrinsics: Any = None, depth_scale: Optional[float] = None, min_size: Optional[int] = None,
              timeout_s: Optional[float] = None, request_id: Optional[str] = None) -> ScoreOutput:
        """SGS-Net's quality estimate of ``labels`` (``rice.v1.Refiner/Score``); ``timeout_s`` is the gRPC deadline."""
        import grpc

        images = prepare_images(depth_scale or rio.DEFAULT_DEPTH_SCALE, rgb=rgb, depth=depth, xyz=xyz,
                                labels=labels, foreground=foreground)
        req = build_score_request(images, build_score_options(intrinsics=intrinsics, depth_scale=depth_scale,
                                                              min_size=min_size, request_id=request_id))
        try:
            return score_from_message(self.stub.Score(req, timeout=timeout_s, metadata=self.metadata))
        except grpc.RpcError as e:
            raise _grpc_error(e) from None

    def stream(self, requests: Iterable[Any], *, timeout_s: Optional[float] = None) -> Iterator[RefineOutput]:
        """Send ``RefineRequest`` messages (see :meth:`request`) or kwargs dicts; yields results in order.

        A frame that failed yields a RefineOutput with ``error`` set; the stream goes on.
        """
        import grpc

        def gen():
            for r in requests:
                yield self.request(**r) if isinstance(r, dict) else r

        try:
            for msg in self.stub.RefineStream(gen(), timeout=timeout_s, metadata=self.metadata):
                yield output_from_message(msg)
        except grpc.RpcError as e:
            raise _grpc_error(e) from None


def _grpc_error(e) -> RiceError:
    md = dict(e.trailing_metadata() or ())
    retry = md.get("retry-after-ms")
    return RiceError(e.details() or str(e.code()), code=e.code().name, field=md.get("rice-error-field"),
                     retry_after_s=int(retry) / 1000.0 if retry else None, type=md.get("rice-error-type"))
