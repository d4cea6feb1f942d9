"""Cameras on a circle around the object, for orbit videos."""

from __future__ import annotations

import math

import torch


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
    out = []
    for k in range(n):
        phi = 2 * math.pi * k / n
        pos = dist * (
            math.cos(elev) * (math.cos(phi) * a + math.sin(phi) * b) + math.sin(elev) * up
        )
        z = -pos / pos.norm()
        x = torch.cross(z, up, dim=0)  # OpenCV: x = y × z with y = -up
        x = x / x.norm()
        y = torch.cross(z, x, dim=0)
        m = torch.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, pos
        out.append(m)
    return torch.stack(out)
