"""SDF derivatives (central 6-tap, tetrahedral 4-tap, autograd) on analytic functions, and the
geometric initialisation of the SDF network.

Orders (see ``neuralsurf.field.gradients``): ``central6`` gradient and Laplacian are O(eps^2);
``tetra4`` is exact for linear functions, its Laplacian is exact for every quadratic, and its
gradient errs by exactly ``eps/sqrt(3) * (f_yz, f_xz, f_xy)`` on a quadratic, so it is O(eps)
wherever mixed second derivatives are non-zero (the sphere's SDF, for one).
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from neuralsurf.encoding.hashgrid import HashGridConfig
from neuralsurf.field.gradients import sdf_derivatives
from neuralsurf.field.sdf import SDFConfig, SDFNetwork

R = 0.5


def as_field(f):
    """Wrap ``f(x) -> (P,)`` as a field returning (sdf, feature); the feature is 2 x."""

    def field(x: torch.Tensor, features: int | None = None):
        return f(x), 2.0 * x[:features]

    return field


def sphere(x: torch.Tensor) -> torch.Tensor:
    return x.norm(dim=-1) - R


def wavy(x: torch.Tensor) -> torch.Tensor:
    """Smooth, with non-zero mixed second and third derivatives."""
    a, b, c = x.unbind(-1)
    return torch.sin(1.3 * a) * torch.cos(0.7 * b) + a * b * c + torch.exp(0.5 * c) * a**2


def true_derivatives(f, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient (P, 3) and Laplacian (P,) by autograd, point by point."""
    grads, laps = [], []
    for p in x:
        grads.append(torch.autograd.functional.jacobian(lambda q: f(q[None])[0], p))
        laps.append(torch.autograd.functional.hessian(lambda q: f(q[None])[0], p).trace())
    return torch.stack(grads), torch.stack(laps)


def points(n: int = 64, r_min: float = 0.4, r_max: float = 1.0, seed: int = 0) -> torch.Tensor:
    """Random float64 points with r_min <= |x| <= r_max (away from the sphere's kink at 0)."""
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    r = r_min + (r_max - r_min) * torch.rand(n, 1, generator=g, dtype=torch.float64)
    return d * r


def errors(f, x, mode: str, eps: float) -> tuple[float, float]:
    """Max gradient error and max Laplacian error of ``mode`` at ``eps``."""
    grad, lap = true_derivatives(f, x)
    d = sdf_derivatives(as_field(f), x, mode, eps)
    return (d.gradient - grad).norm(dim=-1).max().item(), (d.laplacian - lap).abs().max().item()


@pytest.mark.parametrize("f", [sphere, wavy], ids=["sphere", "wavy"])
def test_central6_is_second_order(f):
    x = points()
    (g1, l1), (g2, l2) = errors(f, x, "central6", 1e-2), errors(f, x, "central6", 5e-3)
    assert 3.5 < g1 / g2 < 4.5
    assert 3.5 < l1 / l2 < 4.5
    assert g2 < 1e-4 and l2 < 1e-3


def test_central6_on_the_sphere_against_closed_form():
    x = points()
    r = x.norm(dim=-1)
    d = sdf_derivatives(as_field(sphere), x, "central6", 1e-3)
    torch.testing.assert_close(d.sdf, r - R, rtol=0, atol=1e-15)
    torch.testing.assert_close(d.gradient, x / r[:, None], rtol=0, atol=1e-5)
    torch.testing.assert_close(d.laplacian, 2.0 / r, rtol=0, atol=1e-4)
    # The feature belongs to the centre points, not to the taps.
    torch.testing.assert_close(d.feature, 2.0 * x, rtol=0, atol=0)


def test_tetra4_is_exact_for_linear_functions():
    a = torch.tensor([0.3, -1.7, 2.2], dtype=torch.float64)
    x = points()
    d = sdf_derivatives(as_field(lambda p: p @ a + 0.4), x, "tetra4", 1e-2)
    torch.testing.assert_close(d.gradient, a.expand_as(x), rtol=0, atol=1e-12)
    torch.testing.assert_close(
        d.laplacian, torch.zeros(len(x), dtype=torch.float64), atol=1e-9, rtol=0
    )


def quadratic(A: torch.Tensor, b: torch.Tensor):
    def f(x: torch.Tensor) -> torch.Tensor:
        return 0.5 * ((x @ A) * x).sum(-1) + x @ b + 0.1

    return f


def test_tetra4_on_quadratics():
    b = torch.tensor([0.5, -0.2, 0.9], dtype=torch.float64)
    x = points()
    eps = 1e-2
    # No mixed terms: gradient and Laplacian exact.
    diag = torch.diag(torch.tensor([1.5, -0.8, 2.4], dtype=torch.float64))
    d = sdf_derivatives(as_field(quadratic(diag, b)), x, "tetra4", eps)
    torch.testing.assert_close(d.gradient, x @ diag + b, rtol=0, atol=1e-12)
    torch.testing.assert_close(d.laplacian, torch.full_like(d.laplacian, 3.1), rtol=0, atol=1e-9)
    # Mixed terms: the Laplacian is still exact (sum_i v_i v_i^T = 4 I), the gradient is off by
    # h * (A_yz, A_xz, A_xy) with h = eps / sqrt(3): first order.
    A = torch.tensor([[1.5, 0.6, -0.4], [0.6, -0.8, 0.9], [-0.4, 0.9, 2.4]], dtype=torch.float64)
    d = sdf_derivatives(as_field(quadratic(A, b)), x, "tetra4", eps)
    bias = eps / math.sqrt(3.0) * torch.tensor([A[1, 2], A[0, 2], A[0, 1]], dtype=torch.float64)
    torch.testing.assert_close(d.gradient, x @ A + b + bias, rtol=0, atol=1e-12)
    torch.testing.assert_close(d.laplacian, torch.full_like(d.laplacian, 3.1), rtol=0, atol=1e-9)


@pytest.mark.parametrize("f", [sphere, wavy], ids=["sphere", "wavy"])
def test_tetra4_converges_at_least_linearly(f):
    x = points()
    (g1, l1), (g2, l2) = errors(f, x, "tetra4", 2e-2), errors(f, x, "tetra4", 1e-2)
    assert g1 / g2 > 1.8 and l1 / l2 > 1.8
    g3, l3 = errors(f, x, "tetra4", 1e-3)
    assert g3 < 2e-3
    assert l3 < 2e-2


def test_tetra4_sphere_gradient_error_is_first_order_not_better():
    """Documented behaviour: the tetrahedron's third moment makes the sphere gradient O(eps)."""
    x = points()
    g1, _ = errors(sphere, x, "tetra4", 2e-2)
    g2, _ = errors(sphere, x, "tetra4", 1e-2)
    assert 1.8 < g1 / g2 < 2.2


@pytest.mark.parametrize("f", [sphere, wavy], ids=["sphere", "wavy"])
def test_analytical_matches_autograd_truth(f):
    x = points(32)
    grad, lap = true_derivatives(f, x)
    d = sdf_derivatives(as_field(f), x, "analytical", eps=1.0)  # eps is unused
    torch.testing.assert_close(d.gradient.detach(), grad, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(d.laplacian.detach(), lap, rtol=1e-10, atol=1e-12)
    if f is sphere:
        r = x.norm(dim=-1)
        torch.testing.assert_close(d.gradient.detach(), x / r[:, None])
        torch.testing.assert_close(d.laplacian.detach(), 2.0 / r)


def test_analytical_gradient_is_differentiable():
    """The eikonal loss backpropagates through the autograd gradient (create_graph)."""
    w = torch.tensor([1.0, 2.0, -0.5], dtype=torch.float64, requires_grad=True)

    def field(x):
        return (x * w).sum(-1) ** 2, x

    x = points(8)
    d = sdf_derivatives(field, x, "analytical", eps=1.0, laplacian=False)
    ((d.gradient.norm(dim=-1) - 1) ** 2).mean().backward()
    assert w.grad is not None and w.grad.abs().sum() > 0


@pytest.mark.parametrize("mode", ["central6", "tetra4", "analytical"])
def test_laplacian_is_optional(mode):
    d = sdf_derivatives(as_field(sphere), points(4), mode, 1e-3, laplacian=False)
    assert d.laplacian is None
    assert d.gradient.shape == (4, 3) and d.sdf.shape == (4,) and d.feature.shape == (4, 3)


def test_unknown_mode_is_rejected():
    with pytest.raises(ValueError, match="unknown gradient mode"):
        sdf_derivatives(as_field(sphere), points(2), "sobel", 1e-3)


# -- geometric initialisation --------------------------------------------------------------


def ball(n: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    return d * torch.rand(n, 1, generator=g) ** (1 / 3)


SMALL_GRID = HashGridConfig(
    levels=6, features=2, log2_table=14, min_res=8, max_res=128, backend="torch"
)
# The initial SDF is |x| - 0.5 only up to the random-feature error (std ~ |x| sqrt(2/width))
# and the softplus offset (sqrt(pi width) ln2 / beta at the origin, the same in the official
# NeuS init), so the bounds below are for width 256 and looser for the deep NeuS network.
INIT_CASES = {
    "hashgrid": (SDFConfig(grid=SMALL_GRID, hidden=256, layers=1, feature_dim=16), 0.1),
    "fourier": (
        SDFConfig(encoding="fourier", fourier_freqs=6, hidden=256, layers=8, skips=(4,)),
        0.15,
    ),
}


def zero_crossing_radius(net: SDFNetwork, n_dirs: int = 64) -> torch.Tensor:
    """Radius of the first sign change of the SDF along rays from the origin: (n_dirs,)."""
    g = torch.Generator().manual_seed(2)
    d = torch.nn.functional.normalize(torch.randn(n_dirs, 3, generator=g), dim=-1)
    t = torch.linspace(0.0, 1.0, 201)
    with torch.no_grad():
        s = net.sdf((d[:, None] * t[None, :, None]).reshape(-1, 3)).reshape(n_dirs, -1)
    if net.cfg.inside_out:
        s = -s
    return t[(s >= 0).float().argmax(1)]


@pytest.mark.parametrize("name", list(INIT_CASES))
@pytest.mark.parametrize("inside_out", [False, True], ids=["outside-in", "inside-out"])
def test_geometric_init_is_a_sphere(name, inside_out):
    cfg, bound = INIT_CASES[name]
    cfg = dataclasses.replace(cfg, inside_out=inside_out)
    torch.manual_seed(0)
    net = SDFNetwork(cfg)
    x = ball(2048)
    r = x.norm(dim=-1)
    with torch.no_grad():
        sdf, feature = net(x)
    assert sdf.shape == (2048,) and feature.shape == (2048, cfg.feature_dim)
    sign = -1.0 if inside_out else 1.0
    assert (sdf - sign * (r - 0.5)).abs().mean() < bound
    assert torch.all(sign * sdf[r < 0.2] < 0) and torch.all(sign * sdf[r > 0.8] > 0)
    radius = zero_crossing_radius(net)
    assert abs(radius.mean().item() - 0.5) < 0.08 and radius.min() > 0.3


@pytest.mark.parametrize("name", list(INIT_CASES))
def test_inside_out_flips_the_sign(name):
    cfg, _ = INIT_CASES[name]
    x = ball(512)
    with torch.no_grad():
        torch.manual_seed(0)
        out = SDFNetwork(cfg).sdf(x)
        torch.manual_seed(0)
        inside = SDFNetwork(dataclasses.replace(cfg, inside_out=True)).sdf(x)
    # Same random draws; only the last layer's mean weight and bias change sign.
    torch.testing.assert_close(inside, -out, rtol=0, atol=1e-2)


def test_geometric_init_ignores_the_encoding():
    """The encoding's first-layer columns start at zero: the initial SDF depends on xyz only."""
    torch.manual_seed(0)
    net = SDFNetwork(INIT_CASES["hashgrid"][0])
    with torch.no_grad():
        net.grid.table.uniform_(-1.0, 1.0)
    x = ball(64)
    mask = torch.zeros(SMALL_GRID.levels)
    with torch.no_grad():
        torch.testing.assert_close(net.sdf(x), net.sdf(x, mask), rtol=0, atol=0)


@pytest.mark.parametrize("encoding", ["hashgrid", "fourier"])
def test_feature_of_the_first_points_only_matches_the_full_forward_and_backward(encoding):
    """``forward(x, features=n)``: the SDF of every point and the feature of the first n, as
    the full forward gives them, with the same parameter gradients (the taps' shortcut)."""
    cfg = INIT_CASES[encoding][0]
    torch.manual_seed(0)
    net = SDFNetwork(cfg).double()  # float64: the same arithmetic, so tight tolerances
    with torch.no_grad():  # leave the initialisation, so every column of the last layer counts
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    x, n = ball(50).double(), 10

    def loss_and_grads(sdf, feat):
        loss = (sdf**2).sum() + (feat.sin() * torch.arange(feat.shape[1])).sum()
        grads = torch.autograd.grad(loss, list(net.parameters()), allow_unused=True)
        return loss, grads

    sdf_full, feat_full = net(x)
    sdf_part, feat_part = net(x, features=n)
    assert feat_part.shape == (n, cfg.feature_dim)
    torch.testing.assert_close(sdf_part, sdf_full, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(feat_part, feat_full[:n], rtol=1e-12, atol=1e-12)
    loss_full, grads_full = loss_and_grads(sdf_full, feat_full[:n])
    loss_part, grads_part = loss_and_grads(sdf_part, feat_part)
    torch.testing.assert_close(loss_part, loss_full, rtol=1e-12, atol=1e-12)
    for a, b in zip(grads_part, grads_full, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
