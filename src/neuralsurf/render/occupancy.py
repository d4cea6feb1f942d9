"""Empty-space skipping: an occupancy grid over the unit cube refreshed from the SDF.

A cell is occupied when the SDF at its centre is within ``margin`` cell diagonals of zero
(the SDF is close to a distance function thanks to the eikonal loss, so a cell whose centre
is farther than its half-diagonal from the surface cannot contain it; the margin absorbs the
SDF's error early in training). Each ray's sampling interval is shrunk to the span between
its first and last occupied cell, and rays that cross no occupied cell are not sampled at all
— the same samples then resolve the surface much more finely (NeuS2 / instant-NSR idea).

Because occupancy comes from the SDF itself, a spurious surface far from the object becomes
occupied at the next refresh, is rendered, and is corrected by the colour loss.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


class OccupancyGrid:
    """A boolean grid of ``res^3`` cells over [-1, 1]^3."""

    def __init__(self, res: int, margin: float = 2.0, device: torch.device | str = "cpu"):
        self.res = res
        self.margin = margin
        self.occupied = torch.ones((res,) * 3, dtype=torch.bool, device=device)

    @property
    def cell(self) -> float:
        return 2.0 / self.res

    def centers(self) -> torch.Tensor:
        axis = (torch.arange(self.res, device=self.occupied.device) + 0.5) * self.cell - 1.0
        return torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)

    @torch.no_grad()
    def update(self, sdf_fn: Callable[[torch.Tensor], torch.Tensor], chunk: int = 65536) -> None:
        """Re-mark cells from ``sdf_fn(points (P, 3)) -> (P,)`` at the cell centres."""
        pts = self.centers()
        vals = torch.cat([sdf_fn(pts[i : i + chunk]) for i in range(0, len(pts), chunk)])
        threshold = self.margin * self.cell * 3**0.5
        occ = (vals.abs() < threshold) & (pts.norm(dim=-1) < 1.0 + self.cell * 3**0.5)
        self.occupied = occ.reshape((self.res,) * 3)

    @torch.no_grad()
    def intervals(
        self,
        rays_o: torch.Tensor,
        rays_d: torch.Tensor,
        near: torch.Tensor,
        far: torch.Tensor,
        hit: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Shrink [near, far] (R,) of each ray to its occupied span; returns near, far, hit."""
        steps = 2 * self.res
        t = torch.linspace(0.0, 1.0, steps, device=rays_o.device)
        z = near[:, None] + (far - near)[:, None] * t[None]  # (R, steps)
        pts = rays_o[:, None] + rays_d[:, None] * z[..., None]
        ijk = ((pts + 1.0) / self.cell).floor().long()
        inside = ((ijk >= 0) & (ijk < self.res)).all(-1)
        ijk = ijk.clamp(0, self.res - 1)
        occ = self.occupied[ijk[..., 0], ijk[..., 1], ijk[..., 2]] & inside & hit[:, None]
        any_occ = occ.any(-1)
        first = torch.argmax(occ.int(), -1)
        last = steps - 1 - torch.argmax(occ.flip(-1).int(), -1)
        dt = (far - near) / (steps - 1)
        pad = self.cell * 3**0.5  # the first/last occupied cell may start before its sample
        new_near = torch.maximum(near, z.gather(1, first[:, None])[:, 0] - pad - dt)
        new_far = torch.minimum(far, z.gather(1, last[:, None])[:, 0] + pad + dt)
        return (torch.where(any_occ, new_near, near), torch.where(any_occ, new_far, far), any_occ)
