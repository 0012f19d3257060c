"""Training: a short run on a tiny dataset lowers the loss, resumes, and produces loadable weights."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rice_engine.data import write_frame

from scenes import box_scene


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    layouts = [
        [(40, 30, 120, 110), (40, 110, 120, 190), (130, 200, 200, 280), (140, 40, 210, 120)],
        [(30, 60, 110, 150), (110, 60, 190, 150), (60, 180, 150, 260)],
    ]
    for i, boxes in enumerate(layouts):
        frame, labels = box_scene(240, 320, boxes, seed=i)
        write_frame(root / f"f{i}", frame, labels)
    return root


def _rows(out, stage):
    return [json.loads(l) for l in (out / "log.jsonl").read_text().splitlines()
            if json.loads(l).get("stage") == stage and "loss" in json.loads(l)]


def test_twenty_steps_decrease_the_loss_and_resume(tiny_dataset, tmp_path):
    from rice_engine.refiner import Refiner
    from rice_engine.train.trainer import TrainConfig, Trainer

    out = tmp_path / "run"
    cfg = TrainConfig(data=[str(tiny_dataset)], out=str(out), steps1=10, steps2=0, lr=1e-3, seed=0,
                      log_every=1, ckpt_every=5, max_split_masks=8, max_delete_masks=8, depth_noise=False)
    Trainer(cfg).run(stages=(1,))
    assert len(_rows(out, 1)) == 10
    # resuming continues from step 10 instead of starting over
    cfg.steps1 = 20
    Trainer(cfg).run(stages=(1,))
    rows = _rows(out, 1)
    assert [r["step"] for r in rows] == list(range(1, 21))
    first = np.mean([r["loss"] for r in rows[:5]])
    last = np.mean([r["loss"] for r in rows[-5:]])
    assert last < first, (first, last)
    assert (out / "loss.png").stat().st_size > 0
    # stage 2 on top of it, then the final weights load into a Refiner
    cfg.steps2 = 6
    final = Trainer(cfg).run(stages=(2,))
    assert len(_rows(out, 2)) == 6
    r = Refiner.load(final)
    assert r.version.startswith("rice@")
    assert r.licence["commercial_use"] is None  # these frames record no sources: unknown, not "free"
    assert final.stat().st_size < 25 * 2**20


def test_split_losses():
    import torch

    from rice_engine.train.trainer import split_loss

    logits = torch.tensor([[[2.0, -1.0], [0.5, 3.0]]])
    target = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    valid = torch.tensor([[[1.0, 1.0], [1.0, 0.0]]])  # the last pixel is outside the mask
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits[0].flatten()[:3], target[0].flatten()[:3])
    assert torch.allclose(split_loss(logits, target, valid, "plain"), bce)
    # balanced: the one positive pixel weighs as much as the two negatives together
    raw = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="none")[0].flatten()
    balanced = 0.5 * raw[0] + 0.25 * (raw[1] + raw[2])
    assert torch.allclose(split_loss(logits, target, valid, "balanced"), balanced)
    with pytest.raises(ValueError, match="split_loss"):
        split_loss(logits, target, valid, "focal")


@pytest.mark.parametrize("only, parts", [("split_only", ("split.",)), ("delete_only", ("delete.", "delete_head."))])
def test_stage1_only_one_network_updates_only_it(tiny_dataset, tmp_path, only, parts):
    import torch

    from rice_engine.train.trainer import TrainConfig, Trainer

    cfg = TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "run"), steps1=3, steps2=0, lr=1e-2, seed=0,
                      max_split_masks=8, max_delete_masks=8, depth_noise=False, split_loss="plain", **{only: True})
    tr = Trainer(cfg)
    before = {k: v.detach().clone() for k, v in tr.nets.state_dict().items()}
    tr.run(stages=(1,))
    after = tr.nets.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed, "nothing was trained"
    assert all(k.startswith(parts) for k in changed), sorted(changed)[:5]
    assert all(any(k.startswith(p) for k in changed) for p in parts), sorted(changed)[:5]


def test_split_only_and_delete_only_exclude_each_other(tiny_dataset, tmp_path):
    from rice_engine.train.trainer import TrainConfig, Trainer

    with pytest.raises(ValueError, match="exclude"):
        Trainer(TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "r"), split_only=True, delete_only=True))


def test_a_stream_turned_off_sees_nothing_and_stays_off_through_the_checkpoint(tiny_dataset, tmp_path):
    import torch

    from rice_engine.nets.config import NetConfig
    from rice_engine.nets.model import RiceNets, load_checkpoint, save_checkpoint
    from rice_engine.train.trainer import TrainConfig, Trainer

    with pytest.raises(ValueError, match="streams_off"):
        NetConfig(streams_off=("depth",))
    torch.manual_seed(0)
    nets = RiceNets(NetConfig(streams_off=("xyz",)), pretrained=False).eval()
    s = nets.cfg.crop
    rgb, mask = torch.randn(2, nets.cfg.feat_channels, s, s), (torch.rand(2, 1, s, s) > 0.5).float()
    with torch.no_grad():
        a = nets.encode(rgb, torch.randn(2, 3, s, s), mask)
        b = nets.encode(rgb, torch.randn(2, 3, s, s), mask)
        c = nets.encode(rgb, torch.randn(2, 3, s, s), 1 - mask)
    assert torch.equal(a["split"], b["split"]) and torch.equal(a["delete"], b["delete"])  # xyz ignored
    assert not torch.equal(a["split"], c["split"])  # the mask stream still counts
    path = tmp_path / "w.pt"
    save_checkpoint(nets, path)
    assert load_checkpoint(path)[0].cfg.streams_off == ("xyz",)
    # training with --streams-off sets it on the loaded weights and writes it into the result
    cfg = TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "run"), steps1=2, steps2=0, lr=1e-3, seed=0,
                      max_split_masks=4, max_delete_masks=4, depth_noise=False, init=str(path), streams_off=("rgb",))
    final = Trainer(cfg).run(stages=(1,))
    assert load_checkpoint(final)[0].cfg.streams_off == ("rgb",)


def test_stage2_trees_rooted_in_the_classical_segmenter(tiny_dataset, tmp_path, monkeypatch):
    from rice_engine import initial
    from rice_engine.train.trainer import TrainConfig, Trainer

    with pytest.raises(ValueError, match="score_target"):
        Trainer(TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "bad"), score_target="f1"))
    with pytest.raises(ValueError, match="sum to at most 1"):
        Trainer(TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "bad"), gt_root_share=0.5,
                            classical_root_share=0.6))
    calls = []
    real = initial.segment
    monkeypatch.setattr(initial, "segment", lambda frame, **kw: calls.append(1) or real(frame, **kw))
    cfg = TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "run"), steps1=0, steps2=3, lr=1e-3, seed=0,
                      depth_noise=False, gt_root_share=0.0, classical_root_share=1.0, max_graphs=8, log_every=1)
    Trainer(cfg).run(stages=(2,))
    assert len(calls) == 3
    assert len(_rows(tmp_path / "run", 2)) == 3


def test_stage1_trains_splitnets_boundary_head_from_shipped_weights(tiny_dataset, tmp_path):
    import torch

    from rice_engine.nets.config import NetConfig
    from rice_engine.nets.model import RiceNets, load_checkpoint, save_checkpoint
    from rice_engine.train.trainer import TrainConfig, Trainer

    torch.manual_seed(0)
    init = tmp_path / "init.pt"
    save_checkpoint(RiceNets(NetConfig(), pretrained=False), init, half=False)
    cfg = TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "run"), steps1=4, steps2=0, lr=1e-3, seed=0,
                      max_split_masks=8, max_delete_masks=8, depth_noise=False, init=str(init), split_geo=True)
    tr = Trainer(cfg)
    assert tr.nets.cfg.split_geo and not tr.nets.split.geo[-1].weight.any()  # starts at zero …
    final = tr.run(stages=(1,))
    nets, _ = load_checkpoint(final)
    assert nets.cfg.split_geo and nets.split.geo[-1].weight.any()  # … and learns
