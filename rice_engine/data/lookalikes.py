"""Looks that mislead appearance: one object with strong internal colour edges, two objects that look alike.

Issue #25 item 2: SGS-Net and SplitNet must learn that a colour edge is not an object boundary (a two-tone
plastic bottle, a sticker on a scanned product) and that the lack of one is not a reason to keep two
objects together (identical products side by side, touching objects of the same colour). This module
makes the textures; ``realistic._Builder`` decides which objects wear them and where the look-alike
copies go (``SynthConfig.two_tone``, ``SynthConfig.twins``).
"""

from __future__ import annotations

import cv2
import numpy as np

from .synth import OBJECT_TEXTURES, _hsv_colour, make_texture

MAX_LOOK_PX = 512  # a sticker's look is made at most this large (since 2026-12-24 session 14's ltrain data)


def _look(rng: np.random.Generator, s: int) -> np.ndarray:
    """float RGB s×s×3 in [0, 1]: a plain colour with faint noise, or one of the default style's textures."""
    if rng.random() < 0.6:
        base = _hsv_colour(rng)
        return np.clip(base * (1 + rng.uniform(-0.04, 0.04, (s, s, 1))), 0, 1)
    kind = str(rng.choice(sorted(k for k in OBJECT_TEXTURES if k != "photo")))
    return make_texture(rng, kind, max(s, 128))[:s, :s].astype(np.float32) / 255.0  # labels need 128 px


def _contrasting(rng: np.random.Generator, a: np.ndarray, s: int, tries: int = 8) -> np.ndarray:
    """A second look whose mean colour differs clearly from ``a``'s (an edge a network cannot miss)."""
    b = _look(rng, s)
    for _ in range(tries):
        if np.abs(b.mean(axis=(0, 1)) - a.mean(axis=(0, 1))).sum() > 0.35:
            break
        b = _look(rng, s)
    return b


def two_tone_texture(rng: np.random.Generator, size: int = 256) -> tuple[np.ndarray, str]:
    """(uint8 RGB size×size×3, how it was split): two contrasting looks on either side of a straight line
    ("split"), or a band of one across the other ("band": a cap, a label ring, a coloured handle)."""
    s = int(size)
    a = _look(rng, s)
    b = _contrasting(rng, a, s)
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32) / s
    ang = rng.uniform(0, np.pi)
    t = xx * np.cos(ang) + yy * np.sin(ang)
    lo, hi = float(t.min()), float(t.max())
    if rng.random() < 0.5:
        cut = lo + rng.uniform(0.3, 0.7) * (hi - lo)
        side, how = t > cut, "split"
    else:
        c = lo + rng.uniform(0.2, 0.8) * (hi - lo)
        half = rng.uniform(0.06, 0.2) * (hi - lo)
        side, how = np.abs(t - c) < half, "band"
    out = np.where(side[..., None], b, a)
    return (np.clip(out, 0, 1) * 255).astype(np.uint8), how


def add_sticker(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """A copy of ``img`` (uint8 RGB, e.g. a scanned product's texture atlas) with 1–3 stickers: rectangles or
    ellipses of a contrasting look, some with a border, covering 2–12 % of the image each."""
    out = img.copy()
    h, w = out.shape[:2]
    for _ in range(int(rng.integers(1, 4))):
        area = rng.uniform(0.02, 0.12) * h * w
        aspect = rng.uniform(0.4, 2.5)
        sh = int(np.clip(np.sqrt(area / aspect), 4, h - 2))
        sw = int(np.clip(np.sqrt(area * aspect), 4, w - 2))
        y, x = int(rng.integers(0, h - sh)), int(rng.integers(0, w - sw))
        region = out[y:y + sh, x:x + sw].astype(np.float32) / 255.0
        side = max(sh, sw)
        if side <= MAX_LOOK_PX:
            patch = _contrasting(rng, region, side)[:sh, :sw]
        else:  # a scan's 2–4K atlas: make the look at MAX_LOOK_PX and stretch it (time, memory)
            patch = cv2.resize(_contrasting(rng, region, MAX_LOOK_PX), (sw, sh), interpolation=cv2.INTER_LINEAR)
        mask = np.zeros((sh, sw), np.uint8)
        if rng.random() < 0.5:
            mask[:] = 1
        else:
            cv2.ellipse(mask, (sw // 2, sh // 2), (max(1, sw // 2 - 1), max(1, sh // 2 - 1)), 0, 0, 360, 1, -1)
        if rng.random() < 0.4:  # a printed border
            edge = _hsv_colour(rng)
            k = max(1, min(sh, sw) // 12)
            inner = cv2.erode(mask, np.ones((2 * k + 1, 2 * k + 1), np.uint8))
            patch = np.where(((mask > 0) & (inner == 0))[..., None], edge, patch)
        m = mask.astype(bool)[..., None]
        out[y:y + sh, x:x + sw] = np.where(m, (np.clip(patch, 0, 1) * 255).astype(np.uint8), out[y:y + sh, x:x + sw])
    return out
