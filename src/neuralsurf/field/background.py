"""NeRF++ background: a small NeRF on the inverted sphere, for scenery beyond the unit sphere.

A point x with |x| > 1 is represented as (x/|x|, 1/|x|) in a bounded 4-d space; samples are
drawn uniformly in disparity 1/|x| in (0, 1), so far scenery gets as many samples as near.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from neuralsurf.bounds import setting
from neuralsurf.field.color import spherical_harmonics


@dataclass
class BackgroundConfig:
    """Settings of the background model."""

    enabled: bool | None = None
    """On/off; None = automatic: on unless the scene has a known background colour or masks."""
    samples: int = setting(32, 1, 1024)
    """Samples per ray beyond the unit sphere (official: 32)."""
    freqs: int = setting(10, 0, 20)
    """Positional-encoding frequencies of the 4-d inverted-sphere coordinates."""
    hidden: int = setting(128, 2, 4096)
    """Width of the hidden layers."""
    layers: int = setting(4, 1, 32)
    """Number of hidden layers of the density trunk."""


def fourier4(x: torch.Tensor, freqs: int) -> torch.Tensor:
    """(P, 4) -> (P, 4 + 8 * freqs) positional encoding with the identity."""
    scales = 2.0 ** torch.arange(freqs, device=x.device, dtype=x.dtype)
    xb = x[:, None, :] * scales[None, :, None]
    return torch.cat([x, xb.sin().flatten(1), xb.cos().flatten(1)], -1)


class BackgroundNeRF(nn.Module):
    """``forward(points (P,3) with |x|>1, view_dir (P,3)) -> (density (P,), rgb (P,3))``."""

    def __init__(self, cfg: BackgroundConfig):
        super().__init__()
        self.cfg = cfg
        dims = [4 + 8 * cfg.freqs] + [cfg.hidden] * cfg.layers
        trunk: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            trunk += [nn.Linear(a, b), nn.ReLU()]
        self.trunk = nn.Sequential(*trunk)
        self.density = nn.Linear(cfg.hidden, 1)
        self.color = nn.Sequential(
            nn.Linear(cfg.hidden + 16, cfg.hidden // 2), nn.ReLU(), nn.Linear(cfg.hidden // 2, 3)
        )

    def forward(self, points: torch.Tensor, view_dir: torch.Tensor):
        r = points.norm(dim=-1, keepdim=True)
        inv = torch.cat([points / r, 1.0 / r], -1)
        h = self.trunk(fourier4(inv, self.cfg.freqs))
        density = torch.nn.functional.softplus(self.density(h)[:, 0])
        rgb = torch.sigmoid(self.color(torch.cat([h, spherical_harmonics(view_dir, 3)], -1)))
        return density, rgb
