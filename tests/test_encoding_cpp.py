"""Parity of the fused C++/OpenMP hash-grid kernel with the pure-PyTorch reference."""

import pytest
import torch

from neuralsurf.encoding.cpp import hash_encode_cpu, load_extension
from neuralsurf.encoding.hashgrid import HashGrid, HashGridConfig, hash_encode


@pytest.fixture(scope="module")
def ext():
    module = load_extension()
    assert module is not None, "the C++ kernel must build on the test machine (g++, ninja)"
    return module


@pytest.mark.parametrize("n_points", [1, 7, 1001, 2100])
@pytest.mark.parametrize("features", [1, 2, 8])
@pytest.mark.parametrize("masked", [False, True])
def test_forward_and_table_gradient_match_the_reference(ext, n_points, features, masked):
    # log2 table 12: the first levels are dense, the finer ones hashed.
    cfg = HashGridConfig(levels=6, features=features, log2_table=12, min_res=4, max_res=96)
    grid = HashGrid(cfg)
    assert grid.dense.any() and not grid.dense.all()
    torch.nn.init.normal_(grid.table)
    gen = torch.Generator().manual_seed(n_points)
    x = torch.rand(n_points, 3, generator=gen) * 1.04 - 0.02  # a few taps just outside
    mask = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]) if masked else None
    args = (grid.table, grid.resolutions, grid.dense, grid.offsets, mask)
    ref = hash_encode(x, *args)
    out = hash_encode_cpu(x, *args)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    g = torch.randn(ref.shape, generator=gen)
    (g_ref,) = torch.autograd.grad(ref, grid.table, g)
    (g_out,) = torch.autograd.grad(out, grid.table, g)
    torch.testing.assert_close(g_out, g_ref, rtol=1e-5, atol=1e-5)
    if masked:
        first = sum(grid.rows[:3])  # the inactive levels' rows, the last ones
        assert torch.all(g_out[first:] == 0) and torch.all(out.reshape(n_points, 6, -1)[:, 3:] == 0)


def test_auto_backend_uses_the_reference_when_points_need_gradients(ext):
    grid = HashGrid(HashGridConfig(levels=3, features=2, log2_table=10, min_res=4, max_res=16))
    x = torch.rand(5, 3, requires_grad=True)
    (gx,) = torch.autograd.grad(grid(x).sum(), x, create_graph=True)
    assert gx.requires_grad  # twice differentiable: the reference path was taken
    with pytest.raises(ValueError, match="no gradient to the points"):
        HashGrid(HashGridConfig(3, 2, 10, 4, 16, backend="cpp"))(x)
