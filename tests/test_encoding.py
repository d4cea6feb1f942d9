"""Hash encoding: dense and hashed indexing, trilinear interpolation, level masking, autograd.

Everything here runs the pure-PyTorch reference (``backend="torch"``), which is what native
kernels are compared against.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from neuralsurf.encoding.hashgrid import (
    HashGrid,
    HashGridConfig,
    growth_factor,
    hash_encode,
    level_resolutions,
)

# Resolutions 4, 8, 16, 32; with T = 2^12 = 4096 the levels 4 (125 vertices) and
# 8 (729) are dense, 16 (4913) and 32 are hashed.
CFG = HashGridConfig(
    levels=4, features=2, log2_table=12, min_res=4, max_res=32, init_scale=1.0, backend="torch"
)


def grid(cfg: HashGridConfig = CFG, dtype=torch.float64, seed: int = 0) -> HashGrid:
    torch.manual_seed(seed)
    return HashGrid(cfg).to(dtype)


def vertices(res: int, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """All (res+1)^3 vertices of a level: integer coordinates (V, 3) and points in [0,1]^3."""
    ax = torch.arange(res + 1)
    ijk = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    return ijk, ijk.to(dtype) / res


def dense_index(ijk: torch.Tensor, res: int) -> torch.Tensor:
    return ijk[:, 0] + (res + 1) * (ijk[:, 1] + (res + 1) * ijk[:, 2])


def level_features(out: torch.Tensor, level: int, features: int) -> torch.Tensor:
    return out[:, level * features : (level + 1) * features]


def test_resolutions_and_dense_flags():
    g = grid()
    assert g.resolutions.tolist() == [4, 8, 16, 32]
    assert g.dense.tolist() == [True, True, False, False]
    assert growth_factor(CFG) == pytest.approx(2.0)


@pytest.mark.parametrize(
    "cfg",
    [HashGridConfig(12, 2, 19, 16, 512), HashGridConfig(16, 8, 22, 32, 2048), CFG],
    ids=["fast", "official", "tiny"],
)
def test_resolutions_span_min_to_max(cfg):
    res = level_resolutions(cfg)
    assert len(res) == cfg.levels
    assert res[0] == cfg.min_res and res[-1] == cfg.max_res
    assert all(a < b for a, b in zip(res[:-1], res[1:], strict=True))


def test_output_shape_and_dtype():
    g = grid(dtype=torch.float32)
    out = g(torch.rand(37, 3))
    assert out.shape == (37, CFG.levels * CFG.features) == (37, g.out_dim)
    assert out.dtype == torch.float32


@pytest.mark.parametrize("level", [0, 1])
def test_dense_levels_give_every_vertex_its_own_row(level):
    g = grid()
    res = int(g.resolutions[level])
    assert (res + 1) ** 3 <= 2**CFG.log2_table
    ijk, x = vertices(res)
    feats = level_features(g(x), level, CFG.features)
    # At a vertex the interpolation weights are one-hot: the row of the dense index.
    expected = g.level(level)[dense_index(ijk, res)]
    torch.testing.assert_close(feats, expected.detach(), rtol=0, atol=1e-12)
    assert torch.unique(feats.detach(), dim=0).shape[0] == (res + 1) ** 3


def test_hashed_levels_use_the_instant_ngp_hash():
    g = grid()
    table_size = 2**CFG.log2_table
    for level in (2, 3):
        res = int(g.resolutions[level])
        ijk, x = vertices(res)
        i, j, k = (ijk[:, c].numpy().astype(np.uint64) for c in range(3))
        with np.errstate(over="ignore"):  # uint32 wrap-around, as in Instant-NGP
            h = (i * np.uint64(1)) ^ (j * np.uint64(2654435761)) ^ (k * np.uint64(805459861))
        rows = torch.from_numpy(
            ((h & np.uint64(0xFFFFFFFF)) % np.uint64(table_size)).astype(np.int64)
        )
        feats = level_features(g(x), level, CFG.features)
        torch.testing.assert_close(feats, g.level(level)[rows].detach(), rtol=0, atol=1e-12)


def test_trilinear_interpolation_reproduces_a_linear_table():
    g = grid()
    a = torch.tensor([[0.7, -1.3], [2.0, 0.4], [-0.5, 1.1]], dtype=torch.float64)  # (3, F)
    b = torch.tensor([0.25, -2.0], dtype=torch.float64)
    with torch.no_grad():
        for level in (0, 1):
            res = int(g.resolutions[level])
            ijk, xv = vertices(res)
            g.level(level)[dense_index(ijk, res)] = xv @ a + b
    x = torch.rand(500, 3, dtype=torch.float64)
    x = torch.cat([x, torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.0, 0.5]])])
    out = g(x).detach()
    for level in (0, 1):
        torch.testing.assert_close(
            level_features(out, level, CFG.features), x @ a + b, rtol=0, atol=1e-12
        )


def test_inactive_levels_have_zero_features_and_zero_table_gradient():
    g = grid(dtype=torch.float32)
    mask = torch.tensor([1.0, 1.0, 0.0, 0.0])
    x = torch.rand(200, 3)
    out = g(x, mask)
    active = 2 * CFG.features
    assert torch.all(out[:, active:] == 0)
    torch.testing.assert_close(out[:, :active], g(x)[:, :active], rtol=0, atol=0)
    out.sum().backward()
    start = sum(g.rows[:2])  # the inactive levels' rows, end to end after the active ones'
    grad = g.table.grad
    assert torch.all(grad[start:] == 0)
    assert grad[: g.rows[0]].abs().sum() > 0 and grad[g.rows[0] : start].abs().sum() > 0


def test_mask_of_ones_equals_no_mask():
    g = grid(dtype=torch.float32)
    x = torch.rand(50, 3)
    torch.testing.assert_close(g(x, torch.ones(CFG.levels)), g(x), rtol=0, atol=0)


def interior_points(n: int, res_list: list[int], margin: float = 1e-3) -> torch.Tensor:
    """Random points at least ``margin`` cells away from every cell face of every level."""
    pts = []
    gen = torch.Generator().manual_seed(3)
    while sum(len(p) for p in pts) < n:
        x = torch.rand(4 * n, 3, dtype=torch.float64, generator=gen) * 0.9 + 0.05
        ok = torch.ones(len(x), dtype=torch.bool)
        for r in res_list:
            f = (x * r).frac()
            ok &= ((f > margin) & (f < 1 - margin)).all(-1)
        pts.append(x[ok])
    return torch.cat(pts)[:n]


def test_double_backward_matches_finite_differences():
    g = grid()
    res = g.resolutions.tolist()
    x = interior_points(16, res).requires_grad_(True)
    c = torch.randn(1, g.out_dim, dtype=torch.float64)
    v = torch.randn(16, 3, dtype=torch.float64)

    def s(pts: torch.Tensor) -> torch.Tensor:  # scalar per point
        return (g(pts) * c).sum(-1)

    (grad,) = torch.autograd.grad(s(x).sum(), x, create_graph=True)
    (grad * v).sum().backward()  # the analytical eikonal path: reaches x and the table

    h = 1e-6
    eye = torch.eye(3, dtype=torch.float64)
    with torch.no_grad():
        fd = torch.stack([(s(x + h * e) - s(x - h * e)) / (2 * h) for e in eye], -1)
    torch.testing.assert_close(grad.detach(), fd, rtol=1e-6, atol=1e-7)

    # x.grad = H v; inside a cell the encoding is multilinear, so central differences of the
    # analytical gradient are exact up to rounding.
    def gv(pts: torch.Tensor) -> torch.Tensor:
        p = pts.detach().requires_grad_(True)
        (gp,) = torch.autograd.grad(s(p).sum(), p)
        return (gp * v).sum()

    hv = torch.zeros_like(x)
    for p in range(x.shape[0]):
        for k in range(3):
            xp, xm = x.detach().clone(), x.detach().clone()
            xp[p, k] += h
            xm[p, k] -= h
            hv[p, k] = (gv(xp) - gv(xm)) / (2 * h)
    torch.testing.assert_close(x.grad, hv, rtol=1e-5, atol=1e-6)
    assert g.table.grad is not None and g.table.grad.abs().sum() > 0


def test_gradgradcheck_small_grid():
    cfg = HashGridConfig(2, 2, 6, 2, 3, init_scale=1.0, backend="torch")
    g = grid(cfg)
    x = interior_points(4, g.resolutions.tolist(), margin=1e-2).requires_grad_(True)
    table = g.table.detach().clone().requires_grad_(True)

    def f(pts, tab):
        return hash_encode(pts, tab, g.resolutions, g.dense, g.offsets)

    assert torch.autograd.gradcheck(f, (x, table), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradgradcheck(f, (x, table), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_points_on_the_upper_faces_stay_in_range(dtype):
    g = grid(dtype=dtype)
    x = torch.tensor(
        [[1.0, 1.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5], [1.0, 0.3, 1.0], [0.0, 0.0, 0.0]],
        dtype=dtype,
    )
    out = g(x)  # an index past a table would raise here
    assert torch.isfinite(out).all()
    for level in (0, 1):  # dense: the corner (1,1,1) is the last vertex
        res = int(g.resolutions[level])
        last = g.level(level)[(res + 1) ** 3 - 1]
        torch.testing.assert_close(level_features(out, level, CFG.features)[0], last)
    # Finite-difference taps just outside the cube extrapolate the boundary cell.
    taps = torch.tensor([[1.0 + 1e-3, 0.5, 0.5], [-1e-3, 0.5, 1.0 + 1e-3]], dtype=dtype)
    assert torch.isfinite(g(taps)).all()


def test_unknown_backend_is_rejected():
    g = HashGrid(HashGridConfig(2, 2, 6, 2, 3, backend="torch"))
    g.cfg.backend = "cuda-magic"
    with pytest.raises(ValueError, match="unknown hash-grid backend"):
        g(torch.rand(3, 3))
