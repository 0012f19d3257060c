"""EfficientNet-Lite0 port, RGBBackbone (frozen trunk + modality tuning), adapter, level rule."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import skimage.data
import torch
from torch import nn

from rice_engine.nets.backbone import (
    LEVEL_CHANNELS,
    LEVEL_LAST_BLOCK,
    LEVEL_STRIDES,
    Conv2dSame,
    EfficientNetLite0,
    FeatureAdapter,
    RGBBackbone,
    pick_level,
    pretrained_weights_path,
)
from rice_engine.nets.roi import roi_crop


@pytest.fixture(scope="module")
def imagenet_model() -> EfficientNetLite0:
    return EfficientNetLite0.pretrained()


@pytest.fixture(scope="module")
def backbone() -> RGBBackbone:
    return RGBBackbone()


def _photo(img: np.ndarray, size: int = 224) -> torch.Tensor:
    small = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(np.ascontiguousarray(small)).permute(2, 0, 1)[None]


def _reference_trunk(net: EfficientNetLite0, rgb: torch.Tensor) -> list[torch.Tensor]:
    x = net.stem((rgb.float() - 127.0) / 128.0)
    out = []
    for i, block in enumerate(net._blocks[: LEVEL_LAST_BLOCK[-1] + 1]):
        x = block(x)
        if i in LEVEL_LAST_BLOCK:
            out.append(x)
    return out


def test_state_dict_loads_strictly():
    state = torch.load(pretrained_weights_path(), map_location="cpu", weights_only=True)
    assert len(state) == 296
    model = EfficientNetLite0()
    result = model.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert set(model.state_dict()) == set(state)
    for key, value in model.state_dict().items():
        assert value.shape == state[key].shape, key


@pytest.mark.parametrize(
    ("name", "cls", "prob"),
    [("chelsea", 285, 0.78), ("coffee", 967, 0.90)],
)
def test_imagenet_classification(imagenet_model, name, cls, prob):
    with torch.inference_mode():
        p = imagenet_model(_photo(getattr(skimage.data, name)())).softmax(1)[0]
    assert int(p.argmax()) == cls
    assert abs(float(p[cls]) - prob) < 0.05


@pytest.mark.parametrize("hw", [(480, 640), (479, 641), (37, 70)])
def test_backbone_shapes(backbone, hw):
    rgb = torch.randint(0, 256, (2, 3, *hw), dtype=torch.uint8)
    with torch.inference_mode():
        feats = backbone(rgb)
    assert len(feats) == 4
    for f, s, c in zip(feats, LEVEL_STRIDES, LEVEL_CHANNELS):
        assert tuple(f.shape) == (2, c, math.ceil(hw[0] / s), math.ceil(hw[1] / s))
        assert f.dtype == torch.float32 and f.is_contiguous()


def test_inference_equals_pretrained_trunk(backbone, imagenet_model):
    rgb = _photo(skimage.data.coffee(), 160)
    with torch.inference_mode():
        ref = _reference_trunk(imagenet_model, rgb)
        got = backbone(rgb.float())  # float input in 0..255 as well as uint8
        backbone.modality_tuning = True  # untrained tuned copy starts at the pretrained weights
        try:
            tuned = backbone(rgb)
        finally:
            backbone.modality_tuning = False
    for r, g, t in zip(ref, got, tuned):
        scale = float(r.abs().max())
        assert float((r - g).abs().max()) < 1e-4 * scale
        assert float((r - t).abs().max()) < 1e-4 * scale


def test_modality_tuning_trains_only_the_copy(imagenet_model):
    torch.manual_seed(0)
    bb = RGBBackbone(tune_blocks=2)
    trainable = [n for n, p in bb.named_parameters() if p.requires_grad]
    assert trainable and all(n.startswith("tuned.") for n in trainable)
    assert any(n.startswith("tuned.blocks.1.") for n in trainable)
    frozen_before = {k: v.clone() for k, v in bb._frozen_state().items()}
    tuned_before = {k: v.clone() for k, v in bb.tuned.state_dict().items()}

    parent = nn.Sequential(bb)
    parent.train()
    assert all(not m.training for m in bb.modules() if isinstance(m, nn.BatchNorm2d))
    bb.modality_tuning = True
    opt = torch.optim.SGD([p for p in parent.parameters() if p.requires_grad], lr=0.1)
    rgb = torch.randint(0, 256, (2, 3, 64, 96), dtype=torch.uint8)
    loss = sum(f.square().mean() for f in bb(rgb))
    loss.backward()
    opt.step()

    for k, v in bb._frozen_state().items():
        assert torch.equal(v, frozen_before[k]), k
    changed = [k for k, v in bb.tuned.state_dict().items() if not torch.equal(v, tuned_before[k])]
    assert any("_conv_stem" in k for k in changed) and any("blocks.1." in k for k in changed)
    # running statistics stay pretrained (BatchNorm in eval mode under .train())
    assert all("running" not in k for k in changed)

    # reverting: inference uses the pretrained trunk, untouched by the step
    bb.modality_tuning = False
    parent.eval()
    with torch.inference_mode():
        got = bb(rgb)
        ref = _reference_trunk(imagenet_model, rgb)
    for r, g in zip(ref, got):
        assert float((r - g).abs().max()) < 1e-4 * float(r.abs().max())


def test_checkpoint_holds_only_the_tuned_copy():
    bb = RGBBackbone()
    with torch.no_grad():
        bb.tuned["stem"]._conv_stem.weight.add_(1.0)
    parent = nn.ModuleDict({"backbone": bb, "head": nn.Linear(3, 2)})
    state = parent.state_dict()
    assert all(k.startswith(("backbone.tuned.", "head.")) for k in state)
    assert sum(v.numel() for v in state.values()) < 5000

    fresh = nn.ModuleDict({"backbone": RGBBackbone(), "head": nn.Linear(3, 2)})
    result = fresh.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert torch.equal(fresh["backbone"].tuned["stem"]._conv_stem.weight, bb.tuned["stem"]._conv_stem.weight)
    assert torch.equal(fresh["backbone"].stem.conv.weight, bb.stem.conv.weight)

    other = RGBBackbone()
    other.load_trainable_state_dict(bb.trainable_state_dict())
    assert torch.equal(other.tuned["stem"]._conv_stem.weight, bb.tuned["stem"]._conv_stem.weight)


@pytest.mark.parametrize("hw", [(480, 640), (479, 641), (90, 75)])
def test_level_offsets_match_same_padding(hw):
    """A chain of box-filter convs with the trunk's stride-2 kernels maps a ramp to cell centres."""
    kernels = {4: (3, 3), 8: (5,), 16: (3,), 32: (5,)}  # stride-2 layers ending at each level
    ramp = torch.arange(hw[1], dtype=torch.float64).expand(1, 1, *hw).contiguous()
    offsets = RGBBackbone.level_offsets(hw)
    x = ramp
    for level, (stride, ks) in enumerate(kernels.items()):
        for k in ks:
            conv = Conv2dSame(1, 1, k, stride=2).double()
            conv.weight.data.fill_(1.0 / k**2)
            x = conv(x)
        h, w = x.shape[-2:]
        margin = 3  # interior cells: no zero padding in their receptive field (<= 51 px at stride 32)
        if min(h, w) <= 2 * margin:
            continue
        j = torch.arange(margin, w - margin, dtype=torch.float64)
        centre = (j + 0.5) * stride + offsets[level][1] - 0.5  # pixel index = coordinate - 0.5
        assert torch.allclose(x[0, 0, h // 2, margin : w - margin], centre, atol=1e-9)
        # roi_crop with these offsets samples the ramp at the image coordinates asked for
        n = w - 2 * margin
        y = (h // 2 + 0.5) * stride
        box = torch.tensor([[margin * stride, y - 1.0, (w - margin) * stride, y + 1.0]], dtype=torch.float32)
        crop = roi_crop(x.float(), box, hw, out_size=(1, n), offset=offsets[level])
        u = box[0, 0] + (torch.arange(n) + 0.5) * stride
        assert torch.allclose(crop[0, 0, 0], u - 0.5, atol=1e-3)


def test_feature_adapter(backbone):
    adapter = FeatureAdapter(width=16)
    rgb = torch.randint(0, 256, (1, 3, 96, 128), dtype=torch.uint8)
    with torch.no_grad():
        out = adapter(backbone(rgb))
    assert [tuple(o.shape) for o in out] == [(1, 16, 24, 32), (1, 16, 12, 16), (1, 16, 6, 8), (1, 16, 3, 4)]
    assert all(bool((o >= 0).all()) for o in out)
    assert all(p.requires_grad for p in adapter.parameters())
    with pytest.raises(ValueError):
        adapter(out[:3])


def test_pick_level_rule():
    sizes = torch.tensor([0.0, 50, 111.9, 112, 223.9, 224, 447.9, 448, 5000])
    levels = pick_level(torch.stack([sizes, sizes], 1))
    assert levels.tolist() == [0, 0, 0, 1, 1, 2, 2, 3, 3]
    assert levels.dtype == torch.int64
    # non-square boxes use sqrt(w*h): 448 x 112 -> sqrt = 224 -> level 2; 600 x 20 -> ~110 -> 0
    assert pick_level(torch.tensor([[448.0, 112.0], [600.0, 20.0]])).tolist() == [2, 0]
