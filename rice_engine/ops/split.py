"""Split sampling: the numeric core of the split op (paper appendix, Algorithm "Sampling a Split").

``sample_split`` works on one crop (mask + SplitNet boundary probabilities) and proposes a
cut; ``rice_engine.ops.graph_ops.upsample_pieces`` carries it back to the full-resolution mask.
Pure numpy / OpenCV / scikit-image / scipy: the networks live elsewhere.

Choices where the paper is silent (reference constants from ``anchors/rice-reference.md`` §1):

* Boundary components: ``p >= boundary_threshold`` (ν = 0.3) **inside the mask**, 8-connected;
  responses outside the mask cannot be cut through, so they must not attract end points.
* Contour probabilities: a Gaussian (σ = 1 px, truncated at 4σ, zero outside the crop) average
  of the component-size image p̃, read at the contour pixels (one ``GaussianBlur``, not a
  [h, w, P] weight tensor).
* End points: both sampled (paper). The end-point distribution is the contour probabilities
  times ``sigmoid(12·d − 6)``, d = contour-index distance from the start / (P/2) ∈ [0, 1]
  (≈0.0025 next to the start, 0.5 a quarter of the contour away, ≈1 opposite; the start pixel
  itself gets 0). The reference takes the argmax of the same product instead of sampling.
* Path cost: ``1 − p`` inside the mask, floored at 1e-3 so zero-cost plateaus do not produce
  wandering paths; 1 (the maximum) outside the mask **and on the 1-px contour band** (mask
  pixels with a 4-neighbour outside). The reference gives the band a fixed 0.7, which is
  *cheaper* than the interior wherever p < 0.3 and so pulls paths onto the contour; a path along
  the contour cuts nothing off anyway (the validity check rejects it), so we make the band as
  expensive as the outside and let the path follow p through the interior.
* Score: mean p over the path **excluding its two end points** (they are chosen from the
  contour probabilities, not by the path search, and often sit just off the boundary ridge);
  a path of ≤ 2 pixels uses all its pixels. Path pixels outside the mask count with their p.
* Best of ``tries`` valid attempts by score; an attempt is valid when the cut leaves ≥ 2 pieces
  of more than ``min_piece`` pixels.
* A mask of several components: end points come from the largest contour only, but the pieces
  are the 4-connected components of the *whole* mask minus the path, so the other components
  become pieces of their own (if > ``min_piece`` px). The score still judges only the path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np
from scipy import ndimage
from skimage.graph import MCP_Geometric

_COST_FLOOR = 1e-3
_SIGMOID_RANGE = 6.0  # end-point weight runs over sigmoid(-6) .. sigmoid(6) (reference constant)
_CROSS = ndimage.generate_binary_structure(2, 1)


@dataclass(frozen=True)
class SplitProposal:
    """A cut of one crop mask.

    labels: int32[h, w], 0 outside the mask (and on dropped slivers), 1..k the pieces (k ≥ 2).
    score:  mean SplitNet probability along the path (see module docstring).
    path:   int[L, 2] (row, col) pixels of the cut, start to end.
    """

    labels: np.ndarray
    score: float
    path: np.ndarray

    @property
    def num_pieces(self) -> int:
        return int(self.labels.max())

    @property
    def cut_labels(self) -> np.ndarray:
        """int32[h, w]: ``labels`` with the path pixels set back to 0.

        Passing these to ``graph_ops.upsample_pieces`` lets the full-resolution nearest fill split each
        path pixel between the pieces on either side instead of giving the whole path to one
        piece (a 1-crop-pixel shift of the cut, ≈ 3–4 px at full resolution).
        """
        out = self.labels.copy()
        out[self.path[:, 0], self.path[:, 1]] = 0
        return out


def _largest_contour(mask_u8: np.ndarray) -> Optional[np.ndarray]:
    """(row, col) int[P, 2] pixels of the largest external contour, or None."""
    contours, _ = cv2.findContours(mask_u8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    best = max(contours, key=lambda c: (cv2.contourArea(c), len(c)))
    xy = best.reshape(-1, 2)
    return np.ascontiguousarray(xy[:, ::-1]).astype(np.intp)


def contour_probabilities(mask: np.ndarray, prob: np.ndarray, contour: np.ndarray, *,
                          boundary_threshold: float = 0.3, sigma: float = 1.0) -> np.ndarray:
    """float64[P]: Gaussian-weighted average of the component-size image p̃ at each contour pixel.

    mask bool[h, w]; prob float[h, w]; contour int[P, 2] (row, col). Not normalised.
    """
    boundary = ((prob >= boundary_threshold) & mask).astype(np.uint8)
    n, comp, stats, _ = cv2.connectedComponentsWithStats(boundary, connectivity=8)
    sizes = stats[:, cv2.CC_STAT_AREA].astype(np.float32)
    sizes[0] = 0.0
    p_tilde = sizes[comp]
    radius = max(1, int(np.ceil(4.0 * sigma)))
    blurred = cv2.GaussianBlur(p_tilde, (2 * radius + 1, 2 * radius + 1), sigmaX=sigma, sigmaY=sigma,
                               borderType=cv2.BORDER_CONSTANT)
    return blurred[contour[:, 0], contour[:, 1]].astype(np.float64)


def end_point_weights(num_points: int, start: int) -> np.ndarray:
    """float64[P]: ~0 near ``start`` along the (closed) contour, ~1 half a contour away, 0 at start."""
    idx = np.arange(num_points)
    d = np.abs(idx - start)
    d = np.minimum(d, num_points - d) / max(num_points / 2.0, 1.0)
    w = 1.0 / (1.0 + np.exp(-(2.0 * _SIGMOID_RANGE * d - _SIGMOID_RANGE)))
    w[start] = 0.0
    return w


def path_cost(mask: np.ndarray, prob: np.ndarray) -> np.ndarray:
    """float64[h, w] cost for the minimum-cost path: 1 − p inside, 1 outside and on the contour band."""
    cost = np.clip(1.0 - prob.astype(np.float64), _COST_FLOOR, 1.0)
    interior = ndimage.binary_erosion(mask, structure=_CROSS, border_value=0)
    cost[~interior] = 1.0
    return cost


def cut_mask(mask: np.ndarray, path: np.ndarray, min_piece: int = 5) -> Optional[np.ndarray]:
    """int32[h, w] pieces of ``mask`` cut along ``path`` (int[L, 2]), or None if < 2 pieces survive.

    Path pixels are removed, the rest split into 4-connected components (an 8-connected path
    separates them), components of ≤ ``min_piece`` px are dropped (label 0). The in-mask path
    pixels then go to the surviving piece that is 8-adjacent to most of them; path pixels not
    adjacent to that piece go to the piece most of their 8 neighbours belong to (0 if none).
    """
    on_path = np.zeros(mask.shape, dtype=bool)
    on_path[path[:, 0], path[:, 1]] = True
    rest = mask & ~on_path
    comp, n = ndimage.label(rest, structure=_CROSS)
    if n < 2:
        return None
    sizes = np.bincount(comp.ravel(), minlength=n + 1)
    sizes[0] = 0
    keep = np.flatnonzero(sizes > min_piece)
    if keep.size < 2:
        return None
    remap = np.zeros(n + 1, dtype=np.int32)
    remap[keep] = np.arange(1, keep.size + 1, dtype=np.int32)
    labels = remap[comp]

    pr, pc = np.nonzero(on_path & mask)
    if pr.size:
        k = keep.size
        # counts[j, t]: number of 8-neighbours of path pixel t that belong to piece j+1
        padded = np.pad(labels, 1)
        counts = np.zeros((k, pr.size), dtype=np.int32)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr or dc:
                    nb = padded[pr + 1 + dr, pc + 1 + dc]
                    hit = nb > 0
                    np.add.at(counts, (nb[hit] - 1, np.flatnonzero(hit)), 1)
        adjacent = counts > 0
        major = int(np.argmax(adjacent.sum(axis=1)))
        assign = np.where(counts.max(axis=0) > 0, np.argmax(counts, axis=0) + 1, 0)
        assign[adjacent[major]] = major + 1
        labels[pr, pc] = assign
    return labels


def sample_split(mask: np.ndarray, prob: np.ndarray, rng: np.random.Generator, *,
                 boundary_threshold: float = 0.3, sigma: float = 1.0, tries: int = 5,
                 min_piece: int = 5) -> Optional[SplitProposal]:
    """Sample a split of a crop mask from SplitNet's boundary probabilities.

    mask bool[h, w]; prob float32[h, w] in [0, 1]. Returns the best valid attempt of ``tries``
    (highest score) or None when no valid split exists: mask too small (< 2·(min_piece+1) px),
    all-zero contour probabilities, or no attempt leaving ≥ 2 pieces of > min_piece px.
    Uses ``rng`` for two draws per attempt (start, end). See the module docstring for details.
    """
    out = sample_splits(mask, prob, rng, pool=1, boundary_threshold=boundary_threshold, sigma=sigma,
                        tries=tries, min_piece=min_piece)
    return out[0] if out else None


def sample_splits(mask: np.ndarray, prob: np.ndarray, rng: np.random.Generator, *, pool: int = 1,
                  boundary_threshold: float = 0.3, sigma: float = 1.0, tries: int = 5,
                  min_piece: int = 5) -> list[SplitProposal]:
    """Up to ``pool`` valid splits with different cuts from the same ``tries`` attempts, best
    (highest score) first; the first is ``sample_split``'s answer (same draws, same order, ties
    to the earlier attempt). ``pool`` > 1 gives the sample tree alternative cuts of one mask."""
    mask = np.asarray(mask, dtype=bool)
    prob = np.asarray(prob, dtype=np.float32)
    if mask.shape != prob.shape or mask.ndim != 2:
        raise ValueError(f"mask {mask.shape} and prob {prob.shape} must be the same 2-D shape")
    if int(mask.sum()) < 2 * (min_piece + 1):
        return []
    contour = _largest_contour(mask.astype(np.uint8))
    if contour is None or len(contour) < 4:
        return []
    cp = contour_probabilities(mask, prob, contour, boundary_threshold=boundary_threshold, sigma=sigma)
    total = cp.sum()
    if not np.isfinite(total) or total <= 0:
        return []
    start_p = cp / total
    cost = path_cost(mask, prob)
    mcp = MCP_Geometric(cost, fully_connected=True)
    P = len(contour)

    found: list[SplitProposal] = []
    for _ in range(tries):
        s = int(rng.choice(P, p=start_p))
        w = cp * end_point_weights(P, s)
        if w.sum() <= 0:
            continue
        e = int(rng.choice(P, p=w / w.sum()))
        start, end = tuple(contour[s]), tuple(contour[e])
        if start == end:  # a contour may revisit a pixel (1-px-wide parts)
            continue
        mcp.find_costs([start], [end])
        path = np.asarray(mcp.traceback(end), dtype=np.intp)
        inner = path[1:-1] if len(path) > 2 else path
        score = float(prob[inner[:, 0], inner[:, 1]].mean())
        if pool == 1 and found and score <= found[0].score:
            continue  # only the best is wanted: no need to cut
        labels = cut_mask(mask, path, min_piece=min_piece)
        if labels is None:
            continue
        prop = SplitProposal(labels=labels, score=score, path=path)
        if pool == 1:
            found = [prop]
            continue
        same = [k for k, f in enumerate(found) if np.array_equal(labels, f.labels)]
        if same:  # the same pieces by another path: keep the better-scoring one
            if score > found[same[0]].score:
                found[same[0]] = prop
            continue
        found.append(prop)
    found.sort(key=lambda p: -p.score)  # stable: ties keep the earlier attempt first
    return found[:pool]
