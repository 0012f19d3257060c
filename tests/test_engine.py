"""Engine behaviour: graph, encoder cache, operations, sample tree, Refiner contract."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from rice_engine import Frame, InputError, RefineParams
from rice_engine.encoding import FrameEncoder, xyz_crops
from rice_engine.graph import Mask, SegGraph, crop_image, crop_mask
from rice_engine.nets.config import NetConfig
from rice_engine.nets.model import RiceNets
from rice_engine.ops.graph_ops import OpContext
from rice_engine.ops.merge import shared_boundary
from rice_engine.refiner import Refiner
from rice_engine.tree import build_tree

from scenes import box_scene

SMALL = dict(min_size=30)


@pytest.fixture(scope="module")
def refiner() -> Refiner:
    torch.manual_seed(0)
    return Refiner(RiceNets(NetConfig()), torch.device("cpu"), "test-random")


@pytest.fixture(scope="module")
def scene():
    return box_scene()


def test_graph_from_labels_and_adjacency(scene):
    frame, gt = scene
    g = SegGraph.from_labels(gt)
    assert len(g) == 3 and g.num_nodes == 4
    assert [m.area for m in g.masks] == [1600, 1600, 1200]
    assert (g.labels > 0).sum() == 4400 and g.labels.dtype == np.uint16
    assert g.touching == [(0, 1)]  # the two boxes share an edge
    assert (0, 1) in g.edges and g.num_edges == 2 * len(g.edges)
    # keys are content hashes: the same mask built twice has the same key
    m2 = Mask.from_full(gt == 1)
    assert m2.key == g.masks[0].key and m2.iou(g.masks[0]) == 1.0
    u = g.masks[0].union(g.masks[1])
    assert u.area == 3200 and u.box == (30, 20, 70, 100)


def test_child_adjacency_from_the_parent_equals_the_full_search():
    """Children derive edges / touching pairs from their parent; they must equal a fresh search."""
    from rice_engine.train.examples import RandomOps

    rng = np.random.default_rng(0)
    for trial in range(6):
        gt = np.zeros((120, 160), np.int32)
        for k in range(1, 9):  # random rectangles, later ones painted over earlier ones
            y, x = rng.integers(0, 100), rng.integers(0, 140)
            gt[y:y + rng.integers(8, 40), x:x + rng.integers(8, 40)] = k
        root = SegGraph.from_labels(gt, 20)
        ops = RandomOps(gt, rng, min_size=20)
        g = root
        for _ in range(4):
            _ = g.edges, g.touching  # the parent has computed its pairs
            child = ops.random_child(g)
            if child is None:
                break
            fresh = SegGraph(child.masks, child.hw, child.edge_distance)
            assert child._pairs_from_parent("edges", child.edge_distance) is not None
            assert child.edges == fresh.edges, trial
            assert child.touching == fresh.touching, trial
            g = child


def test_min_size_drops_small_masks(scene):
    _, gt = scene
    g = SegGraph.from_labels(gt, min_size=1500)
    assert len(g) == 2


def test_crop_mask_square_and_padded(scene):
    _, gt = scene
    m = SegGraph.from_labels(gt).masks[2]  # 30×40 box
    box = m.crop_box(0.25)
    assert box[2] - box[0] == pytest.approx(60.0) and box[3] - box[1] == pytest.approx(60.0)
    c = crop_mask(m, box, 64)
    assert c.shape == (64, 64) and c.dtype == np.float32 and set(np.unique(c)) <= {0.0, 1.0}
    # the box covers 40/60 of the width and 30/60 of the height, centred
    assert abs(c.mean() - (40 * 30) / (60 * 60)) < 0.03


def _xyz_crop_one_at_a_time(xyz, box, mask, size):
    """The definition: the nearest crop, less the median valid point under the mask (else of all valid
    points, else nothing), invalid points 0."""
    crop = crop_image(xyz, box, size)
    ok = crop[..., 2] > 0
    sel = ok & (mask > 0.5)
    pts = crop[sel] if sel.any() else crop[ok]
    centre = np.median(pts, axis=0) if len(pts) else np.zeros(3, np.float32)
    return np.where(ok[..., None], crop - centre, 0.0).astype(np.float32).transpose(2, 0, 1)


def test_batched_xyz_crops_equal_the_one_box_definition_exactly():
    rng = np.random.default_rng(0)
    h, w, s = 60, 80, 16
    for trial in range(60):
        xyz = rng.normal(0, 1, (h, w, 3)).astype(np.float32)
        xyz[..., 2] = np.abs(xyz[..., 2]) + 0.3
        xyz[rng.random((h, w)) < rng.random()] = 0.0  # holes, up to all of it
        n = int(rng.integers(1, 9))
        boxes = []
        for _ in range(n):  # inside, across the border and outside the image
            x0, y0, side = rng.uniform(-30, w), rng.uniform(-30, h), rng.uniform(1, 60)
            boxes.append((x0, y0, x0 + side, y0 + side))
        # empty masks, sparse ones (an even or odd count of points under them) and full ones
        masks = (rng.random((n, s, s)) < rng.choice([0.0, 0.01, 0.3, 1.0])).astype(np.float32)
        got = xyz_crops(xyz, boxes, masks, s)
        want = np.stack([_xyz_crop_one_at_a_time(xyz, b, m, s) for b, m in zip(boxes, masks)])
        assert got.dtype == np.float32 and got.shape == (n, 3, s, s)
        assert np.array_equal(got, want), trial


def test_encoder_shapes_and_cache(refiner, scene):
    frame, gt = scene
    g = SegGraph.from_labels(gt)
    enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"))
    store = enc.ensure(enc.graph_items(g, need_split=True))
    cfg = refiner.config
    e = store[g.masks[0].key]
    assert e.delete.shape == (3 * cfg.embed,) and e.sgs.shape == (cfg.sgs_dim,)
    assert e.split.shape == (cfg.crop, cfg.crop) and e.split.dtype == np.float32
    assert 0 <= e.split.min() and e.split.max() <= 1
    misses = enc.misses
    enc.ensure(enc.graph_items(g, need_split=True))
    assert enc.misses == misses  # everything came from the cache
    assert enc.hits >= len(g.masks)


def test_cached_and_uncached_encodings_are_identical(refiner, scene):
    frame, gt = scene
    g = SegGraph.from_labels(gt)
    a = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"), cache=True)
    b = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"), cache=False)
    sa = a.ensure(a.graph_items(g, True))
    # the uncached encoder sees items one graph-chunk at a time, in another order
    sb = b.ensure(list(reversed(b.graph_items(g, True))), {})
    for k, e in sa.items():
        assert torch.equal(e.sgs, sb[k].sgs) and torch.equal(e.delete, sb[k].delete)


def test_cpu_crops_run_channels_last_and_encode_as_nchw_does(refiner, scene, monkeypatch):
    """The refiner runs the crops' CNNs channels-last on the CPU; the crops reach them in that layout,
    and the encodings equal the NCHW ones up to the rounding of float sums (a wrong permutation of
    the layout would change them outright)."""
    frame, gt = scene
    g = SegGraph.from_labels(gt)
    nets = refiner.nets
    assert nets.crop_layout == torch.channels_last
    assert nets.streams.rgb.block1[0][0].weight.is_contiguous(memory_format=torch.channels_last)
    assert nets.split.up1[0][0].weight.is_contiguous(memory_format=torch.channels_last)
    seen = []
    encode = nets.encode

    def spy(feat, xyz, msk, **kw):
        seen.append(all(t.is_contiguous(memory_format=torch.channels_last) for t in (feat, xyz, msk)))
        return encode(feat, xyz, msk, **kw)

    monkeypatch.setattr(nets, "encode", spy)
    enc = FrameEncoder(nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"))
    last = enc.ensure(enc.graph_items(g, True))
    monkeypatch.undo()
    assert seen and all(seen)
    try:
        nets.set_crop_layout(False)
        assert nets.crop_layout == torch.contiguous_format
        assert nets.streams.rgb.block1[0][0].weight.is_contiguous()
        ref = FrameEncoder(nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"))
        nchw = ref.ensure(ref.graph_items(g, True))
    finally:
        nets.set_crop_layout(True)
    for k, e in last.items():
        torch.testing.assert_close(e.sgs, nchw[k].sgs, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(e.delete, nchw[k].delete, rtol=1e-4, atol=1e-4)
        if e.split is not None:
            np.testing.assert_allclose(e.split, nchw[k].split, rtol=1e-4, atol=1e-4)


def test_spare_groups_fill_only_the_padding_of_the_last_chunk(refiner, scene):
    frame, gt = scene
    m0, m1, m2 = SegGraph.from_labels(gt).masks

    def encoder(cache=True):
        return FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"),
                            cache=cache, chunk=4)

    enc = encoder()
    u01, u02, u12 = (enc.pair_item(a, b, False) for a, b in ((m0, m1), (m0, m2), (m1, m2)))
    first = [enc.mask_item(m, False) for m in (m0, m1, m2)]  # 3 misses: one chunk of 4, 1 slot free
    calls = []
    run = enc._run
    enc._run = lambda items: (calls.append(len(items)), run(items))[1]
    store = enc.ensure(first, spare=lambda: [[u01, u02], [u12]])
    # the 2-item group is left out whole, the 1-item group takes the free slot: still one call
    assert calls == [4] and enc.misses == 4
    assert u12.key in store and u01.key not in store and u02.key not in store
    alone = encoder().ensure([enc.pair_item(m1, m2, False)])[u12.key]  # encoded by itself
    assert torch.equal(store[u12.key].sgs, alone.sgs) and torch.equal(store[u12.key].delete, alone.delete)
    # items already in this call do not take slots
    enc = encoder()
    store = enc.ensure(first, spare=lambda: [[first[0], first[1], u01]])
    assert u01.key in store and enc.misses == 4
    # nothing to encode: no spare work either
    enc.ensure(first, spare=lambda: [[u02]])
    assert u02.key not in enc.entries and enc.misses == 4
    # uncached mode ignores spares
    assert u01.key not in encoder(cache=False).ensure(first, {}, spare=lambda: [[u01]])


def test_add_crops_ride_in_the_scoring_chunk_and_score_as_uncached(refiner):
    from rice_engine.tree import score_graphs

    frame, gt = box_scene()
    initial = np.where(gt == 3, 0, gt)  # box 3 left out: the foreground offers it to Add
    out = {}
    for cache in (True, False):
        enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"),
                           cache=cache, chunk=8)
        ctx = OpContext(enc, RefineParams(seed=0, cache=cache, **SMALL), gt > 0)
        g = SegGraph.from_labels(initial, SMALL["min_size"])
        score_graphs(ctx, [g], [enc.new_scope()])
        before = enc.misses
        props = ctx.add_proposals(g, enc.new_scope())
        out[cache] = (props.scores, enc.misses - before)
    assert len(out[True][0]) == 1
    assert out[True][1] == 0  # candidate and background came with the scoring call
    assert out[False][1] == 2  # the reference work pattern encodes them for the op
    assert np.array_equal(out[True][0], out[False][0])


def test_add_offers_no_region_without_depth(refiner):
    """The box left out is offered to Add while the sensor sees it; with its depth gone (a hole in the
    depth image, as a sensor's shadow beside an object) the same foreground offers nothing."""
    frame, gt = box_scene()
    initial = np.where(gt == 3, 0, gt)
    g = SegGraph.from_labels(initial, SMALL["min_size"])
    found = []
    for depth_gone, min_seen in ((False, None), (True, None), (True, 0.0)):
        depth = frame.depth.copy()
        if depth_gone:
            depth[gt == 3] = 0
        f = Frame(frame.rgb, depth=depth, intrinsics=frame.intrinsics)
        enc = FrameEncoder(refiner.nets, f.rgb, f.point_cloud(), device=torch.device("cpu"))
        rule = {} if min_seen is None else {"add_min_seen": min_seen}
        ctx = OpContext(enc, RefineParams(seed=0, **SMALL, **rule), gt > 0)
        found.append(len(ctx.add_proposals(g, enc.new_scope()).scores))
    assert found == [1, 0, 1], "add_min_seen 0 turns the rule off: the unseen box is offered again"


def test_add_min_seen_defaults_to_the_add_rule_and_is_range_checked():
    from rice_engine.ops.add import MIN_SEEN

    assert RefineParams().add_min_seen == MIN_SEEN
    for bad in (-0.1, 1.5):
        with pytest.raises(InputError, match="add_min_seen"):
            RefineParams(add_min_seen=bad)


def test_graphs_the_search_will_not_expand_get_no_split_maps_and_the_same_score(refiner, scene):
    from rice_engine.tree import score_graphs

    frame, gt = scene
    g = SegGraph.from_labels(gt, SMALL["min_size"])
    out = {}
    for expandable in (True, False):
        enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"))
        ctx = OpContext(enc, RefineParams(seed=0, **SMALL), gt > 0)
        scores = score_graphs(ctx, [g], [None], expandable=expandable)
        out[expandable] = (scores, [enc.entries[m.key].split is not None for m in g.masks])
    assert all(out[True][1]) and not any(out[False][1])
    assert out[True][0] == out[False][0]


def _blas_threads() -> list[int]:
    import numpy  # noqa: F401 - numpy's OpenBLAS must be loaded for threadpoolctl to see it
    from threadpoolctl import threadpool_info

    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def test_refine_runs_numpy_blas_single_threaded_and_restores_it(refiner, scene, monkeypatch):
    from threadpoolctl import threadpool_limits

    import rice_engine.refiner as refiner_module

    seen = []
    real = refiner_module.build_tree
    monkeypatch.setattr(refiner_module, "build_tree", lambda *a, **k: (seen.append(_blas_threads()), real(*a, **k))[1])
    frame, gt = scene
    with threadpool_limits(2, user_api="blas"):
        before = _blas_threads()
        assert before and all(n == 2 for n in before)
        refiner.refine(frame, gt, params=RefineParams(iterations=1, **SMALL))
        assert seen and seen[0] and all(n == 1 for n in seen[0])
        assert _blas_threads() == before
        with pytest.raises(InputError):  # a failed refinement restores it too
            refiner.refine(frame, gt[:-1])
        assert _blas_threads() == before


def test_overlapping_blas_limits_set_once_and_restore_when_the_last_leaves(monkeypatch):
    import threading

    import rice_engine.blas as blas

    events = []

    class Limiter:
        def restore_original_limits(self):
            events.append("restore")

    class Controller:
        def limit(self, limits):
            events.append(("limit", limits))
            return Limiter()

    monkeypatch.setattr(blas, "_blas_controller", lambda: Controller())
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()
    during = []

    def a():
        with blas.single_threaded_blas():
            a_in.set()
            b_in.wait(5)
        a_out.set()

    def b():
        a_in.wait(5)
        with blas.single_threaded_blas():
            b_in.set()
            a_out.wait(5)  # A has left, B is still inside
            during.append(list(events))

    ts = [threading.Thread(target=f) for f in (a, b)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(10)
    assert during == [[("limit", 1)]]  # one limit for both; A leaving did not restore under B
    assert events == [("limit", 1), "restore"]
    with pytest.raises(RuntimeError):  # an exception inside still restores
        with blas.single_threaded_blas():
            raise RuntimeError("boom")
    assert events[-2:] == [("limit", 1), "restore"] and blas._active == 0


def _oracle_split_context(refiner, frame, gt, union_labels):
    """Op context whose SplitNet output is replaced by the true boundary inside each crop."""
    enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"))
    g = SegGraph.from_labels(union_labels)
    gt_masks = SegGraph.from_labels(gt).masks
    real_ensure = enc.ensure

    def ensure(items, scratch=None):
        store = real_ensure(items, scratch)
        for it in items:
            e = store[it.key]
            if e.split is not None:
                crops = [crop_mask(m, it.box, enc.cfg.crop) > 0.5 for m in gt_masks]
                b = np.zeros_like(e.split, dtype=bool)
                for i in range(len(crops)):
                    for j in range(i + 1, len(crops)):
                        b |= shared_boundary(crops[i], crops[j], 1)
                e.split = (b & (it.mask > 0.5)).astype(np.float32)
        return store

    enc.ensure = ensure
    return OpContext(enc, RefineParams(seed=3, **SMALL), None), g


def test_split_op_splits_an_under_segmented_mask_with_the_true_boundary(refiner, scene):
    frame, gt = scene
    merged = gt.copy()
    merged[merged == 2] = 1  # one mask covers both boxes
    ctx, g = _oracle_split_context(refiner, frame, gt, merged)
    props = ctx.split_proposals(g, None)
    assert props.scores[0] > 0.7  # the merged mask
    child = ctx.make_child(g, props, np.random.default_rng(0))
    assert child is not None and len(child) == len(g) + 1
    gt_masks = SegGraph.from_labels(gt).masks[:2]
    pieces = [m for m in child.masks if m.origin == "split"]
    assert len(pieces) == 2
    for gm in gt_masks:
        assert max(gm.iou(p) for p in pieces) > 0.9


def _tree(refiner, frame, gt, params, deadline=None):
    enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"), cache=params.cache)
    from rice_engine.geometry import fit_table_plane, foreground_mask

    xyz = frame.point_cloud()
    fg = foreground_mask(xyz, fit_table_plane(xyz))
    ctx = OpContext(enc, params, fg)
    root = SegGraph.from_labels(gt, params.min_size)
    return build_tree(ctx, root, np.random.default_rng(params.seed), deadline), root


@pytest.fixture
def growing_tree(monkeypatch):
    """Random networks rarely prefer a child to its parent. Add a deterministic, content-keyed
    jitter to the real SGS-Net scores so that trees grow (the real scores are still computed
    from the real encodings, so cache on/off equality is still tested bit for bit)."""
    import hashlib

    from rice_engine import tree as tree_mod

    real = tree_mod.score_graphs

    def jittered(ctx, graphs, scopes, **kw):
        out = []
        for g, s in zip(graphs, real(ctx, graphs, scopes, **kw)):
            h = hashlib.blake2b(b"".join(sorted(g.keyset)) + bytes([ctx.params.seed % 256]), digest_size=4).digest()
            out.append(0.5 * s + 0.5 * int.from_bytes(h, "little") / 2**32)
        return out

    monkeypatch.setattr(tree_mod, "score_graphs", jittered)


def test_tree_invariants(refiner, scene, growing_tree):
    frame, gt = scene
    accepted = 0
    for seed in range(4):
        p = RefineParams(seed=seed, threshold=0.0, iterations=3, branch=3, max_nodes=40, max_edges=200, **SMALL)
        tree, root = _tree(refiner, frame, gt, p)
        accepted += tree.stats.accepted
        root_score = tree.nodes[0].score
        for i in tree.leaves():
            assert tree.nodes[i].score >= root_score
        for n in tree.nodes:
            assert len(n.children) <= p.branch
            assert n.depth <= p.iterations
            if n.parent is not None:
                assert n.score > tree.nodes[n.parent].score
        assert sum(n.graph.num_nodes for n in tree.nodes) <= p.max_nodes
        assert sum(n.graph.num_edges for n in tree.nodes) <= p.max_edges
        assert tree.stats.graphs == len(tree.nodes)
    assert accepted > 0, "no tree grew: the invariants were only checked on roots"


def test_budget_stops_the_search(refiner, scene, growing_tree):
    frame, gt = scene
    p = RefineParams(threshold=0.0, iterations=5, branch=3, max_nodes=12, **SMALL)
    tree, root = _tree(refiner, frame, gt, p)
    assert sum(n.graph.num_nodes for n in tree.nodes) <= 12
    assert len(tree.nodes) <= 3


@pytest.mark.parametrize("pool", [1, 3])
def test_cache_on_and_off_give_identical_results(refiner, scene, growing_tree, pool):
    frame, gt = scene
    merged = gt.copy()
    merged[merged == 2] = 1
    for seed in range(10):  # the first seed whose tree grows, so accepted children are compared
        first = refiner.refine(frame, merged, params=RefineParams(seed=seed, threshold=0.0, split_pool=pool, **SMALL))
        if first.stats.accepted >= 2:
            break
    assert first.stats.accepted >= 2
    out = [first, refiner.refine(frame, merged, params=RefineParams(seed=seed, threshold=0.0, cache=False,
                                                                    split_pool=pool, **SMALL))]
    assert np.array_equal(out[0].labels, out[1].labels)
    assert np.array_equal(out[0].uncertainty, out[1].uncertainty)
    # the promise (README, docs/performance.md): the same output bit for bit, score included. It holds
    # because both modes run the networks on batches of the same make-up: crops in fixed chunks of 8, the
    # children of a leaf scored in one SGS-Net call (when the uncached mode scored the parent in the same
    # call, the scores differed in the 8th digit on an AMD EPYC: a GEMM's rounding depends on its rows)
    assert out[0].score == out[1].score, (out[0].score, out[1].score)
    assert out[0].stats.graphs == out[1].stats.graphs and out[0].stats.accepted == out[1].stats.accepted
    assert out[0].stats.cache_misses < out[1].stats.cache_misses


def test_seed_reproducible(refiner, scene, growing_tree):
    frame, gt = scene
    a = refiner.refine(frame, gt, params=RefineParams(seed=7, threshold=0.0, **SMALL))
    b = refiner.refine(frame, gt, params=RefineParams(seed=7, threshold=0.0, **SMALL))
    assert np.array_equal(a.labels, b.labels) and a.score == b.score


def test_deadline_returns_partial_within_one_expansion(refiner, scene, growing_tree):
    frame, gt = scene
    t = {"now": 0.0}
    calls = {"n": 0}

    def clock():
        calls["n"] += 1
        return t["now"]

    p = RefineParams(seed=0, threshold=0.0, iterations=3, branch=3, **SMALL)
    enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"))
    ctx = OpContext(enc, p, None)
    root = SegGraph.from_labels(gt, p.min_size)
    # the clock passes the deadline as soon as the first expansion is done
    orig = ctx.make_child

    def make_child(*a, **k):
        t["now"] = 10.0
        return orig(*a, **k)

    ctx.make_child = make_child
    tree = build_tree(ctx, root, np.random.default_rng(0), deadline=5.0, clock=clock)
    assert tree.partial
    assert tree.stats.expansions <= 1
    # wall-clock version through the Refiner: a tiny deadline still answers, flagged partial
    t0 = time.perf_counter()
    res = refiner.refine(frame, gt, params=RefineParams(deadline_ms=1, threshold=0.0, **SMALL))
    assert res.partial and "deadline" in " ".join(res.notes)
    assert time.perf_counter() - t0 < 5


def test_result_contract(refiner, scene, growing_tree):
    frame, gt = scene
    noisy = gt.copy()
    noisy[100:104, 10:14] = 9  # a 16-px speck under min_size
    noisy[noisy == 3] = 40  # non-contiguous ids
    res = refiner.refine(frame, noisy, params=RefineParams(threshold=0.0, seed=2, ops=("split", "merge"), **SMALL))
    assert res.stats.accepted > 0
    assert res.labels.dtype == np.uint16 and res.labels.shape == gt.shape
    ids = np.unique(res.labels)
    ids = ids[ids > 0]
    assert len(ids) >= 2 and list(ids) == list(range(1, len(ids) + 1))
    areas = np.bincount(res.labels.ravel())[1:]
    assert areas.min() >= SMALL["min_size"]
    assert len(res.objects) == len(ids)
    for o in res.objects:
        assert o.area == areas[o.id - 1] and 0.0 <= o.confidence <= 1.0
        assert o.op in ("initial", "split", "merge", "add")
        x0, y0, x1, y1 = o.bbox
        assert (res.labels[y0:y1, x0:x1] == o.id).sum() == o.area
    for a in (res.uncertainty, res.contour_mean):
        assert a.dtype == np.float32 and a.shape == gt.shape and a.min() >= 0 and a.max() <= 1
    assert 0.0 <= res.score <= 1.0
    assert res.timings["total"] >= res.timings["tree"] > 0
    assert res.model_version == "test-random"


def test_invalid_inputs_name_the_field(refiner, scene):
    frame, gt = scene
    with pytest.raises(InputError) as e:
        refiner.refine(frame, gt[:-1])
    assert e.value.field == "initial"
    # an all-zero initial segmentation is valid input (tests/test_scorer.py: the search starts from
    # the background-only graph)
    bad = Frame(frame.rgb, depth=np.zeros_like(frame.depth), intrinsics=frame.intrinsics)
    with pytest.raises(InputError) as e:
        refiner.refine(bad, gt)
    assert e.value.field == "depth"
    nan = Frame(frame.rgb, depth=np.full_like(frame.depth, np.nan), intrinsics=frame.intrinsics)
    with pytest.raises(InputError) as e:
        refiner.refine(nan, gt)
    assert e.value.field == "depth"
    with pytest.raises(InputError) as e:
        Frame(frame.rgb, depth=frame.depth[:, :-2], intrinsics=frame.intrinsics)
    assert e.value.field == "depth"
    with pytest.raises(InputError) as e:
        Frame(frame.rgb, depth=frame.depth)
    assert e.value.field == "intrinsics"
    with pytest.raises(InputError) as e:
        refiner.refine(frame, gt, foreground=np.ones((3, 3), bool))
    assert e.value.field == "foreground"
    with pytest.raises(InputError) as e:
        RefineParams(threshold=2.0)
    assert e.value.field == "params.threshold"
    with pytest.raises(InputError) as e:
        RefineParams(ops=("split", "explode"))
    assert e.value.field == "params.ops"


def test_ops_subset_is_respected(refiner, scene):
    frame, gt = scene
    res = refiner.refine(frame, gt, params=RefineParams(ops=("delete",), threshold=0.0, seed=1, **SMALL))
    assert all(o.op == "initial" for o in res.objects)
    assert len(res.objects) <= 3


def test_sgs_ablation_keeps_every_child(refiner, scene):
    frame, gt = scene
    p = RefineParams(use_sgs=False, branch=1, iterations=3, threshold=0.0, seed=0, **SMALL)
    tree, _ = _tree(refiner, frame, gt, p)
    assert tree.stats.rejected == 0
    assert max(n.depth for n in tree.nodes) == len(tree.nodes) - 1  # a chain


def test_should_stop_cancels_the_search(refiner, scene, growing_tree):
    frame, gt = scene
    calls = []

    def stop():
        calls.append(1)
        return len(calls) > 1  # let the first expansion run, then cancel

    res = refiner.refine(frame, gt, params=RefineParams(threshold=0.0, **SMALL), should_stop=stop)
    assert res.partial and res.stats.expansions <= 1 and len(calls) == 2
    assert res.labels.max() >= 1  # still the best graph so far


def test_masks_without_a_valid_split_are_never_split_even_at_threshold_zero(refiner, scene):
    frame, gt = scene
    enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"))
    ctx = OpContext(enc, RefineParams(threshold=0.0, perturbations=3, **SMALL), None)
    g = SegGraph.from_labels(gt, SMALL["min_size"])
    props = ctx.split_proposals(g, None)
    props.payloads = [None] * len(props.payloads)  # no mask has a valid split
    props.scores = np.zeros(len(g.masks))
    assert ctx.make_child(g, props, np.random.default_rng(0)) is None


# --------------------------------------------------------------------------- budgets, confidence, seeds
def test_edge_budget_stops_the_search(refiner, scene, growing_tree):
    """A frame and budget where max_edges, not max_nodes, ends the search: the budget is exactly
    the edges of the first graphs the unbounded search keeps, so the next graph it kept (with
    edges) no longer fits, while the node budget is out of reach."""
    frame, gt = scene
    for seed in range(4):
        base = dict(seed=seed, threshold=0.0, iterations=3, branch=3, max_nodes=10**6, **SMALL)
        full, _ = _tree(refiner, frame, gt, RefineParams(max_edges=10**8, **base))
        edges = [n.graph.num_edges for n in full.nodes]  # in the order the search kept them (root first)
        k = next((i for i in range(1, len(edges) - 1) if edges[i + 1] > 0), None)
        if k is not None:
            break
    assert k is not None, "no tree kept a child and then a graph with edges"
    assert not full.stats.budget_exhausted
    budget = sum(edges[:k + 1])
    tree, _ = _tree(refiner, frame, gt, RefineParams(max_edges=budget, **base))
    assert tree.stats.budget_exhausted and not tree.partial
    assert tree.stats.edges == sum(n.graph.num_edges for n in tree.nodes) <= budget
    assert tree.stats.nodes == sum(n.graph.num_nodes for n in tree.nodes)
    # the same search up to the graph that did not fit ...
    assert [n.graph.keyset for n in tree.nodes] == [n.graph.keyset for n in full.nodes[:k + 1]]
    nxt = full.nodes[k + 1].graph
    assert tree.stats.edges + nxt.num_edges > budget  # ... which the edge budget refused
    assert tree.stats.nodes + nxt.num_nodes <= base["max_nodes"]  # and the node budget would have taken
    # with a larger max_edges (and the same max_nodes) the same search went further
    assert len(full.nodes) > len(tree.nodes) and full.stats.edges > budget


def _rect_mask(hw, y0, y1, x0, x1, origin="initial") -> Mask:
    full = np.zeros(hw, bool)
    full[y0:y1, x0:x1] = True
    return Mask.from_full(full, origin)


@pytest.mark.parametrize("k", [0, 1, 3, 5])
def test_object_confidence_is_the_fraction_of_leaves_holding_the_mask(k):
    from rice_engine.uncertainty import object_confidence

    hw = (40, 50)
    target = _rect_mask(hw, 5, 15, 5, 15)  # 100 px
    same = _rect_mask(hw, 5, 15, 5, 15, origin="split")  # the same pixels from another op
    near = _rect_mask(hw, 5, 15, 5, 14)  # 90 px inside the target: IoU exactly 0.9
    far = _rect_mask(hw, 5, 15, 5, 13)  # IoU 0.8
    other = _rect_mask(hw, 20, 30, 20, 30)
    n = 5
    holding = [SegGraph((other, target), hw), SegGraph((same,), hw)]
    missing = [SegGraph((far, other), hw), SegGraph((other,), hw), SegGraph((), hw)]
    leaves = [holding[i % 2] for i in range(k)] + [missing[i % 3] for i in range(n - k)]
    assert object_confidence(target, leaves) == k / n
    # a mask with IoU ≥ 0.9 counts as the same object (inclusive), one below does not
    assert object_confidence(target, leaves + [SegGraph((near,), hw)]) == (k + 1) / (n + 1)
    assert object_confidence(target, leaves + [SegGraph((near,), hw)], iou=0.95) == k / (n + 1)
    assert object_confidence(target, []) == 1.0  # no leaves: nothing contradicts the mask


@pytest.fixture
def seedless_growth(monkeypatch):
    """Like ``growing_tree``, but the jitter depends on the graph only, not on ``params.seed``:
    whatever differs between two seeds comes from the search's own random draws."""
    import hashlib

    from rice_engine import tree as tree_mod

    real = tree_mod.score_graphs

    def jittered(ctx, graphs, scopes, **kw):
        out = []
        for g, s in zip(graphs, real(ctx, graphs, scopes, **kw)):
            h = hashlib.blake2b(b"".join(sorted(g.keyset)), digest_size=4).digest()
            out.append(0.5 * s + 0.5 * int.from_bytes(h, "little") / 2**32)
        return out

    monkeypatch.setattr(tree_mod, "score_graphs", jittered)


GROW = dict(threshold=0.0, iterations=2, branch=2, **SMALL)


def test_object_confidence_of_a_refinement_is_recomputed_from_its_tree(refiner, scene, seedless_growth):
    frame, gt = scene
    for seed in range(6):  # the first seed whose tree has several leaves that disagree on a mask
        res = refiner.refine(frame, gt, params=RefineParams(seed=seed, **GROW), keep_tree=True)
        if min(o.confidence for o in res.objects) < 1.0:
            break
    tree = res.tree
    leaves = [tree.nodes[i].graph for i in tree.leaves()]
    assert len(leaves) == res.stats.leaves >= 2
    assert np.array_equal(res.labels, tree.nodes[tree.best()].graph.labels)
    confidences = []
    for o in res.objects:
        a = res.labels == o.id
        hits = 0
        for g in leaves:  # a leaf holds the object if one of its masks has IoU ≥ 0.9 with it
            ious = [np.count_nonzero(a & (g.labels == j)) / np.count_nonzero(a | (g.labels == j))
                    for j in range(1, len(g) + 1)]
            hits += max(ious, default=0.0) >= 0.9
        assert 0.0 <= o.confidence <= 1.0
        assert o.confidence == hits / len(leaves), o.id
        confidences.append(o.confidence)
    assert min(confidences) < 1.0, "every leaf agreed on every mask: nothing was checked"


def test_different_seeds_grow_different_trees_and_a_seed_repeats(refiner, scene, seedless_growth):
    frame, gt = scene

    def run(seed):
        return refiner.refine(frame, gt, params=RefineParams(seed=seed, **GROW), keep_tree=True)

    def layout(res):
        return [(n.parent, n.op, n.graph.keyset, n.score) for n in res.tree.nodes]

    a, again, b = run(0), run(0), run(1)
    assert a.stats.accepted >= 1 and b.stats.accepted >= 1  # both trees grew
    assert layout(a) == layout(again) and a.stats == again.stats
    assert np.array_equal(a.labels, again.labels) and a.score == again.score
    assert {n.graph.keyset for n in a.tree.nodes} != {n.graph.keyset for n in b.tree.nodes}


def test_add_margin_is_stricter_with_the_estimated_foreground(refiner):
    r = Refiner(refiner.nets, torch.device("cpu"), "meta-test",
                {"margin": 0.03, "add_margin": 0.1, "add_margin_estimated_foreground": 0.2})
    assert r.resolve_params(RefineParams()).add_margin == 0.1  # a foreground was given
    assert r.resolve_params(RefineParams(), estimated_foreground=True).add_margin == 0.2
    assert r.resolve_params(RefineParams(add_margin=0.05), estimated_foreground=True).add_margin == 0.05
    plain = Refiner(refiner.nets, torch.device("cpu"), "meta-test", {"margin": 0.03, "add_margin": 0.1})
    assert plain.resolve_params(RefineParams(), estimated_foreground=True).add_margin == 0.1



def test_delete_margin_resolves_from_the_checkpoint_else_the_margin(refiner):
    r = Refiner(refiner.nets, torch.device("cpu"), "meta-test", {"margin": 0.03, "delete_margin": 0.2})
    assert r.resolve_params(RefineParams()).delete_margin == 0.2
    assert r.resolve_params(RefineParams(delete_margin=0.0)).delete_margin == 0.0  # 0 is a value, not "unset"
    plain = Refiner(refiner.nets, torch.device("cpu"), "meta-test", {"margin": 0.03})
    assert plain.resolve_params(RefineParams()).delete_margin == 0.03
    with pytest.raises(InputError, match="params.delete_margin"):
        RefineParams(delete_margin=1.5)
    p = RefineParams(margin=0.03, merge_margin=0.2)
    assert (p.margin_for("merge"), p.margin_for("delete"), p.margin_for("split")) == (0.2, 0.03, 0.03)
    assert RefineParams().margin_for("add") == 0.0  # nothing set: the paper's strict comparison


@pytest.mark.parametrize("op", ["delete", "split"])
def test_delete_margin_binds_the_delete_op_only(refiner, scene, growing_tree, op):
    """A delete margin above any score gap stops every Delete child and no other op's; the
    plain margin above any gap with a loose delete margin stops every child but deletes."""
    frame, gt = scene
    base = dict(ops=(op,), threshold=0.0, iterations=2, branch=2, seed=3, **SMALL)
    loose, _ = _tree(refiner, frame, gt, RefineParams(margin=-1.0, delete_margin=-1.0, **base))
    assert len(loose.nodes) > 1  # every child kept: the op does make children here
    strict_delete, _ = _tree(refiner, frame, gt, RefineParams(margin=-1.0, delete_margin=1.0, **base))
    strict_rest, _ = _tree(refiner, frame, gt, RefineParams(margin=1.0, delete_margin=-1.0, **base))
    kept, stopped = (strict_rest, strict_delete) if op == "delete" else (strict_delete, strict_rest)
    assert len(stopped.nodes) == 1 and stopped.stats.rejected > 0
    assert len(kept.nodes) == len(loose.nodes) and kept.stats.rejected == 0

# --------------------------------------------------------------------------- doubts / evidence estimator
def test_mask_doubts_are_the_so_nets_own_outputs_for_each_mask(refiner, scene):
    """delete = DeleteNet on the graph, merge = the best merge score of a touching pair, split =
    the best sampled cut's score before the surface check; the doubt map is SplitNet's inside the masks."""
    from rice_engine.ops.graph_ops import DOUBT_KINDS

    frame, gt = scene
    params = refiner.resolve_params(RefineParams(threshold=0.0, **SMALL))
    g = SegGraph.from_labels(gt, params.min_size)
    enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"), cache=True,
                       chunk=refiner.chunk)
    ctx = OpContext(enc, params, None)
    doubts, belief = ctx.mask_doubts(g)
    assert doubts.shape == (len(g.masks), len(DOUBT_KINDS)) and ((doubts >= 0) & (doubts <= 1)).all()
    assert np.allclose(doubts[:, 0], ctx.delete_proposals(g, None).scores)
    merge = ctx.merge_proposals(g, None)
    assert len(merge.payloads) >= 1
    for k in range(len(g.masks)):
        best = max([s for s, (i, j) in zip(merge.scores, merge.payloads) if k in (i, j)], default=0.0)
        assert doubts[k, 2] == pytest.approx(best)
    split = ctx.split_proposals(g, None)  # passing cuts only: never above the raw best
    assert (split.scores <= doubts[:, 1] + 1e-12).all()
    assert belief.shape == gt.shape and belief.dtype == np.float32
    assert not belief[gt == 0].any() and belief.max() > 0
    inside = [float(belief[g.labels == k + 1].max()) for k in range(len(g.masks))]
    assert max(inside) <= 1.0
    # with a foreground, the uncovered part of it that the Add op would offer carries DeleteNet's
    # p(object): drop one object from the graph and its region is doubted with the add score
    missing = max(g.masks, key=lambda m: m.area)
    g2 = g.replace([m for m in g.masks if m is not missing])
    ctx2 = OpContext(enc, params, gt > 0)
    _, belief2 = ctx2.mask_doubts(g2)
    add = ctx2.add_proposals(g2, None)
    assert len(add.payloads) >= 1
    for cand, p_obj in zip(add.payloads, add.scores):
        region = np.zeros(gt.shape, bool)
        cand.paint(region, True)
        assert np.allclose(belief2[region], p_obj)
    assert np.count_nonzero(belief2[g.labels == g.masks.index(missing) + 1]) > 0.5 * missing.area
    assert np.array_equal(belief2[g2.labels > 0], belief[g2.labels > 0])  # the masks' part is unchanged


def test_evidence_estimator_scales_confidence_by_the_doubts_and_adds_splitnets_belief(refiner, scene):
    import dataclasses

    from rice_engine.uncertainty import contour_statistics, doubted_uncertainty, estimator_graphs, object_confidence

    frame, gt = scene
    params = RefineParams(threshold=0.0, iterations=1, branch=2, **SMALL)
    evid = Refiner(refiner.nets, torch.device("cpu"), "test-evidence",
                   {"uncertainty": {"estimator": "evidence", "temperature": 0.1, "uncertain_below": 0.6}})
    res = evid.refine(frame, gt, params=params, keep_tree=True)
    graphs, w = estimator_graphs(res.tree, "evidence", 0.1)
    best = res.tree.nodes[res.tree.best()].graph
    _, std = contour_statistics(graphs, w)
    assert np.allclose(res.uncertainty, doubted_uncertainty(std, res.doubt_map))
    assert (res.uncertainty >= std - 1e-6).all() and (res.uncertainty > std + 1e-3).any()
    for o, m in zip(res.objects, best.masks):
        assert set(o.doubts) == {"delete", "split", "merge"}
        share = object_confidence(m, graphs, weights=w)
        expect = share * np.prod([1 - v for v in o.doubts.values()])
        assert o.confidence == pytest.approx(expect) and o.uncertain == (o.confidence < 0.6)
        assert o.to_dict()["doubts"] == o.doubts
    # the same tree under "scored": the doubts are reported, the confidence is the share alone
    scored = Refiner(refiner.nets, torch.device("cpu"), "test-scored",
                     {"uncertainty": {"estimator": "scored", "temperature": 0.1}})
    res2 = scored.refine(frame, gt, params=params)
    assert np.array_equal(res2.labels, res.labels)
    assert [o.doubts for o in res2.objects] == [o.doubts for o in res.objects]
    assert all(b.confidence >= a.confidence - 1e-9 for a, b in zip(res.objects, res2.objects))
    assert any(b.confidence > a.confidence + 1e-6 for a, b in zip(res.objects, res2.objects))
    # a deadline that cut the search leaves no time for the doubts: reported empty, not guessed
    late = evid.refine(frame, gt, params=dataclasses.replace(params, deadline_ms=0.001, iterations=3))
    assert late.partial and late.objects and all(o.doubts == {} for o in late.objects)
    assert any("no time left for the SO-Nets' doubts" in n for n in late.notes)


def test_masks_outside_a_given_foreground_are_dropped_as_background(refiner, scene):
    frame, gt = scene
    fg = gt == 1  # the caller's foreground leaves out box 3 entirely...
    fg[:, :62] |= gt[:, :62] == 2  # ...and holds the first 2 of box 2's 40 columns only (a sliver of it)
    p = dict(ops=("delete",), threshold=1.0, seed=0, **SMALL)  # no child can pass: the root is the answer
    res = refiner.refine(frame, gt, foreground=fg, params=RefineParams(**p))
    assert len(res.objects) == 1 and res.labels[50, 40] > 0 and not res.labels[gt >= 2].any()
    assert any("2 of 3 initial masks" in n and "foreground_gate" in n for n in res.notes), res.notes
    # half a mask inside is enough at the default share; 0 turns the gate off; no foreground, no gate
    fg2 = fg | ((gt == 2) & (np.arange(gt.shape[1])[None, :] < 80))
    assert len(refiner.refine(frame, gt, foreground=fg2, params=RefineParams(**p)).objects) == 2
    assert len(refiner.refine(frame, gt, foreground=fg, params=RefineParams(foreground_gate=0, **p)).objects) == 3
    assert len(refiner.refine(frame, gt, params=RefineParams(**p)).objects) == 3
    with pytest.raises(InputError, match="foreground_gate"):
        RefineParams(foreground_gate=1.5)


def test_the_encoder_refuses_a_chunk_that_would_end_past_stop_at_and_keeps_its_cache(refiner, scene):
    from rice_engine.encoding import DeadlineReached

    frame, gt = scene
    g = SegGraph.from_labels(gt, SMALL["min_size"])
    enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"), chunk=2)
    first = enc.graph_items(g)[:2]  # one chunk: times a chunk
    enc.ensure(first)
    kept = dict(enc.entries)
    enc.stop_at = time.perf_counter() + 0.5 * enc._chunk_estimate(False)  # less than one chunk is left
    with pytest.raises(DeadlineReached):
        enc.ensure(enc.graph_items(g))
    assert enc.entries.keys() == kept.keys(), "an abandoned call stored something"
    enc.stop_at = time.perf_counter() + 60.0  # room enough: the same call completes
    store = enc.ensure(enc.graph_items(g))
    fresh = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"), chunk=2)
    ref = fresh.ensure(fresh.graph_items(g))
    assert set(store) == set(ref) and all(torch.equal(store[k].sgs, ref[k].sgs) for k in ref)


def test_a_search_stopped_inside_an_expansion_keeps_the_tree_it_had(refiner, scene, monkeypatch):
    """The encoder gives up inside the third expansion: the tree is the one after two expansions,
    flagged partial, and its nodes are the full search's first ones (same graphs, same scores)."""
    from rice_engine import tree as tree_module
    from rice_engine.encoding import DeadlineReached

    frame, gt = scene
    initial = np.where(gt == 2, 1, gt)  # two boxes merged: something to split
    params = RefineParams(seed=0, iterations=3, branch=2, threshold=0.0, margin=-1.0, **SMALL)
    real_expand = tree_module._expand

    def search(fail_after=None):
        enc = FrameEncoder(refiner.nets, frame.rgb, frame.point_cloud(), device=torch.device("cpu"))
        done = {"expansions": 0}
        real_run = enc._run

        def run(items):  # the encoder's chunk guard, forced: it fires once `fail_after` expansions are done
            if fail_after is not None and done["expansions"] >= fail_after:
                raise DeadlineReached("test")
            return real_run(items)

        def expand(*a, **kw):
            out = real_expand(*a, **kw)
            done["expansions"] += out is not None
            return out

        enc._run = run
        monkeypatch.setattr(tree_module, "_expand", expand)
        root = SegGraph.from_labels(initial, SMALL["min_size"])
        tree = tree_module.build_tree(OpContext(enc, params, gt > 0), root, np.random.default_rng(0),
                                      deadline=time.perf_counter() + 600)
        return tree, enc

    full, _ = search()
    assert full.stats.expansions >= 3 and not full.partial, "the scene must allow three expansions"
    cut, enc = search(fail_after=2)
    assert cut.partial and cut.stats.expansions == 2
    assert enc.stop_at is None  # the search leaves the encoder without a limit
    assert 1 < len(cut.nodes) < len(full.nodes)
    for a, b in zip(cut.nodes, full.nodes):
        assert a.graph.keyset == b.graph.keyset and a.score == b.score
