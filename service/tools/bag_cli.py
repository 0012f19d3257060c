"""``rice bag IN --out OUT``: refine every synchronised RGB-D frame of a recorded ROS bag.

Reads a ROS 1 ``.bag`` or a ROS 2 bag folder (``rosbags``, pure Python), pairs each RGB image with the depth
image, camera info and (optionally) initial segmentation nearest to its stamp (within ``--slop``), refines
each frame through the service over gRPC (``--target``) or the engine in this process (``--engine``), and
writes OUT in the input's format: every original topic and message, unchanged, plus ``PREFIX/labels``
(sensor_msgs/Image 16UC1), ``PREFIX/uncertainty`` (32FC1), ``PREFIX/objects`` (std_msgs/String, the JSON of
the ROS node's ``~objects`` topic) and, with ``--overlay``, ``PREFIX/overlay`` (rgb8), each with the header
and the bag time of its RGB image. Without an initial-segmentation topic the bundled classical segmenter
makes one (``rice segment``'s). The message conversion is rice_ros.convert's, the node's.

Resumable: every refined frame is kept in ``OUT.rice-partial/`` as it is done; a second run with the same
input and settings refines only the frames missing there, and the bag is written (to a temporary name, then
moved to OUT) once all are done. A summary (frames, unsynchronised images, failures, latency) is printed
and written to ``OUT.rice-partial/summary.json``; the partial folder is removed unless ``--keep-partial``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import time
from bisect import bisect_left
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Optional

import numpy as np

IMAGE = "sensor_msgs/msg/Image"
INFO = "sensor_msgs/msg/CameraInfo"
STRING = "std_msgs/msg/String"


def _convert():
    """rice_ros.convert (clients/ros): installed, or beside this checkout."""
    try:
        from rice_ros import convert
    except ImportError:
        here = Path(__file__).resolve().parents[2] / "clients" / "ros"
        if not (here / "rice_ros" / "convert.py").is_file():
            raise SystemExit("rice bag needs rice-ros: pip install ./clients/ros") from None
        sys.path.append(str(here))
        from rice_ros import convert
    return convert


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader  # noqa: F401
    except ImportError:
        raise SystemExit("rice bag needs rosbags: pip install rosbags (the dev extras have it)") from None


# --------------------------------------------------------------------------- topics and synchronisation
@dataclass
class Topics:
    rgb: str
    depth: str
    info: str
    initial: Optional[str] = None


def detect_topics(conns: Iterable[Any], args: argparse.Namespace) -> Topics:
    """The topics from the flags, else guessed from the bag's image and camera-info topics."""
    conns = list(conns)
    images = sorted({c.topic for c in conns if c.msgtype == IMAGE})
    infos = sorted({c.topic for c in conns if c.msgtype == INFO})
    listing = f"image topics: {images or 'none'}; camera-info topics: {infos or 'none'}"

    def pick(given: Optional[str], pool: list[str], keys: tuple[str, ...], avoid: tuple[str, ...], what: str) -> str:
        if given:
            if given not in pool:
                raise SystemExit(f"--{what}-topic {given}: not an {'image' if pool is images else 'info'} topic of "
                                 f"the bag ({listing})")
            return given
        hits = [t for t in pool if any(k in t for k in keys) and not any(a in t for a in avoid)]
        if len(hits) != 1:
            raise SystemExit(f"cannot tell the {what} topic ({len(hits)} candidates); pass --{what}-topic ({listing})")
        return hits[0]

    rgb = pick(args.rgb_topic, images, ("color", "rgb"), ("depth", "rice", "label", "overlay"), "rgb")
    depth = pick(args.depth_topic, images, ("depth",), ("rice", "label", "colorized"), "depth")
    ns = rgb.rsplit("/", 1)[0]
    near = [t for t in infos if t.startswith(ns + "/")]
    info = pick(args.info_topic, near if (near and not args.info_topic) else infos, ("camera_info",), (), "info")
    initial = args.initial_topic
    if initial and initial not in images:
        raise SystemExit(f"--initial-topic {initial}: not an image topic of the bag ({listing})")
    return Topics(rgb=rgb, depth=depth, info=info, initial=initial)


def _nearest(stamps: list[int], t: int, slop_ns: int) -> Optional[int]:
    """Index of the stamp nearest to t within slop_ns (stamps sorted), else None."""
    i = bisect_left(stamps, t)
    best = None
    for j in (i - 1, i):
        if 0 <= j < len(stamps) and abs(stamps[j] - t) <= slop_ns and (best is None or
                                                                        abs(stamps[j] - t) < abs(stamps[best] - t)):
            best = j
    return best


@dataclass
class FrameRef:
    key: int  # the frame's number (the rgb message's index on its topic)
    stamp_ns: int
    parts: dict[str, int] = field(default_factory=dict)  # role -> message index on that role's topic


def match(stamps: dict[str, list[int]], topics: Topics, slop_s: float) -> tuple[list[FrameRef], int]:
    """(frames, unsynchronised rgb images): each rgb stamp with the nearest depth / info / initial within slop."""
    slop = int(round(slop_s * 1e9))
    order = {role: sorted(range(len(v)), key=v.__getitem__) for role, v in stamps.items()}
    sorted_stamps = {role: [stamps[role][i] for i in order[role]] for role in stamps}
    frames, unsynced = [], 0
    roles = ["depth", "info"] + (["initial"] if topics.initial else [])
    for k, t in enumerate(stamps["rgb"]):
        parts = {"rgb": k}
        for role in roles:
            j = _nearest(sorted_stamps[role], t, slop)
            if j is None:
                break
            parts[role] = order[role][j]
        else:
            frames.append(FrameRef(key=k, stamp_ns=t, parts=parts))
            continue
        unsynced += 1
    return frames, unsynced


def _stamp_ns(msg: Any) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


# --------------------------------------------------------------------------- refinement
def _tree_params(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in args.param or []:
        k, sep, v = item.partition("=")
        if not sep:
            raise SystemExit(f"--param {item}: expected KEY=VALUE")
        try:
            out[k.strip()] = json.loads(v)
        except ValueError:
            out[k.strip()] = v.split(",") if k.strip() == "ops" else v
    return out


class Refine:
    """Refines one converted frame: over gRPC (rice_client) or in this process (rice_engine)."""

    def __init__(self, args: argparse.Namespace, params: dict[str, Any]):
        self.args, self.params = args, params
        self.client = None
        self.refiner = None
        if args.engine:
            from rice_engine import Refiner

            self.refiner = Refiner.load(weights=args.weights, device=args.device)
        else:
            from rice_client import GrpcClient

            self.client = GrpcClient(args.target, api_key=args.api_key)

    def close(self) -> None:
        if self.client is not None:
            self.client.close()

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, depth_scale: Optional[float], intrinsics: tuple,
                 initial: np.ndarray) -> dict[str, Any]:
        a = self.args
        if self.refiner is not None:
            from rice_engine import Frame, Intrinsics, RefineParams

            d = depth if depth.dtype == np.float32 else depth.astype(np.float32) * np.float32(depth_scale)
            res = self.refiner.refine(Frame(rgb=rgb, depth=d, intrinsics=Intrinsics(*intrinsics)), initial,
                                      params=RefineParams(seed=a.seed, deadline_ms=a.deadline_ms, **self.params))
            return {"labels": res.labels.astype(np.uint16), "uncertainty": np.clip(res.uncertainty, 0, 1)
                    .astype(np.float32), "objects": [o.to_dict() for o in res.objects],
                    "num_objects": len(res.objects), "score": float(res.score), "partial": bool(res.partial),
                    "model_version": res.model_version}
        from rice_client import RiceError

        kw: dict[str, Any] = dict(intrinsics=intrinsics, seed=a.seed, params=self.params or None,
                                  timeout_s=a.timeout_s)
        if a.deadline_ms is not None:
            kw["deadline_ms"] = a.deadline_ms
        if depth.dtype == np.uint16:
            kw["depth_scale"] = depth_scale
        for attempt in range(a.retries + 1):
            try:
                out = self.client.refine(rgb=rgb, depth=depth, initial=initial, **kw)
                break
            except RiceError as e:
                if not e.retryable or attempt == a.retries:
                    raise
                time.sleep(min(e.retry_after_s or 0.5 * 2 ** attempt, 10.0))
        return {"labels": out.labels, "uncertainty": out.uncertainty, "objects": out.objects,
                "num_objects": out.num_objects, "score": out.score, "partial": out.partial,
                "model_version": out.model_version}


# --------------------------------------------------------------------------- the command
def _partial_dir(out: Path) -> Path:
    return out.with_name(out.name + ".rice-partial")


def _config_digest(args: argparse.Namespace, topics: Topics, params: dict[str, Any], src: Path) -> str:
    cfg = {"in": str(src.resolve()), "topics": topics.__dict__, "params": params, "seed": args.seed,
           "deadline_ms": args.deadline_ms, "slop": args.slop, "depth_scale": args.depth_scale,
           "mode": "engine" if args.engine else "service", "overlay": args.overlay, "prefix": args.prefix}
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _save(path: Path, res: dict[str, Any], latency: float) -> None:
    tmp = path.with_name("tmp-" + path.name)  # np.savez wants the .npz ending; rename is atomic
    meta = {k: res[k] for k in ("objects", "num_objects", "score", "partial", "model_version")}
    meta["latency_s"] = latency
    np.savez(tmp, labels=res["labels"], uncertainty=res["uncertainty"],
             meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
    tmp.replace(path)


def _load(path: Path) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        return {"labels": z["labels"], "uncertainty": z["uncertainty"], **meta}


def run(args: argparse.Namespace) -> int:
    _rosbags()
    C = _convert()
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    from tqdm import tqdm

    src, out = Path(args.input), Path(args.out)
    if not src.exists():
        raise SystemExit(f"{src}: no such bag")
    if out.exists() and not args.overwrite:
        raise SystemExit(f"{out} exists (--overwrite replaces it)")
    is2 = src.is_dir()
    store = get_typestore(Stores.ROS2_HUMBLE if is2 else Stores.ROS1_NOETIC)
    params = _tree_params(args)
    t_start = time.monotonic()
    with AnyReader([src], default_typestore=store) as reader:
        topics = detect_topics(reader.connections, args)
        roles = {"rgb": topics.rgb, "depth": topics.depth, "info": topics.info}
        if topics.initial:
            roles["initial"] = topics.initial
        by_topic = {t: r for r, t in roles.items()}
        conns = [c for c in reader.connections if c.topic in by_topic]
        # pass 1: the stamps of every message of the frame topics
        stamps: dict[str, list[int]] = {r: [] for r in roles}
        for c, _, raw in reader.messages(connections=conns):
            stamps[by_topic[c.topic]].append(_stamp_ns(reader.deserialize(raw, c.msgtype)))
        frames, unsynced = match(stamps, topics, args.slop)
        if args.limit is not None:
            frames = frames[:args.limit]
        part = _partial_dir(out)
        digest = _config_digest(args, topics, params, src)
        cfg_path = part / "config.json"
        if part.exists():
            old = json.loads(cfg_path.read_text()).get("digest") if cfg_path.is_file() else None
            if old != digest:
                if not args.restart:
                    raise SystemExit(f"{part} holds frames refined with other settings (--restart discards them)")
                shutil.rmtree(part)
        part.mkdir(parents=True, exist_ok=True)
        cfg_path.write_text(json.dumps({"digest": digest, "input": str(src), "topics": topics.__dict__,
                                        "params": params}, indent=1))
        todo = {f.key: f for f in frames if not (part / f"frame-{f.key:06d}.npz").is_file()}
        resumed = len(frames) - len(todo)
        print(f"rice bag: {src} ({'ROS 2' if is2 else 'ROS 1'}): {len(frames)} synchronised frames on {topics.rgb} + "
              f"{topics.depth} + {topics.info}{' + ' + topics.initial if topics.initial else ''}; {unsynced} rgb "
              f"images without a partner within {args.slop} s; {resumed} already refined in {part}", file=sys.stderr)

        # pass 2: refine the frames not done yet (buffering only the messages a pending frame still needs)
        need: dict[tuple[str, int], list[int]] = {}
        for f in todo.values():
            for role, idx in f.parts.items():
                need.setdefault((role, idx), []).append(f.key)
        have: dict[int, dict[str, Any]] = {}
        latencies, failed = [], []
        refine = Refine(args, params) if todo else None
        segment = None
        counter = {r: 0 for r in roles}
        bar = tqdm(total=len(frames), initial=resumed, unit="frame", disable=args.no_progress, file=sys.stderr)
        try:
            if todo:
                for c, _, raw in reader.messages(connections=conns):
                    role = by_topic[c.topic]
                    idx = counter[role]
                    counter[role] += 1
                    keys = need.pop((role, idx), None)
                    if not keys:
                        continue
                    msg = reader.deserialize(raw, c.msgtype)
                    for k in keys:
                        have.setdefault(k, {})[role] = msg
                        f = todo[k]
                        if len(have[k]) < len(f.parts):
                            continue
                        parts = have.pop(k)
                        try:
                            rgb = C.rgb_from_image(parts["rgb"])
                            depth, scale = C.depth_for_service(parts["depth"], args.depth_scale)
                            intr = C.intrinsics_from_camera_info(parts["info"])
                            if "initial" in parts:
                                initial = C.labels_from_image(parts["initial"])
                            else:
                                if segment is None:
                                    from rice_engine.initial import segment
                                from rice_engine import Frame, Intrinsics

                                dm = depth if scale is None else depth.astype(np.float32) * np.float32(scale)
                                initial = segment(Frame(rgb=rgb, depth=dm, intrinsics=Intrinsics(*intr)))
                            t0 = time.monotonic()
                            res = refine(rgb, depth, scale, intr, initial.astype(np.uint16))
                            lat = time.monotonic() - t0
                        except Exception as e:  # noqa: BLE001 - one bad frame is reported, the others go on
                            failed.append({"frame": k, "stamp_ns": f.stamp_ns, "error": f"{type(e).__name__}: {e}"})
                            bar.write(f"frame {k} (stamp {f.stamp_ns / 1e9:.3f}): {type(e).__name__}: {e}")
                            bar.update(1)
                            continue
                        latencies.append(lat)
                        _save(part / f"frame-{k:06d}.npz", res, lat)
                        bar.update(1)
        finally:
            bar.close()
            if refine is not None:
                refine.close()

        summary = {"input": str(src), "output": str(out), "format": "ros2" if is2 else "ros1",
                   "topics": topics.__dict__, "frames": len(frames), "refined": len(latencies), "resumed": resumed,
                   "failed": len(failed), "unsynchronised": unsynced, "failures": failed[:20],
                   "latency_s": _quantiles(latencies), "mode": "engine" if args.engine else f"service {args.target}"}
        if failed:
            summary["elapsed_s"] = time.monotonic() - t_start
            (part / "summary.json").write_text(json.dumps(summary, indent=1))
            print(json.dumps(summary), file=sys.stdout)
            print(f"rice bag: {len(failed)} frames failed; run the same command again to retry them (the "
                  f"{len(frames) - len(failed)} done are kept in {part})", file=sys.stderr)
            return 1

        # pass 3: the output bag, originals first, the results right after their rgb image
        results = {f.key: f for f in frames}
        tmp = out.with_name(out.name + ".rice-tmp")
        _remove(tmp)
        written = _write(reader, tmp, is2, store, C, topics, results, part, args)
    _remove(out)
    tmp.replace(out)
    summary["written"] = written
    summary["elapsed_s"] = time.monotonic() - t_start
    (part / "summary.json").write_text(json.dumps(summary, indent=1))
    if not args.keep_partial:
        shutil.rmtree(part)
    print(json.dumps(summary), file=sys.stdout)
    lat = summary["latency_s"]
    print(f"rice bag: wrote {out}: {len(frames)} frames ({summary['refined']} refined now, {resumed} resumed), "
          f"{unsynced} unsynchronised rgb images, latency p50 {lat.get('p50', float('nan')):.3f} s "
          f"p95 {lat.get('p95', float('nan')):.3f} s, {summary['elapsed_s']:.1f} s", file=sys.stderr)
    return 0


def _quantiles(v: list[float]) -> dict[str, float]:
    if not v:
        return {}
    a = np.asarray(v)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)), "max": float(a.max()),
            "mean": float(a.mean())}


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p)
    elif p.exists():
        p.unlink()


def _write(reader: Any, path: Path, is2: bool, store: Any, C: Any, topics: Topics, frames: dict[int, Any],
           part: Path, args: argparse.Namespace) -> int:
    """Copy every message of ``reader`` into a new bag at ``path`` and add the result topics; returns the number
    of result messages written."""
    Image = store.types[IMAGE]
    String = store.types[STRING]
    ser = store.serialize_cdr if is2 else store.serialize_ros1
    if is2:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=8)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    prefix = args.prefix.rstrip("/")
    n = 0
    with writer:
        copied = {}
        for c in reader.connections:
            if is2:
                copied[c.id] = writer.add_connection(c.topic, c.msgtype, typestore=store,
                                                     serialization_format=c.ext.serialization_format,
                                                     offered_qos_profiles=c.ext.offered_qos_profiles)
            else:
                copied[c.id] = writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest,
                                                     callerid=c.ext.callerid, latching=c.ext.latching)
        out_topics = {"labels": IMAGE, "uncertainty": IMAGE, "objects": STRING}
        if args.overlay:
            out_topics["overlay"] = IMAGE
        new = {k: writer.add_connection(f"{prefix}/{k}", t, typestore=store) for k, t in out_topics.items()}
        rgb_index = 0
        for c, t, raw in reader.messages():
            writer.write(copied[c.id], t, raw)
            if c.topic != topics.rgb:
                continue
            k, rgb_index = rgb_index, rgb_index + 1
            if k not in frames:
                continue
            res = _load(part / f"frame-{k:06d}.npz")
            msg = reader.deserialize(raw, c.msgtype)
            hdr = msg.header

            def image(fields: dict) -> Any:
                f = dict(fields)
                f["data"] = np.frombuffer(f["data"], dtype=np.uint8)
                return Image(header=hdr, **f)

            doc = C.objects_json(res["objects"], stamp=(int(hdr.stamp.sec), int(hdr.stamp.nanosec)),
                                 frame_id=hdr.frame_id, num_objects=res["num_objects"], score=res["score"],
                                 partial=res["partial"], model_version=res["model_version"],
                                 latency_s=res["latency_s"], frame=k)
            msgs = {"labels": image(C.labels_fields(res["labels"])),
                    "uncertainty": image(C.uncertainty_fields(res["uncertainty"])), "objects": String(data=doc)}
            if args.overlay:
                rgb = C.rgb_from_image(msg)
                msgs["overlay"] = image(C.rgb_fields(C.overlay(rgb, res["labels"], res["uncertainty"], uncertain_ids=[
                    o["id"] for o in res["objects"] if o.get("uncertain")])))
            for name, m in msgs.items():
                writer.write(new[name], t, ser(m, out_topics[name]))
                n += 1
    return n


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("bag", help="refine every synchronised RGB-D frame of a ROS 1 or ROS 2 bag; write a bag "
                                          "with the refined labels, uncertainty and objects topics added",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="IN", help="a ROS 1 .bag file or a ROS 2 bag folder")
    p.add_argument("--out", required=True, help="the bag to write (the input's format)")
    g = p.add_argument_group("topics (guessed from the bag when left out: *color*/*rgb*, *depth*, camera_info)")
    g.add_argument("--rgb-topic")
    g.add_argument("--depth-topic", help="16UC1 (millimetres, or --depth-scale) or 32FC1 metres")
    g.add_argument("--info-topic", help="the rgb image's sensor_msgs/CameraInfo")
    g.add_argument("--initial-topic", help="16UC1/mono16 initial segmentation; without: the classical segmenter")
    g.add_argument("--slop", type=float, default=0.02, help="seconds between stamps that still pair (0.02)")
    g.add_argument("--depth-scale", type=float, default=None, help="metres per 16UC1 depth unit (0.001)")
    g.add_argument("--prefix", default="/rice", help="namespace of the added topics (/rice)")
    g.add_argument("--overlay", action="store_true", help="also write PREFIX/overlay (rgb8)")
    s = p.add_argument_group("refinement")
    s.add_argument("--target", default="127.0.0.1:50051", help="the service's gRPC address (127.0.0.1:50051)")
    s.add_argument("--api-key", default=None)
    s.add_argument("--engine", action="store_true", help="refine in this process (rice_engine) instead")
    s.add_argument("--device", default=None, help="--engine: cpu, cuda, cuda:1 (default: a GPU when present)")
    s.add_argument("--weights", default=None, help="--engine: a checkpoint (default: the shipped weights)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--deadline-ms", type=float, default=None, help="refinement budget per frame")
    s.add_argument("--timeout-s", type=float, default=120.0, help="gRPC deadline per call (120)")
    s.add_argument("--retries", type=int, default=5, help="retries of a frame refused as overloaded/unavailable")
    s.add_argument("--param", action="append", metavar="KEY=VALUE",
                   help="a tree or budget parameter (iterations=3, branch=3, margin=0.05, ops=split,merge, "
                        "max_nodes=350, ...); repeatable")
    r = p.add_argument_group("run")
    r.add_argument("--limit", type=int, default=None, help="only the first N frames")
    r.add_argument("--restart", action="store_true", help="discard frames refined earlier with other settings")
    r.add_argument("--overwrite", action="store_true", help="replace OUT when it exists")
    r.add_argument("--keep-partial", action="store_true", help="keep OUT.rice-partial/ (the per-frame results)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
