"""The interactive scene (rice_engine.data.interactive) and the look-here loop (examples/look_here_loop.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")

from rice_engine import InputError  # noqa: E402
from rice_engine.data.interactive import InteractiveScene  # noqa: E402
from rice_engine.types import ObjectInfo, RefineResult  # noqa: E402

from example_scripts import load_example  # noqa: E402

SMALL = dict(width=240, height=180, min_objects=4, max_objects=5, min_area=100, settle_steps=120)
SEED = 2


def _example():
    return load_example("look_here_loop")


@pytest.fixture(scope="module")
def example():
    return _example()


@pytest.fixture
def scene():
    with InteractiveScene(SEED, **SMALL) as s:
        yield s


# --------------------------------------------------------------------------- the scene
def test_scene_builds_and_renders(scene):
    f = scene.frame
    assert f.rgb.shape == (180, 240, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (180, 240) and f.depth.dtype == np.float32 and f.intrinsics == scene.intrinsics
    ids = set(np.unique(scene.labels).tolist()) - {0}
    assert len(ids) >= 3 and ids == set(range(1, len(ids) + 1))
    assert [o["label"] for o in scene.objects] == sorted(ids) and scene.num_visible == len(ids)
    for o in scene.objects:
        assert o["area"] == int((scene.labels == o["label"]).sum()) >= SMALL["min_area"]
        assert scene.object_of_label(o["label"]) == o["object"]
    assert (f.depth[scene.labels > 0] > 0).all()
    assert scene.num_objects >= scene.num_visible
    # the camera is fixed and a render reuses the first one's random draws: the same state, the same image
    rgb, depth, labels = f.rgb.copy(), f.depth.copy(), scene.labels.copy()
    scene.render()
    assert np.array_equal(scene.frame.rgb, rgb) and np.array_equal(scene.frame.depth, depth)
    assert np.array_equal(scene.labels, labels)
    with pytest.raises(InputError):
        scene.object_of_label(len(ids) + 1)


def test_first_render_is_the_datasets_view_0(scene, tmp_path):
    """The scene and camera are those of ``rice data synth`` (same seed, split, index)."""
    from rice_engine.data import read_frame
    from rice_engine.data.scenes import generate_scene
    from rice_engine.data.synth import SynthConfig

    generate_scene(SynthConfig(seed=SEED, split="test", views=1, **SMALL), 0, tmp_path)
    frame, labels, _ = read_frame(tmp_path / "scene_000000" / "view_0")
    assert np.array_equal(frame.rgb, scene.frame.rgb)
    assert np.array_equal(labels, scene.labels)
    assert np.abs(frame.depth - scene.frame.depth).max() <= 0.0005 + 1e-6  # the PNG's millimetres
    meta = json.loads((tmp_path / "scene_000000" / "view_0" / "meta.json").read_text())
    assert np.allclose(meta["camera"]["world_from_camera"], scene.world_from_camera)


def test_remove_takes_that_object_out_and_leaves_the_others(scene):
    before = {o["object"]: o for o in scene.objects}
    victim = max(scene.objects, key=lambda o: o["area"])
    where = scene.labels == victim["label"]
    depth0 = scene.frame.depth.copy()
    n = scene.num_objects
    r = scene.remove(victim["label"])
    assert r.object == victim["object"] and r.label == victim["label"] and r.name == victim["name"]
    after = {o["object"]: o for o in scene.objects}
    assert victim["object"] not in after and victim["object"] not in scene.present()
    assert scene.num_objects == n - 1 - len(r.fell)
    # every other visible object is still labelled (under a possibly new label), unless it fell off
    assert set(before) - {victim["object"]} - set(r.fell) <= set(after)
    # where the victim was, the camera now sees what lay behind it: farther away
    gain = scene.frame.depth[where] - depth0[where]
    assert np.median(gain) > 0.005 and (gain > -0.002).mean() > 0.9
    # labels stay 1..N in drop order
    assert [o["label"] for o in scene.objects] == list(range(1, len(after) + 1))
    # removing everything empties the table
    while scene.objects:
        scene.remove(scene.objects[0]["label"])
    assert scene.num_visible == 0 and not scene.labels.any()


def test_remove_under_picks_the_largest_overlap(scene):
    a, b = sorted(scene.objects, key=lambda o: -o["area"])[:2]
    mask = scene.labels == a["label"]
    ys, xs = np.nonzero(scene.labels == b["label"])
    mask[ys[:10], xs[:10]] = True  # a little of b as well: a has the larger overlap
    r = scene.remove_under(mask)
    assert r is not None and r.object == a["object"] and r.overlap == a["area"]
    objs = [o["object"] for o in scene.objects]
    assert a["object"] not in objs and b["object"] in objs
    # a mask over the background removes nothing and changes nothing
    n, labels = scene.num_objects, scene.labels.copy()
    assert scene.remove_under(scene.labels == 0) is None
    assert scene.num_objects == n and np.array_equal(scene.labels, labels)
    with pytest.raises(InputError):
        scene.remove_under(np.ones((4, 4), bool))


def test_realistic_style_without_assets():
    with InteractiveScene(1, "realistic", assets="none", **SMALL) as s:
        assert s.frame.rgb.shape == (180, 240, 3) and s.num_visible >= 1
        assert s.camera["height_above_table"] > 0
        first = s.objects[0]["object"]
        s.remove(s.objects[0]["label"])
        assert first not in [o["object"] for o in s.objects]


# --------------------------------------------------------------------------- the loop, with a scripted refiner
class ScriptedRefiner:
    """Refines to the initial segmentation; confidences from ``script(round, labels) -> {id: conf}``."""

    uncertain_below = 0.5
    version, device = "scripted", "cpu"

    def __init__(self, script, extra_mask=None):
        self.script, self.extra, self.calls = script, extra_mask, 0

    def refine(self, frame, initial, params=None):
        labels = initial.astype(np.uint16).copy()
        if self.extra is not None:
            labels[self.extra & (labels == 0)] = labels.max() + 1
        conf = self.script(self.calls, labels)
        self.calls += 1
        objs = []
        for i in np.unique(labels)[1:].tolist():
            ys, xs = np.nonzero(labels == i)
            c = conf.get(i, 1.0)
            objs.append(ObjectInfo(i, len(ys), (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1), c, "initial",
                                   uncertain=c < self.uncertain_below))
        z = np.zeros(labels.shape, np.float32)
        return RefineResult(labels=labels, uncertainty=z, contour_mean=z, objects=objs)


def test_loop_grasps_the_most_uncertain_until_none_is_left(scene, example):
    gt0 = scene.labels.copy()
    n0 = scene.num_objects

    def script(rnd, labels):  # the two largest masks uncertain (the largest least sure) for two rounds
        if rnd >= 2:
            return {}
        ids, areas = np.unique(labels[labels > 0], return_counts=True)
        big = ids[np.argsort(-areas)][:2].tolist()
        return {big[0]: 0.1, big[1]: 0.3}

    lines = []
    s = example.run(scene, ScriptedRefiner(script), initial="simulated", profile="clean", max_interactions=10,
                    log=lines.append)
    assert s["stop"] == "no uncertain object left"
    assert s["rounds"] == 3 and s["interactions"] == s["grasps"] == 2 and s["empty_grasps"] == 0
    r0 = s["per_round"][0]
    ids, areas = np.unique(gt0[gt0 > 0], return_counts=True)
    assert r0["acted"]["removed"]["label"] == int(ids[np.argmax(areas)])  # the least sure: the largest
    assert [d["confidence"] for d in r0["look_here"]] == [0.1, 0.3]
    assert r0["Fn@.75_refined"] == 1.0  # the clean profile is the ground truth
    assert s["objects_left"] == n0 - 2 - sum(len(r["acted"]["removed"]["fell"]) for r in s["per_round"][:2])
    assert s["per_round"][1]["objects"] < n0
    assert "look here: none" in lines[-3] and "singulating every object would have cost" in lines[-1]


def test_loop_does_not_probe_an_empty_spot_twice(scene, example):
    fp = np.zeros(scene.labels.shape, bool)
    ys, xs = np.nonzero(scene.labels == 0)
    fp[ys[0]:ys[0] + 12, xs[0]:xs[0] + 12] = True  # a false positive on the background
    fp &= scene.labels == 0
    n0, labels0 = scene.num_objects, scene.labels.copy()
    fp_id = lambda labels: int(labels[fp].max())  # noqa: E731
    s = example.run(scene, ScriptedRefiner(lambda rnd, labels: {fp_id(labels): 0.05}, extra_mask=fp),
                    initial="simulated", profile="clean", max_interactions=5, log=lambda _: None)
    assert s["interactions"] == s["empty_grasps"] == 1 and s["grasps"] == 0
    assert s["stop"] == "no uncertain object left" and s["rounds"] == 2
    assert s["objects_left"] == n0 and np.array_equal(scene.labels, labels0)


def test_look_here_order_and_threshold(example):
    lab = np.zeros((10, 10), np.uint16)
    lab[:5] = 1
    lab[5:, :5] = 2
    lab[5:, 5:] = 3
    objs = [ObjectInfo(1, 50, (0, 0, 10, 5), 0.4, "initial", True), ObjectInfo(2, 25, (0, 5, 5, 10), 0.2, "split", True),
            ObjectInfo(3, 25, (5, 5, 10, 10), 0.9, "initial", False)]
    assert [o.id for o in example.look_here(objs, lab, None, [])] == [2, 1]
    assert [o.id for o in example.look_here(objs, lab, 0.95, [])] == [2, 1, 3]
    assert [o.id for o in example.look_here(objs, lab, None, [lab == 2])] == [1]


# --------------------------------------------------------------------------- the example, real weights
@pytest.fixture(scope="module")
def refiner():
    from rice_engine.refiner import DEFAULT_WEIGHTS, Refiner

    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip("no shipped weights")
    return Refiner.load()


def test_example_runs_two_rounds_with_the_shipped_weights(example, refiner, monkeypatch, tmp_path, capsys):
    from rice_engine.refiner import Refiner

    monkeypatch.setattr(Refiner, "load", classmethod(lambda cls, *a, **k: refiner))  # loaded once per module
    out = tmp_path / "rounds"
    rc = example.main(["--seed", str(SEED), "--width", "240", "--height", "180", "--min-objects", "4",
                       "--max-objects", "5", "--min-area", "100", "--settle-steps", "120", "--initial", "simulated",
                       "--profile", "uoisnet3d", "--uncertain-below", "1.01", "--max-interactions", "2",
                       "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    # every refined object is below 1.01: the loop acts twice, then looks a third time and stops
    assert s["stop"] == "max interactions reached" and s["rounds"] == 3 and s["interactions"] == 2
    assert sorted(p.name for p in out.glob("round_*.png")) == ["round_00.png", "round_01.png", "round_02.png"]
    for k, r in enumerate(s["per_round"]):
        assert f"round {k}: {r['objects']} objects" in text
        assert 0.0 <= r["Fn@.75_refined"] <= 1.0 and r["refined_masks"] >= 1
        conf = [d["confidence"] for d in r["look_here"]]
        assert len(conf) == r["refined_masks"] and conf == sorted(conf)
    for a, b in zip(s["per_round"], s["per_round"][1:]):
        removed = a["acted"]["removed"]
        gone = (1 + len(removed["fell"])) if removed else 0
        assert b["objects"] == a["objects"] - gone
        if removed:
            assert removed["overlap"] > 0
    assert s["objects_left"] == s["per_round"][-1]["objects"] < s["objects_start"]
    assert f"singulating every object would have cost {s['objects_start']}" in text
