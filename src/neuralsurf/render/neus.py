"""NeuS volume-rendering math as plain functions on tensors.

Along a ray with sections [t_i, t_i + delta_i], NeuS's opacity of section i is::

    alpha_i = max((Phi_s(f(t_i)) - Phi_s(f(t_i + delta_i))) / Phi_s(f(t_i)), 0)

with Phi_s the logistic sigmoid of sharpness s (``inv_s``). The section-end SDF values are
estimated from the mid-point SDF and the directional derivative ``cos = <d, grad f>``
("cos annealing", official NeuS/Neuralangelo): early in training ``cos`` is relaxed towards
``-(cos/2 + 1/2)`` so rays can pass through backfaces. Weights ``w_i = T_i alpha_i`` with
``T_i = prod_{j<i} (1 - alpha_j)``.

Example: a plane ``f(t) = 0.5 - t`` seen head-on (``cos = -1``) with sharp ``inv_s`` gives
weights that peak in the section containing t = 0.5 and sum to ~1::

    t = torch.linspace(0, 1, 101)[None]; mid = t[:, :-1] + 0.005
    alpha = neus_alpha(0.5 - mid, -torch.ones_like(mid), torch.full_like(mid, 0.01), 500.0)
    w, T = weights_from_alpha(alpha)
"""

from __future__ import annotations

import torch


def sphere_intersection(
    rays_o: torch.Tensor, rays_d: torch.Tensor, radius: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entry/exit distances of unit-direction rays with a sphere at the origin.

    rays_o, rays_d: (R, 3). Returns near (R,), far (R,) (near clamped to >= 0 for cameras
    inside) and hit (R,) bool. Rays that miss get near = far = their closest approach.
    """
    b = (rays_o * rays_d).sum(-1)
    c = (rays_o * rays_o).sum(-1) - radius * radius
    disc = b * b - c
    hit = disc > 0
    root = disc.clamp_min(0).sqrt()
    near = (-b - root).clamp_min(0.0)
    far = (-b + root).clamp_min(0.0)
    far = torch.where(hit, far, near)
    return near, far, hit & (far > near)


def neus_alpha(
    sdf: torch.Tensor,
    cos: torch.Tensor,
    dists: torch.Tensor,
    inv_s: torch.Tensor | float,
    cos_anneal_ratio: float = 1.0,
) -> torch.Tensor:
    """NeuS alpha from mid-point SDF values. All (R, S); returns alpha (R, S) in [0, 1]."""
    iter_cos = -(
        torch.relu(-cos * 0.5 + 0.5) * (1.0 - cos_anneal_ratio)
        + torch.relu(-cos) * cos_anneal_ratio
    )
    prev_sdf = sdf - iter_cos * dists * 0.5
    next_sdf = sdf + iter_cos * dists * 0.5
    prev_cdf = torch.sigmoid(prev_sdf * inv_s)
    next_cdf = torch.sigmoid(next_sdf * inv_s)
    return ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)


def weights_from_alpha(alpha: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights and transmittance. alpha: (R, S) -> w (R, S), T (R, S+1) with T[:, 0] = 1."""
    # No epsilon inside the product (official NeuS adds 1e-7): it makes transmittance grow
    # above 1 along transparent rays, and PyTorch's cumprod backward handles zeros exactly.
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha], -1), -1)
    return alpha * trans[:, :-1], trans


def upsample_alpha(z: torch.Tensor, sdf: torch.Tensor, inv_s: torch.Tensor | float) -> torch.Tensor:
    """Alpha between consecutive samples for importance sampling (official NeuS ``up_sample``).

    z, sdf: (R, S) at the sample positions. The slope is clamped to be non-positive and the
    smaller of each section's and its predecessor's is used, which makes the estimate robust
    to the SDF being wrong far from the surface. Returns (R, S-1).
    """
    mid = 0.5 * (sdf[:, :-1] + sdf[:, 1:])
    dz = (z[:, 1:] - z[:, :-1]).clamp_min(1e-6)
    cos = (sdf[:, 1:] - sdf[:, :-1]) / dz
    prev_cos = torch.cat([torch.zeros_like(cos[:, :1]), cos[:, :-1]], -1)
    cos = torch.minimum(cos, prev_cos).clamp(-1e3, 0.0)
    prev_est = mid - cos * dz * 0.5
    next_est = mid + cos * dz * 0.5
    prev_cdf = torch.sigmoid(prev_est * inv_s)
    next_cdf = torch.sigmoid(next_est * inv_s)
    return (prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)


def sample_pdf(
    bins: torch.Tensor, weights: torch.Tensor, n: int, deterministic: bool
) -> torch.Tensor:
    """Inverse-CDF sampling. bins: (R, B+1) edges, weights: (R, B) -> samples (R, n)."""
    weights = weights + 1e-5
    pdf = weights / weights.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
    if deterministic:
        u = torch.linspace(0.5 / n, 1.0 - 0.5 / n, n, device=bins.device).expand(bins.shape[0], n)
    else:
        u = torch.rand(bins.shape[0], n, device=bins.device)
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True)
    below = (idx - 1).clamp_min(0)
    above = idx.clamp_max(cdf.shape[-1] - 1)
    cdf_b, cdf_a = cdf.gather(1, below), cdf.gather(1, above)
    bin_b, bin_a = bins.gather(1, below), bins.gather(1, above)
    denom = torch.where(cdf_a - cdf_b < 1e-5, torch.ones_like(cdf_a), cdf_a - cdf_b)
    return bin_b + (u - cdf_b) / denom * (bin_a - bin_b)
