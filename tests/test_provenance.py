"""Training provenance: what the frames were made of decides what the weights may be used for."""

from __future__ import annotations

import json

import pytest

from rice_engine.data import write_frame
from rice_engine.data.assets.sources import ASSET_SETS, LIBERO_LICENCES
from rice_engine.licences import classify, combine
from rice_engine.train.provenance import data_licences, weights_licence

from scenes import box_scene

GEN = {"source": "procedural", "licence": "generated (rice_engine)", "items": ["box"]}
HOPE = {"source": "hope", "licence": LIBERO_LICENCES["stable_hope_objects"][1], "items": ["cereal"]}


def test_the_asset_sources_are_classified_as_issue_25_says() -> None:
    by_tag = {tag: classify(lic) for tag, lic in LIBERO_LICENCES.values()}
    assert by_tag == {"hope": False, "gso": True, "turbosquid": False, "libero": None}
    by_set = {a.name: classify(a.licence) for a in ASSET_SETS}
    assert by_set["libero-pro"] is False  # the package mixes HOPE and TurboSquid in
    assert all(by_set[n] is True for n in ("robosuite", "fonts", "openclipart", "gimp-patterns")), by_set
    assert classify("zlib (pybullet_data)") and classify("generated (rice_engine)")
    assert classify("something nobody wrote down") is None
    assert classify("permits commit limits") is None  # "mit" only as a word


def test_combine() -> None:
    assert combine([True, True]) is True
    assert combine([True, None]) is None and combine([]) is None
    assert combine([None, False, True]) is False


def frames(root, metas) -> None:
    for i, assets in enumerate(metas):
        frame, labels = box_scene(60, 80, [(10, 10, 40, 40)], seed=i)
        write_frame(root / f"f{i}", frame, labels, extra_meta={"assets": assets} if assets is not None else None)


def test_data_licences_count_frames_and_one_bad_source_decides(tmp_path) -> None:
    frames(tmp_path / "a", [[GEN], [GEN]])
    frames(tmp_path / "b", [[GEN, HOPE]])
    free = data_licences([tmp_path / "a"])
    assert free["frames"] == 2 and free["commercial_use"] is True
    assert free["sources"] == [{"source": "procedural", "licence": "generated (rice_engine)", "frames": 2,
                                "commercial_use": True}]
    mixed = data_licences([tmp_path / "a", tmp_path / "b"])
    assert mixed["commercial_use"] is False and {r["source"]: r["frames"] for r in mixed["sources"]} == {
        "procedural": 3, "hope": 1}
    frames(tmp_path / "c", [None])  # a frame that records nothing makes the answer unknown, not "free"
    assert data_licences([tmp_path / "a", tmp_path / "c"])["commercial_use"] is None


def test_weights_inherit_the_licence_of_their_starting_point(tmp_path) -> None:
    frames(tmp_path / "a", [[GEN]])
    data = data_licences([tmp_path / "a"])
    assert weights_licence(data)["commercial_use"] is True
    nc = {"name": "rice", "licence": {"commercial_use": False, "terms": "CC BY-NC-SA 4.0"}}
    lic = weights_licence(data, nc, "rice_v1.pt")
    assert lic["commercial_use"] is False and "rice_v1.pt: CC BY-NC-SA 4.0" in lic["terms"]
    assert weights_licence(data, {"name": "old"})["commercial_use"] is None  # a start that states nothing


def test_rice_train_writes_the_licence_into_the_checkpoint(tmp_path, random_nets) -> None:
    torch = pytest.importorskip("torch")
    from rice_engine.licences import licence_of
    from rice_engine.nets.model import save_checkpoint
    from rice_engine.train.trainer import TrainConfig, Trainer

    frames(tmp_path / "data", [[GEN], [GEN]])
    init = tmp_path / "nc.pt"
    save_checkpoint(random_nets, init, {"name": "nc", "licence": {"commercial_use": False, "terms": "NC"}})
    for start, want in ((None, True), (str(init), False)):
        cfg = TrainConfig(data=[str(tmp_path / "data")], out=str(tmp_path / f"run_{want}"), steps1=0, steps2=0,
                          init=start, depth_noise=False)
        meta = torch.load(Trainer(cfg).run(stages=()), map_location="cpu", weights_only=True)["meta"]
        assert licence_of(meta)["commercial_use"] is want, meta["licence"]
        assert meta["data_licences"]["frames"] == 2
        json.dumps(meta["data_licences"])  # plain data: it goes into /v1/models and the model card


def test_default_style_frames_record_their_sources(tmp_path) -> None:
    pytest.importorskip("pybullet")
    from rice_engine.data.synth import SynthConfig, default_style_assets, generate_default_scene

    cfg = SynthConfig(split="train", seed=3, width=96, height=72, views=1, min_objects=3, max_objects=4)
    generate_default_scene(cfg, 0, tmp_path)
    meta = json.loads(next(tmp_path.glob("scene_*/view_0/meta.json")).read_text())
    assert meta["assets"] == default_style_assets("train")
    assert data_licences([tmp_path])["commercial_use"] is True
