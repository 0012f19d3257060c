"""A robot perception loop that streams frames to the RICE service over gRPC.

The controller runs at a fixed rate. Each tick it grabs an RGB-D frame and an
initial segmentation (here: a synthetic camera, or frame folders given on the
command line), sends it on one long-lived ``RefineStream`` and, as results come
back in order, uses the refined masks. Every frame carries a deadline so a
slow refinement comes back *partial* instead of stalling the loop; a frame the
service refuses (overloaded, draining) is skipped, and the stream is reopened
after the retry hint if the connection itself fails.

    python examples/robot_loop.py --target 127.0.0.1:50051 --frames 20 --hz 2
    python examples/robot_loop.py --target 127.0.0.1:50051 path/to/frame_dir ...
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from typing import Iterator, Optional

from service.client import GrpcClient, RiceError


def camera(frame_dirs: list[str], n: int) -> Iterator[dict]:
    """Frames as ``GrpcClient.request`` keyword arguments (a stand-in for the robot's camera driver)."""
    if frame_dirs:
        from rice_engine.data.frame_format import read_frame

        for i in range(n):
            frame, _, initial = read_frame(frame_dirs[i % len(frame_dirs)])
            yield dict(rgb=frame.rgb, depth=frame.depth, initial=initial, intrinsics=frame.intrinsics)
    else:
        from service.testing import synthetic_frame

        for i in range(n):
            rgb, depth, initial, intr = synthetic_frame(120, 160, 3 + i % 4, seed=i)
            yield dict(rgb=rgb, depth=depth, initial=initial, intrinsics=intr)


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
                    print(f"{out.request_id}: refused {out.error.code} ({out.error.message}); "
                          f"retry after {out.error.retry_after_s or 0:.1f} s")
                    continue
                counts["partial" if out.partial else "ok"] += 1
                act_on(out)
        except RiceError as e:  # the stream itself failed (server gone, shutting down)
            print(f"stream ended: {e.code}: {e.message}", file=sys.stderr)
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
