"""Generating a synthetic dataset: the style dispatch and the run loop (``rice data synth``).

A scene of ``SynthConfig.style`` is made by its style's module: ``default`` by
``rice_engine.data.synth``, ``realistic`` by ``rice_engine.data.realistic``, ``shelf`` by
``rice_engine.data.shelf``. The styles share helpers of ``synth``; this module is the one that
knows all of them, so none of them imports another style's module back.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
import time
from pathlib import Path
from typing import Any

from .synth import SynthConfig, scene_dir, scene_done


def generate_scene(cfg: SynthConfig, index: int, out: Path) -> dict[str, Any]:
    """Simulate and render scene ``index`` of ``cfg.style`` into ``out/scene_XXXXXX``; returns a summary."""
    if cfg.style == "realistic":
        from .realistic import generate_realistic_scene

        return generate_realistic_scene(cfg, index, out)
    if cfg.style == "shelf":  # objects in shelf bins and totes
        from .shelf import generate_shelf_scene

        return generate_shelf_scene(cfg, index, out)
    from .synth import generate_default_scene

    return generate_default_scene(cfg, index, out)


def _worker(job: tuple[SynthConfig, int, str]) -> dict[str, Any]:
    cfg, index, out = job
    return generate_scene(cfg, index, Path(out))


def run_synth(cfg: SynthConfig, out: Path, scenes: int, workers: int = 1, start: int = 0,
              progress: bool = True) -> dict[str, Any]:
    """Generate scenes ``start .. start+scenes-1`` under ``out``, skipping finished ones.

    Returns {"generated", "skipped", "seconds", "scenes_per_minute"}.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "synth_config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    todo = [i for i in range(start, start + scenes) if not scene_done(out, i, cfg.views)]
    skipped = scenes - len(todo)
    for i in todo:  # a half-written scene is regenerated from scratch
        if scene_dir(out, i).exists():
            shutil.rmtree(scene_dir(out, i))
    from tqdm import tqdm

    bar = tqdm(total=scenes, initial=skipped, unit="scene", disable=not progress, desc=f"synth {cfg.split}")
    t0 = time.perf_counter()
    jobs = [(cfg, i, str(out)) for i in todo]
    try:
        if workers <= 1:
            for job in jobs:
                _worker(job)
                bar.update(1)
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers) as pool:
                for _ in pool.imap_unordered(_worker, jobs):
                    bar.update(1)
    finally:
        bar.close()
    dt = time.perf_counter() - t0
    return {"generated": len(todo), "skipped": skipped, "seconds": dt,
            "scenes_per_minute": (len(todo) / dt * 60.0) if todo and dt > 0 else None}
