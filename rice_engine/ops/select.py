"""Choosing which perturbations to apply (paper appendix, implementation details).

Among the candidates whose SO-Net score is **≥ threshold** (paper; the reference uses >),
draw up to k one at a time without replacement, each draw with probability proportional to
the score among the candidates left (the reference's multinomial draws).
"""

from __future__ import annotations

from typing import Callable, Optional, TypeVar

import numpy as np

R = TypeVar("R")


def _eligible(scores: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    scores = np.asarray(scores, dtype=np.float64).ravel()
    idx = np.flatnonzero(np.isfinite(scores) & (scores >= threshold))
    return idx, np.clip(scores[idx], 0.0, None)


def _draw_one(weights: np.ndarray, alive: np.ndarray, rng: np.random.Generator) -> int:
    """Position (into ``weights``) of one draw among ``alive``, ∝ weight (uniform if all alive weights are 0)."""
    w = np.where(alive, weights, 0.0)
    if w.sum() <= 0:
        w = alive.astype(np.float64)
    c = np.cumsum(w)
    pos = min(int(np.searchsorted(c, rng.random() * c[-1], side="right")), len(w) - 1)
    while w[pos] == 0:  # float round-off at the top end
        pos -= 1
    return pos


def draw_valid_perturbations(scores: np.ndarray, threshold: float, k: int, rng: np.random.Generator,
                             accept: Callable[[int], Optional[R]]) -> list[tuple[int, R]]:
    """Draw eligible candidates until ``k`` are accepted or none are left.

    ``accept(index)`` returns a result (kept, e.g. the upsampled pieces of a split) or None /
    False (the draw is discarded and does not count, e.g. a split whose pieces are too small,
    or a merge pair sharing a mask with an accepted one — discarding such a pair when drawn
    gives the same distribution as removing it beforehand). Returns (index, result) pairs in
    draw order. One ``rng.random()`` per draw.
    """
    idx, weights = _eligible(scores, threshold)
    alive = np.ones(idx.size, dtype=bool)
    out: list[tuple[int, R]] = []
    while len(out) < k and alive.any():
        pos = _draw_one(weights, alive, rng)
        alive[pos] = False
        result = accept(int(idx[pos]))
        if result is not None and result is not False:
            out.append((int(idx[pos]), result))
    return out


def draw_perturbations(scores: np.ndarray, threshold: float, k: int, rng: np.random.Generator) -> list[int]:
    """Indices into ``scores`` (float[n]) with score ≥ threshold, up to ``k``, drawn without replacement ∝ score."""
    return [i for i, _ in draw_valid_perturbations(scores, threshold, k, rng, lambda i: True)]
