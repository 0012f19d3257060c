"""``rice bench-service``: service overhead and throughput for the reference case.

Starts the real service on loopback (one process, real worker processes with the shipped
weights), sends the reference frame (640×480, 20 objects, the paper's budget) over REST and
gRPC, and reports round-trip time minus the engine's own time — what the service costs — and
throughput with 1..N concurrent clients. Prints a table, writes JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Optional

import numpy as np

from rice_engine.bench import bench_scene
from rice_engine.data.perturb import simulate_initial


def run(weights: Optional[str] = None, requests: int = 8, concurrency: tuple[int, ...] = (1, 2, 4),
        workers: int = 1, threads: int = 2, objects: int = 20, devices: str = "cpu",
        size: tuple[int, int] = (640, 480)) -> dict[str, Any]:
    """``devices``: the server's ``devices`` setting (cpu, cuda:0, auto, …); ``workers`` per device;
    ``size``: (width, height) of the frame."""
    from .client import GrpcClient, RestClient
    from .config import Settings
    from .server import ThreadedServer

    settings = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices=devices, workers_per_device=workers,
                        torch_threads=threads, weights=weights, log_level="warning", queue_size=64)
    frame, gt = bench_scene(objects, 0, size[1], size[0])
    initial = simulate_initial(gt, "uoisnet3d", seed=0)
    intr = frame.intrinsics
    kw = dict(rgb=frame.rgb, depth=frame.depth, initial=initial,
              intrinsics=(intr.fx, intr.fy, intr.cx, intr.cy), seed=0)
    srv = ThreadedServer(settings).start(wait_ready_s=180)
    out: dict[str, Any] = {"objects": objects, "size": list(size), "workers": workers, "threads": threads,
                           "devices": devices}
    try:
        out["engine_devices"] = sorted({str(w.get("engine_device")) for w in srv.server.pool.snapshot()["workers"]})
        rest, grpc = RestClient(srv.http_url), GrpcClient(srv.grpc_target)
        for name, call in (("rest", lambda: rest.refine(**kw)), ("grpc", lambda: grpc.refine(**kw))):
            call()  # warm-up
            rt, eng = [], []
            for _ in range(requests):
                t = time.perf_counter()
                r = call()
                rt.append(time.perf_counter() - t)
                eng.append(r.timings["engine"])
            over = np.array(rt) - np.array(eng)
            out[name] = {"round_trip_p50": float(np.median(rt)), "engine_p50": float(np.median(eng)),
                         "overhead_p50": float(np.median(over)),
                         "overhead_fraction": float(np.median(over) / np.median(eng))}
        tp = []
        for c in concurrency:
            n = max(requests, 2 * c)
            t = time.perf_counter()
            with ThreadPoolExecutor(c) as ex:
                list(ex.map(lambda _: grpc.refine(**kw), range(n)))
            wall = time.perf_counter() - t
            tp.append({"clients": c, "requests": n, "frames_per_s": n / wall})
        out["throughput"] = tp
        rest.close()
        grpc.close()
    finally:
        srv.stop()
    return out


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-service", help="service overhead and throughput for the reference case")
    p.add_argument("--weights", default=None)
    p.add_argument("--requests", type=int, default=8)
    p.add_argument("--concurrency", default="1,2,4")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--devices", default="cpu", help="the server's devices: cpu (default), cuda:0, cuda:0,cuda:1, auto")
    p.add_argument("--objects", type=int, default=20)
    p.add_argument("--size", default="640x480", help="frame WIDTHxHEIGHT (default 640x480)")
    p.add_argument("--json", type=Path, default=Path("bench_service.json"))
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    w, h = (int(v) for v in args.size.lower().split("x"))
    r = run(args.weights, args.requests, tuple(int(c) for c in args.concurrency.split(",")), args.workers, args.threads,
            args.objects, args.devices, (w, h))
    print(f"server devices {r['devices']!r}: workers on {', '.join(r.get('engine_devices', []))}")
    for name in ("rest", "grpc"):
        x = r[name]
        print(f"{name}: round trip p50 {x['round_trip_p50'] * 1000:.0f} ms, engine {x['engine_p50'] * 1000:.0f} ms, "
              f"service overhead {x['overhead_p50'] * 1000:.0f} ms = {100 * x['overhead_fraction']:.1f} % of engine time")
    for t in r["throughput"]:
        print(f"{t['clients']} clients: {t['frames_per_s']:.2f} frames/s ({t['requests']} requests)")
    args.json.write_text(json.dumps(r, indent=1) + "\n")
    print(f"wrote {args.json}")
    return 0
