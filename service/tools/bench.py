"""``rice bench-service``: service overhead, where it goes, and throughput for the reference case.

Starts the real service on loopback (one process, real worker processes with the shipped
weights), sends the reference frame (640×480, 20 objects, the paper's budget) over REST and
gRPC, and reports the round trip, the engine's own time (the search and the method's work after
it: doubts, uncertainty, confidences) and what the service costs beside it (round trip − engine),
broken into the stages of :data:`STAGES`; then throughput with 1..N concurrent clients. Prints
tables, writes JSON.

``--compare REF`` measures another revision the same way in the same run, alternating with this
one round by round (so a slow spell of the machine falls on both), and prints the two side by
side: REF is a git revision (checked out under ``~/.cache/rice/bench-ref/`` and installed there
with its own ``make install``, once) or the path of a checkout that has its ``.venv``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Optional

import numpy as np

from rice_engine.commands.bench import bench_scene
from rice_engine.data.perturb import simulate_initial

from ..pipeline.operations import SERVER_STAGES

# a request's stages in the order it passes them: the client's, the server's (operations.SERVER_STAGES,
# which add up to the server's ``total``), the client's again; together they make the round trip
CLIENT_BEFORE, CLIENT_AFTER = ("client_encode",), ("wire", "client_decode")
STAGES = CLIENT_BEFORE + SERVER_STAGES + CLIENT_AFTER
# stages that are the engine's own work (the overhead is the rest)
ENGINE_STAGES = ("search", "post_search")
REF_CACHE = Path.home() / ".cache" / "rice" / "bench-ref"


def summarise(rows: list[dict[str, float]]) -> dict[str, Any]:
    """Medians of one API's requests: round trip, engine, overhead (round trip − engine) and each stage.
    ``stages_sum_error``: how far the median stages' sum is from the median round trip (a fraction)."""
    rt = np.array([r["round_trip"] for r in rows])
    eng = np.array([r["engine"] for r in rows])
    stages = {k: float(np.median([r.get(k, 0.0) for r in rows])) for k in STAGES}
    total = sum(stages.values())
    over = rt - eng
    return {"requests": len(rows), "round_trip_p50": float(np.median(rt)), "engine_p50": float(np.median(eng)),
            "overhead_p50": float(np.median(over)), "overhead_fraction": float(np.median(over) / np.median(eng)),
            "stages_p50": stages, "stages_sum_p50": total,
            "stages_sum_error": float(abs(total - np.median(rt)) / np.median(rt))}


def run(weights: Optional[str] = None, requests: int = 8, concurrency: tuple[int, ...] = (1, 2, 4),
        workers: int = 1, threads: int = 2, objects: int = 20, devices: str = "cpu",
        size: tuple[int, int] = (640, 480), image_encoding: str = "auto") -> dict[str, Any]:
    """``devices``: the server's ``devices`` setting (cpu, cuda:0, auto, …); ``workers`` per device;
    ``size``: (width, height) of the frame; ``image_encoding``: the clients' (auto: raw on loopback)."""
    from ..client import GrpcClient, RestClient
    from ..config import Settings
    from ..server import ThreadedServer

    settings = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices=devices, workers_per_device=workers,
                        torch_threads=threads, weights=weights, log_level="warning", queue_size=64)
    frame, gt = bench_scene(objects, 0, size[1], size[0])
    initial = simulate_initial(gt, "uoisnet3d", seed=0)
    intr = frame.intrinsics
    kw = dict(rgb=frame.rgb, depth=frame.depth, initial=initial,
              intrinsics=(intr.fx, intr.fy, intr.cx, intr.cy), seed=0)
    srv = ThreadedServer(settings).start(wait_ready_s=180)
    out: dict[str, Any] = {"objects": objects, "size": list(size), "workers": workers, "threads": threads,
                           "devices": devices, "machine": machine()}
    try:
        out["engine_devices"] = sorted({str(w.get("engine_device")) for w in srv.server.pool.snapshot()["workers"]})
        rest = RestClient(srv.http_url, image_encoding=image_encoding)
        grpc = GrpcClient(srv.grpc_target, image_encoding=image_encoding)
        out["image_encoding"] = {"rest": rest.image_encoding, "grpc": grpc.image_encoding}
        calls = {"rest": lambda: rest.refine(**kw), "grpc": lambda: grpc.refine(**kw)}
        for c in calls.values():
            c()  # warm-up
        rows: dict[str, list[dict[str, float]]] = {name: [] for name in calls}
        for _ in range(requests):  # the APIs take turns, so a slow spell falls on both
            for name, call in calls.items():
                rows[name].append(call().timings)
        for name in calls:
            out[name] = summarise(rows[name])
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


def machine() -> dict[str, Any]:
    """The CPU model and core count (the figures only compare within one machine)."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count()}


# --------------------------------------------------------------------------- --compare
def ref_python(ref: str, log=print) -> tuple[Path, str]:
    """The Python of revision ``ref`` (a checkout path with ``.venv``, or a git revision installed once under
    :data:`REF_CACHE` with that revision's own ``make install``) and a label for it."""
    p = Path(ref).expanduser()
    if p.is_dir():
        py = p / ".venv" / "bin" / "python"
        if not py.exists():
            raise SystemExit(f"--compare {ref}: no {py}; run `make install` there first")
        return py, str(p)
    root = Path(__file__).resolve().parents[2]  # the checkout (service/tools/bench.py)
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--verify", f"{ref}^{{commit}}"], check=True,
                             capture_output=True, text=True).stdout.strip()
    except (subprocess.CalledProcessError, FileNotFoundError):
        raise SystemExit(f"--compare {ref}: neither a directory nor a git revision of {root}") from None
    tree = REF_CACHE / sha[:12]
    py = tree / ".venv" / "bin" / "python"
    if not (tree / ".venv" / ".installed").exists():
        if not tree.exists():
            log(f"checking out {sha[:12]} into {tree}")
            tree.parent.mkdir(parents=True, exist_ok=True)
            subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", str(tree), sha], check=True,
                           capture_output=True)
        log(f"installing {sha[:12]} there (`make install`, a few minutes once)")
        done = subprocess.run(["make", "-C", str(tree), "install"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True)
        if done.returncode != 0:
            raise SystemExit(f"--compare {ref}: `make install` in {tree} failed:\n{done.stderr[-4000:]}")
    return py, f"{ref} ({sha[:12]})"


def bench_subprocess(python: Path, requests: int, workers: int, threads: int, weights: Optional[str]) -> dict[str, Any]:
    """One ``rice bench-service`` run of the revision behind ``python`` (its own flags only: those every
    revision since 2026-12-13 has), concurrency 1; its JSON."""
    with tempfile.TemporaryDirectory() as d:
        js = Path(d) / "bench.json"
        cmd = [str(python), "-m", "service.cli", "bench-service", "--requests", str(requests), "--concurrency", "1",
               "--workers", str(workers), "--threads", str(threads), "--json", str(js)]
        if weights:
            cmd += ["--weights", weights]
        subprocess.run(cmd, check=True, cwd=d, stdout=subprocess.DEVNULL)
        return json.loads(js.read_text())


def compare(ref: str, rounds: int = 2, requests: int = 8, workers: int = 1, threads: int = 2,
            weights: Optional[str] = None, log=print) -> dict[str, Any]:
    """This revision and ``ref``, ``rounds`` times each, alternating; per API the medians over the rounds."""
    ref_py, ref_label = ref_python(ref, log)
    runs: dict[str, list[dict[str, Any]]] = {"this": [], "ref": []}
    for r in range(rounds):
        for who, py in (("this", Path(sys.executable)), ("ref", ref_py)):
            log(f"round {r + 1}/{rounds}: {who}")
            runs[who].append(bench_subprocess(py, requests, workers, threads, weights))
    out: dict[str, Any] = {"ref_label": ref_label, "rounds": rounds, "requests": requests, "machine": machine()}
    for who in runs:
        out[who] = {api: {k: float(np.median([x[api][k] for x in runs[who]]))
                          for k in ("round_trip_p50", "engine_p50", "overhead_p50", "overhead_fraction")}
                    for api in ("rest", "grpc")}
        out[who]["runs"] = runs[who]
    return out


# --------------------------------------------------------------------------- CLI
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-service", help="service overhead (with its breakdown) and throughput for the "
                                             "reference case; --compare REF measures another revision beside it")
    p.add_argument("--weights", default=None)
    p.add_argument("--requests", type=int, default=8)
    p.add_argument("--concurrency", default="1,2,4")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--devices", default="cpu", help="the server's devices: cpu (default), cuda:0, cuda:0,cuda:1, auto")
    p.add_argument("--objects", type=int, default=20)
    p.add_argument("--size", default="640x480", help="frame WIDTHxHEIGHT (default 640x480)")
    p.add_argument("--image-encoding", default="auto", choices=("auto", "png", "raw"),
                   help="how the clients send arrays (auto: raw to this machine, PNG elsewhere)")
    p.add_argument("--compare", metavar="REF", default=None,
                   help="also measure revision REF (a git revision, or a checkout with its .venv), alternating")
    p.add_argument("--rounds", type=int, default=2, help="with --compare: runs of each revision (default 2)")
    p.add_argument("--json", type=Path, default=Path("bench_service.json"))
    p.set_defaults(func=_main)


def _ms(x: float) -> str:
    return f"{x * 1000:.1f}"


def print_breakdown(r: dict[str, Any]) -> None:
    print(f"server devices {r['devices']!r}: workers on {', '.join(r.get('engine_devices', []))}; "
          f"{r['machine']['cpu'] or 'unknown CPU'}, {r['machine']['cores']} cores")
    for name in ("rest", "grpc"):
        x = r[name]
        print(f"{name}: round trip p50 {_ms(x['round_trip_p50'])} ms, engine {_ms(x['engine_p50'])} ms, "
              f"service overhead {_ms(x['overhead_p50'])} ms = {100 * x['overhead_fraction']:.1f} % of engine time "
              f"(images sent {r['image_encoding'][name]})")
    print("\nstage (p50 ms)        " + "".join(f"{n:>9s}" for n in ("rest", "grpc")))
    for k in STAGES:
        tag = "  (engine)" if k in ENGINE_STAGES else ""
        print(f"  {k:20s}" + "".join(f"{_ms(r[n]['stages_p50'][k]):>9s}" for n in ("rest", "grpc")) + tag)
    print(f"  {'sum of stages':20s}" + "".join(f"{_ms(r[n]['stages_sum_p50']):>9s}" for n in ("rest", "grpc")))
    print(f"  {'round trip':20s}" + "".join(f"{_ms(r[n]['round_trip_p50']):>9s}" for n in ("rest", "grpc")))
    for t in r["throughput"]:
        print(f"{t['clients']} clients: {t['frames_per_s']:.2f} frames/s ({t['requests']} requests)")


def print_compare(c: dict[str, Any]) -> None:
    print(f"\n--compare: this revision beside {c['ref_label']}, {c['rounds']} alternating runs of {c['requests']} requests "
          f"each, medians ({c['machine']['cpu'] or 'unknown CPU'})")
    print("| revision | API | round trip p50 ms | engine p50 ms | overhead ms | of engine time |")
    print("| --- | --- | --- | --- | --- | --- |")
    for who, label in (("ref", c["ref_label"]), ("this", "this")):
        for api in ("rest", "grpc"):
            x = c[who][api]
            print(f"| {label} | {api} | {_ms(x['round_trip_p50'])} | {_ms(x['engine_p50'])} | {_ms(x['overhead_p50'])} | "
                  f"{100 * x['overhead_fraction']:.1f} % |")
    for api in ("rest", "grpc"):
        a, b = c["this"][api]["overhead_p50"], c["ref"][api]["overhead_p50"]
        print(f"{api}: overhead this/ref = {a / b:.2f}" if b > 0 else f"{api}: ref overhead 0")


def _main(args: argparse.Namespace) -> int:
    w, h = (int(v) for v in args.size.lower().split("x"))
    r = run(args.weights, args.requests, tuple(int(c) for c in args.concurrency.split(",")), args.workers, args.threads,
            args.objects, args.devices, (w, h), args.image_encoding)
    print_breakdown(r)
    if args.compare:
        r["compare"] = compare(args.compare, args.rounds, args.requests, args.workers, args.threads, args.weights)
        print_compare(r["compare"])
    args.json.write_text(json.dumps(r, indent=1) + "\n")
    print(f"wrote {args.json}")
    return 0
