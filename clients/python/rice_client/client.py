"""REST and gRPC clients for the RICE service: numpy arrays or file paths in, numpy arrays out.

Inputs: ``rgb`` uint8 H×W×3 or a PNG/JPEG path; ``depth`` float32 metres H×W (sent exactly:
.npy / RAW float32), uint16 PNG units, or a PNG/.npy path; ``xyz`` float32 H×W×3;
``initial`` / ``labels`` integer H×W or a PNG path; ``foreground`` bool H×W or a PNG path;
encoded ``bytes`` are sent as they are. Failures raise a :class:`~rice_client.errors.RiceError`
subclass (:mod:`rice_client.errors`) with the HTTP status / gRPC code, the field and the retry hint.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Optional, Sequence, Union

import numpy as np

from . import errors as E
from .images import decode_labels, decode_png, encode_png, npy_bytes, sniff
from ._proto.rice.v1 import refiner_pb2 as _pb2  # the messages only (grpc is imported by GrpcClient)

ImageInput = Union[np.ndarray, str, Path, bytes]
DEFAULT_DEPTH_SCALE = 0.001  # metres per depth PNG unit (millimetres), the server's default
# the tree / budget fields a request carries: those of the proto's TreeParams and Budget messages, in their
# order (the server's RefineParams declares the same; tests/test_param_schema.py holds all of them together)
TREE_FIELDS = tuple(f.name for f in _pb2.TreeParams.DESCRIPTOR.fields)
BUDGET_FIELDS = tuple(f.name for f in _pb2.Budget.DESCRIPTOR.fields)
_ENGINE_ONLY = ("cache",)  # RefineParams fields that change how the engine works, never its result


@dataclass
class RefineOutput:
    request_id: str
    labels: Optional[np.ndarray]  # uint16 H×W, ids 1..N
    uncertainty: Optional[np.ndarray] = None  # float32 H×W in [0, 1]
    contour_mean: Optional[np.ndarray] = None  # float32 H×W
    objects: list[dict[str, Any]] = field(default_factory=list)  # id, area, bbox, confidence, op, uncertain, doubts
    num_objects: int = 0
    score: float = 0.0
    stats: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    partial: bool = False
    notes: list[str] = field(default_factory=list)
    model_version: str = ""
    error: Optional[E.RiceError] = None  # RefineStream only: this frame failed


@dataclass
class ScoreOutput:
    """The answer of ``/v1/score`` / ``Score``."""

    request_id: str
    score: float  # SGS-Net's estimate of the labels' quality (its training target), in [0, 1]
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


def _encode_array(name: str, a: np.ndarray, encoding: str = "png") -> Union[bytes, np.ndarray]:
    """Arrays that PNG carries exactly become PNG bytes (``encoding="png"``) or stay arrays sent raw
    (``"raw"``: no encoding or decoding on either side, larger on the wire); float arrays are always raw."""
    if encoding not in ("png", "raw"):
        raise ValueError(f"image encoding: expected png or raw, got {encoding!r}")
    png = encode_png if encoding == "png" else np.ascontiguousarray
    if name == "rgb":
        if a.dtype != np.uint8 or a.ndim not in (2, 3):
            raise ValueError(f"rgb: expected a uint8 H×W×3 array, got {a.dtype} {a.shape}")
        return png(a)
    if name in ("initial", "labels", "foreground"):
        if a.dtype == bool:
            a = a.astype(np.uint8)
        if not np.issubdtype(a.dtype, np.integer) or a.ndim != 2:
            raise ValueError(f"{name}: expected an integer H×W array, got {a.dtype} {a.shape}")
        lo, hi = (int(a.min()), int(a.max())) if a.size else (0, 0)
        if lo < 0 or hi > 65535:
            raise ValueError(f"{name}: ids must lie in [0, 65535], got [{lo}, {hi}]")
        return png(a.astype(np.uint16 if hi > 255 else np.uint8))
    if name == "depth" and a.dtype == np.uint16:
        return png(a)
    return np.ascontiguousarray(a, dtype=np.float32)


def prepare_images(depth_scale: Optional[float] = None, *, image_encoding: str = "png",
                   **images: Optional[ImageInput]) -> dict[str, Union[bytes, np.ndarray]]:
    """Each given image as bytes to send (PNG/JPEG/.npy) or an array (sent raw).

    ``image_encoding``: ``png`` (arrays PNG carries exactly are sent as PNG) or ``raw`` (every array
    is sent as it is: nothing to encode here or decode there, the better choice on loopback and fast
    links). Files and bytes are always sent as they are. ``depth_scale`` is unused (kept for the call
    shape: a uint16 depth is sent in its units and the request's ``depth_scale`` says what they are).
    """
    out = {}
    for name, v in images.items():
        if v is None:
            continue
        x = _load(v, name)
        out[name] = _encode_array(name, x, image_encoding) if isinstance(x, np.ndarray) else x
    return out


IMAGE_ENCODINGS = ("auto", "png", "raw")


def is_local_target(target: str) -> bool:
    """Whether a server address (``http://host:port``, ``host:port``, a gRPC target such as
    ``dns:///host:port``, ``ipv4:127.0.0.1:50051`` or ``unix:/path``) names this machine:
    ``localhost``, 127.0.0.0/8, ``::1`` or a Unix socket."""
    import ipaddress
    from urllib.parse import urlsplit

    t = target.strip()
    if t.startswith(("unix:", "unix-abstract:")):
        return True
    if "://" in t and not t.startswith("dns:"):
        host = urlsplit(t).hostname or ""
    else:
        t = re.sub(r"^(dns:(//[^/]*)?/|ipv4:|ipv6:)", "", t).split(",")[0]
        if t.startswith("["):
            host = t[1:t.find("]")] if "]" in t else t[1:]
        elif t.count(":") > 1:  # a bare IPv6 address
            host = t
        else:
            host = t.rsplit(":", 1)[0] if ":" in t else t
    host = host.lower().rstrip(".")
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def resolve_image_encoding(image_encoding: str, target: str) -> str:
    """``auto`` → ``raw`` for a server on this machine (PNG costs more time than its bytes save on
    loopback), ``png`` for one across a network; ``png`` and ``raw`` as they are."""
    if image_encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"image_encoding: expected one of {', '.join(IMAGE_ENCODINGS)}, got {image_encoding!r}")
    if image_encoding == "auto":
        return "raw" if is_local_target(target) else "png"
    return image_encoding


def _intrinsics(v: Any) -> dict[str, float]:
    keys = ("fx", "fy", "cx", "cy")
    if isinstance(v, Mapping):
        return {k: float(v[k]) for k in keys}
    if all(hasattr(v, k) for k in keys):  # e.g. rice_engine.Intrinsics
        return {k: float(getattr(v, k)) for k in keys}
    fx, fy, cx, cy = v
    return {"fx": float(fx), "fy": float(fy), "cx": float(cx), "cy": float(cy)}


def _params_dict(params: Any) -> dict[str, Any]:
    """A params dict, or an object with ``to_dict()`` / a dataclass (e.g. ``rice_engine.RefineParams``)."""
    if params is None:
        return {}
    if isinstance(params, Mapping):
        return {k: v for k, v in params.items() if v is not None}
    if hasattr(params, "to_dict"):
        d, as_dict = dict(params.to_dict()), lambda x: dict(x.to_dict())
    elif dataclasses.is_dataclass(params) and not isinstance(params, type):
        d, as_dict = dataclasses.asdict(params), dataclasses.asdict
    else:
        raise TypeError(f"params: expected a dict or RefineParams, got {type(params).__name__}")
    for k in _ENGINE_ONLY:
        d.pop(k, None)
    try:
        defaults = as_dict(type(params)())
    except Exception:  # noqa: BLE001 - a class without defaults: every field must be one the API carries
        defaults = {}
    known = TREE_FIELDS + BUDGET_FIELDS + ("seed",)
    missing = object()
    # engine fields the API does not carry are fine at their defaults (the server uses the same); None: the
    # server's (the checkpoint's) default
    return {k: v for k, v in d.items() if v is not None and (k in known or v != defaults.get(k, missing))}


def build_options(*, intrinsics: Any = None, depth_scale: Optional[float] = None, params: Any = None,
                  seed: Optional[int] = None, deadline_ms: Optional[float] = None,
                  outputs: Optional[Sequence[str]] = None, float_encoding: str = "png",
                  request_id: Optional[str] = None) -> dict[str, Any]:
    """The JSON ``params`` object (the same shape as the protobuf request's fields).

    ``params``: a dict of tree / budget fields (``TREE_FIELDS``: ``iterations``, ``branch``, ``perturbations``,
    ``threshold``, ``ops``, ``min_size``, ``use_sgs``, ``margin``, ``add_margin``, ``merge_margin``,
    ``delete_margin``, ``min_cut_step``, ``split_pool``, ``foreground_gate``, ``seam_weight``, ``outline_weight``, ``add_min_seen``;
    ``BUDGET_FIELDS``: ``max_nodes``,
    ``max_edges``, ``deadline_ms``; and ``seed``), or a ``RefineParams``.
    """
    d: dict[str, Any] = {}
    if request_id:
        d["request_id"] = request_id
    if intrinsics is not None:
        d["intrinsics"] = _intrinsics(intrinsics)
    if depth_scale is not None:
        d["depth_scale"] = float(depth_scale)
    p = _params_dict(params)
    tree = {k: p.pop(k) for k in TREE_FIELDS if k in p}
    budget = {k: p.pop(k) for k in BUDGET_FIELDS if k in p}
    if "seed" in p:
        d["seed"] = p.pop("seed")
    if p:
        raise ValueError(f"unknown params {sorted(p)}; known: {sorted(TREE_FIELDS + BUDGET_FIELDS + ('seed',))}")
    if "ops" in tree:
        tree["ops"] = [tree["ops"]] if isinstance(tree["ops"], str) else list(tree["ops"])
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


def _float_map(a: np.ndarray) -> np.ndarray:
    return a if a.dtype == np.float32 else a.astype(np.float32) / 255.0


def add_client_timings(out: Any, t0: float, t_sent: float, t_back: float, t_done: float) -> Any:
    """Add the client's side of one round trip to ``out.timings`` (seconds; ``time.perf_counter()`` marks):
    ``client_encode`` (arrays → request body), ``client_decode`` (response → arrays), ``round_trip`` (all
    of it) and ``wire`` (the time between sending and receiving that the server's ``total`` does not
    cover: the bytes on the wire, HTTP/2 or HTTP framing, the reply's final serialisation)."""
    tm = out.timings
    tm["client_encode"] = t_sent - t0
    tm["client_decode"] = t_done - t_back
    tm["round_trip"] = t_done - t0
    if "total" in tm:
        tm["wire"] = max(0.0, (t_back - t_sent) - float(tm["total"]))
    return out


# --------------------------------------------------------------------------- protobuf
def _pb():
    return _pb2


def _fill_images(req: Any, images: dict[str, Union[bytes, np.ndarray]]) -> None:
    pb = _pb()
    for name, v in images.items():
        img = getattr(req, name)
        if isinstance(v, np.ndarray):
            dt = {np.dtype(np.uint8): pb.Image.UINT8, np.dtype(np.uint16): pb.Image.UINT16,
                  np.dtype(np.float32): pb.Image.FLOAT32}[v.dtype]
            img.CopyFrom(pb.Image(encoding=pb.Image.RAW, data=np.ascontiguousarray(v, dtype=v.dtype.newbyteorder("<"))
                                  .tobytes(), dtype=dt, shape=list(v.shape)))
        else:
            enc = {"png": pb.Image.PNG, "jpeg": pb.Image.JPEG}.get(sniff(v), pb.Image.ENCODING_UNSPECIFIED)
            img.CopyFrom(pb.Image(encoding=enc, data=v))


def _message(cls: Any, images: dict[str, Union[bytes, np.ndarray]], options: dict[str, Any]) -> Any:
    """A request message of ``cls`` with what refine and score requests share: images, request id,
    intrinsics, depth scale."""
    req = cls()
    _fill_images(req, images)
    if options.get("request_id"):
        req.request_id = options["request_id"]
    if "intrinsics" in options:
        req.intrinsics.CopyFrom(_pb().Intrinsics(**options["intrinsics"]))
    if "depth_scale" in options:
        req.depth_scale = options["depth_scale"]
    return req


def build_request(images: dict[str, Union[bytes, np.ndarray]], options: dict[str, Any]):
    """A ``rice.v1.RefineRequest`` from prepared images and an options dict (:func:`build_options`)."""
    pb = _pb()
    req = _message(pb.RefineRequest, images, options)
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


def build_score_request(images: dict[str, Union[bytes, np.ndarray]], options: dict[str, Any]):
    """A ``rice.v1.ScoreRequest`` from prepared images and a score options dict."""
    req = _message(_pb().ScoreRequest, images, options)
    for k in ("min_size", "deadline_ms"):
        if k in options:
            setattr(req, k, options[k])
    return req


_DECODERS: Optional[Any] = None
_DECODERS_LOCK = threading.Lock()


def _side_by_side(jobs: dict[str, Callable[[], Any]]) -> dict[str, Any]:
    """Run independent decoders in threads (PNG decoding releases the GIL: a reply's three maps in about
    the time of the largest); one job runs here."""
    global _DECODERS
    if len(jobs) <= 1:
        return {k: f() for k, f in jobs.items()}
    with _DECODERS_LOCK:
        if _DECODERS is None:
            from concurrent.futures import ThreadPoolExecutor

            _DECODERS = ThreadPoolExecutor(3, thread_name_prefix="rice-client-decode")
    futures = {k: _DECODERS.submit(f) for k, f in jobs.items()}
    return {k: f.result() for k, f in futures.items()}


def _pb_image(img: Any) -> Optional[np.ndarray]:
    pb = _pb()
    if not img.data:
        return None
    if img.encoding == pb.Image.RAW:
        dt = {pb.Image.UINT8: "<u1", pb.Image.UINT16: "<u2", pb.Image.FLOAT32: "<f4"}[img.dtype]
        return np.frombuffer(img.data, dtype=dt).reshape(tuple(img.shape)).astype(np.dtype(dt).newbyteorder("="))
    return decode_png(img.data, "output")


def output_from_message(msg: Any) -> RefineOutput:
    """A ``rice.v1.RefineResponse`` as a :class:`RefineOutput`."""
    from google.protobuf.json_format import MessageToDict

    err = None
    if msg.HasField("error"):
        e = msg.error
        err = E.make_error(e.message, code=e.code, field=e.field or None, retry_after_s=e.retry_after_s or None,
                           type=e.type or None)
    maps = _side_by_side({k: (lambda m=getattr(msg, k): _pb_image(m)) for k in ("labels", "uncertainty", "contour_mean")
                          if getattr(msg, k).data})
    unc, cm, labels = maps.get("uncertainty"), maps.get("contour_mean"), maps.get("labels")
    return RefineOutput(
        request_id=msg.request_id, labels=labels.astype(np.uint16) if labels is not None else None,
        uncertainty=_float_map(unc) if unc is not None else None,
        contour_mean=_float_map(cm) if cm is not None else None,
        objects=[{"id": o.id, "area": o.area, "bbox": list(o.bbox), "confidence": o.confidence, "op": o.op,
                  "uncertain": o.uncertain, "doubts": dict(o.doubts)}
                 for o in msg.objects],
        num_objects=msg.num_objects, score=msg.score,
        stats=MessageToDict(msg.stats, preserving_proto_field_name=True, always_print_fields_with_no_presence=True),
        timings=dict(msg.timings), partial=msg.partial, notes=list(msg.notes), model_version=msg.model_version,
        error=err)


def score_from_message(msg: Any) -> ScoreOutput:
    """A ``rice.v1.ScoreResponse`` as a :class:`ScoreOutput`."""
    missed = _pb_image(msg.missed_labels)
    return ScoreOutput(
        request_id=msg.request_id, score=msg.score,
        objects=[{"id": o.id, "area": o.area, "bbox": list(o.bbox), "keep": o.keep if o.HasField("keep") else None}
                 for o in msg.objects],
        missed=[{"id": m.id, "area": m.area, "bbox": list(m.bbox), "keep": m.keep} for m in msg.missed],
        missed_labels=missed.astype(np.uint16) if missed is not None else None,
        notes=list(msg.notes), timings=dict(msg.timings), model_version=msg.model_version)


def _json_image(d: dict[str, Any], name: str) -> np.ndarray:
    """One output image of a JSON reply (``{"encoding", "data", ...}``) as an array."""
    raw = base64.b64decode(d["data"])
    if d["encoding"] == "raw":
        return np.frombuffer(raw, dtype="<f4").reshape(d["shape"]).astype(np.float32)
    if name == "labels":
        return decode_labels(raw, name)
    return _float_map(decode_png(raw, name).astype(np.uint8))


# --------------------------------------------------------------------------- REST
class RestClient:
    """``POST /v1/refine`` and ``POST /v1/score`` over HTTP (httpx, one pooled connection)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8080", *, api_key: Optional[str] = None,
                 timeout_s: float = 120.0, verify: Any = True, image_encoding: str = "auto"):
        """``image_encoding``: how arrays are sent (:data:`IMAGE_ENCODINGS`): ``auto`` (default) sends them
        raw to a server on this machine and as PNG to any other; ``png``; ``raw``."""
        import httpx

        self.image_encoding = resolve_image_encoding(image_encoding, base_url)
        headers = {"X-API-Key": api_key} if api_key else {}
        if isinstance(verify, (str, Path)):  # a CA bundle / self-signed certificate file
            import ssl

            verify = ssl.create_default_context(cafile=str(verify))
        self.http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout_s, verify=verify)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "RestClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def refine(self, rgb: ImageInput, initial: Optional[ImageInput] = None, depth: Optional[ImageInput] = None,
               xyz: Optional[ImageInput] = None, foreground: Optional[ImageInput] = None, *,
               body: str = "multipart", accept: str = "json", request_id: Optional[str] = None,
               **options: Any) -> RefineOutput:
        """``initial``: the segmentation to refine; None: the server's classical segmenter makes one.
        ``options``: intrinsics, depth_scale, params (dict or RefineParams), seed, deadline_ms, outputs,
        float_encoding. ``body``: multipart | protobuf; ``accept``: json | protobuf | png.

        The result's ``timings`` add the client's side of the round trip (:func:`add_client_timings`)."""
        t0 = time.perf_counter()
        images = prepare_images(rgb=rgb, depth=depth, xyz=xyz, initial=initial, foreground=foreground,
                                image_encoding=self.image_encoding)
        opts = build_options(request_id=request_id, **options)
        accept_h = {"json": "application/json", "protobuf": "application/x-protobuf", "png": "image/png"}[accept]
        r = self._post("/v1/refine", images, opts, lambda: build_request(images, opts), body, {"Accept": accept_h},
                       sent=(t_sent := []))
        t_back = time.perf_counter()
        out = self._parse(r, accept)
        return add_client_timings(out, t0, t_sent[0] if t_sent else t0, t_back, time.perf_counter())

    def score(self, rgb: ImageInput, labels: ImageInput, depth: Optional[ImageInput] = None,
              xyz: Optional[ImageInput] = None, foreground: Optional[ImageInput] = None, *,
              intrinsics: Any = None, depth_scale: Optional[float] = None, min_size: Optional[int] = None,
              deadline_ms: Optional[float] = None, body: str = "multipart", accept: str = "json",
              request_id: Optional[str] = None) -> ScoreOutput:
        """SGS-Net's quality estimate of ``labels`` (``POST /v1/score``). ``body``: multipart | protobuf;
        ``accept``: json | protobuf."""
        images = prepare_images(rgb=rgb, depth=depth, xyz=xyz, labels=labels, foreground=foreground,
                                image_encoding=self.image_encoding)
        opts = build_score_options(intrinsics=intrinsics, depth_scale=depth_scale, min_size=min_size,
                                   deadline_ms=deadline_ms, request_id=request_id)
        accept_h = {"json": "application/json", "protobuf": "application/x-protobuf"}[accept]
        r = self._post("/v1/score", images, opts, lambda: build_score_request(images, opts), body,
                       {"Accept": accept_h})
        if r.status_code != 200:
            self._raise(r)
        if accept == "protobuf":
            return score_from_message(_pb().ScoreResponse.FromString(r.content))
        d = r.json()
        missed = decode_labels(base64.b64decode(d["missed_labels"]["data"]), "missed_labels")
        return ScoreOutput(request_id=d["request_id"], score=d["score"], objects=d["objects"], missed=d["missed"],
                           missed_labels=missed, notes=d["notes"], timings=d["timings"],
                           model_version=d["model_version"])

    def _send(self, method: str, path: str, **kw: Any):
        import httpx

        try:
            return self.http.request(method, path, **kw)
        except httpx.TimeoutException as e:
            raise E.DeadlineExceeded(f"no answer from {self.http.base_url} within the client's timeout "
                                     f"({type(e).__name__})") from e
        except httpx.TransportError as e:
            raise E.ConnectionFailed(f"cannot reach {self.http.base_url}: {type(e).__name__}: {e}") from e

    def _post(self, path: str, images: dict[str, Union[bytes, np.ndarray]], opts: dict[str, Any],
              message: Any, body: str, headers: dict[str, str], sent: Optional[list[float]] = None):
        """``sent``: gets the ``time.perf_counter()`` at which the body was ready to send."""
        sent = [] if sent is None else sent
        if body == "protobuf":
            content = message().SerializeToString()
            sent.append(time.perf_counter())
            return self._send("POST", path, content=content,
                              headers={**headers, "Content-Type": "application/x-protobuf"})
        if body != "multipart":
            raise ValueError(f"body: expected multipart or protobuf, got {body!r}")
        files = []
        for name, v in images.items():
            if isinstance(v, np.ndarray):
                files.append((name, (f"{name}.npy", npy_bytes(v), "application/octet-stream")))
            else:
                kind = sniff(v)
                files.append((name, (f"{name}.{'jpg' if kind == 'jpeg' else kind}", v,
                                     {"png": "image/png", "jpeg": "image/jpeg"}.get(kind, "application/octet-stream"))))
        files.append(("params", ("params.json", json.dumps(opts).encode(), "application/json")))
        sent.append(time.perf_counter())
        return self._send("POST", path, files=files, headers=headers)

    @staticmethod
    def _raise(r: Any) -> None:
        try:
            p = r.json()
            if not isinstance(p, dict):
                raise ValueError
        except ValueError:
            p = {"detail": r.text.strip() or r.reason_phrase}
        if p.get("retry_after_s") is None and r.headers.get("retry-after", "").isdigit():
            p["retry_after_s"] = float(r.headers["retry-after"])
        raise E.from_problem(r.status_code, p, r.reason_phrase)

    def _parse(self, r: Any, accept: str) -> RefineOutput:
        if r.status_code != 200:
            self._raise(r)
        if accept == "protobuf":
            return output_from_message(_pb().RefineResponse.FromString(r.content))
        if accept == "png":
            return RefineOutput(request_id=r.headers.get("x-request-id", ""),
                                labels=decode_labels(r.content, "labels"),
                                num_objects=int(r.headers.get("x-rice-num-objects", 0)),
                                score=float(r.headers.get("x-rice-score", 0)),
                                partial=r.headers.get("x-rice-partial") == "true",
                                notes=json.loads(r.headers.get("x-rice-notes", "[]")),
                                model_version=r.headers.get("x-rice-model-version", ""))
        d = r.json()
        arrays = _side_by_side({name: (lambda name=name: _json_image(d[name], name))
                                for name in ("labels", "uncertainty", "contour_mean") if d.get(name)})
        return RefineOutput(request_id=d["request_id"], labels=arrays.get("labels"),
                            uncertainty=arrays.get("uncertainty"), contour_mean=arrays.get("contour_mean"),
                            objects=d["objects"], num_objects=d["num_objects"], score=d["score"], stats=d["stats"],
                            timings=d["timings"], partial=d["partial"], notes=d["notes"],
                            model_version=d["model_version"])

    def health(self) -> bool:
        """``GET /healthz``: the process is alive (raises ConnectionFailed when nothing answers)."""
        return self._send("GET", "/healthz").status_code == 200

    def ready(self) -> bool:
        """``GET /readyz``: every worker loaded, the queue has room, not draining."""
        return self._send("GET", "/readyz").status_code == 200

    def models(self) -> dict[str, Any]:
        """``GET /v1/models``: model version, devices, limits."""
        r = self._send("GET", "/v1/models")
        if r.status_code != 200:
            self._raise(r)
        return r.json()


# --------------------------------------------------------------------------- gRPC
class GrpcClient:
    """``rice.v1.Refiner`` over gRPC (sync stubs): Refine, RefineStream, Score."""

    def __init__(self, target: str = "127.0.0.1:50051", *, api_key: Optional[str] = None,
                 root_certificates: Optional[bytes] = None, tls: bool = False, max_message_bytes: int = 256 << 20,
                 image_encoding: str = "auto"):
        """``image_encoding``: how arrays are sent (:data:`IMAGE_ENCODINGS`): ``auto`` (default) sends them
        raw to a server on this machine and as PNG to any other; ``png``; ``raw``."""
        import grpc

        from .proto import refiner_pb2_grpc as pb_grpc

        opts = [("grpc.max_receive_message_length", max_message_bytes),
                ("grpc.max_send_message_length", max_message_bytes)]
        if tls or root_certificates:
            self.channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates), options=opts)
        else:
            self.channel = grpc.insecure_channel(target, options=opts)
        self.stub = pb_grpc.RefinerStub(self.channel)
        self.image_encoding = resolve_image_encoding(image_encoding, target)
        self.metadata = (("x-api-key", api_key),) if api_key else ()

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> "GrpcClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @staticmethod
    def request(rgb: ImageInput, initial: Optional[ImageInput] = None, depth: Optional[ImageInput] = None,
                xyz: Optional[ImageInput] = None, foreground: Optional[ImageInput] = None, *,
                request_id: Optional[str] = None, image_encoding: str = "png", **options: Any):
        """A ``rice.v1.RefineRequest`` (same arguments as :meth:`refine`; arrays as PNG unless
        ``image_encoding="raw"``)."""
        images = prepare_images(rgb=rgb, depth=depth, xyz=xyz, initial=initial, foreground=foreground,
                                image_encoding=image_encoding)
        return build_request(images, build_options(request_id=request_id, **options))

    def refine(self, rgb: ImageInput, initial: Optional[ImageInput] = None, depth: Optional[ImageInput] = None,
               xyz: Optional[ImageInput] = None, foreground: Optional[ImageInput] = None, *,
               timeout_s: Optional[float] = None, request_id: Optional[str] = None, **options: Any) -> RefineOutput:
        """``timeout_s`` is the gRPC deadline (the server returns a partial result within it). The result's
        ``timings`` add the client's side of the round trip (:func:`add_client_timings`)."""
        import grpc

        t0 = time.perf_counter()
        req = self.request(rgb, initial, depth, xyz, foreground, request_id=request_id,
                           image_encoding=self.image_encoding, **options)
        t_sent = time.perf_counter()
        try:
            msg = self.stub.Refine(req, timeout=timeout_s, metadata=self.metadata)
        except grpc.RpcError as e:
            raise E.from_grpc(e) from None
        t_back = time.perf_counter()
        return add_client_timings(output_from_message(msg), t0, t_sent, t_back, time.perf_counter())

    def score(self, rgb: ImageInput, labels: ImageInput, depth: Optional[ImageInput] = None,
              xyz: Optional[ImageInput] = None, foreground: Optional[ImageInput] = None, *,
              intrinsics: Any = None, depth_scale: Optional[float] = None, min_size: Optional[int] = None,
              timeout_s: Optional[float] = None, request_id: Optional[str] = None) -> ScoreOutput:
        """SGS-Net's quality estimate of ``labels`` (``rice.v1.Refiner/Score``); ``timeout_s`` is the gRPC deadline."""
        import grpc

        images = prepare_images(rgb=rgb, depth=depth, xyz=xyz, labels=labels, foreground=foreground,
                                image_encoding=self.image_encoding)
        req = build_score_request(images, build_score_options(intrinsics=intrinsics, depth_scale=depth_scale,
                                                              min_size=min_size, request_id=request_id))
        try:
            return score_from_message(self.stub.Score(req, timeout=timeout_s, metadata=self.metadata))
        except grpc.RpcError as e:
            raise E.from_grpc(e) from None

    def stream(self, requests: Iterable[Any], *, timeout_s: Optional[float] = None) -> Iterator[RefineOutput]:
        """Send ``RefineRequest`` messages (see :meth:`request`) or kwargs dicts; yields results in order.

        A frame that failed yields a RefineOutput with ``error`` set (a RiceError subclass); the
        stream goes on. Only stream-level failures (authentication, shutdown, transport) raise.
        """
        import grpc

        def gen():
            for r in requests:
                yield self.request(**{"image_encoding": self.image_encoding, **r}) if isinstance(r, dict) else r

        try:
            for msg in self.stub.RefineStream(gen(), timeout=timeout_s, metadata=self.metadata):
                yield output_from_message(msg)
        except grpc.RpcError as e:
            raise E.from_grpc(e) from None
