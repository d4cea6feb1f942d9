"""Rendering rays through a :class:`NeuralSurface`: sampling, SDF derivatives, compositing."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from neuralsurf.field.gradients import GradientMode, sdf_derivatives
from neuralsurf.field.model import NeuralSurface
from neuralsurf.render.neus import (
    neus_alpha,
    sample_pdf,
    sphere_intersection,
    upsample_alpha,
    weights_from_alpha,
)


@dataclass
class SamplingConfig:
    """How samples are placed along rays (official: 64 + 4 x 16, 32 background)."""

    coarse: int = 64
    """Stratified samples between the ray's entry into and exit from the unit sphere."""
    importance_rounds: int = 4
    """Rounds of hierarchical NeuS importance sampling (fixed inv_s = 64 * 2^round)."""
    importance: int = 16
    """Samples added per round."""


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
    weights: torch.Tensor  # (R, S)
    gradient: torch.Tensor  # (R, S, 3)
    laplacian: torch.Tensor | None  # (R, S)
    valid: torch.Tensor  # (R, S) bool: sample inside the sphere on a ray that hits it


def _sample_depths(
    model: NeuralSurface,
    state: FieldState,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    cfg: SamplingConfig,
    perturb: bool,
) -> torch.Tensor:
    """Stratified + hierarchical NeuS importance sampling. Returns sorted depths (R, S)."""
    n_rays = rays_o.shape[0]
    t = torch.linspace(0.0, 1.0, cfg.coarse, device=rays_o.device)
    z = near[:, None] + (far - near)[:, None] * t[None]
    if perturb:
        z = z + (torch.rand_like(z) - 0.5) * ((far - near) / cfg.coarse)[:, None]
        z = torch.minimum(torch.maximum(z, near[:, None]), far[:, None])
    if cfg.importance_rounds == 0:
        return z
    with torch.no_grad():
        pts = rays_o[:, None] + rays_d[:, None] * z[..., None]
        sdf = model.sdf.sdf(pts.reshape(-1, 3), state.level_mask).reshape(n_rays, -1)
        for i in range(cfg.importance_rounds):
            alpha = upsample_alpha(z, sdf, 64.0 * 2**i)
            w, _ = weights_from_alpha(alpha)
            new_z = sample_pdf(z, w, cfg.importance, deterministic=True)
            new_pts = rays_o[:, None] + rays_d[:, None] * new_z[..., None]
            new_sdf = model.sdf.sdf(new_pts.reshape(-1, 3), state.level_mask).reshape(n_rays, -1)
            z, order = torch.sort(torch.cat([z, new_z], -1), -1)
            sdf = torch.cat([sdf, new_sdf], -1).gather(1, order)
    return z


def _background(
    model: NeuralSurface,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    t_exit: torch.Tensor,
    samples: int,
    perturb: bool,
) -> torch.Tensor:
    """Colour of the scenery beyond the unit sphere (R, 3), NeRF++ inverted-sphere sampling."""
    n_rays = rays_o.shape[0]
    s = (torch.arange(samples, device=rays_o.device) + 0.5) / samples
    s = s.flip(0).expand(n_rays, samples)
    if perturb:
        s = (s + (torch.rand_like(s) - 0.5) / samples).clamp(1e-4, 1.0 - 1e-4)
    r = 1.0 / s  # radii > 1, increasing along the ray
    b = (rays_o * rays_d).sum(-1, keepdim=True)
    disc = b * b - (rays_o * rays_o).sum(-1, keepdim=True) + r * r
    t = -b + disc.clamp_min(0).sqrt()
    valid = (disc > 0) & (t > t_exit[:, None])
    t = torch.where(valid, t, t_exit[:, None])
    t, _ = torch.sort(t, -1)
    pts = rays_o[:, None] + rays_d[:, None] * t[..., None]
    dirs = rays_d[:, None].expand_as(pts)
    density, rgb = model.background(pts.reshape(-1, 3), dirs.reshape(-1, 3))
    density, rgb = density.reshape(n_rays, samples), rgb.reshape(n_rays, samples, 3)
    delta = torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], 1e10)], -1)
    alpha = 1.0 - torch.exp(-density * delta)
    w, _ = weights_from_alpha(alpha)
    return (w[..., None] * rgb).sum(1)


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
) -> RenderOutput:
    """Render rays (R, 3) in the normalised frame.

    background_color: (3,) composited behind the object when the model has no background
    network (a scene with a known background); image_index: (R,) for appearance codes.
    """
    n_rays = rays_o.shape[0]
    near, far, hit = sphere_intersection(rays_o, rays_d)
    z = _sample_depths(model, state, rays_o, rays_d, near, far, sampling, perturb)
    n_samples = z.shape[1]
    sample_dist = ((far - near) / sampling.coarse)[:, None]
    dists = torch.cat([z[:, 1:] - z[:, :-1], sample_dist], -1)
    mid = z + 0.5 * dists
    pts = (rays_o[:, None] + rays_d[:, None] * mid[..., None]).reshape(-1, 3)
    dirs = rays_d[:, None].expand(n_rays, n_samples, 3).reshape(-1, 3)

    def field(x: torch.Tensor):
        return model.sdf(x, state.level_mask)

    der = sdf_derivatives(field, pts, state.gradient_mode, state.eps, laplacian=laplacian)
    sdf = der.sdf.reshape(n_rays, n_samples)
    grad = der.gradient.reshape(n_rays, n_samples, 3)
    normals = torch.nn.functional.normalize(der.gradient, dim=-1)
    img_idx = None if image_index is None else image_index[:, None].expand(n_rays, n_samples)
    rgb = model.color(
        pts, normals, dirs, der.feature, None if img_idx is None else img_idx.reshape(-1)
    ).reshape(n_rays, n_samples, 3)
    cos = (dirs * der.gradient).sum(-1).reshape(n_rays, n_samples)
    alpha = neus_alpha(sdf, cos, dists, model.inv_s(), state.cos_anneal)
    alpha = alpha * hit[:, None]
    weights, trans = weights_from_alpha(alpha)
    opacity = weights.sum(-1)
    color = (weights[..., None] * rgb).sum(1)
    rest = trans[:, -1:]
    if model.background is not None:
        t_exit = torch.where(hit, far, torch.zeros_like(far))
        bg = _background(model, rays_o, rays_d, t_exit, model.cfg.background.samples, perturb)
        color = color + rest * bg
    elif background_color is not None:
        color = color + rest * background_color.to(color)
    normal = (weights[..., None] * normals.reshape(n_rays, n_samples, 3)).sum(1)
    depth = (weights * mid).sum(-1)
    lap = None if der.laplacian is None else der.laplacian.reshape(n_rays, n_samples)
    valid = hit[:, None].expand(n_rays, n_samples)
    return RenderOutput(color, depth, normal, opacity, weights, grad, lap, valid)
