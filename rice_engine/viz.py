"""Pictures a person can look at: label overlays, uncertainty maps, side-by-side panels."""

from __future__ import annotations

from typing import Optional, Sequence

import cv2
import numpy as np


def label_colours(n: int, seed: int = 3) -> np.ndarray:
    """uint8 [n+1, 3] distinct-ish RGB colours; row 0 (background) is black."""
    rng = np.random.default_rng(seed)
    hsv = np.stack([np.linspace(0, 179, n, endpoint=False), np.full(n, 200), np.full(n, 255)], 1)
    hsv = hsv[rng.permutation(n)] if n else hsv
    rgb = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0] if n else np.zeros((0, 3), np.uint8)
    return np.vstack([np.zeros((1, 3), np.uint8), rgb])


def colorize_labels(labels: np.ndarray) -> np.ndarray:
    """uint8 H×W×3 RGB: a colour per id, black background."""
    ids, inv = np.unique(labels, return_inverse=True)
    n = len(ids) - (1 if ids[0] == 0 else 0)
    pal = label_colours(max(n, 0))
    idx = inv.reshape(labels.shape) + (0 if ids[0] == 0 else 1)
    return pal[idx]


def overlay(rgb: np.ndarray, labels: np.ndarray, alpha: float = 0.5, contours: bool = True) -> np.ndarray:
    """RGB with coloured, outlined instances."""
    col = colorize_labels(labels)
    out = rgb.copy()
    m = labels > 0
    out[m] = (rgb[m] * (1 - alpha) + col[m] * alpha).astype(np.uint8)
    if contours:
        edge = (cv2.morphologyEx(labels.astype(np.uint16), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0) & m
        out[edge] = 255
    return out


def heatmap(values: np.ndarray, rgb: Optional[np.ndarray] = None) -> np.ndarray:
    """[0,1] map → RGB heat colours, blended over a dimmed grey image if given."""
    v = np.clip(values, 0, 1)
    heat = cv2.cvtColor(cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)
    if rgb is None:
        return heat
    grey = cv2.cvtColor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    a = (v > 0.02)[..., None] * 0.85
    return (grey * 0.5 * (1 - a) + heat * a).astype(np.uint8)


def titled(img: np.ndarray, title: str) -> np.ndarray:
    bar = np.full((24, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, title, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, img])


def panels(images: Sequence[np.ndarray], titles: Sequence[str], width: Optional[int] = None) -> np.ndarray:
    """Side-by-side titled panels, each resized to ``width`` px wide if given."""
    out = []
    for img, t in zip(images, titles):
        if width is not None and img.shape[1] != width:
            h = int(round(img.shape[0] * width / img.shape[1]))
            img = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
        out.append(titled(img, t))
    hmax = max(o.shape[0] for o in out)
    out = [np.vstack([o, np.full((hmax - o.shape[0], o.shape[1], 3), 255, np.uint8)]) for o in out]
    sep = np.full((hmax, 4, 3), 255, np.uint8)
    row = [out[0]]
    for o in out[1:]:
        row += [sep, o]
    return np.hstack(row)


def uncertainty_view(rgb: np.ndarray, refined: np.ndarray, uncertainty: np.ndarray,
                     contour_mean: Optional[np.ndarray] = None, uncertain_ids: Sequence[int] = ()) -> np.ndarray:
    """What a person reads at a glance: the image dimmed, the mean contour in thin white, contour
    uncertainty in heat colours on top (dark = certain), and the objects on the "look here" list
    outlined in thick cyan with a question mark."""
    grey = cv2.cvtColor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    out = (grey * 0.45).astype(np.uint8)
    if contour_mean is not None:
        thin = cv2.morphologyEx((contour_mean >= 0.5).astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        out[thin] = (200, 200, 200)
    v = np.clip(uncertainty, 0, 1)
    hot = v > 0.02
    if hot.any():
        heat = cv2.cvtColor(cv2.applyColorMap((55 + v * 200).astype(np.uint8), cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)
        out[hot] = heat[hot]
    for i in uncertain_ids:
        m = (refined == i).astype(np.uint8)
        if not m.any():
            continue
        cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, cs, -1, (0, 230, 255), 3, cv2.LINE_AA)
        ys, xs = np.nonzero(m)
        cv2.putText(out, "?", (int(xs.mean()) - 8, int(ys.mean()) + 10), cv2.FONT_HERSHEY_SIMPLEX, 1.0,
                    (0, 230, 255), 2, cv2.LINE_AA)
    return out


def refinement_figure(rgb: np.ndarray, initial: np.ndarray, refined: np.ndarray, uncertainty: np.ndarray,
                      gt: Optional[np.ndarray] = None, width: int = 320, contour_mean: Optional[np.ndarray] = None,
                      uncertain_ids: Sequence[int] = ()) -> np.ndarray:
    imgs = [overlay(rgb, initial), overlay(rgb, refined),
            uncertainty_view(rgb, refined, uncertainty, contour_mean, uncertain_ids)]
    titles = [f"initial ({len(np.unique(initial)) - 1})", f"refined ({len(np.unique(refined)) - 1})",
              f"uncertainty ({len(uncertain_ids)} to look at)"]
    if gt is not None:
        imgs.append(overlay(rgb, gt))
        titles.append(f"ground truth ({len(np.unique(gt)) - 1})")
    return panels(imgs, titles, width)


def save_rgb(path, img: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def tree_figure(rgb: np.ndarray, tree, gt: Optional[np.ndarray] = None, thumb: int = 200,
                max_per_row: int = 9) -> np.ndarray:
    """The sample tree drawn level by level: each graph as an overlay thumbnail captioned with its
    SGS-Net score and, given ground truth, its true score 0.8·F + 0.2·F@.75 (paper appendix figure).
    The best graph is framed in green; arrows are replaced by a "parent #i" caption."""
    from .metrics import graph_score_target

    best = tree.best()
    by_depth: dict[int, list[int]] = {}
    for i, n in enumerate(tree.nodes):
        by_depth.setdefault(n.depth, []).append(i)
    rows = []
    for depth in sorted(by_depth):
        cells = []
        for i in by_depth[depth][:max_per_row]:
            n = tree.nodes[i]
            img = overlay(rgb, n.graph.labels)
            h = int(round(img.shape[0] * thumb / img.shape[1]))
            img = cv2.resize(img, (thumb, h), interpolation=cv2.INTER_AREA)
            if i == best:
                cv2.rectangle(img, (0, 0), (thumb - 1, h - 1), (0, 200, 0), 4)
            cap = f"#{i} {n.op} sgs {n.score:.3f}"
            if gt is not None:
                cap += f" gt {graph_score_target(n.graph.labels, gt):.3f}"
            if n.parent is not None:
                cap = f"{cap} <#{n.parent}"
            bar = np.full((18, thumb, 3), 255, np.uint8)
            cv2.putText(bar, cap, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
            cells.append(np.vstack([bar, img]))
        row = np.hstack([np.hstack([c, np.full((c.shape[0], 4, 3), 255, np.uint8)]) for c in cells])
        rows.append(titled(row, f"depth {depth}"))
    width = max(r.shape[1] for r in rows)
    rows = [np.hstack([r, np.full((r.shape[0], width - r.shape[1], 3), 255, np.uint8)]) for r in rows]
    return np.vstack(rows)
