"""Gradients and Laplacian of an SDF: numerical (6-tap, 4-tap) or analytical (autograd).

Numerical schemes evaluate the SDF at taps around each point, so the gradient's backward pass
spreads over neighbouring hash cells (Neuralangelo's key idea) and no double backward through
the encoding is needed.

- ``central6``: taps ``x ± eps e_k``; ``g_k = (f(x+eps e_k) - f(x-eps e_k)) / 2 eps`` and
  ``lap = sum_k (f(x+eps e_k) + f(x-eps e_k) - 2 f(x)) / eps^2``. Both O(eps^2).
- ``tetra4``: taps ``x + h v_i`` with ``v_i`` the tetrahedron (1,-1,-1), (-1,-1,1), (-1,1,-1),
  (1,1,1) and ``h = eps / sqrt(3)`` (taps at distance eps, like ``central6``, as in the
  official code's 4-tap mode). Since ``sum_i v_i v_i^T = 4 I``: ``g = sum_i v_i f_i / 4h`` and
  ``lap = (sum_i f_i - 4 f(x)) / (2 h^2)``, reusing the centre value. The tetrahedron's third
  moment is not zero, so both are only O(eps) accurate where the SDF has mixed second (or
  third) derivatives: cheaper (5 evaluations instead of 7), not more accurate.
- ``analytical``: autograd with ``create_graph`` (double backward through the encoding); the
  Laplacian is the trace of the autograd Hessian.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch

GradientMode = Literal["central6", "tetra4", "analytical"]

TETRA = torch.tensor([[1.0, -1.0, -1.0], [-1.0, -1.0, 1.0], [-1.0, 1.0, -1.0], [1.0, 1.0, 1.0]])


@dataclass
class SDFDerivatives:
    """SDF value, its gradient and Laplacian at a batch of points, and the feature."""

    sdf: torch.Tensor  # (P,)
    feature: torch.Tensor  # (P, D)
    gradient: torch.Tensor  # (P, 3)
    laplacian: torch.Tensor | None  # (P,) or None when not asked for


def sdf_derivatives(
    field: Callable[..., tuple[torch.Tensor, torch.Tensor]],
    x: torch.Tensor,
    mode: GradientMode,
    eps: float,
    laplacian: bool = True,
) -> SDFDerivatives:
    """Evaluate ``field(x, features=None) -> (sdf (P,), feature (F, D))`` with derivatives, x:
    (P, 3); the numerical schemes ask for the feature of the first ``features`` points only
    (the centres: the taps after them need the SDF alone)."""
    n = x.shape[0]
    match mode:
        case "central6":
            offsets = torch.cat([torch.eye(3), -torch.eye(3)]).to(x) * eps  # (6, 3)
            pts = torch.cat([x, (x[None] + offsets[:, None]).reshape(-1, 3)])
            sdf_all, feat = field(pts, features=n)
            f0, taps = sdf_all[:n], sdf_all[n:].reshape(6, n)
            grad = (taps[:3] - taps[3:]).T / (2 * eps)
            lap = ((taps[:3] + taps[3:]).sum(0) - 6 * f0) / eps**2 if laplacian else None
            return SDFDerivatives(f0, feat, grad, lap)
        case "tetra4":
            h = eps / math.sqrt(3.0)
            v = TETRA.to(x)
            pts = torch.cat([x, (x[None] + h * v[:, None]).reshape(-1, 3)])
            sdf_all, feat = field(pts, features=n)
            f0, taps = sdf_all[:n], sdf_all[n:].reshape(4, n)
            grad = (taps.T @ v) / (4 * h)
            lap = (taps.sum(0) - 4 * f0) / (2 * h * h) if laplacian else None
            return SDFDerivatives(f0, feat, grad, lap)
        case "analytical":
            with torch.enable_grad():
                xg = x if x.requires_grad else x.detach().requires_grad_(True)
                sdf, feat = field(xg)
                (grad,) = torch.autograd.grad(sdf.sum(), xg, create_graph=True)
                lap = None
                if laplacian:
                    lap = sum(
                        torch.autograd.grad(grad[:, k].sum(), xg, create_graph=True)[0][:, k]
                        for k in range(3)
                    )
            return SDFDerivatives(sdf, feat, grad, lap)
        case other:
            raise ValueError(f"unknown gradient mode '{other}'")
