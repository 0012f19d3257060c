"""``rice client`` (send one frame to a running service: refine it, or ``--score`` its labels) and
``rice demo`` (the README's quick start)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Optional

import numpy as np

import rice_engine
from rice_engine import image_io as rio
from rice_engine.types import add_param_flags, param_specs, params_from_flags

DEMO_FRAME = Path(rice_engine.__file__).resolve().parent / "assets" / "demo"
DEFAULT_URL = "http://127.0.0.1:8080"
DEFAULT_GRPC = "127.0.0.1:50051"


# --------------------------------------------------------------------------- pictures
def colorize(labels: np.ndarray) -> np.ndarray:
    """uint16 H×W labels → uint8 H×W×3 RGB, a fixed colour per id, black background."""
    rng = np.random.default_rng(12345)
    lut = rng.integers(60, 256, size=(int(labels.max(initial=0)) + 1, 3), dtype=np.uint8)
    lut[0] = 0
    return lut[labels]


def overlay(rgb: np.ndarray, labels: np.ndarray, uncertainty: Optional[np.ndarray] = None,
            initial: Optional[np.ndarray] = None, uncertain_ids: tuple[int, ...] = ()) -> np.ndarray:
    """uint8 RGB panels side by side: [initial over RGB |] refined over RGB [| uncertainty: heat over the
    dimmed image, the objects on the "look here" list outlined]."""
    from rice_engine.viz import uncertainty_view

    def blend(lab: np.ndarray) -> np.ndarray:
        col = colorize(lab)
        out = np.where(lab[..., None] > 0, (0.45 * rgb + 0.55 * col).astype(np.uint8), rgb)
        edge = np.zeros(lab.shape, bool)
        edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
        edge[1:, :] |= lab[1:, :] != lab[:-1, :]
        out[edge] = 255
        return out

    panels = ([blend(initial)] if initial is not None else []) + [blend(labels)]
    if uncertainty is not None:
        panels.append(uncertainty_view(rgb, labels, uncertainty, uncertain_ids=uncertain_ids))
    return np.concatenate(panels, axis=1)


def write_outputs(out_dir: Path, out: Any, rgb: Optional[np.ndarray] = None,
                  initial: Optional[np.ndarray] = None, stem: str = "") -> list[Path]:
    """labels.png, uncertainty.png, result.json (and overlay.png with ``rgb``) under ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if out.labels is not None:
        rio.write_labels(out_dir / f"{stem}labels.png", out.labels)
        written.append(out_dir / f"{stem}labels.png")
    if out.uncertainty is not None:
        (out_dir / f"{stem}uncertainty.png").write_bytes(rio.encode_uncertainty(out.uncertainty))
        written.append(out_dir / f"{stem}uncertainty.png")
    summary = {k: getattr(out, k) for k in ("request_id", "num_objects", "objects", "score", "stats", "timings",
                                            "partial", "notes", "model_version")}
    (out_dir / f"{stem}result.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    written.append(out_dir / f"{stem}result.json")
    if rgb is not None and out.labels is not None:
        look = tuple(int(o["id"]) for o in (out.objects or []) if o.get("uncertain"))
        rio.write_rgb(out_dir / f"{stem}overlay.png", overlay(rgb, out.labels, out.uncertainty, initial, look))
        written.append(out_dir / f"{stem}overlay.png")
    return written


# --------------------------------------------------------------------------- rice client
WIRE_PARAMS = tuple(s.name for s in param_specs() if s.wire)  # the RefineParams fields a request carries


def _params_from_args(a: argparse.Namespace) -> dict[str, Any]:
    """The tree / budget fields set on the command line (seed and deadline_ms travel apart)."""
    return params_from_flags(a, [n for n in WIRE_PARAMS if n not in ("seed", "deadline_ms")])


def _intrinsics(text: Optional[str]):
    if text is None:
        return None
    if Path(text).is_file():
        return rio.read_intrinsics(text)
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 4:
        raise SystemExit("--intrinsics: expected fx,fy,cx,cy or a JSON file")
    return tuple(parts)


def _client(a: argparse.Namespace):
    from ..client import GrpcClient, RestClient

    if a.grpc:
        return GrpcClient(a.grpc, api_key=a.api_key)
    return RestClient(a.url, api_key=a.api_key)


def run_client(a: argparse.Namespace) -> int:
    from rice_engine.data.frame_format import read_frame

    from ..client import GrpcClient, RiceError

    kw: dict[str, Any] = {"seed": a.seed, "deadline_ms": a.deadline_ms, "params": _params_from_args(a)}
    rgb_arr = initial_arr = None
    given = a.labels or a.initial  # the labels to send, if named on the command line
    if a.frame:
        frame, _, initial = read_frame(a.frame)
        if initial is None and given is None:
            print(f"rice client: {a.frame} has no initial.png; pass --initial (or --labels)", file=sys.stderr)
            return 2
        images = {"rgb": frame.rgb, "depth": frame.depth, "initial": given or initial}
        kw["intrinsics"] = frame.intrinsics
        rgb_arr, initial_arr = frame.rgb, (rio.read_labels(given) if given else initial)
    else:
        if not (a.rgb and given and (a.depth or a.xyz)):
            print("rice client: pass --frame DIR, or --rgb, --initial (or --labels) and --depth (or --xyz)",
                  file=sys.stderr)
            return 2
        images = {"rgb": a.rgb, "initial": given, "depth": a.depth, "xyz": a.xyz, "foreground": a.foreground}
        kw["intrinsics"] = _intrinsics(a.intrinsics)
        kw["depth_scale"] = a.depth_scale
        rgb_arr = rio.read_rgb(a.rgb)
        initial_arr = rio.read_labels(given)
    if a.score:
        return _run_score(a, images, kw)
    client = _client(a)
    try:
        if isinstance(client, GrpcClient):
            out = client.refine(**images, timeout_s=a.timeout_s, **kw)
        else:
            out = client.refine(**images, body=a.body, **kw)
    except RiceError as e:
        print(f"rice client: refused: {e!r}", file=sys.stderr)
        return 1
    finally:
        client.close()
    for p in write_outputs(Path(a.out), out, rgb_arr, initial_arr):
        print(p)
    print(json.dumps({"num_objects": out.num_objects, "score": out.score, "partial": out.partial,
                      "notes": out.notes, "timings": out.timings}))
    return 0


def _run_score(a: argparse.Namespace, images: dict[str, Any], kw: dict[str, Any]) -> int:
    """``rice client --score``: the labels' quality estimate; writes score.json and missed_labels.png."""
    from ..client import GrpcClient, RiceError

    images = dict(images)
    images["labels"] = images.pop("initial")
    opts = {"intrinsics": kw.get("intrinsics"), "depth_scale": kw.get("depth_scale"),
            "min_size": kw["params"].get("min_size")}
    client = _client(a)
    try:
        if isinstance(client, GrpcClient):
            out = client.score(**images, timeout_s=a.timeout_s, **opts)
        else:
            out = client.score(**images, body=a.body, deadline_ms=a.deadline_ms, **opts)
    except RiceError as e:
        print(f"rice client: refused: {e!r}", file=sys.stderr)
        return 1
    finally:
        client.close()
    out_dir = Path(a.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {k: getattr(out, k) for k in ("request_id", "score", "objects", "missed", "notes", "timings",
                                            "model_version")}
    (out_dir / "score.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    print(out_dir / "score.json")
    if out.missed_labels is not None:
        rio.write_labels(out_dir / "missed_labels.png", out.missed_labels)
        print(out_dir / "missed_labels.png")
    print(json.dumps({"score": out.score, "num_objects": len(out.objects), "missed": len(out.missed),
                      "notes": out.notes}))
    return 0


# --------------------------------------------------------------------------- rice demo
def run_demo(a: argparse.Namespace) -> int:
    from rice_engine.data.frame_format import is_frame_dir, read_frame

    from ..client import GrpcClient, RestClient, RiceError

    frame_dir = Path(a.frame)
    if not is_frame_dir(frame_dir) or not (frame_dir / "initial.png").is_file():
        print(f"rice demo: skipped: no bundled demo frame at {frame_dir} (expected rgb.png, depth.png, "
              "initial.png, meta.json); pass --frame DIR to use another frame")
        return 0
    frame, _, initial = read_frame(frame_dir)
    server = None
    url, target = a.url, a.grpc
    if a.start:
        from ..config import Settings
        from ..logs import setup_logging
        from ..server import ThreadedServer

        setup_logging("warning", "text")
        print("rice demo: starting a service in this process (loading the engine) …")
        server = ThreadedServer(Settings(host="127.0.0.1", http_port=0, grpc_port=0)).start(wait_ready_s=600)
        url, target = server.http_url, server.grpc_target
    try:
        rest = RestClient(url, api_key=a.api_key)
        try:
            rest.health()
        except Exception as e:  # noqa: BLE001 - tell the user what to do
            print(f"rice demo: no service at {url} ({type(e).__name__}); start one with `make serve` "
                  "(or `rice serve`), or run `rice demo --start`", file=sys.stderr)
            return 1
        out_dir = Path(a.out)
        kw = dict(rgb=frame.rgb, depth=frame.depth, initial=initial, intrinsics=frame.intrinsics, seed=a.seed)
        try:
            r1 = rest.refine(**kw)
            print(f"REST: {r1.num_objects} objects (from {len(np.unique(initial)) - 1}), score {r1.score:.3f}, "
                  f"{r1.timings.get('total', 0):.2f} s, partial={r1.partial}")
            write_outputs(out_dir, r1, frame.rgb, initial, stem="rest_")
            with GrpcClient(target, api_key=a.api_key) as g:
                r2 = g.refine(**kw)
            print(f"gRPC: {r2.num_objects} objects, score {r2.score:.3f}, {r2.timings.get('total', 0):.2f} s, "
                  f"same labels as REST: {bool(np.array_equal(r1.labels, r2.labels))}")
            write_outputs(out_dir, r2, frame.rgb, initial, stem="grpc_")
        except RiceError as e:
            print(f"rice demo: the service refused the frame: {e!r}", file=sys.stderr)
            return 1
        finally:
            rest.close()
        print(f"wrote {out_dir}/rest_overlay.png (initial | refined | uncertainty) and the other outputs")
        return 0
    finally:
        if server is not None:
            server.stop()


def register(subparsers) -> None:
    p = subparsers.add_parser("client", help="send one frame to a running service and write the outputs "
                                             "(--score: the quality estimate of its labels instead)")
    g = p.add_argument_group("where")
    g.add_argument("--url", default=DEFAULT_URL, help="REST base URL")
    g.add_argument("--grpc", default=None, metavar="HOST:PORT", help="use gRPC at this target instead of REST")
    g.add_argument("--api-key", default=None)
    g.add_argument("--body", choices=["multipart", "protobuf"], default="multipart", help="REST request body")
    g.add_argument("--timeout-s", type=float, default=None, help="gRPC deadline")
    f = p.add_argument_group("input")
    f.add_argument("--frame", help="a frame folder (rgb.png, depth.png, meta.json, initial.png)")
    f.add_argument("--rgb")
    f.add_argument("--depth", help="uint16 PNG (× --depth-scale metres) or float32 .npy metres")
    f.add_argument("--xyz", help="float32 .npy H×W×3")
    f.add_argument("--initial", help="initial segmentation PNG")
    f.add_argument("--labels", help="the segmentation to send (overrides --initial and the frame's initial.png)")
    f.add_argument("--foreground")
    f.add_argument("--intrinsics", help="fx,fy,cx,cy or a JSON file")
    f.add_argument("--depth-scale", type=float, default=None, help="metres per depth PNG unit (default 0.001)")
    t = p.add_argument_group("refinement")
    add_param_flags(t, WIRE_PARAMS)  # one flag per RefineParams field a request carries, from its schema
    p.add_argument("--score", action="store_true",
                   help="POST /v1/score (gRPC Score): SGS-Net's quality estimate of the labels, keep probability "
                        "per mask and uncovered foreground regions; writes score.json and missed_labels.png")
    p.add_argument("--out", default="rice_out", help="output folder")
    p.set_defaults(func=run_client)

    d = subparsers.add_parser("demo", help="send the bundled demo frame through REST and gRPC; write an overlay")
    d.add_argument("--url", default=DEFAULT_URL)
    d.add_argument("--grpc", default=DEFAULT_GRPC, metavar="HOST:PORT")
    d.add_argument("--api-key", default=None)
    d.add_argument("--frame", default=str(DEMO_FRAME), help="frame folder (default: the bundled demo frame)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", default="demo_out")
    d.add_argument("--start", action="store_true", help="start a service in this process instead of using one")
    d.set_defaults(func=run_demo)
