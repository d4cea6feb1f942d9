"""NeuS rendering math on hand-computed cases, and rendering rays through small models."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from builders import SAMPLING, sphere_model, state, tiny_model

from neuralsurf.field.model import ModelConfig, NeuralSurface
from neuralsurf.render.image import render_view
from neuralsurf.render.neus import (
    neus_alpha,
    sample_pdf,
    sphere_intersection,
    upsample_alpha,
    weights_from_alpha,
)
from neuralsurf.render.occupancy import OccupancyGrid
from neuralsurf.render.renderer import (
    FieldState,
    SamplingConfig,
    background_depths,
    distortion,
    render_rays,
)
from neuralsurf.settings.schedules import ScheduleConfig
from neuralsurf.train.losses import step_loss


def alpha_from_ends(sdf_ends: torch.Tensor, inv_s: float) -> torch.Tensor:
    """NeuS alpha of sections whose end SDF values are known exactly, with the renderer's 1e-5
    stabiliser. sdf_ends: (R, S+1) -> (R, S)."""
    prev_cdf = torch.sigmoid(sdf_ends[:, :-1] * inv_s)
    next_cdf = torch.sigmoid(sdf_ends[:, 1:] * inv_s)
    return ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)


def plane_sections(t0: float, n: int, t_max: float = 1.0):
    """Sections of [0, t_max] and the SDF f(t) = t0 - t of a plane seen head-on."""
    edges = torch.linspace(0.0, t_max, n + 1, dtype=torch.float64)[None]
    delta = edges[:, 1:] - edges[:, :-1]
    mid = edges[:, :-1] + 0.5 * delta
    return edges, mid, delta


# -- alpha, weights, transmittance ---------------------------------------------------------


def test_plane_alpha_matches_the_closed_form():
    t0, inv_s = 0.6, 8.0
    edges, mid, delta = plane_sections(t0, 40)
    alpha = neus_alpha(t0 - mid, -torch.ones_like(mid), delta, inv_s, cos_anneal_ratio=1.0)
    f_in, f_out = t0 - edges[:, :-1], t0 - edges[:, 1:]  # SDF at section entry and exit
    phi_in, phi_out = torch.sigmoid(inv_s * f_in), torch.sigmoid(inv_s * f_out)
    closed = (phi_in - phi_out) / phi_in
    # The 1e-5 stabiliser shifts alpha by at most 1e-5 / Phi(f_in) (Phi >= 0.047 here).
    torch.testing.assert_close(alpha, closed, rtol=0, atol=3e-4)
    torch.testing.assert_close(alpha, alpha_from_ends(t0 - edges, inv_s), rtol=0, atol=1e-12)
    assert torch.all(alpha >= 0) and torch.all(alpha <= 1)


@pytest.mark.parametrize(
    "cos, ratio, slope",
    [(-1.0, 0.0, -1.0), (0.0, 0.0, -0.5), (0.0, 1.0, 0.0), (-0.5, 0.5, -0.625), (0.8, 1.0, 0.0)],
)
def test_cos_annealing(cos, ratio, slope):
    """Section ends are f_mid -/+ slope' * delta / 2 with the relaxed slope
    -(relu(1/2 - cos/2) (1 - r) + relu(-cos) r)."""
    sdf = torch.tensor([[0.3, 0.05, -0.02, -0.2]], dtype=torch.float64)
    delta = torch.full_like(sdf, 0.04)
    alpha = neus_alpha(sdf, torch.full_like(sdf, cos), delta, 30.0, ratio)
    prev, nxt = sdf - slope * delta / 2, sdf + slope * delta / 2
    p, n = torch.sigmoid(30.0 * prev), torch.sigmoid(30.0 * nxt)
    expected = ((p - n + 1e-5) / (p + 1e-5)).clamp(0, 1)
    torch.testing.assert_close(alpha, expected, rtol=0, atol=1e-12)


def test_plane_weights_peak_at_the_plane():
    t0, inv_s = 0.537, 500.0
    edges, mid, delta = plane_sections(t0, 100)
    alpha = neus_alpha(t0 - mid, -torch.ones_like(mid), delta, inv_s)
    w, trans = weights_from_alpha(alpha)
    assert int(w.argmax()) == 53  # the section [0.53, 0.54] holds the plane
    assert abs(w.sum().item() - 1.0) < 1e-2
    assert abs((w * mid).sum().item() - t0) < 0.01
    assert trans.shape == (1, 101) and trans[0, 0] == 1
    assert trans[0, -1] < 1e-6


def test_weights_and_transmittance_of_known_alphas():
    alpha = torch.tensor([[0.0, 0.5, 0.0, 0.25, 1.0, 0.3], [0.1] * 6], dtype=torch.float64)
    w, trans = weights_from_alpha(alpha)
    t_expected = torch.tensor(
        [[1.0, 1.0, 0.5, 0.5, 0.375, 0.0, 0.0], [0.9**k for k in range(7)]], dtype=torch.float64
    )
    torch.testing.assert_close(trans, t_expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(w, alpha * t_expected[:, :-1], rtol=0, atol=1e-6)


@pytest.mark.parametrize("case", ["known", "plane", "transparent"])
def test_light_is_conserved(case):
    """T_0 = 1 >= T_1 >= ... and sum_i w_i + T_S = 1: a ray never gains light. With alpha = 0
    everywhere T stays exactly 1 and every weight is 0."""
    if case == "known":
        alpha = torch.tensor([[0.0, 0.5, 0.0, 0.25, 1.0, 0.3], [0.1] * 6], dtype=torch.float64)
    elif case == "plane":
        edges, mid, delta = plane_sections(0.537, 100)
        alpha = neus_alpha(0.537 - mid, -torch.ones_like(mid), delta, 500.0)
    else:
        alpha = torch.zeros(3, 64, dtype=torch.float64)
    w, trans = weights_from_alpha(alpha)
    assert torch.all(trans[:, 0] == 1)
    assert torch.all(trans[:, 1:] <= trans[:, :-1]), "transmittance grows along the ray"
    assert torch.all(w.sum(-1) <= 1.0 + 1e-12), f"weights sum to {w.sum(-1).max().item()!r}"
    torch.testing.assert_close(
        w.sum(-1) + trans[:, -1], torch.ones(len(alpha), dtype=torch.float64), rtol=0, atol=1e-12
    )
    if case == "transparent":
        assert torch.all(w == 0) and torch.all(trans == 1)


def test_upsample_alpha_on_a_plane_and_a_receding_surface():
    z = torch.linspace(0.0, 1.0, 33)[None]
    t0, inv_s = 0.41, 64.0
    torch.testing.assert_close(
        upsample_alpha(z, t0 - z, inv_s), alpha_from_ends(t0 - z, inv_s), atol=1e-6, rtol=0
    )
    # Outside and moving away from a surface (SDF growing): the slope is clamped to 0, so the
    # sampler sees nothing there.
    assert upsample_alpha(z, z + 0.05, inv_s).max() < 1e-4


# -- ray-sphere intersection ---------------------------------------------------------------


def test_sphere_intersection_by_hand():
    o = torch.tensor([[0.0, 0.0, -3.0], [0.0, 2.0, -3.0], [0.0, 0.0, 0.5], [0.0, 0.0, 3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    near, far, hit = sphere_intersection(o, d)
    assert hit.tolist() == [True, False, True, False]  # hit, miss, inside, sphere behind
    torch.testing.assert_close(near[[0, 2]], torch.tensor([2.0, 0.0]))
    torch.testing.assert_close(far[[0, 2]], torch.tensor([4.0, 0.5]))
    assert near[1] == far[1]
    # Oblique: from (0, 0.6, -3) along +z the chord has half-length 0.8.
    near, far, hit = sphere_intersection(torch.tensor([[0.0, 0.6, -3.0]]), d[:1])
    torch.testing.assert_close(torch.stack([near, far], -1), torch.tensor([[2.2, 3.8]]))
    near, far, hit = sphere_intersection(o[:1], d[:1], radius=2.0)
    torch.testing.assert_close(torch.stack([near, far], -1), torch.tensor([[1.0, 5.0]]))


# -- importance sampling -------------------------------------------------------------------


@pytest.mark.parametrize("deterministic", [True, False])
def test_sample_pdf_follows_the_weights(deterministic):
    torch.manual_seed(0)
    bins = torch.linspace(0.0, 1.0, 11).expand(2, 11).contiguous()
    weights = torch.zeros(2, 10)
    weights[0, 6] = 1.0
    weights[1, 2], weights[1, 7] = 0.25, 0.75
    n = 40 if deterministic else 4000
    s = sample_pdf(bins, weights, n, deterministic)
    assert s.shape == (2, n)
    assert torch.all((s[0] >= 0.6) & (s[0] <= 0.7))
    in2 = ((s[1] >= 0.2) & (s[1] <= 0.3)).float().mean()
    in7 = ((s[1] >= 0.7) & (s[1] <= 0.8)).float().mean()
    assert abs(in2 - 0.25) < 0.03 and abs(in7 - 0.75) < 0.03 and in2 + in7 > 0.99
    if deterministic:
        assert torch.all(s[:, 1:] >= s[:, :-1])


def test_sample_pdf_with_uniform_weights_is_uniform():
    bins = torch.linspace(2.0, 4.0, 9)[None]
    s = sample_pdf(bins, torch.ones(1, 8), 8, deterministic=True)
    torch.testing.assert_close(s, torch.linspace(2.125, 3.875, 8)[None], atol=1e-4, rtol=0)


# -- rendering through models --------------------------------------------------------------

N_SAMPLES = 16 + 2 * 8
BG = torch.tensor([0.2, 0.4, 0.9])


def rays() -> tuple[torch.Tensor, torch.Tensor]:
    """Through the centre, off-centre, a miss, and from inside the sphere."""
    o = torch.tensor([[0.0, 0.0, -3.0], [0.1, 0.2, -3.0], [0.0, 2.0, -3.0], [0.0, 0.0, 0.8]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    return o, d


def check_shapes(out, n_rays: int, n_samples: int) -> None:
    assert out.rgb.shape == (n_rays, 3) and out.normal.shape == (n_rays, 3)
    assert out.depth.shape == (n_rays,) and out.opacity.shape == (n_rays,)
    assert out.weights.shape == (n_rays, n_samples)
    assert out.gradient.shape == (n_rays, n_samples, 3)
    assert out.valid.shape == (n_rays, n_samples) and out.valid.dtype == torch.bool
    assert torch.equal(out.ray_index, torch.arange(n_rays))  # no occupancy: every ray sampled
    for t in (out.rgb, out.depth, out.normal, out.opacity, out.weights, out.gradient):
        assert torch.isfinite(t).all()
    # (Light conservation itself is checked exactly in test_light_is_conserved.)
    assert torch.all(out.opacity >= 0) and torch.all(out.opacity <= 1 + 1e-5)
    assert torch.all(out.rgb >= 0) and torch.all(out.rgb <= 1 + 1e-5)


def test_render_an_analytic_sphere():
    o, d = rays()
    out = render_rays(sphere_model(), o, d, state(eps=1e-3), SAMPLING, BG, perturb=False)
    check_shapes(out, 4, N_SAMPLES)
    assert out.laplacian.shape == (4, N_SAMPLES)
    assert out.valid[:, 0].tolist() == [True, True, False, True]
    # Centre ray: surface at t = 3 - 0.5, normal facing the camera.
    assert abs(out.depth[0].item() - 2.5) < 0.02
    off_centre = 3.0 - (0.25 - 0.05) ** 0.5
    assert abs(out.depth[1].item() - off_centre) < 0.02
    assert out.opacity[:2].min() > 0.99 and out.opacity[2] == 0
    torch.testing.assert_close(out.normal[0], torch.tensor([0.0, 0.0, -1.0]), atol=0.02, rtol=0)
    # The analytic SDF is an exact distance: unit gradients where the weights are.
    g = out.gradient.norm(dim=-1)[out.weights > 0.01]
    assert len(g) > 0
    torch.testing.assert_close(g, torch.ones_like(g), atol=0.01, rtol=0)


def test_missed_ray_shows_exactly_the_background():
    o, d = rays()
    out = render_rays(sphere_model(), o, d, state(), SAMPLING, BG, perturb=False)
    assert out.opacity[2] == 0
    assert torch.equal(out.rgb[2], BG), f"{out.rgb[2].tolist()} != {BG.tolist()}"


@pytest.mark.parametrize("mode", ["tetra4", "central6", "analytical"])
def test_render_rays_on_a_tiny_model(mode):
    model = tiny_model()
    with torch.no_grad():  # the geometric init silences the encoding; wake it up
        model.sdf.linears[0].weight[:, 3:].normal_(0.0, 0.1)
    o, d = rays()
    out = render_rays(model, o, d, state(mode), SAMPLING, BG, perturb=True)
    check_shapes(out, 4, N_SAMPLES)
    assert out.laplacian.shape == (4, N_SAMPLES)
    assert out.opacity[2] == 0
    torch.testing.assert_close(out.rgb[2], BG)
    loss = (
        out.rgb.sum() + ((out.gradient.norm(dim=-1) - 1) ** 2).mean() + out.laplacian.abs().mean()
    )
    loss.backward()
    assert model.sdf.grid.table.grad.abs().sum() > 0
    assert model.variance.grad is not None
    assert all(p.grad is not None for p in model.color.parameters())


def test_zero_importance_samples_is_no_importance_sampling():
    """``importance=0`` with rounds left on renders the coarse samples alone, as
    ``importance_rounds=0`` does (it divided by zero in the inverse-CDF sampling)."""
    model = tiny_model()
    o, d = rays()
    rounds_off = SamplingConfig(coarse=16, importance_rounds=0, importance=8)
    none_per_round = SamplingConfig(coarse=16, importance_rounds=2, importance=0)
    a = render_rays(model, o, d, state(), rounds_off, BG, perturb=False)
    b = render_rays(model, o, d, state(), none_per_round, BG, perturb=False)
    torch.testing.assert_close(b.rgb, a.rgb, rtol=0, atol=0)


def test_render_without_laplacian_and_with_appearance():
    model = tiny_model(appearance=4)
    o, d = rays()
    idx = torch.tensor([0, 2, 1, 0])
    out = render_rays(
        model, o, d, state(), SAMPLING, BG, image_index=idx, perturb=False, laplacian=False
    )
    check_shapes(out, 4, N_SAMPLES)
    assert out.laplacian is None


def test_render_with_the_background_network():
    model = tiny_model(background=True)
    o, d = rays()
    out = render_rays(model, o, d, state(), SAMPLING, BG, perturb=True)
    check_shapes(out, 4, N_SAMPLES)
    # A miss sees only the background network (not the fixed colour).
    with torch.no_grad():
        again = render_rays(model, o, d, state(), SAMPLING, None, perturb=False)
    assert not torch.allclose(again.rgb[2], BG)
    torch.testing.assert_close(out.rgb[2], again.rgb[2], atol=0.05, rtol=0)
    out.rgb.sum().backward()
    assert all(p.grad is not None for p in model.background.parameters())


def test_background_samples_beyond_the_sphere_are_even_in_disparity():
    """A ray that leaves the sphere: NeRF++'s samples, 1/|x| at the stratum centres from 1 to
    0, all beyond the exit."""
    o, d = torch.tensor([[0.0, 0.3, -3.0]]), torch.tensor([[0.0, 0.0, 1.0]])
    near, far, hit = sphere_intersection(o, d)
    t = background_depths(o, d, far, 16, None)
    disparity = 1.0 / (o + d * t[..., None]).norm(dim=-1)
    expected = 1.0 - (torch.arange(16) + 0.5) / 16
    torch.testing.assert_close(disparity[0], expected, rtol=0, atol=1e-5)
    assert bool(hit[0]) and torch.all(t >= far[0])


def test_background_samples_of_a_missed_ray_come_closer_then_recede():
    """A ray that misses the sphere (closest approach 1.5 at depth 3) is sampled from the
    camera on: its disparity rises from 1/|camera| to 1/1.5 and falls to 0 in equal steps,
    and no sample lies at a radius the ray never reaches (they were put at the camera)."""
    o, d = torch.tensor([[0.0, 1.5, -3.0]]), torch.tensor([[0.0, 0.0, 1.0]])
    t = background_depths(o, d, torch.zeros(1), 32, None)[0]
    radius = (o + d * t[:, None]).norm(dim=-1)
    assert torch.all(t[1:] > t[:-1]) and t[0] >= 0
    assert radius.min() >= 1.5 - 1e-5
    path = (1.0 / 1.5 - 1.0 / o.norm()) + 1.0 / 1.5  # disparity there and back
    s = 1.0 / radius
    steps = torch.where(t[1:] <= 3.0, s[1:] - s[:-1], s[:-1] - s[1:])
    crossing = int((t <= 3.0).sum()) - 1  # the step over the closest approach
    steps = torch.cat([steps[:crossing], steps[crossing + 1 :]])
    torch.testing.assert_close(steps, torch.full_like(steps, path / 32), rtol=0, atol=1e-5)
    assert 8 <= int((t < 3.0).sum()) <= 14  # about 0.37 / 1.03 of the samples in front of it


class Wall(torch.nn.Module):
    """Scenery outside the unit sphere: a red slab across -2.5 < z < -0.5 and a blue backdrop
    beyond z = 5."""

    def forward(self, x: torch.Tensor, view_dir: torch.Tensor):
        wall = (x[:, 2] + 1.5).abs() < 1.0
        density = 200.0 * wall + 1.0 * (x[:, 2] > 5.0)
        rgb = torch.zeros_like(x)
        rgb[:, 0], rgb[:, 2] = wall.to(x), (~wall).to(x)
        return density, rgb


@pytest.mark.parametrize("perturb", [False, True])
def test_scenery_in_front_of_a_missed_rays_closest_approach_is_drawn(perturb):
    """A ray passing 1.5 from the centre meets a slab at depths 0.5 to 2.5, before its closest
    approach (depth 3): with 8 samples it shows the slab, not the backdrop behind."""
    model = tiny_model(background=True)
    model.background = Wall()
    o, d = torch.tensor([[0.0, 1.5, -3.0]]), torch.tensor([[0.0, 0.0, 1.0]])
    out = render_rays(model, o, d, state(), SAMPLING, None, perturb=perturb)
    assert out.opacity[0] == 0
    torch.testing.assert_close(out.rgb[0], torch.tensor([1.0, 0.0, 0.0]), rtol=0, atol=1e-3)


class Counting(torch.nn.Module):
    """A background network that counts the points it is asked for."""

    def __init__(self, inner: torch.nn.Module):
        super().__init__()
        self.inner, self.points = inner, 0

    def forward(self, x: torch.Tensor, view_dir: torch.Tensor):
        self.points += x.shape[0]
        return self.inner(x, view_dir)


def test_the_background_behind_an_opaque_object_is_not_evaluated():
    """``background_cutoff``: rays the sphere hides (transmittance ~1e-5) get no background
    samples; every ray's colour stays within the cutoff of the full render, the others' alike,
    and the background still receives its gradients from the rays it shows."""
    model, scenery = sphere_model(), tiny_model(background=True)
    background = scenery.background
    model.background = Counting(background)
    model.cfg.background = scenery.cfg.background
    y = torch.linspace(-0.9, 0.9, 16)
    o = torch.stack([torch.zeros(16), y, torch.full((16,), -3.0)], -1)
    d = torch.tensor([[0.0, 0.0, 1.0]]).expand(16, 3)
    hidden = y.abs() < 0.45  # these rays cross the opaque sphere of radius 0.5
    full = render_rays(
        model, o, d, state(eps=1e-3), SAMPLING, None, perturb=True, ray_keys=torch.arange(16)
    )
    all_points, model.background.points = model.background.points, 0
    cut = dataclasses.replace(SAMPLING, background_cutoff=1e-3)
    part = render_rays(
        model, o, d, state(eps=1e-3), cut, None, perturb=True, ray_keys=torch.arange(16)
    )
    samples = model.cfg.background.samples
    assert all_points == 16 * samples
    assert model.background.points == int((~hidden).sum()) * samples
    assert torch.all(1.0 - full.opacity[hidden] < 1e-3)
    torch.testing.assert_close(part.rgb, full.rgb, rtol=0, atol=1e-3)
    torch.testing.assert_close(part.rgb[~hidden], full.rgb[~hidden], rtol=0, atol=1e-6)
    part.rgb.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in background.parameters())


def test_render_with_an_occupancy_grid():
    """Rays crossing no occupied cell get no samples; the others render as before."""
    model = sphere_model()
    grid = OccupancyGrid(32, margin=2.0)
    grid.update(model.sdf.sdf)
    o, d = rays()
    o = torch.cat([o, torch.tensor([[0.0, 0.9, -3.0]])])  # in the unit sphere, 0.4 from the surface
    d = torch.cat([d, torch.tensor([[0.0, 0.0, 1.0]])])
    s = state(eps=1e-3)
    out = render_rays(model, o, d, s, SAMPLING, BG, perturb=False, occupancy=grid)
    ref = render_rays(model, o, d, s, SAMPLING, BG, perturb=False)
    assert out.ray_index.tolist() == [0, 1]
    assert out.weights.shape == (2, N_SAMPLES) and out.gradient.shape == (2, N_SAMPLES, 3)
    assert out.rgb.shape == (5, 3) and out.opacity.shape == (5,)
    torch.testing.assert_close(out.depth[:2], ref.depth[:2], atol=0.01, rtol=0)
    assert abs(out.depth[0].item() - 2.5) < 0.01 and out.opacity[:2].min() > 0.99
    assert torch.all(out.opacity[2:] == 0)
    for i in (2, 3, 4):
        torch.testing.assert_close(out.rgb[i], BG, rtol=0, atol=0)


def many_rays(n: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays from a ring of cameras at distance 3 towards points near the origin."""
    g = torch.Generator().manual_seed(1)
    o = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1) * 3.0
    d = torch.nn.functional.normalize(0.4 * torch.randn(n, 3, generator=g) - o, dim=-1)
    return o, d


def test_pruning_that_keeps_every_sample_is_the_full_pass():
    """prune_keep = 1 evaluates every valid sample: the same colours, weights and losses."""
    model = tiny_model(background=True)
    with torch.no_grad():
        model.sdf.linears[0].weight[:, 3:].normal_(0.0, 0.1)
    o, d = many_rays(64)
    keys = torch.arange(64)
    pruned = SamplingConfig(
        coarse=16, importance_rounds=2, importance=8, prune_weight=0.5, prune_keep=1.0
    )
    full = render_rays(model, o, d, state(), SAMPLING, None, ray_keys=keys)
    out = render_rays(model, o, d, state(), pruned, None, ray_keys=keys)
    assert full.sample_weight is None
    torch.testing.assert_close(out.sample_weight, out.valid.float(), rtol=0, atol=0)
    for a, b in [(out.rgb, full.rgb), (out.weights, full.weights)]:
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # Samples outside the sphere are not evaluated at all (the full pass computes and masks them).
    torch.testing.assert_close(
        out.laplacian[full.valid], full.laplacian[full.valid], rtol=1e-5, atol=1e-6
    )
    assert torch.all(out.laplacian[~full.valid] == 0)
    valid = full.valid[..., None].expand_as(full.gradient)
    torch.testing.assert_close(out.gradient[valid], full.gradient[valid], rtol=1e-5, atol=1e-6)


def test_pruning_evaluates_the_samples_near_the_surface_and_renders_the_same():
    """On a sharp sphere a fraction of the samples carries the weight: the pruned pass
    evaluates those (and a few others by chance) and renders what the full pass renders."""
    model = sphere_model()
    o, d = many_rays()
    keys = torch.arange(len(o))
    pruned = SamplingConfig(
        coarse=16, importance_rounds=2, importance=8, prune_weight=1e-3, prune_keep=0.125
    )
    s = state(eps=1e-3)
    full = render_rays(model, o, d, s, SAMPLING, BG, ray_keys=keys)
    out = render_rays(model, o, d, s, pruned, BG, ray_keys=keys)
    evaluated = out.sample_weight > 0
    assert evaluated.float().mean() < 0.5 * full.valid.float().mean()
    torch.testing.assert_close(out.rgb, full.rgb, atol=0.01, rtol=0)
    torch.testing.assert_close(out.opacity, full.opacity, atol=0.01, rtol=0)
    # The samples left out carried (almost) no weight; the ones kept by chance weigh 8x.
    assert full.weights[~evaluated].max() < 0.01
    chance = out.sample_weight[evaluated & (full.weights < 1e-4)]
    assert len(chance) > 0 and torch.all((chance == 1.0) | (chance == 8.0))
    # Only evaluated samples have gradients for the eikonal term.
    assert torch.all(out.gradient[~evaluated] == 0)
    g = out.gradient[evaluated].norm(dim=-1)
    torch.testing.assert_close(g, torch.ones_like(g), atol=0.01, rtol=0)


def test_renders_are_pruned_only_when_asked():
    """Renders without jitter (validation, render, eval, the viewer) evaluate every sample unless
    ``render_prune_weight`` is set; then the samples that carry weight alone, none by chance,
    and the colour stays within the pruning's tolerance."""
    model = sphere_model()
    o, d = many_rays(32)
    pruned = SamplingConfig(coarse=16, importance_rounds=2, importance=8, prune_weight=1e-3)
    s = state(eps=1e-3)
    out = render_rays(model, o, d, s, pruned, BG, perturb=False)
    ref = render_rays(model, o, d, s, SAMPLING, BG, perturb=False)
    assert out.sample_weight is None
    torch.testing.assert_close(out.rgb, ref.rgb, rtol=0, atol=0)

    fast = dataclasses.replace(pruned, render_prune_weight=1e-3)
    a = render_rays(model, o, d, s, fast, BG, perturb=False)
    b = render_rays(model, o, d, s, fast, BG, perturb=False)
    torch.testing.assert_close(a.rgb, b.rgb, rtol=0, atol=0)  # deterministic
    evaluated = a.gradient.norm(dim=-1) > 0
    assert evaluated.float().mean() < 0.5 * ref.valid.float().mean()
    assert torch.all(ref.weights[~evaluated] < 1e-3)
    torch.testing.assert_close(a.rgb, ref.rgb, atol=0.01, rtol=0)
    torch.testing.assert_close(a.opacity, ref.opacity, atol=0.01, rtol=0)


def test_render_view_shapes_and_background():
    model = sphere_model()
    K = torch.tensor([[8.0, 0.0, 3.0], [0.0, 8.0, 2.5], [0.0, 0.0, 1.0]])
    c2w = torch.eye(4)
    c2w[2, 3] = -3.0  # OpenCV camera on -z looking along +z at the origin
    r = render_view(model, K, c2w, 6, 5, state(), SAMPLING, torch.ones(3), chunk=7)
    assert r.rgb.shape == (5, 6, 3) and r.normal.shape == (5, 6, 3)
    assert r.depth.shape == (5, 6) and r.opacity.shape == (5, 6)
    assert r.rgb.min() >= 0 and r.rgb.max() <= 1
    # The centre pixel sees the sphere, a corner pixel misses the unit sphere: white.
    assert r.opacity[2, 3] > 0.99 and abs(r.depth[2, 3].item() - 2.5) < 0.05
    assert r.opacity[0, 0] == 0
    torch.testing.assert_close(r.rgb[0, 0], torch.ones(3))


def test_rays_that_cross_no_occupied_cell_show_the_background():
    """A chunk in which no ray crosses an occupied cell (e.g. a corner of a validation view)
    renders exactly the background and samples nothing."""
    from neuralsurf.render.occupancy import OccupancyGrid
    from neuralsurf.render.renderer import SamplingConfig, render_rays

    model = NeuralSurface(ModelConfig(), n_images=4, background=False)
    grid = OccupancyGrid(16)
    grid.occupied[:] = False
    o = torch.tensor([[0.0, 0.0, -3.0]]).repeat(5, 1)
    d = torch.tensor([[0.0, 0.0, 1.0]]).repeat(5, 1)
    bg = torch.tensor([1.0, 0.5, 0.0])
    out = render_rays(
        model,
        o,
        d,
        FieldState(None, 1e-2, 1.0, "tetra4"),
        SamplingConfig(8, 1, 4),
        bg,
        occupancy=grid,
    )
    assert out.ray_index.numel() == 0
    torch.testing.assert_close(out.rgb, bg.expand(5, 3))
    assert torch.all(out.opacity == 0)


def test_orbit_cameras_are_upright_and_look_at_the_origin():
    """Orbit views keep the training cameras' up direction (an upside-down orbit was seen on
    spot) and look at the origin from the training cameras' distance."""
    from neuralsurf import load_scene
    from neuralsurf.render.orbit import orbit_cameras

    scene = load_scene("synthetic:sphere?views=8&size=16", split="all")
    train_up = -scene.c2w[:, :3, 1].mean(0)
    for m in orbit_cameras(scene.c2w, 6):
        r = m[:3, :3]
        torch.testing.assert_close(r.T @ r, torch.eye(3), atol=1e-5, rtol=0)
        assert torch.det(r) > 0.99
        assert float(-r[:, 1] @ train_up) > 0.5  # image up is world up
        to_origin = -m[:3, 3] / m[:3, 3].norm()
        assert float(r[:, 2] @ to_origin) > 0.999


def test_distortion_is_mip_nerf_360s_double_sum():
    """The O(S) prefix-sum form equals the double sum over sample pairs; weight in one
    interval costs a third of its width, the same weight spread over the ray far more."""
    torch.manual_seed(0)
    w = torch.rand(5, 12) / 12
    s = torch.sort(torch.rand(5, 12), -1).values
    pairs = (w[:, :, None] * w[:, None, :] * (s[:, :, None] - s[:, None, :]).abs()).sum((1, 2))
    torch.testing.assert_close(distortion(w, s, 0.1), pairs + (w * w).sum(-1) * 0.1 / 3)
    centres = ((torch.arange(10) + 0.5) / 10)[None]
    peak = torch.zeros(1, 10)
    peak[0, 4] = 1.0
    torch.testing.assert_close(distortion(peak, centres, 0.1), torch.tensor([0.1 / 3]))
    assert distortion(torch.full((1, 10), 0.1), centres, 0.1) > 9 * distortion(peak, centres, 0.1)


def test_the_distortion_loss_counts_the_scenery_a_ray_shows():
    """Each ray's background distortion is weighted by its transmittance past the object: the
    rays the opaque sphere hides add nothing; ``distortion_weight`` adds the mean to the loss."""
    model, scenery = sphere_model(), tiny_model(background=True)
    model.background, model.cfg.background = scenery.background, scenery.cfg.background
    o, d = rays()
    out = render_rays(model, o, d, state(eps=1e-3), SAMPLING, None, perturb=True)
    assert out.background_distortion.shape == (4,)
    assert out.background_distortion[0] < 1e-4 * out.background_distortion[2]
    target = torch.zeros(4, 3)
    counted = out.valid
    off = step_loss(out, target, None, ScheduleConfig(), 0.0, counted)[0]
    on = step_loss(out, target, None, ScheduleConfig(distortion_weight=0.5), 0.0, counted)[0]
    torch.testing.assert_close(on - off, 0.5 * out.background_distortion.mean())


def test_the_colour_term_is_l1_or_the_weighted_squared_error():
    """``color_loss=mse`` swaps the L1 colour term for ``color_weight`` times the mean
    squared error; the logged ``rgb_l1`` stays the L1 either way."""
    model = sphere_model()
    o, d = rays()
    out = render_rays(model, o, d, state(eps=1e-3), SAMPLING, None, perturb=False)
    target = torch.full((4, 3), 0.3)
    counted = out.valid
    l1, l1_parts = step_loss(out, target, None, ScheduleConfig(), 0.0, counted)
    mse, mse_parts = step_loss(
        out, target, None, ScheduleConfig(color_loss="mse", color_weight=10.0), 0.0, counted
    )
    err = out.rgb.detach() - target
    torch.testing.assert_close((mse - l1).detach(), 10.0 * (err**2).mean() - err.abs().mean())
    torch.testing.assert_close(mse_parts["rgb_l1"], l1_parts["rgb_l1"])
    assert float(err.abs().mean()) > 0.01
