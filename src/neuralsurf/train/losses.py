"""Losses: L1 colour, eikonal, curvature, and the optional mask loss."""

from __future__ import annotations

import torch


def rgb_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute colour error. pred, target: (R, 3)."""
    return (pred - target).abs().mean()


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
