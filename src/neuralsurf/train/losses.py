"""Losses: colour (L1 or squared), eikonal, curvature, the optional distortion and mask."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from neuralsurf.distributed import Group
    from neuralsurf.render.renderer import RenderOutput
    from neuralsurf.settings.schedules import ScheduleConfig


def rgb_l1(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean absolute colour error. pred, target: (R, 3); ``mask`` (R,): over the rays on the
    object only (NeuS's setting with masks: there is no background model then, so the
    scenery's pixels cannot be rendered and must not be asked for)."""
    return _mean_over((pred - target).abs(), mask)


def squared_error(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None
) -> torch.Tensor:
    """Mean squared colour error (for the logged PSNR), over the object's rays when ``mask``
    is given, as the colour loss."""
    return _mean_over((pred - target) ** 2, mask)


def _mean_over(err: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of per-ray colour errors (R, 3), over the rays in ``mask`` (R,) when given."""
    if mask is None:
        return err.mean()
    return (err * mask.to(err.dtype)[:, None]).sum() / (err.shape[1] * _count(mask, None))


def _count(valid: torch.Tensor, count: torch.Tensor | None) -> torch.Tensor:
    return valid.sum().clamp_min(1) if count is None else count


def eikonal(
    gradient: torch.Tensor, valid: torch.Tensor, count: torch.Tensor | None = None
) -> torch.Tensor:
    """mean (|grad f| - 1)^2 over valid samples. gradient: (R, S, 3), valid: (R, S).

    ``count`` replaces the number of valid samples as the divisor (multi-process training
    divides by a count over all processes)."""
    res = (gradient.norm(dim=-1) - 1.0) ** 2
    return (res * valid).sum() / _count(valid, count)


def curvature(
    laplacian: torch.Tensor, valid: torch.Tensor, count: torch.Tensor | None = None
) -> torch.Tensor:
    """mean |Laplacian f| over valid samples. laplacian, valid: (R, S); ``count`` as in
    :func:`eikonal`."""
    return (laplacian.abs() * valid).sum() / _count(valid, count)


def mask_bce(opacity: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of the rendered opacity against the object mask. (R,), (R,)."""
    o = opacity.clamp(1e-3, 1.0 - 1e-3)
    return torch.nn.functional.binary_cross_entropy(o, mask.to(o.dtype))


def per_process_count(
    counted: torch.Tensor, group: Group, device: torch.device
) -> torch.Tensor | None:
    """The divisor of the per-sample means (``count`` of :func:`eikonal`) under several
    processes: the samples of all of them over their number, since DDP averages the processes'
    gradients. None for one process: each loss counts its own samples. counted: (R, S)."""
    if not group.active:
        return None
    n_valid = group.sum([float(counted.sum())], device)[0]
    return torch.tensor(max(n_valid, 1.0) / group.world, device=device)


def step_loss(
    out: RenderOutput,
    target: torch.Tensor,
    mask: torch.Tensor | None,
    schedule: ScheduleConfig,
    curvature_weight: float,
    counted: torch.Tensor,
    count: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """A training step's loss and its terms (detached): colour (logged as its L1 whatever
    ``schedule.color_loss``), eikonal, curvature (when the
    render computed the Laplacian), the background's distortion (logged whatever its weight)
    and mask (when ``mask``, the rays' object mask, is given:
    the colour term then counts the rays on the object alone).
    ``counted``: (R, S) each sample's weight in the per-sample means, ``count`` as in
    :func:`eikonal`."""
    zero = torch.zeros((), device=target.device)
    l_rgb = rgb_l1(out.rgb, target, mask)
    l_color = l_rgb if schedule.color_loss == "l1" else squared_error(out.rgb, target, mask)
    l_eik = eikonal(out.gradient, counted, count)
    l_curv = zero if out.laplacian is None else curvature(out.laplacian, counted, count)
    l_mask = zero if mask is None else mask_bce(out.opacity, mask)
    bg = out.background_distortion
    l_dist = zero if bg is None else bg.mean()
    loss = schedule.color_weight * l_color + schedule.eikonal_weight * l_eik
    if bg is not None and schedule.distortion_weight > 0:
        loss = loss + schedule.distortion_weight * l_dist
    if out.laplacian is not None:
        loss = loss + curvature_weight * l_curv
    if mask is not None:
        loss = loss + schedule.mask_weight * l_mask
    parts = {
        "rgb_l1": l_rgb,
        "eikonal": l_eik,
        "curvature": l_curv,
        "mask": l_mask,
        "distortion": l_dist,
    }
    return loss, {k: v.detach() for k, v in parts.items()}
