"""Cameras on a circle around the object, for orbit videos."""

from __future__ import annotations

import math

import numpy as np
import torch

from neuralsurf.data.cameras import look_at


def orbit_cameras(c2w: torch.Tensor, n: int) -> torch.Tensor:
    """n cameras on a circle around the origin at the training cameras' median distance and
    mean elevation, looking at the origin; the up axis is the training cameras' mean up."""
    centers = c2w[:, :3, 3]
    up = -c2w[:, :3, 1].mean(0)
    up = up / up.norm().clamp_min(1e-8)
    dist = centers.norm(dim=-1).median()
    elev = torch.asin(((centers / centers.norm(dim=-1, keepdim=True)) @ up).clamp(-1, 1)).mean()
    elev = float(elev.clamp(math.radians(10), math.radians(60)))
    a = torch.linalg.svd(torch.eye(3) - up[:, None] * up[None])[0][:, 0]
    b = torch.cross(up, a, dim=0)
    phi = 2 * math.pi * torch.arange(n)[:, None] / n
    pos = dist * (math.cos(elev) * (phi.cos() * a + phi.sin() * b) + math.sin(elev) * up)
    out = torch.eye(4).repeat(n, 1, 1)
    out[:, :3, :3] = torch.from_numpy(look_at(pos.numpy(), np.zeros(3), up.numpy()))
    out[:, :3, 3] = pos
    return out
