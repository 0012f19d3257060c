"""A robot perception loop that streams frames to the RICE service over gRPC.

The controller runs at a fixed rate. Each tick it grabs an RGB-D frame and an
initial segmentation (here: a synthetic camera, or frame folders given on the
command line), sends it on one long-lived ``RefineStream`` and, as results come
back in order, uses the refined masks. Every frame carries a deadline so a
slow refinement comes back *partial* instead of stalling the loop; a frame the
service refuses (overloaded, draining) is skipped, and the stream is reopened
after the retry hint if the connection itself fails.

It needs only the light client (``pip install ./clients/python``: numpy, grpcio, protobuf,
httpx, Pillow; no torch, no server code):

    python examples/robot_loop.py --target 127.0.0.1:50051 --frames 20 --hz 2
    python examples/robot_loop.py --target 127.0.0.1:50051 path/to/frame_dir ...
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from rice_client import GrpcClient, RiceError


def synthetic_frame(i: int, height: int = 120, width: int = 160) -> dict:
    """A tilted table with 3-6 boxes on it, and an initial segmentation that splits the first box in two."""
    rng = np.random.default_rng(i)
    ys, xs = np.mgrid[0:height, 0:width]
    depth = (0.9 + 0.4 * (height - ys) / height).astype(np.float32)  # metres; farther at the top
    rgb = np.empty((height, width, 3), np.uint8)
    rgb[:] = (150, 130, 110)
    initial = np.zeros((height, width), np.uint16)
    for k in range(3 + i % 4):
        y0, x0 = (k // 3) * height // 2 + 8, (k % 3) * width // 3 + 6
        box = (slice(y0, y0 + height // 2 - 16), slice(x0, x0 + width // 3 - 12))
        depth[box] -= rng.uniform(0.05, 0.15)
        rgb[box] = rng.integers(30, 230, size=3)
        initial[box] = k + 1
    initial[(initial == 1) & (xs % (width // 3) > width // 6)] = 99  # one box over-segmented
    return dict(rgb=rgb, depth=depth, initial=initial, intrinsics=(0.9 * width, 0.9 * width, width / 2, height / 2))


def frame_files(folder: str) -> dict:
    """A frame folder (rgb.png, depth.png, initial.png, meta.json) as file paths: sent as they are."""
    d = Path(folder)
    meta = json.loads((d / "meta.json").read_text())
    i = meta["intrinsics"]
    return dict(rgb=d / "rgb.png", depth=d / "depth.png", initial=d / "initial.png",
                intrinsics=(i["fx"], i["fy"], i["cx"], i["cy"]), depth_scale=meta.get("depth_scale", 0.001))


def camera(frame_dirs: list[str], n: int) -> Iterator[dict]:
    """Frames as ``GrpcClient.request`` keyword arguments (a stand-in for the robot's camera driver)."""
    for i in range(n):
        yield frame_files(frame_dirs[i % len(frame_dirs)]) if frame_dirs else synthetic_frame(i)


def run(target: str, frame_dirs: list[str], frames: int, hz: float, deadline_ms: float,
        api_key: Optional[str] = None) -> dict:
    """Stream ``frames`` frames at ``hz``; returns counts of ok / partial / refused frames."""
    outbox: "queue.Queue[Optional[object]]" = queue.Queue(maxsize=4)  # frames waiting to be sent
    counts = {"sent": 0, "ok": 0, "partial": 0, "refused": 0}

    def produce() -> None:
        period = 1.0 / hz
        for i, kw in enumerate(camera(frame_dirs, frames)):
            t0 = time.monotonic()
            req = GrpcClient.request(**kw, request_id=f"tick-{i}", deadline_ms=deadline_ms, seed=0)
            try:
                outbox.put(req, timeout=period)  # never block the controller for longer than a tick
                counts["sent"] += 1
            except queue.Full:
                print(f"tick-{i}: service behind, frame dropped")
            time.sleep(max(0.0, period - (time.monotonic() - t0)))
        outbox.put(None)

    def requests() -> Iterator[object]:
        while (req := outbox.get()) is not None:
            yield req

    threading.Thread(target=produce, daemon=True).start()
    with GrpcClient(target, api_key=api_key) as client:
        try:
            for out in client.stream(requests()):
                if out.error is not None:
                    counts["refused"] += 1
                    print(f"{out.request_id}: refused, {type(out.error).__name__} ({out.error.message}); "
                          f"retry after {out.error.retry_after_s or 0:.1f} s")
                    continue
                counts["partial" if out.partial else "ok"] += 1
                act_on(out)
        except RiceError as e:  # the stream itself failed (server gone, shutting down, wrong API key)
            print(f"stream ended: {type(e).__name__} ({e.code}): {e.message}", file=sys.stderr)
    return counts


def act_on(out) -> None:
    """Where the robot would plan grasps; here: print the largest object and the most uncertain one."""
    if not out.objects:
        print(f"{out.request_id}: no objects")
        return
    largest = max(out.objects, key=lambda o: o["area"])
    least_sure = min(out.objects, key=lambda o: o["confidence"])
    tag = " (partial)" if out.partial else ""
    print(f"{out.request_id}: {out.num_objects} objects{tag}; grasp #{largest['id']} at bbox {largest['bbox']}; "
          f"least sure #{least_sure['id']} ({least_sure['confidence']:.2f}); "
          f"{1000 * out.timings.get('total', 0):.0f} ms in service")


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("frames_dirs", nargs="*", help="frame folders to replay (default: a synthetic camera)")
    ap.add_argument("--target", default="127.0.0.1:50051")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--hz", type=float, default=2.0)
    ap.add_argument("--deadline-ms", type=float, default=2000.0, help="per-frame budget (partial result after)")
    ap.add_argument("--api-key", default=None)
    a = ap.parse_args(argv)
    counts = run(a.target, a.frames_dirs, a.frames, a.hz, a.deadline_ms, a.api_key)
    print(counts)
    return 0 if counts["ok"] + counts["partial"] > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
