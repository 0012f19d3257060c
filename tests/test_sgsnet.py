"""SGS-Net's segment mean: the dense (CUDA) and index_add_ (CPU) forms agree."""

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
