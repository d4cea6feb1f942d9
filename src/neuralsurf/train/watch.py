"""Warnings for a foreground that is not learning: no surface in the sphere, or a surface
that is still the initial sphere long after training started.

Both are what a wrong bounding sphere looks like (the object outside it, or the sphere inside
the object), or a background model that explains the images on its own. The SDF is probed on
a coarse grid of cell centres every ``every`` steps; each warning is given once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

HINT = (
    "check the bounding sphere ('neuralsurf info DATA'; for your own photos DATA/preview.png "
    "of 'neuralsurf process') or set it with --center/--radius"
)


@dataclass
class SurfaceWatch:
    """Probe the SDF's sign on ``res^3`` cell centres inside the unit sphere."""

    res: int = 24
    every: int = 100
    still_after: int = 500
    """Steps after which a surface still on the initial sphere is reported."""
    initial: torch.Tensor | None = None
    warned: set[str] = field(default_factory=set)

    def _signs(self, sdf_fn: Callable[[torch.Tensor], torch.Tensor], device) -> torch.Tensor:
        axis = (torch.arange(self.res, device=device) + 0.5) * (2.0 / self.res) - 1.0
        pts = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
        pts = pts[pts.norm(dim=-1) < 1.0]
        with torch.no_grad():
            return sdf_fn(pts) > 0

    def check(
        self, step: int, sdf_fn: Callable[[torch.Tensor], torch.Tensor], device
    ) -> str | None:
        """A warning (once per kind) at ``step``, or None."""
        if self.initial is None:
            self.initial = self._signs(sdf_fn, device)
            return None
        if step % self.every:
            return None
        signs = self._signs(sdf_fn, device)
        outside = float(signs.float().mean())
        if (outside == 1.0 or outside == 0.0) and "none" not in self.warned:
            self.warned.add("none")
            where = "outside" if outside == 1.0 else "inside"
            return (
                f"step {step}: the SDF has no surface inside the bounding sphere (every probe is "
                f"{where} it): the foreground is not learning; {HINT}"
            )
        same = float((signs == self.initial).float().mean())
        if step >= self.still_after and same > 0.995 and "still" not in self.warned:
            self.warned.add("still")
            return (
                f"step {step}: the surface is still the initial sphere ({same:.1%} of the probes "
                f"unchanged): the foreground is not learning and the background explains the "
                f"images; {HINT}"
            )
        return None
