"""examples/outline_figure.py: the outline term's picture measures what the term measures."""

from __future__ import annotations

import cv2
import numpy as np

from rice_engine.graph import Mask

from example_scripts import load_example
from test_boundary_evidence import H, W
from test_outline_weight import BOX, evidence, scene


def test_an_add_region_cut_from_a_foreground_past_the_object_has_an_outline_only_before(capsys):
    """A foreground 12 px past a box on the table (the labelled one reaches 7 px; here far enough that the map's
    evidence at the box's step, a few px wide, does not reach the band) and the Add region cut from it: its outline
    band lies on the table. Measured over every uncovered pixel (the term until
    session 23) it is unsupported; more than 3 px off the foreground there is none. The panels mark the measured
    band (red: no evidence) only in the first."""
    ex = load_example("outline_figure")
    ev = evidence(scene())
    fg = cv2.dilate(BOX.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (25, 25))) > 0
    region = Mask.from_full(fg, "add")
    labels = region.full((H, W)).astype(np.int32)
    rgb = np.full((H, W, 3), 128, np.uint8)
    before = ex.panel(rgb, ev, region, labels, fg, False, "before")
    now = ex.panel(rgb, ev, region, labels, fg, True, "now")
    out = capsys.readouterr().out
    u_before = float(out.split("before: unsupported outline ")[1].split()[0])
    assert u_before > 0.5
    assert "now: unsupported outline 0.000" in out
    red = lambda img: np.count_nonzero(np.all(img == (255, 40, 40), axis=2))
    assert red(before) > 50 and red(now) == 0
    assert before.shape == now.shape and before.shape[2] == 3
