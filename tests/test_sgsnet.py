"""SGS-Net's readouts: the segment mean (dense on CUDA, index_add_ on CPU) and the segment max."""

import torch

from rice_engine.nets.sgsnet import segment_mean


def test_dense_segment_mean_equals_index_add_with_empty_groups_and_gradients():
    torch.manual_seed(0)
    x = torch.randn(50, 7, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, 9, (50,))
    index[index == 4] = 5  # group 4 stays empty
    n = 10  # so does group 9
    a = segment_mean(x, index, n, dense=False)
    b = segment_mean(x, index, n, dense=True)
    assert torch.allclose(a, b, atol=1e-12)
    assert torch.equal(a[4], torch.zeros(7, dtype=torch.float64)) and torch.equal(b[9], a[9])
    want = torch.stack([x[index == k].mean(0) if (index == k).any() else torch.zeros(7, dtype=torch.float64)
                        for k in range(n)])
    assert torch.allclose(a, want, atol=1e-12)
    ga, = torch.autograd.grad(a.square().sum(), x)
    gb, = torch.autograd.grad(b.square().sum(), x)
    assert torch.allclose(ga, gb, atol=1e-12)
    empty = segment_mean(x[:0], index[:0], 3, dense=True)
    assert empty.shape == (3, 7) and not empty.any()


def test_segment_max_per_group_with_empty_groups_and_gradients():
    from rice_engine.nets.sgsnet import segment_max

    torch.manual_seed(0)
    x = torch.rand(40, 5, dtype=torch.float64, requires_grad=True)  # non-negative, as ReLU outputs
    index = torch.randint(0, 6, (40,))
    index[index == 2] = 3  # group 2 stays empty, and group 6 of n = 7
    m = segment_max(x, index, 7)
    want = torch.stack([x[index == k].max(0).values if (index == k).any() else torch.zeros(5, dtype=torch.float64)
                        for k in range(7)])
    assert torch.equal(m, want)
    g, = torch.autograd.grad(m.sum(), x)  # the gradient reaches each group's maximal row, per column
    assert g.sum() == (index.unique().numel()) * 5
    assert segment_max(x[:0], index[:0], 2).shape == (2, 5)


def test_max_readout_starts_at_zero_and_then_moves_the_score(added_head, tmp_path):
    """``--sgs-max`` from shipped weights: the same scores until the new head learns, other scores
    once it has; the head round-trips through a checkpoint."""
    from rice_engine.nets.model import load_checkpoint, save_checkpoint

    a, b, _ = added_head("sgs_max")
    d = a.cfg.sgs_dim
    g = torch.Generator().manual_seed(1)
    v, e = torch.rand(6, d, generator=g), torch.rand(4, d, generator=g)
    ei = torch.tensor([[1, 2, 4, 5], [2, 1, 5, 4]])
    ng = torch.tensor([0, 0, 0, 1, 1, 1])
    with torch.no_grad():
        assert torch.equal(a.sgs(v, e, ei, ng, 2), b.sgs(v, e, ei, ng, 2))
        torch.nn.init.normal_(b.sgs.max_out[-1].weight, std=1.0)
        assert not torch.equal(a.sgs(v, e, ei, ng, 2), b.sgs(v, e, ei, ng, 2))
    save_checkpoint(b, tmp_path / "max.pt", half=False)
    c, _ = load_checkpoint(tmp_path / "max.pt")
    assert c.cfg.sgs_max and torch.equal(c.sgs.max_out[-1].weight, b.sgs.max_out[-1].weight)
