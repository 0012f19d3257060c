"""What every experiment does to a labelled frame before the engine sees it: load the frames, make an
initial segmentation (a simulated method, the classical segmenter or the truth), give a foreground
(the engine's estimate or the labelled one), and drop the masks the engine would never hold. The
experiments (``paper``, ``judgement``, ``uncertainty``, ``generalisation``) import from here, and
``paper`` dispatches to them: no circle."""

from __future__ import annotations

from typing import Optional

import numpy as np

from ..types import Frame

DEFAULT_METHODS = ("uoisnet3d", "ucn", "maskrcnn", "pointgroup", "classical")
FOREGROUNDS = ("estimate", "labels")


def load_frames(root: str, fmt: str = "auto", limit: Optional[int] = None) -> list[tuple[str, Frame, np.ndarray]]:
    from ..data.loaders import load_dataset

    ds = load_dataset(root, fmt)
    n = len(ds) if limit is None else min(limit, len(ds))
    # spread a limited selection over the whole dataset (scenes are stored in order)
    idx = np.unique(np.linspace(0, len(ds) - 1, n).round().astype(int)) if n else []
    out = []
    for i in idx:
        s = ds[int(i)]
        out.append((s.name, s.frame, s.labels))
    return out


def initial_segmentation(method: str, frame: Frame, gt: np.ndarray, index: int) -> np.ndarray:
    """``classical`` (the bundled segmenter), ``truth`` (the labels themselves: what RICE does to
    a perfect segmentation) or a simulated profile seeded by the frame index."""
    if method == "truth":
        from ..types import relabel_sequential

        return relabel_sequential(np.asarray(gt)).astype(np.uint16)
    if method == "classical":
        from ..initial import segment

        return segment(frame)
    from ..data.perturb import simulate_initial

    return simulate_initial(gt, method, seed=1000 + index, depth=frame.depth, rgb=frame.rgb)


def labelled_foreground(gt: np.ndarray, dilation: int = 7) -> np.ndarray:
    """The labelled objects' region dilated by ``dilation`` px (bool H×W): a foreground as a
    learned one would give, reaching a few pixels past the objects."""
    import cv2

    k = np.ones((2 * dilation + 1, 2 * dilation + 1), np.uint8)
    return cv2.dilate((np.asarray(gt) > 0).astype(np.uint8), k).astype(bool)


def frame_foreground(kind: str, gt: np.ndarray) -> Optional[np.ndarray]:
    """``estimate``: None (the engine fits the table plane); ``labels``: ``labelled_foreground``."""
    if kind == "estimate":
        return None
    if kind == "labels":
        return labelled_foreground(gt)
    raise ValueError(f"foreground must be one of {FOREGROUNDS}, got {kind!r}")


def engine_view(initial: np.ndarray, min_size: int) -> np.ndarray:
    """The initial segmentation as the engine starts from it: masks under ``min_size`` px dropped.
    Both sides of every comparison are scored on this (the engine never sees smaller masks, so
    scoring the raw initial would credit RICE with their removal)."""
    from ..graph import SegGraph

    return SegGraph.from_labels(initial, min_size).labels
