"""examples/deletenet_check.py: the shares it prints, from an engine whose answers are fixed.

Each comparison of the script is met on both sides and at its boundary: "deleted" is keep < 0.5
(0.5 is kept), "kept" for background masks is keep ≥ 0.5, the truth "beats" the truth without an
object only when it scores strictly higher, and a mask with no majority (exactly half on an object)
is neither an object nor background.
"""

from __future__ import annotations

import json
import re

import numpy as np

from rice_engine.types import ScoredObject, ScoreResult

from example_scripts import load_example
from scenes import box_scene


class FixedEngine:
    """``assess``: the keep of each input id from ``keeps`` (None: not scored) and ``score`` for the
    full labels; ``score`` of a labels image lacking one id: ``without[id]``."""

    def __init__(self, keeps: dict, score: float = 0.5, without: dict | None = None):
        self.keeps, self.full, self.without = keeps, score, without or {}
        self.assessed: list = []

    def assess(self, frame, labels, foreground=None, min_size=None):
        self.assessed.append(foreground)
        ids = [int(i) for i in np.unique(labels) if i]
        return ScoreResult(score=self.full, objects=[ScoredObject(i, int((labels == i).sum()), (0, 0, 1, 1),
                                                                  self.keeps[i]) for i in ids])

    def score(self, frame, labels, foreground=None):
        (gone,) = [i for i in self.keeps if self.keeps[i] is not None and not (labels == i).any()]
        return self.without[gone]


def _truth_frame(tmp_path):
    frame, _ = box_scene()  # the engine above never looks at the frame
    gt = np.zeros((120, 160), np.uint16)
    for i, (y0, x0, y1, x1) in enumerate([(5, 5, 25, 25), (5, 30, 25, 50), (30, 5, 50, 25), (30, 30, 50, 50),
                                          (60, 60, 80, 80), (60, 100, 80, 120)], start=1):
        gt[y0:y1, x0:x1] = i
    (tmp_path / "f").mkdir()
    (tmp_path / "f/meta.json").write_text(json.dumps({"objects": [{"label": 2, "texture": "camouflage:wood"},
                                                                  {"label": 1, "texture": "label"}]}))
    return frame, gt


def _shares(out: str, what: str) -> tuple[str, str, str, str]:
    m = re.search(rf"{what} objects: n=(\d+) deleted ([\d.]+)% \| truth beats truth-less-it ([\d.]+)% \(n=(\d+)\)",
                  out)
    assert m, out
    return m.groups()


def test_truth_check_counts_deletes_below_one_half_and_strict_wins(tmp_path, capsys):
    ex = load_example("deletenet_check")
    frame, gt = _truth_frame(tmp_path)
    # others: 1 deleted (0.4), 3 at the boundary (0.5: kept), 4 and 5 kept; 6 not scored; camouflaged 2 deleted
    keeps = {1: 0.4, 2: 0.49, 3: 0.5, 4: 0.9, 5: 0.7, 6: None}
    # the truth (0.5) beats the truth without 1 (0.4) and without 5 (0.2), ties without 3, loses without 4;
    # it beats the truth without the camouflaged 2 (0.3)
    engine = FixedEngine(keeps, 0.5, {1: 0.4, 2: 0.3, 3: 0.5, 4: 0.6, 5: 0.2})
    ex.truth_check(engine, [("f", frame, gt)], tmp_path)
    out = capsys.readouterr().out
    assert _shares(out, "camouflaged") == ("1", "100.0", "100.0", "1"), out
    assert _shares(out, "other") == ("4", "25.0", "50.0", "4"), out
    assert all(fg is not None and np.array_equal(fg, gt > 0) for fg in engine.assessed)  # the objects' region


def test_profile_check_counts_object_and_background_masks(monkeypatch, capsys):
    ex = load_example("deletenet_check")
    frame, gt = box_scene()  # boxes 1, 2 (30:70 × 20:60, 60:100) and 3 (80:110 × 110:150)
    init = np.zeros(gt.shape, np.uint16)
    init[30:70, 20:60] = 1  # all on box 1: an object mask
    init[30:70, 60:100] = 2  # all on box 2: an object mask
    init[0:20, 0:20] = 3  # all background
    init[0:20, 30:50] = 4  # all background
    init[80:110, 100:120] = 5  # half box 3, half background: no majority
    init[112:120, 0:40] = 6  # background
    init[104:120, 130:150] = 7  # 10 of 16 rows background (110-119), 6 on box 3: background
    init[0:10, 100:110] = 8  # not scored
    keeps = {1: 0.3, 2: 0.5, 3: 0.5, 4: 0.2, 5: 0.9, 6: 0.7, 7: 0.1, 8: None}
    monkeypatch.setattr(ex, "PROFILES", ("only",))
    monkeypatch.setattr(ex, "initial_segmentation", lambda method, frame, gt, i: init)
    engine = FixedEngine(keeps)
    ex.profile_check(engine, [("f", frame, gt)])
    out = capsys.readouterr().out
    # objects: 1 deleted (0.3), 2 kept (0.5); background: 3 (0.5) and 6 (0.7) kept, 4 and 7 not; 5 left out
    m = re.search(r"object masks: n=(\d+) deleted ([\d.]+)% \| background masks: n=(\d+) kept ([\d.]+)%", out)
    assert m and m.groups() == ("2", "50.0", "4", "50.0"), out
    assert engine.assessed == [None]  # the profiles are assessed without a foreground
