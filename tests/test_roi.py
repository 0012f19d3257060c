"""roi_crop / roi_crop_multilevel: coordinate mapping, modes, batch selection, batching."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rice_engine.nets import roi
from rice_engine.nets.roi import infer_stride, roi_crop, roi_crop_multilevel


def _centres(boxes: torch.Tensor, out: int) -> tuple[torch.Tensor, torch.Tensor]:
    """[N,out] image coordinates of the crop's sample centres along x and y."""
    t = (torch.arange(out, dtype=torch.float64) + 0.5) / out
    b = boxes.double()
    ux = b[:, 0:1] + t * (b[:, 2:3] - b[:, 0:1])
    uy = b[:, 1:2] + t * (b[:, 3:4] - b[:, 1:2])
    return ux, uy


def _cell_centre_map(hw: tuple[int, int], stride: int) -> torch.Tensor:
    """[1,2,ceil(H/s),ceil(W/s)]: channel 0 = x, channel 1 = y image coordinate of each cell centre."""
    h, w = math.ceil(hw[0] / stride), math.ceil(hw[1] / stride)
    x = (torch.arange(w, dtype=torch.float32) + 0.5) * stride
    y = (torch.arange(h, dtype=torch.float32) + 0.5) * stride
    return torch.stack([x.expand(h, w), y[:, None].expand(h, w)])[None].contiguous()


def _interior_boxes(rng: np.random.Generator, n: int, hw: tuple[int, int], margin: float) -> torch.Tensor:
    h, w = hw
    x0 = rng.uniform(margin, w / 2, n)
    y0 = rng.uniform(margin, h / 2, n)
    x1 = x0 + rng.uniform(5, w - margin - x0)
    y1 = y0 + rng.uniform(5, h - margin - y0)
    return torch.tensor(np.stack([x0, y0, x1, y1], 1), dtype=torch.float32)


def test_ramp_stride_1():
    hw = (48, 80)
    ramp = torch.stack(
        [torch.arange(hw[1]).float().expand(*hw), torch.arange(hw[0]).float()[:, None].expand(*hw)]
    )[None]  # value = pixel index x (channel 0) and y (channel 1)
    boxes = _interior_boxes(np.random.default_rng(0), 12, hw, margin=0.5)
    crops = roi_crop(ramp, boxes, hw, out_size=16)
    assert crops.shape == (12, 2, 16, 16)
    ux, uy = _centres(boxes, 16)
    # pixel j has its centre at coordinate j + 0.5, so the ramp reads u - 0.5 at coordinate u
    assert torch.allclose(crops[:, 0].double(), (ux - 0.5)[:, None, :].expand(-1, 16, -1), rtol=1e-3, atol=1e-3)
    assert torch.allclose(crops[:, 1].double(), (uy - 0.5)[:, :, None].expand(-1, -1, 16), rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("hw", [(480, 640), (479, 641)])
def test_ramp_stride_8(hw):
    fmap = _cell_centre_map(hw, 8)
    assert infer_stride(hw[0], fmap.shape[2]) == 8 and infer_stride(hw[1], fmap.shape[3]) == 8
    boxes = _interior_boxes(np.random.default_rng(1), 20, hw, margin=4.0)
    crops = roi_crop(fmap, boxes, hw, out_size=32)
    ux, uy = _centres(boxes, 32)
    assert torch.allclose(crops[:, 0].double(), ux[:, None, :].expand(-1, 32, -1), rtol=1e-3)
    assert torch.allclose(crops[:, 1].double(), uy[:, :, None].expand(-1, -1, 32), rtol=1e-3)
    # a shifted grid (cell centres at (j + 0.5) * 8 + offset) is undone by offset=
    shifted = fmap + torch.tensor([3.5, -2.0])[None, :, None, None]
    crops = roi_crop(shifted, boxes, hw, out_size=32, offset=(-2.0, 3.5))
    assert torch.allclose(crops[:, 0].double(), ux[:, None, :].expand(-1, 32, -1), rtol=1e-3)
    assert torch.allclose(crops[:, 1].double(), uy[:, :, None].expand(-1, -1, 32), rtol=1e-3)


def test_whole_image_box_is_a_downsampled_image():
    torch.manual_seed(0)
    img = torch.rand(1, 3, 128, 192)
    box = torch.tensor([[0.0, 0.0, 192.0, 128.0]])
    crop = roi_crop(img, box, (128, 192), out_size=(64, 96))
    assert torch.allclose(crop, F.avg_pool2d(img, 2), atol=1e-5)
    crop = roi_crop(img[:, :, :96], torch.tensor([[0.0, 0.0, 192.0, 96.0]]), (96, 192), (32, 64), "nearest")
    assert torch.equal(crop, img[:, :, 1:96:3, 1::3])  # the pixel containing each sample centre


def test_nearest_keeps_masks_binary():
    rng = np.random.default_rng(2)
    hw = (60, 90)
    masks = torch.from_numpy(rng.random((5, 1, *hw)) > 0.5)
    boxes = _interior_boxes(rng, 5, hw, margin=0.0)
    out = roi_crop(masks, boxes, hw, out_size=24, mode="nearest")
    assert out.dtype == torch.bool and out.shape == (5, 1, 24, 24)
    # each sample is the source pixel containing the sample centre
    ux, uy = _centres(boxes, 24)
    for i in range(5):
        xi = ux[i].floor().long().clamp(0, hw[1] - 1)
        yi = uy[i].floor().long().clamp(0, hw[0] - 1)
        assert torch.equal(out[i, 0], masks[i, 0][yi][:, xi])
    soft = roi_crop(masks.float(), boxes, hw, out_size=24, mode="nearest")
    assert set(torch.unique(soft).tolist()) <= {0.0, 1.0}
    assert not set(torch.unique(roi_crop(masks.float(), boxes, hw, 24)).tolist()) <= {0.0, 1.0}


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_batch_index_picks_the_source(mode):
    torch.manual_seed(3)
    hw = (40, 56)
    maps = torch.rand(3, 2, *hw) + torch.arange(3.0)[:, None, None, None] * 10  # map b in [10b, 10b+1)
    boxes = _interior_boxes(np.random.default_rng(3), 6, hw, margin=0.0)
    index = torch.tensor([2, 0, 1, 2, 2, 0])
    out = roi_crop(maps, boxes, hw, out_size=16, mode=mode, batch_index=index)
    for i, b in enumerate(index.tolist()):
        single = roi_crop(maps[b : b + 1], boxes[i : i + 1], hw, out_size=16, mode=mode)
        assert torch.allclose(out[i], single[0], atol=1e-5)
    # default with B == N: box i reads map i
    out = roi_crop(maps, boxes[:3], hw, out_size=8, mode=mode)
    for i in range(3):
        assert torch.allclose(out[i], roi_crop(maps[i : i + 1], boxes[i : i + 1], hw, 8, mode)[0], atol=1e-5)
    with pytest.raises(ValueError):
        roi_crop(maps, boxes, hw)  # 6 boxes from 3 maps without batch_index
    with pytest.raises(ValueError):
        roi_crop(maps, boxes, hw, batch_index=torch.tensor([0, 1, 2, 3, 0, 0]))


def test_one_grid_sample_call_per_map(monkeypatch):
    calls = []
    real = F.grid_sample

    def counting(*args, **kwargs):
        calls.append(args[0].shape)
        return real(*args, **kwargs)

    monkeypatch.setattr(roi.F, "grid_sample", counting)
    hw = (96, 128)
    boxes = _interior_boxes(np.random.default_rng(4), 9, hw, margin=0.0)
    roi_crop(torch.rand(1, 4, *hw), boxes, hw)
    roi_crop(torch.rand(9, 1, *hw) > 0.5, boxes, hw, mode="nearest")
    assert len(calls) == 2
    # features are never upsampled to image size: the sampled map is the native one
    feats = [torch.rand(1, 4, math.ceil(hw[0] / s), math.ceil(hw[1] / s)) for s in (4, 8, 16, 32)]
    calls.clear()
    levels = torch.tensor([0, 3, 3, 1, 0, 1, 3, 0, 1])
    roi_crop_multilevel(feats, boxes, levels, hw, out_size=16)
    assert len(calls) == 3 and all(shape[-1] <= hw[1] // 4 for shape in calls)


def test_multilevel_matches_per_level_crops():
    torch.manual_seed(5)
    hw = (479, 641)
    strides = (4, 8, 16, 32)
    feats = [torch.rand(1, 6, math.ceil(hw[0] / s), math.ceil(hw[1] / s)) for s in strides]
    offsets = [(1.0, -1.0), (2.0, 0.5), (0.0, 0.0), (-4.0, 8.0)]
    boxes = _interior_boxes(np.random.default_rng(5), 11, hw, margin=0.0)
    levels = torch.tensor([3, 0, 1, 2, 0, 3, 1, 1, 2, 0, 3])
    out = roi_crop_multilevel(feats, boxes, levels, hw, out_size=20, offsets=offsets)
    assert out.shape == (11, 6, 20, 20)
    for i, lvl in enumerate(levels.tolist()):
        ref = roi_crop(feats[lvl], boxes[i : i + 1], hw, 20, offset=offsets[lvl])
        assert torch.allclose(out[i], ref[0], atol=1e-6)
    # batched frames: batch_index carries through the level grouping
    batched = [torch.cat([f, f + 100.0]) for f in feats]
    index = torch.tensor([1, 0, 1, 1, 0, 0, 1, 0, 1, 1, 0])
    out2 = roi_crop_multilevel(batched, boxes, levels, hw, 20, batch_index=index, offsets=offsets)
    assert torch.allclose(out2, out + 100.0 * index[:, None, None, None].float(), atol=1e-4)


def test_empty_and_bad_input():
    hw = (32, 32)
    out = roi_crop(torch.rand(1, 3, 8, 8), torch.zeros(0, 4), hw, out_size=8)
    assert out.shape == (0, 3, 8, 8)
    empty = roi_crop_multilevel([torch.rand(1, 3, 8, 8)] * 4, torch.zeros(0, 4), torch.zeros(0), hw, 8)
    assert empty.shape == (0, 3, 8, 8)
    with pytest.raises(ValueError):
        roi_crop(torch.rand(3, 8, 8), torch.zeros(1, 4), hw)
    with pytest.raises(ValueError):
        roi_crop(torch.rand(1, 3, 8, 8), torch.zeros(1, 3), hw)
    with pytest.raises(ValueError):
        roi_crop_multilevel([torch.rand(1, 3, 8, 8), torch.rand(1, 4, 4, 4)], torch.zeros(1, 4), torch.zeros(1), hw)
