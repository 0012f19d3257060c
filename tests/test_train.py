"""Training: a short run on a tiny dataset lowers the loss, resumes, and produces loadable weights."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rice_engine.data import write_frame

from scenes import box_scene


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    layouts = [
        [(40, 30, 120, 110), (40, 110, 120, 190), (130, 200, 200, 280), (140, 40, 210, 120)],
        [(30, 60, 110, 150), (110, 60, 190, 150), (60, 180, 150, 260)],
    ]
    for i, boxes in enumerate(layouts):
        frame, labels = box_scene(240, 320, boxes, seed=i)
        write_frame(root / f"f{i}", frame, labels)
    return root


def _rows(out, stage):
    return [json.loads(l) for l in (out / "log.jsonl").read_text().splitlines()
            if json.loads(l).get("stage") == stage and "loss" in json.loads(l)]


def test_twenty_steps_decrease_the_loss_and_resume(tiny_dataset, tmp_path):
    from rice_engine.refiner import Refiner
    from rice_engine.train.trainer import TrainConfig, Trainer

    out = tmp_path / "run"
    cfg = TrainConfig(data=[str(tiny_dataset)], out=str(out), steps1=10, steps2=0, lr=1e-3, seed=0,
                      log_every=1, ckpt_every=5, max_split_masks=8, max_delete_masks=8, depth_noise=False)
    Trainer(cfg).run(stages=(1,))
    assert len(_rows(out, 1)) == 10
    # resuming continues from step 10 instead of starting over
    cfg.steps1 = 20
    Trainer(cfg).run(stages=(1,))
    rows = _rows(out, 1)
    assert [r["step"] for r in rows] == list(range(1, 21))
    first = np.mean([r["loss"] for r in rows[:5]])
    last = np.mean([r["loss"] for r in rows[-5:]])
    assert last < first, (first, last)
    assert (out / "loss.png").stat().st_size > 0
    # stage 2 on top of it, then the final weights load into a Refiner
    cfg.steps2 = 6
    final = Trainer(cfg).run(stages=(2,))
    assert len(_rows(out, 2)) == 6
    r = Refiner.load(final)
    assert r.version.startswith("rice@")
    assert final.stat().st_size < 25 * 2**20
