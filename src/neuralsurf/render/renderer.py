"""Rendering rays through a :class:`NeuralSurface`: sampling, SDF derivatives, compositing."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from neuralsurf.bounds import setting
from neuralsurf.field.gradients import GradientMode, sdf_derivatives
from neuralsurf.field.model import NeuralSurface
from neuralsurf.render.jitter import keyed_uniform, random_keys
from neuralsurf.render.neus import (
    neus_alpha,
    sample_pdf,
    sphere_intersection,
    upsample_alpha,
    weights_from_alpha,
)
from neuralsurf.render.occupancy import OccupancyGrid


@dataclass
class SamplingConfig:
    """How samples are placed along rays (official: 64 + 4 x 16, 32 background)."""

    coarse: int = setting(64, 1, 1024)
    """Stratified samples between the ray's entry into and exit from the unit sphere."""
    importance_rounds: int = setting(4, 0, 8)
    """Rounds of hierarchical NeuS importance sampling (fixed inv_s = 64 * 2^round)."""
    importance: int = setting(16, 0, 1024)
    """Samples added per round (0: no importance sampling, whatever ``importance_rounds``)."""
    occupancy_res: int = setting(0, 0, 512)
    """Resolution of the empty-space-skipping occupancy grid (0: off, sample the whole
    sphere as the official code does)."""
    occupancy_every: int = setting(16, 1, None)
    """Steps between occupancy-grid refreshes from the SDF."""
    occupancy_margin: float = setting(2.0, 0, 1000, open_lo=True)
    """A cell is occupied when |SDF| at its centre is below this many cell diagonals."""
    occupancy_warmup: int = setting(200, 0, None)
    """Steps before the grid first prunes: until then the SDF is barely its initial sphere
    and says nothing about where the surface is."""
    occupancy_explore: float = setting(0.0625, 0, 1)
    """Fraction of each training batch's rays sampled over the whole sphere whatever the grid
    says, so a surface the grid does not (yet) mark still gets rays and gradients: a grid
    that pruned the foreground recovers at its next refresh instead of never."""
    prune_weight: float = setting(0.0, 0, 1)
    """Training only (renders: ``render_prune_weight``): a sample whose weight, estimated from
    the SDF values the importance sampling already computed, is below this is left out of the
    final pass (the one with the SDF's derivatives, the colour network and the gradients,
    most of a step's cost); its opacity counts as zero. 0: every sample is evaluated, as the
    official code does."""
    prune_keep: float = setting(0.125, 0, 1, open_lo=True)
    """Chance that a sample below ``prune_weight`` is evaluated anyway (its eikonal and
    curvature terms weighted by 1 / this), so the regularisers still see the empty space and
    a surface the estimate misses still gets gradients."""
    render_prune_weight: float = setting(0.0, 0, 1)
    """Renders without jitter (validation, ``render``, ``eval --images``, the viewer) leave
    out the samples whose estimated weight is below this, none kept by chance. At 1e-5, on a
    15-minute DTU run's 7 held-out views: 2.0x faster, the same PSNR within 0.002 dB, 0.01 %
    of the pixels off by more than 0.05. 0: renders evaluate every sample."""
    background_cutoff: float = setting(0.0, 0, 1)
    """The background network is evaluated only for the rays whose transmittance past the
    object is above this; behind the others it counts as black (their colour moves by at most
    this much). 0: every ray, as the official code does."""


@dataclass
class FieldState:
    """Per-step quantities the renderer needs from the schedules."""

    level_mask: torch.Tensor | None
    eps: float
    cos_anneal: float
    gradient_mode: GradientMode


@dataclass
class RenderOutput:
    """Per-ray results and per-sample quantities for the losses."""

    rgb: torch.Tensor  # (R, 3)
    depth: torch.Tensor  # (R,) expected distance along the ray (object samples)
    normal: torch.Tensor  # (R, 3) weighted unit normals
    opacity: torch.Tensor  # (R,) sum of object weights
    weights: torch.Tensor  # (A, S) for the A sampled rays
    gradient: torch.Tensor  # (A, S, 3)
    laplacian: torch.Tensor | None  # (A, S)
    valid: torch.Tensor  # (A, S) bool: sample inside the sphere on a ray that hits it
    ray_index: torch.Tensor  # (A,) the rays that were sampled (all of them without occupancy)
    # (A, S) weight of each sample in the per-sample losses when the final pass was pruned
    # (0: left out, 1 / prune_keep: kept by chance); None: every valid sample counts once.
    sample_weight: torch.Tensor | None = None
    # (R,) the distortion of the background's weights along each ray, times the ray's
    # transmittance past the object; None without a background network.
    background_distortion: torch.Tensor | None = None


def _sample_depths(
    model: NeuralSurface,
    state: FieldState,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    cfg: SamplingConfig,
    keys: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Stratified (jittered by ``keys``, None: regular) + hierarchical NeuS importance
    sampling. Returns sorted depths (R, S) and the SDF there (no gradient; None without
    importance sampling)."""
    n_rays = rays_o.shape[0]
    t = torch.linspace(0.0, 1.0, cfg.coarse, device=rays_o.device)
    z = near[:, None] + (far - near)[:, None] * t[None]
    if keys is not None:
        u = keyed_uniform(keys, cfg.coarse, stream=0).to(z)
        z = z + (u - 0.5) * ((far - near) / cfg.coarse)[:, None]
        z = torch.minimum(torch.maximum(z, near[:, None]), far[:, None])
    if cfg.importance_rounds == 0 or cfg.importance == 0:
        return z, None
    with torch.no_grad():
        pts = rays_o[:, None] + rays_d[:, None] * z[..., None]
        sdf = model.sdf.sdf(pts.reshape(-1, 3), state.level_mask).reshape(n_rays, cfg.coarse)
        for i in range(cfg.importance_rounds):
            alpha = upsample_alpha(z, sdf, 64.0 * 2**i)
            w, _ = weights_from_alpha(alpha)
            new_z = sample_pdf(z, w, cfg.importance, deterministic=True)
            new_pts = rays_o[:, None] + rays_d[:, None] * new_z[..., None]
            new_sdf = model.sdf.sdf(new_pts.reshape(-1, 3), state.level_mask)
            new_sdf = new_sdf.reshape(n_rays, cfg.importance)
            z, order = torch.sort(torch.cat([z, new_z], -1), -1)
            sdf = torch.cat([sdf, new_sdf], -1).gather(1, order)
    return z, sdf


def _estimated_weights(
    z: torch.Tensor, sdf: torch.Tensor, inv_s: torch.Tensor | float
) -> torch.Tensor:
    """Each sample's weight (R, S) estimated from the sampling pass's SDF values at ``z``:
    the sections between consecutive samples, the last sample given its predecessor's."""
    w, _ = weights_from_alpha(upsample_alpha(z, sdf, inv_s).clamp(0.0, 1.0))
    return torch.cat([w, w[:, -1:]], -1)


def _prune(
    w_est: torch.Tensor,
    valid: torch.Tensor,
    threshold: float,
    keep: float,
    keys: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Flat indices of the samples the final pass evaluates, and every sample's loss
    weight (R, S): those above ``threshold``, and each of the rest with chance ``keep``
    (drawn from the rays' keys, so a resumed run draws the same). Without keys (a render)
    the samples above ``threshold`` alone, and no loss weights."""
    chosen = (w_est >= threshold) & valid
    if keys is None:
        return chosen.reshape(-1).nonzero()[:, 0], None
    u = keyed_uniform(keys, w_est.shape[1], stream=3).to(w_est)
    lucky = ~chosen & valid & (u < keep)
    weight = chosen.to(w_est) + lucky.to(w_est) / keep
    return (chosen | lucky).reshape(-1).nonzero()[:, 0], weight


def background_depths(
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    t_exit: torch.Tensor,
    samples: int,
    keys: torch.Tensor | None,
) -> torch.Tensor:
    """Depths (R, S), increasing, of the background samples of unit-direction rays (R, 3)
    (:func:`background_samples` without their positions on the disparity path)."""
    return background_samples(rays_o, rays_d, t_exit, samples, keys)[1]


def background_samples(
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    t_exit: torch.Tensor,
    samples: int,
    keys: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The background samples of unit-direction rays (R, 3): each one's position along its
    ray's disparity path in (0, 1) and its depth, both (R, S) and increasing.

    NeRF++: stratified in disparity 1/|x| along the part of each ray outside the unit sphere,
    from ``t_exit`` (where the ray leaves the sphere; 0, the camera, for a ray that misses it)
    to infinity. A ray that leaves the sphere recedes from the centre: its disparity falls from
    1 to 0. A ray that misses the sphere first comes closer, to its closest approach d > 1,
    then recedes: its samples follow its disparity up from 1/|camera| to 1/d and down to 0,
    each disparity step alike, so scenery in front of the closest approach (DTU's near table)
    gets samples at its own depth and no sample sits at a radius the ray never reaches.
    """
    n_rays = rays_o.shape[0]
    # Position of each sample along the ray's disparity path, in (0, 1).
    arc = ((torch.arange(samples, device=rays_o.device) + 0.5) / samples).expand(n_rays, samples)
    if keys is not None:
        u = keyed_uniform(keys, samples, stream=1).to(arc)
        arc = arc - (u - 0.5) / samples
    arc = arc.clamp(1e-4, 1.0 - 1e-4)
    b = (rays_o * rays_d).sum(-1, keepdim=True)
    closest = -b  # depth of the closest approach to the centre
    d2 = ((rays_o * rays_o).sum(-1, keepdim=True) - b * b).clamp_min(1e-12)
    start = t_exit[:, None]
    s0 = torch.where(start > 0, 1.0, 1.0 / rays_o.norm(dim=-1, keepdim=True))
    ahead = closest > start
    s_top = torch.where(ahead, d2.rsqrt(), s0)  # the disparity at the closest approach
    rise = s_top - s0
    a = arc * (rise + s_top)
    coming = a < rise
    s = torch.where(coming, s0 + a, s_top - (a - rise))
    half = (1.0 / (s * s) - d2).clamp_min(0).sqrt()
    t = torch.where(coming, closest - half, closest + half)
    return arc, t.clamp_min(start)


def _background(
    model: NeuralSurface,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    t_exit: torch.Tensor,
    samples: int,
    keys: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Colour of the scenery outside the unit sphere (R, 3), NeRF++ inverted-sphere sampling,
    and its distortion (R,) (:func:`distortion`, over the samples' disparity path)."""
    n_rays = rays_o.shape[0]
    arc, t = background_samples(rays_o, rays_d, t_exit, samples, keys)
    pts = rays_o[:, None] + rays_d[:, None] * t[..., None]
    dirs = rays_d[:, None].expand_as(pts)
    density, rgb = model.background(pts.reshape(-1, 3), dirs.reshape(-1, 3))
    density, rgb = density.reshape(n_rays, samples), rgb.reshape(n_rays, samples, 3)
    delta = torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], 1e10)], -1)
    alpha = 1.0 - torch.exp(-density * delta)
    w, _ = weights_from_alpha(alpha)
    return (w[..., None] * rgb).sum(1), distortion(w, arc, 1.0 / samples)


def distortion(w: torch.Tensor, s: torch.Tensor, width: float) -> torch.Tensor:
    """mip-NeRF 360's distortion of each ray (R,): sum_ij w_i w_j |s_i - s_j| + 1/3 sum_i
    w_i^2 width, for weights w (R, S) at increasing positions s (R, S), each the centre of an
    interval of ``width``. Small when the weight sits in one short stretch (a surface),
    large when it is smeared along the ray (fog); computed in O(S) with prefix sums."""
    before = torch.cumsum(w, -1) - w
    moment_before = torch.cumsum(w * s, -1) - w * s
    pairs = 2.0 * (w * (s * before - moment_before)).sum(-1)
    return pairs + (w * w).sum(-1) * (width / 3.0)


def _visible_background(
    model: NeuralSurface,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    t_exit: torch.Tensor,
    keys: torch.Tensor | None,
    transmittance: torch.Tensor,
    cutoff: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The scenery's colour (R, 3) of the rays whose transmittance past the object (R,) is
    above ``cutoff``, black for the rest (all of them are evaluated when it is 0). The network
    runs even on no ray, so that every process of a multi-process run uses its parameters.
    Also each ray's distortion of the background's weights (R,), 0 where not evaluated."""
    samples = model.cfg.background.samples
    if cutoff <= 0:
        return _background(model, rays_o, rays_d, t_exit, samples, keys)
    seen = (transmittance > cutoff).nonzero()[:, 0]
    sub_keys = None if keys is None else keys[seen]
    bg, dist = _background(model, rays_o[seen], rays_d[seen], t_exit[seen], samples, sub_keys)
    n = rays_o.shape[0]
    return bg.new_zeros((n, 3)).index_copy(0, seen, bg), dist.new_zeros(n).index_copy(0, seen, dist)


def render_rays(
    model: NeuralSurface,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    state: FieldState,
    sampling: SamplingConfig,
    background_color: torch.Tensor | None,
    image_index: torch.Tensor | None = None,
    perturb: bool = True,
    laplacian: bool = True,
    occupancy: OccupancyGrid | None = None,
    ray_keys: torch.Tensor | None = None,
    explore: float = 0.0,
) -> RenderOutput:
    """Render rays (R, 3) in the normalised frame.

    background_color: (3,) composited behind the object when the model has no background
    network (a scene with a known background); image_index: (R,) for appearance codes;
    occupancy: skip empty space (rays crossing no occupied cell get no object samples);
    ray_keys: (R,) int64 keys of the rays' jitter when ``perturb`` (default: random), see
    :mod:`neuralsurf.render.jitter`; explore: with ``perturb`` and an occupancy grid, this
    fraction of the rays (chosen by their keys) is sampled over the whole sphere.
    Per-sample outputs cover only the rays that were sampled (``RenderOutput.ray_index``).
    """
    n_rays = rays_o.shape[0]
    keys = None
    if perturb:
        keys = random_keys(n_rays, rays_o.device) if ray_keys is None else ray_keys
    near, far, hit = sphere_intersection(rays_o, rays_d)
    # The scenery starts where the ray leaves the unit sphere, whatever the occupancy.
    t_exit = torch.where(hit, far, torch.zeros_like(far))
    if occupancy is not None:
        shrunk = occupancy.intervals(rays_o, rays_d, near, far, hit)
        if keys is not None and explore > 0:
            free = keyed_uniform(keys, 1, stream=2)[:, 0].to(rays_o.device) < explore
            shrunk = tuple(
                torch.where(free, a, b) for a, b in zip((near, far, hit), shrunk, strict=True)
            )
        near, far, hit = shrunk
        sel = hit.nonzero()[:, 0]
    else:
        sel = torch.arange(n_rays, device=rays_o.device)
    o, d, nr, fr = rays_o[sel], rays_d[sel], near[sel], far[sel]
    n_sel = o.shape[0]
    sel_keys = None if keys is None else keys[sel]
    z, z_sdf = _sample_depths(model, state, o, d, nr, fr, sampling, sel_keys)
    n_samples = z.shape[1]
    sample_dist = ((fr - nr) / sampling.coarse)[:, None]
    dists = torch.cat([z[:, 1:] - z[:, :-1], sample_dist], -1)
    mid = z + 0.5 * dists
    pts = (o[:, None] + d[:, None] * mid[..., None]).reshape(-1, 3)
    dirs = d[:, None].expand(n_sel, n_samples, 3).reshape(-1, 3)
    valid = hit[sel][:, None].expand(n_sel, n_samples)
    img = None
    if image_index is not None:
        img = image_index[sel][:, None].expand(n_sel, n_samples).reshape(-1)

    # The final pass over all samples, or (pruned) over the ones that carry weight.
    evaluated, sample_weight = None, None
    threshold = sampling.render_prune_weight if sel_keys is None else sampling.prune_weight
    if threshold > 0 and z_sdf is not None:
        # At the sharpness the final pass uses (measured on a 15-minute DTU run: 32 % of the
        # samples evaluated, rendered colour within 0.01, mean 0.0002, of the full pass).
        w_est = _estimated_weights(z, z_sdf, model.inv_s().detach())
        evaluated, sample_weight = _prune(w_est, valid, threshold, sampling.prune_keep, sel_keys)
        pts, dirs = pts[evaluated], dirs[evaluated]
        img = None if img is None else img[evaluated]

    def field(x: torch.Tensor, features: int | None = None):
        return model.sdf(x, state.level_mask, features)

    der = sdf_derivatives(field, pts, state.gradient_mode, state.eps, laplacian=laplacian)
    normals = torch.nn.functional.normalize(der.gradient, dim=-1)
    rgb = model.color(pts, normals, dirs, der.feature, img)
    cos = (dirs * der.gradient).sum(-1)

    def dense(values: torch.Tensor) -> torch.Tensor:
        """(n_sel, n_samples, ...) from the evaluated samples' values (zero elsewhere)."""
        if evaluated is not None:
            full = values.new_zeros((n_sel * n_samples, *values.shape[1:]))
            values = full.index_copy(0, evaluated, values)
        return values.reshape(n_sel, n_samples, *values.shape[1:])

    if evaluated is None:
        alpha = neus_alpha(dense(der.sdf), dense(cos), dists, model.inv_s(), state.cos_anneal)
    else:
        flat_dists = dists.reshape(-1)[evaluated]
        alpha = dense(neus_alpha(der.sdf, cos, flat_dists, model.inv_s(), state.cos_anneal))
    alpha = alpha * hit[sel][:, None]
    weights, trans = weights_from_alpha(alpha)
    rgb, normals, grad = dense(rgb), dense(normals), dense(der.gradient)

    def scatter(values: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
        if occupancy is None:
            return values
        out = values.new_full((n_rays, *values.shape[1:]), fill)
        return out.index_copy(0, sel, values)

    color = scatter((weights[..., None] * rgb).sum(1))
    rest = scatter(trans[:, -1:], 1.0)
    bg_distortion = None
    if model.background is not None:
        past = rest[:, 0].detach()
        bg, bg_distortion = _visible_background(
            model, rays_o, rays_d, t_exit, keys, past, sampling.background_cutoff
        )
        color = color + rest * bg
        # What the scenery's smear costs a ray, by the share of its light the scenery gives.
        bg_distortion = bg_distortion * past
    elif background_color is not None:
        color = color + rest * background_color.to(color)
    normal = scatter((weights[..., None] * normals).sum(1))
    depth = scatter((weights * mid).sum(-1))
    opacity = scatter(weights.sum(-1))
    lap = None if der.laplacian is None else dense(der.laplacian)
    return RenderOutput(
        color, depth, normal, opacity, weights, grad, lap, valid, sel, sample_weight, bg_distortion
    )


class RayRenderer(torch.nn.Module):
    """:func:`render_rays` as a module call, so that DistributedDataParallel sees the forward
    pass whose backward it synchronises."""

    def __init__(self, model: NeuralSurface):
        super().__init__()
        self.model = model

    def forward(self, rays_o: torch.Tensor, rays_d: torch.Tensor, **kwargs) -> RenderOutput:
        return render_rays(self.model, rays_o, rays_d, **kwargs)
