"""bench/gpu.sh's last step: its outputs in one JSON and one Markdown table.

    python bench/gpu_report.py OUT   # reads OUT/{environment,engine,service,load}.json and OUT/steps.tsv,
                                     # writes OUT/gpu_report.json and OUT/gpu_report.md

A step that failed or timed out is listed as such and its tables are left out; the report is
written whatever happened. Only the standard library (it runs in whatever venv gpu.sh made).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Optional

STAGES = ("backbone", "foreground", "graph", "encoder", "split_sampling", "deletenet", "sgsnet", "uncertainty",
          "bookkeeping")


def _load(path: Path) -> Optional[Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _steps(path: Path) -> list[dict[str, Any]]:
    rows = []
    if path.is_file():
        for line in path.read_text().splitlines():
            parts = line.split("\t")
            if len(parts) == 4:
                rows.append({"step": parts[0], "status": parts[1], "rc": int(parts[2]), "wall_s": int(parts[3])})
    return rows


def _exit(step: dict[str, Any]) -> str:
    return "" if step["rc"] == 0 else f" (exit {step['rc']})"


def _ms(s: Optional[float]) -> str:
    return "—" if s is None else f"{1000.0 * s:.1f}"


def collect(out: Path) -> dict[str, Any]:
    engine = _load(out / "engine.json")
    if engine is not None and "runs" not in engine:  # one device: the plain `rice bench` JSON
        engine = {"devices": [engine["machine"]["device"]], "runs": {engine["machine"]["device"]: engine}}
    steps = _steps(out / "steps.tsv")
    return {"environment": _load(out / "environment.json"), "steps": steps,
            "ok": bool(steps) and all(s["status"] == "ok" for s in steps),
            "engine": engine, "service": _load(out / "service.json"), "load": _load(out / "load.json")}


def markdown(r: dict[str, Any]) -> str:
    env = r.get("environment") or {}
    lines = ["# bench/gpu.sh" + (" --dry-run (CPU, tiny sizes: checks the script, measures nothing)"
                                 if env.get("dry_run") else ""), ""]
    lines.append(f"GPU {env.get('gpu', 'none')}, driver {env.get('driver') or '—'}, torch {env.get('torch')} "
                 f"(CUDA {env.get('torch_cuda') or 'none'}; pin {env.get('torch_pin')}, index {env.get('torch_index')}), "
                 f"Python {env.get('python')}, {env.get('platform')}")
    lines += ["", "| step | status | wall s |", "| --- | --- | --- |"]
    lines += [f"| {s['step']} | {s['status']}{_exit(s)} | {s['wall_s']} |"
              for s in r["steps"]]
    eng = r.get("engine")
    if eng:
        first = next(iter(eng["runs"].values()))
        size = "×".join(str(v) for v in first.get("size", (640, 480)))
        lines += ["", f"## Engine: {size}, {first['objects']} objects ({first['initial_objects']} initial masks), "
                      f"K=3 B=3, 350/1750, p50 of {len(first['reference']['cached']['totals'])} runs, ms", "",
                  "| device | mode | p50 | p90 | " + " | ".join(STAGES) + " | graphs | crops | labels |",
                  "| --- | --- | --- | --- | " + " | ".join("---" for _ in STAGES) + " | --- | --- | --- |"]
        for dev, run in eng["runs"].items():
            for mode in ("cached", "uncached"):
                c = run["reference"][mode]
                st = c["stages_p50"]
                lines.append(f"| {dev} | {mode} | {_ms(c['p50'])} | {_ms(c['p90'])} | "
                             + " | ".join(_ms(st.get(s)) for s in STAGES)
                             + f" | {c['graphs']} | {c['crops_encoded']} | {c.get('labels_sha1', '')[:10]} |")
        lines.append("")
        for dev, run in eng["runs"].items():
            ref, f = run["reference"], run["flops"]
            lines.append(f"- {dev}: cached {ref['speedup']:.2f}× faster than uncached, identical labels "
                         f"{ref['identical_labels']}; GEMM {f['gemm_flops_per_s'] / 1e9:.0f} GFLOP/s "
                         f"({f.get('gemm_device', dev)}), floor {_ms(f['floor_s'])} ms, measured "
                         f"{f['times_floor']:.1f}× the floor")
        if "same_labels_across_devices" in eng:
            a = eng["same_labels_across_devices"]
            lines.append(f"- same labels on {' and '.join(eng['devices'])}: cached {a['cached']}, uncached "
                         f"{a['uncached']} (every device and mode: {eng['same_labels_everywhere']})")
    svc = r.get("service")
    if svc:
        lines += ["", f"## Service: devices {svc.get('devices')} (workers on {', '.join(svc.get('engine_devices', []))}), "
                      f"{svc['workers']} worker(s) per device", "",
                  "| API | round trip p50 ms | engine p50 ms | overhead p50 ms | overhead |", "| --- | --- | --- | --- | --- |"]
        for api in ("rest", "grpc"):
            x = svc[api]
            lines.append(f"| {api} | {_ms(x['round_trip_p50'])} | {_ms(x['engine_p50'])} | {_ms(x['overhead_p50'])} | "
                         f"{100 * x['overhead_fraction']:.1f} % |")
        lines += ["", "| clients | requests | frames/s |", "| --- | --- | --- |"]
        lines += [f"| {t['clients']} | {t['requests']} | {t['frames_per_s']:.2f} |" for t in svc["throughput"]]
    load = r.get("load")
    if load:
        led, lat = load["ledger"], load["latency_ms"]
        srv = load.get("server", {})
        lines += ["", f"## Load test: real engine on {srv.get('devices')} (workers on "
                      f"{', '.join(srv.get('engine_devices', []) or ['?'])}): {'OK' if load['ok'] else 'FAILED'}", "",
                  "| sent | answered | lost | by kind | results/s | p50 ms | p90 ms | p99 ms |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |",
                  f"| {led['sent']} | {led['answered']} | {led['lost']} | {json.dumps(led['by_category'])} | "
                  f"{load['results_per_s']} | {lat['p50']} | {lat['p90']} | {lat['p99']} |"]
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    out = Path(argv[0])
    r = collect(out)
    (out / "gpu_report.json").write_text(json.dumps(r, indent=1, default=str) + "\n")
    md = markdown(r)
    (out / "gpu_report.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
