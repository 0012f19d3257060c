"""Batched ROI cropping with one ``grid_sample`` call per feature map.

Boxes are ``(x0, y0, x1, y1)`` in input-image pixel coordinates (float,
``x1``/``y1`` exclusive; pixel ``j`` spans ``[j, j + 1)``). Output sample
``i`` of an ``out``-wide crop sits at ``x0 + (i + 0.5) * (x1 - x0) / out``; a
feature map of stride ``s`` has cell ``j`` centred at ``(j + 0.5) * s + offset``
(offset 0 for an ideal grid; see ``RGBBackbone.level_offsets``). Nothing is
ever upsampled to image size. The same functions crop raw image-resolution
tensors (stride 1: XYZ ``[1,3,H,W]``, masks ``[N,1,H,W]`` with ``batch_index``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

Pair = tuple[float, float]


def _pair(v: float | Sequence[float]) -> Pair:
    if isinstance(v, (int, float)):
        return float(v), float(v)
    a, b = v
    return float(a), float(b)


def infer_stride(image_size: int, feature_size: int) -> float:
    """Stride of one axis: the smallest power of two s with ceil(image/s) == feature.

    Falls back to the plain ratio ``image / feature`` for maps not made by
    stride-2 "same" convolutions (pass ``stride=`` to ``roi_crop`` to be explicit).
    """
    s = 1
    while s <= 1024:
        if math.ceil(image_size / s) == feature_size:
            return float(s)
        s *= 2
    return image_size / feature_size


def _axis_grid(lo: Tensor, hi: Tensor, n: int, stride: float, offset: float, size: int) -> Tensor:
    """[N] box edges -> [N,n] normalized grid_sample coordinates (align_corners=False)."""
    t = (torch.arange(n, dtype=lo.dtype, device=lo.device) + 0.5) / n
    u = lo[:, None] + t[None, :] * (hi - lo)[:, None]  # image coordinates of sample centres
    f = (u - offset) / stride  # continuous feature coordinates (cell j spans [j, j + 1))
    return f * (2.0 / size) - 1.0


def roi_crop(
    feature: Tensor,
    boxes: Tensor,
    image_hw: tuple[int, int],
    out_size: int | tuple[int, int] = 64,
    mode: str = "bilinear",
    batch_index: Tensor | None = None,
    *,
    stride: float | Sequence[float] | None = None,
    offset: float | Sequence[float] = 0.0,
    padding_mode: str = "zeros",
) -> Tensor:
    """Crop ``boxes`` from ``feature`` and resample each to ``out_size``.

    feature: [B,C,h,w] (any dtype; non-float is sampled as float32).
    boxes: [N,4] float (x0, y0, x1, y1) in image pixels of an image of size ``image_hw``.
    batch_index: [N] int, which of the B maps each box reads; default all 0 when
        B == 1, ``arange(N)`` when B == N, otherwise required.
    stride: (sy, sx) or one number, image pixels per feature cell; inferred
        from ``image_hw`` and the map size when None (see ``infer_stride``).
    offset: (dy, dx) image-pixel shift of the cell centres (``RGBBackbone.level_offsets``).
    mode: 'bilinear' or 'nearest' (use 'nearest' for binary masks).
    Returns [N,C,oh,ow]: float32 (or the feature's float dtype); with
    mode='nearest' a non-float feature keeps its dtype (bool masks stay bool).
    """
    if feature.ndim != 4:
        raise ValueError(f"feature must be [B,C,h,w], got {tuple(feature.shape)}")
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"boxes must be [N,4], got {tuple(boxes.shape)}")
    nb, c, h, w = feature.shape
    n = boxes.shape[0]
    oh, ow = (out_size, out_size) if isinstance(out_size, int) else out_size
    src_dtype = feature.dtype
    if not feature.is_floating_point():
        feature = feature.float()
    if n == 0:
        return torch.empty(0, c, oh, ow, dtype=_out_dtype(src_dtype, feature.dtype, mode), device=feature.device)

    if stride is None:
        sy, sx = infer_stride(image_hw[0], h), infer_stride(image_hw[1], w)
    else:
        sy, sx = _pair(stride)
    dy, dx = _pair(offset)
    b = boxes.to(device=feature.device, dtype=torch.float32)  # grid in fp32 whatever the map dtype
    gx = _axis_grid(b[:, 0], b[:, 2], ow, sx, dx, w).to(feature.dtype)  # [N,ow]
    gy = _axis_grid(b[:, 1], b[:, 3], oh, sy, dy, h).to(feature.dtype)  # [N,oh]
    gx = gx[:, None, :].expand(n, oh, ow)
    gy = gy[:, :, None].expand(n, oh, ow)

    batch_index = _batch_index(batch_index, nb, n, feature.device)
    if batch_index is None:  # single source map: all boxes in one 2-D call
        grid = torch.stack((gx, gy), dim=-1).reshape(1, n * oh, ow, 2)
        out = F.grid_sample(feature, grid, mode=mode, padding_mode=padding_mode, align_corners=False)
        out = out.view(c, n, oh, ow).transpose(0, 1)
    else:  # several maps: one 3-D call on [1,C,B,h,w], depth coordinate = exact slice centre
        gz = ((2.0 * batch_index.to(feature.dtype) + 1.0) / nb - 1.0)[:, None, None].expand(n, oh, ow)
        grid = torch.stack((gx, gy, gz), dim=-1).unsqueeze(0)  # [1,N,oh,ow,3]
        volume = feature.transpose(0, 1).unsqueeze(0)  # [1,C,B,h,w]
        out = F.grid_sample(volume, grid, mode=mode, padding_mode=padding_mode, align_corners=False)
        out = out[0].transpose(0, 1)
    out = out.contiguous()
    return out.to(_out_dtype(src_dtype, out.dtype, mode))


def _out_dtype(src: torch.dtype, sampled: torch.dtype, mode: str) -> torch.dtype:
    floating = src.is_floating_point
    return src if (mode == "nearest" and not floating) else sampled


def _batch_index(index: Tensor | None, nb: int, n: int, device: torch.device) -> Tensor | None:
    """None when every box reads map 0 of a single map, else an [N] int64 tensor."""
    if index is None:
        if nb == 1:
            return None
        if nb == n:
            return torch.arange(n, device=device)
        raise ValueError(f"batch_index is required to crop {n} boxes from {nb} maps")
    index = torch.as_tensor(index, device=device).long().reshape(-1)
    if index.numel() != n:
        raise ValueError(f"batch_index has {index.numel()} entries for {n} boxes")
    if n and (int(index.min()) < 0 or int(index.max()) >= nb):
        raise ValueError(f"batch_index out of range [0, {nb})")
    return None if nb == 1 else index


def roi_crop_multilevel(
    features: Sequence[Tensor],
    boxes: Tensor,
    levels: Tensor,
    image_hw: tuple[int, int],
    out_size: int | tuple[int, int] = 64,
    mode: str = "bilinear",
    batch_index: Tensor | None = None,
    *,
    strides: Sequence[float] = (4, 8, 16, 32),
    offsets: Sequence[float | Sequence[float]] | None = None,
    padding_mode: str = "zeros",
) -> Tensor:
    """Crop each box from its pyramid level: one ``roi_crop`` per used level.

    features: L maps [B,C,h_l,w_l] with the same C (e.g. ``FeatureAdapter`` output).
    boxes: [N,4] image pixels; levels: [N] int in 0..L-1 (e.g. ``pick_level``).
    offsets: per-level (dy, dx) cell-centre shifts (``RGBBackbone.level_offsets``).
    Returns [N,C,oh,ow] in the order of ``boxes``.

    ``levels`` on the host (a CPU tensor or a list, as the engine passes them) costs the device no
    synchronisation: the range check and the grouping by level run on the host and each level's
    indices travel to the device without blocking. ``levels`` on the device works too (training),
    at a few host synchronisations per call.
    """
    if len({f.shape[1] for f in features}) != 1:
        raise ValueError("all levels must have the same channel count (use FeatureAdapter)")
    on_host = not isinstance(levels, Tensor) or levels.device.type == "cpu"
    levels = torch.as_tensor(levels, device="cpu" if on_host else boxes.device).long().reshape(-1)
    if levels.numel() != boxes.shape[0]:
        raise ValueError("levels must have one entry per box")
    if levels.numel() and (int(levels.min()) < 0 or int(levels.max()) >= len(features)):
        raise ValueError(f"levels out of range [0, {len(features)})")
    oh, ow = (out_size, out_size) if isinstance(out_size, int) else out_size
    ref = features[0]
    dtype = ref.dtype if ref.is_floating_point() else torch.float32
    out = torch.empty(boxes.shape[0], ref.shape[1], oh, ow, dtype=dtype, device=ref.device)
    nb = ref.shape[0]
    if batch_index is None and nb > 1:  # same default as roi_crop, kept across the level subsets
        if nb != boxes.shape[0]:
            raise ValueError(f"batch_index is required to crop {boxes.shape[0]} boxes from {nb} maps")
        batch_index = torch.arange(nb, device=boxes.device)
    if batch_index is not None:
        batch_index = torch.as_tensor(batch_index, device=boxes.device).long().reshape(-1)
    for lvl in torch.unique(levels).tolist():
        idx = to_device(torch.nonzero(levels == lvl).reshape(-1), boxes.device)
        bi = None if batch_index is None else batch_index[idx.to(batch_index.device)]
        out[idx.to(out.device)] = roi_crop(
            features[lvl],
            boxes[idx],
            image_hw,
            (oh, ow),
            mode,
            bi,
            stride=strides[lvl],
            offset=0.0 if offsets is None else offsets[lvl],
            padding_mode=padding_mode,
        ).to(dtype)
    return out


def to_device(t: Tensor, device: torch.device | str) -> Tensor:
    """``t`` (a CPU tensor) on ``device`` without a host synchronisation: a copy from pageable host
    memory to a GPU waits for the stream, one from pinned memory does not (torch's pinned-memory
    cache keeps the block until the copy has run). The tensor itself on the CPU."""
    device = torch.device(device)
    if device.type != "cuda" or t.device.type != "cpu":
        return t.to(device)
    return t.pin_memory().to(device, non_blocking=True)
