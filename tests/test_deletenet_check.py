"""examples/deletenet_check.py: the DeleteNet / SGS-Net delete figures of docs/results.md."""

from __future__ import annotations

import json

import numpy as np
import torch

from rice_engine.nets.config import NetConfig
from rice_engine.nets.model import RiceNets
from rice_engine.refiner import Refiner

from example_scripts import load_example
from scenes import box_scene


def _example():
    return load_example("deletenet_check")


def test_truth_and_profile_checks_count_every_object(tmp_path, capsys):
    ex = _example()
    frame, gt = box_scene()
    (tmp_path / "f").mkdir()
    (tmp_path / "f/meta.json").write_text(json.dumps({"objects": [{"label": 2, "texture": "camouflage:wood"},
                                                                  {"label": 1, "texture": "label"}]}))
    assert ex.camouflaged_labels(tmp_path, "f") == {2}
    refiner = Refiner.load(device="cpu")
    ex.truth_check(refiner, [("f", frame, gt)], tmp_path)
    ex.profile_check(refiner, [("f", frame, gt)])
    out = capsys.readouterr().out
    assert "camouflaged objects: n=1 " in out and "other objects: n=2 " in out, out
    assert "(n=1)" in out and "(n=2)" in out  # one truth-less-it pair per object
    assert "object masks: n=" in out


def test_use_deletenet_swaps_deletenet_only():
    ex = _example()
    frame, gt = box_scene()
    refiner = Refiner.load(device="cpu")
    before = {k: v.clone() for k, v in refiner.nets.state_dict().items()}
    keep0 = [o.keep for o in refiner.assess(frame, gt).objects]
    torch.manual_seed(1)
    ex.use_deletenet(refiner, RiceNets(NetConfig(), pretrained=False))
    after = refiner.nets.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith(("delete.", "delete_head.")) for k in changed)
    assert not np.allclose(keep0, [o.keep for o in refiner.assess(frame, gt).objects])
