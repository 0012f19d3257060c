"""Geometric boundary evidence (rice_engine.boundary_evidence) and SGS-Net's use of it.

The scenes are built from pinhole point clouds: a table plane, boxes standing on it, a print that
only changes colour. The evidence must tell a cut between two objects (a depth step, a concave fold)
from a cut along a print (one smooth surface) whatever the colours, and SGS-Net weights trained
without it must score exactly as before when its heads are added.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rice_engine.boundary_evidence import EDGE_DIM, NODE_DIM, BoundaryEvidence, boundary_map
from rice_engine.graph import Mask, SegGraph

H, W, F = 120, 160, 150.0  # image size, focal length (px)


def cloud(z: np.ndarray) -> np.ndarray:
    """Organised point cloud (H×W×3, metres) of a depth image through a pinhole camera."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    return np.dstack([(u - W / 2) * z / F, (v - H / 2) * z / F, z]).astype(np.float32)


def valid_of(xyz: np.ndarray) -> np.ndarray:
    return np.isfinite(xyz).all(axis=2) & (xyz[..., 2] > 0)


def flat(z0: float = 0.8) -> np.ndarray:
    return np.full((H, W), z0, np.float32)


def rect(y0: int, x0: int, y1: int, x1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_a_flat_surface_has_no_boundary_and_a_step_has_one():
    z = flat()
    assert boundary_map(cloud(z)).max() == 0.0  # a print on one plane: nothing, whatever the colours
    z[:, 80:] = 0.75  # a box front 5 cm nearer the camera
    g = boundary_map(cloud(z))
    assert g[1:-1, 79:81].min() == 1.0  # both sides of the step, along its whole length
    assert g[:, :70].max() == 0.0 and g[:, 90:].max() == 0.0  # and nothing away from it


def test_concave_folds_count_and_convex_ones_do_not():
    # a V: the plane meets a wall tilted towards the camera (concave, like an object on a table) …
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    concave = flat() - np.where(u > 80, (u - 80) * 0.004, 0).astype(np.float32)
    # … and a ridge: the same fold seen from the other side (convex, like a box's own edge)
    convex = flat() + np.where(u > 80, (u - 80) * 0.004, 0).astype(np.float32) - 0.3
    gc, gx = boundary_map(cloud(concave)), boundary_map(cloud(convex))
    assert gc[10:-10, 79:82].mean() > 0.5
    assert gx[10:-10, 70:90].max() == 0.0


def test_invalid_depth_is_no_evidence():
    z = flat()
    z[40:60, 40:60] = 0.0  # a hole
    xyz = cloud(z)
    xyz[40:60, 40:60] = np.nan
    g = boundary_map(xyz)
    assert np.isfinite(g).all() and g[40:60, 40:60].max() == 0.0
    assert g.max() == 0.0  # the hole's rim is not a step either: no depth on one side is no evidence


def test_a_cut_between_two_objects_is_told_from_a_cut_along_a_print():
    z = flat()
    left, right = rect(30, 30, 90, 80), rect(30, 80, 90, 130)
    z[left] = 0.70
    z[right] = 0.74  # two boxes side by side, 4 cm apart in depth
    two = BoundaryEvidence(cloud(z), valid_of(cloud(z)))
    zp = flat()
    zp[left | right] = 0.70  # one box, printed in two colours: the same cut, one surface
    one = BoundaryEvidence(cloud(zp), valid_of(cloud(zp)))
    a, b = Mask.from_full(left), Mask.from_full(right)
    e2, e1 = two.pair(a, b), one.pair(a, b)
    assert e2.shape == (EDGE_DIM,) and e2.dtype == np.float32
    # evidence along the shared boundary (the printed box's: only at its two ends, where it meets the table)
    assert e2[0] > 0.3 and e1[0] < 0.05
    assert e2[2] > 1.0 and e1[2] == 0.0  # the depth gap across it
    assert e2[3] == pytest.approx(e1[3])  # the boundary's length is geometry of the masks alone
    assert np.array_equal(two.pair(b, a), e2)  # a pair is unordered (and cached once)
    # the union of the two boxes holds their boundary inside; the printed box's union does not
    u = Mask.from_full(left | right)
    n2, n1 = two.node(u), one.node(u)
    assert n2.shape == (NODE_DIM,)
    assert n2[0] > 0.2 and n1[0] < 0.02
    assert n2[3] == n1[3] == 1.0  # all of it has depth
    far = Mask.from_full(rect(100, 0, 110, 10))
    assert not BoundaryEvidence(cloud(z), valid_of(cloud(z))).pair(a, far).any()  # not touching: nothing


def test_zero_initialised_evidence_heads_score_exactly_as_before(added_head, tmp_path):
    from rice_engine.nets.model import load_checkpoint, save_checkpoint

    a, b, path = added_head("sgs_geo")
    d = a.cfg.sgs_dim
    g = torch.Generator().manual_seed(1)
    v, e = torch.rand(5, d, generator=g), torch.rand(4, d, generator=g)
    ei = torch.tensor([[1, 2, 3, 4], [2, 1, 4, 3]])
    ng = torch.tensor([0, 0, 0, 1, 1])
    vg, eg = torch.rand(5, NODE_DIM + 1, generator=g), torch.rand(4, EDGE_DIM, generator=g)
    with torch.no_grad():
        sa = a.sgs(v, e, ei, ng, 2)
        sb = b.sgs(v, e, ei, ng, 2, v_geo=vg, e_geo=eg)
        assert torch.equal(sa, sb)
        with pytest.raises(ValueError, match="boundary evidence"):
            b.sgs(v, e, ei, ng, 2)  # weights that weigh evidence never run without it
        # once trained, the evidence moves the score
        torch.nn.init.normal_(b.sgs.geo_e[-1].weight, std=1.0)
        assert not torch.equal(b.sgs(v, e, ei, ng, 2, v_geo=vg, e_geo=eg), sa)
    # a checkpoint with the heads round-trips strictly; one lacking other tensors is refused
    save_checkpoint(b, tmp_path / "geo.pt", half=False)
    c, _ = load_checkpoint(tmp_path / "geo.pt")
    assert c.cfg.sgs_geo and torch.equal(c.sgs.geo_e[-1].weight, b.sgs.geo_e[-1].weight)
    ck = torch.load(path, weights_only=True)
    del ck["state"]["sgs.out.0.weight"]
    torch.save(ck, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match="missing"):
        load_checkpoint(tmp_path / "broken.pt", add={"sgs_geo": True})
    with pytest.raises(ValueError, match="cannot add"):
        load_checkpoint(path, add={"crop": 64})


def test_the_search_feeds_the_evidence_to_weights_that_weigh_it(tmp_path):
    """score_graphs hands SGS-Net one evidence row per node and per directed edge, in its row order."""
    from rice_engine.encoding import FrameEncoder
    from rice_engine.nets.config import NetConfig
    from rice_engine.nets.model import RiceNets
    from rice_engine.tree import score_graphs
    from rice_engine.types import RefineParams

    torch.manual_seed(0)
    nets = RiceNets(NetConfig(sgs_geo=True), pretrained=False).eval()
    seen = {}
    forward = nets.sgs.forward

    def spy(v, e, ei, ng, n, v_geo=None, e_geo=None):
        seen.update(v=v.shape, e=e.shape, v_geo=v_geo, e_geo=e_geo)
        return forward(v, e, ei, ng, n, v_geo=v_geo, e_geo=e_geo)

    nets.sgs.forward = spy
    z = flat()
    left, right = rect(30, 30, 90, 80), rect(30, 80, 90, 130)
    z[left], z[right] = 0.70, 0.74
    labels = np.zeros((H, W), np.int32)
    labels[left], labels[right] = 1, 2
    rgb = np.full((H, W, 3), 128, np.uint8)
    enc = FrameEncoder(nets, rgb, cloud(z), device=torch.device("cpu"))

    class Ctx:
        pass

    ctx = Ctx()
    ctx.enc, ctx.params = enc, RefineParams()
    g = SegGraph.from_labels(labels, 250, 10)
    s = score_graphs(ctx, [g], [None], expandable=False)
    assert 0.0 <= s[0] <= 1.0
    assert seen["v_geo"].shape == (seen["v"][0], NODE_DIM + 1) and seen["e_geo"].shape == (seen["e"][0], EDGE_DIM)
    assert seen["v_geo"][0, -1] == 1.0 and not seen["v_geo"][1:, -1].any()  # the background node's flag
    assert seen["e_geo"].shape[0] == 2 and seen["e_geo"][0, 2] > 1.0  # both directions of the one edge: a step
    assert "evidence" in enc.timers


def test_the_shipped_evidence_weights_judge_by_the_surface_not_the_colour():
    """``weights/rice_v1_geo.pt`` (opt-in): two boxes of two colours, side by side. With a 4 cm step between
    them, the two-object graph must beat the merged one by far; with one surface (a box printed in two
    colours), the same two-mask graph must lose most of its score. Weights that judge by colour alone score
    both scenes alike (the 2026-12-24 control run: 0.52 / 0.51)."""
    from pathlib import Path

    import rice_engine
    from rice_engine.encoding import FrameEncoder
    from rice_engine.licences import licence_of
    from rice_engine.nets.model import load_checkpoint
    from rice_engine.tree import score_graphs
    from rice_engine.types import RefineParams

    torch.set_num_threads(1)
    nets, meta = load_checkpoint(Path(rice_engine.__file__).parent / "weights" / "rice_v1_geo.pt")
    nets.eval()
    assert nets.cfg.sgs_geo and licence_of(meta)["commercial_use"] is False
    left, right = rect(30, 30, 90, 80), rect(30, 80, 90, 130)
    rgb = np.full((H, W, 3), 90, np.uint8)
    rgb[left], rgb[right] = (200, 40, 40), (40, 40, 200)
    two = np.zeros((H, W), np.int32)
    two[left], two[right] = 1, 2
    one = (two > 0).astype(np.int32)

    class Ctx:
        pass

    scores = {}
    for scene, gap in (("step", 0.04), ("print", 0.0)):
        z = flat()
        z[left | right] = 0.70
        z[right] += gap
        ctx = Ctx()
        ctx.enc, ctx.params = FrameEncoder(nets, rgb, cloud(z), device=torch.device("cpu")), RefineParams()
        graphs = [SegGraph.from_labels(lab, 250, 10) for lab in (two, one)]
        scores[scene] = score_graphs(ctx, graphs, [None, None], expandable=False)
    (two_step, one_step), (two_print, one_print) = scores["step"], scores["print"]
    assert two_step > one_step + 0.3, scores  # two objects: not merged (measured 0.64 against 0.11)
    assert two_step > two_print + 0.25, scores  # a cut along a print scores far lower (measured 0.20)


def test_a_shipped_checkpoint_loads_by_name():
    """``Refiner.load("rice_v1_geo")`` (and so ``rice serve --weights rice_v1_geo``) finds the checkpoint shipped
    beside the default; a name that is neither a file nor shipped is an error, not the default weights."""
    from rice_engine import Refiner

    r = Refiner.load("rice_v1_geo", device="cpu")
    assert r.nets.cfg.sgs_geo and r.version.startswith("rice_geo@")
    with pytest.raises(FileNotFoundError, match="no_such_weights"):
        Refiner.load("no_such_weights", device="cpu")


# --------------------------------------------------------------------------- SplitNet's evidence
def test_a_thin_boundary_survives_the_crop_at_every_scale():
    z = flat()
    z[:, 81:] = 0.75  # a step between columns 80 and 81: a line two pixels wide in the map
    ev = BoundaryEvidence(cloud(z), valid_of(cloud(z)))
    s = 16
    for box in ((72, 40, 88, 56), (40, 20, 120, 100), (0, 0, 160, 120)):  # 1, 5 and 10 map pixels per crop pixel
        crop = ev.crops([box], s)[0]
        assert crop.shape == (s, s) and crop.max() == 1.0, box
        cols = np.flatnonzero(crop.max(axis=0) > 0)
        px = (box[2] - box[0]) / s  # where the step falls in the crop, and how far the max filter spreads it
        assert abs(cols.mean() - (80.5 - box[0]) / px) <= 0.5 + 8 / px, (box, cols)
    assert not ev.crops([(0, 0, 60, 60)], s).any()  # away from the step: nothing


def test_splitnet_evidence_head_starts_at_zero_and_then_reads_the_map(tmp_path):
    from rice_engine.encoding import FrameEncoder
    from rice_engine.nets.config import NetConfig
    from rice_engine.nets.model import RiceNets, load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    path = tmp_path / "base.pt"
    save_checkpoint(RiceNets(NetConfig(), pretrained=False), path, half=False)
    a, _ = load_checkpoint(path)
    b, _ = load_checkpoint(path, add={"split_geo": True})
    assert b.cfg.split_geo and not a.cfg.split_geo
    z = flat()
    left, right = rect(30, 30, 90, 80), rect(30, 80, 90, 130)
    z[left], z[right] = 0.70, 0.74
    rgb = np.full((H, W, 3), 128, np.uint8)
    both = Mask.from_full(left | right, "test")

    def split_map(nets):
        enc = FrameEncoder(nets.eval(), rgb, cloud(z), device=torch.device("cpu"), cache=False)
        it = enc.mask_item(both, True)
        return enc.ensure([it])[it.key].split, enc

    pa, _ = split_map(a)
    pb, enc = split_map(b)
    assert np.array_equal(pa, pb)  # zero-initialised: exactly what SplitNet predicted before
    assert "evidence" in enc.__dict__  # … although it did read the boundary map
    with torch.no_grad():  # "trained" to read only the map: the boundary moves where the map has one
        first, last = b.split.geo[0][0], b.split.geo[-1]
        first.weight.zero_()
        first.weight[:, -1, 1, 1] = 5.0  # (the last input channel is the map)
        last.weight.zero_()
        last.weight[0, :, 1, 1] = 1.0
    pc, _ = split_map(b)
    box = enc.mask_item(both, True).box  # x0, y0, x1, y1 of the crop
    n = pc.shape[0]
    xs = box[0] + (np.arange(n) + 0.5) * (box[2] - box[0]) / n
    ys = box[1] + (np.arange(n) + 0.5) * (box[3] - box[1]) / n
    inside = (ys[:, None] > 38) & (ys[:, None] < 82) & (xs[None] > 38) & (xs[None] < 122)  # off the outline
    gain = pc - pa
    at_step = inside & (np.abs(xs[None] - 80) < 3)
    away = inside & (np.abs(xs[None] - 80) > 12)
    assert gain[at_step].min() > gain[away].max() + 0.05, (gain[at_step].min(), gain[away].max())
