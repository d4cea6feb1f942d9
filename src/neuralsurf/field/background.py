"""The background: a small NeRF for the scenery beyond the unit sphere.

Samples are drawn uniformly in disparity 1/|x| along the part of each ray outside the sphere
(NeRF++; ``render.renderer.background_depths``), so far scenery gets as many samples as near.
Two encodings of a point x with |x| > 1:

- ``fourier`` (NeRF++, the official Neuralangelo): (x/|x|, 1/|x|) in a bounded 4-d space,
  positional-encoded. Its detail is bounded by the highest frequency: with 6 frequencies a
  feature spans about 0.2 rad, several times a phone photo's field of view over its width in
  pixels, so walls and tables beyond the sphere come out as a blurry swirl.
- ``hashgrid`` (as nerfacto and NeuS2 do): mip-NeRF 360's contraction
  ``(2 - 1/|x|) x/|x|``, a ball of radius 2 whose shell 1..2 holds all of outer space, read
  by a multi-resolution hash grid over its cube and a one-layer MLP. Sharp at a fraction of
  the cost of a wide positional-encoded MLP.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from neuralsurf.bounds import setting
from neuralsurf.encoding.hashgrid import HashGrid, HashGridConfig
from neuralsurf.field.color import spherical_harmonics


def _background_grid() -> HashGridConfig:
    return HashGridConfig(levels=10, features=2, log2_table=17, min_res=16, max_res=1024)


@dataclass
class BackgroundConfig:
    """Settings of the background model."""

    enabled: bool | None = None
    """On/off; None = automatic: on unless the scene has a known background colour or masks."""
    encoding: Literal["fourier", "hashgrid"] = "fourier"
    """``fourier`` (NeRF++, official) or ``hashgrid`` (contracted space, sharper and cheaper,
    but on DTU it fit the training views' background, not the held-out ones: 22.9 dB held-out
    against 24.5 for 15 minutes of the fast preset)."""
    grid: HashGridConfig = field(default_factory=_background_grid)
    """Hash-grid settings over the contracted cube [-2, 2]^3 (when ``encoding`` is
    ``hashgrid``)."""
    samples: int = setting(32, 1, 1024)
    """Samples per ray beyond the unit sphere (official: 32)."""
    freqs: int = setting(10, 0, 20)
    """Positional-encoding frequencies of the 4-d inverted-sphere coordinates (``fourier``)."""
    hidden: int = setting(128, 2, 4096)
    """Width of the hidden layers."""
    layers: int = setting(4, 1, 32)
    """Number of hidden layers of the density trunk."""
    view_degree: int = setting(3, 0, 3)
    """Spherical-harmonics degree of the view direction the colour head sees (NeRF++: the
    direction itself; 0: none, the scenery's colour depends on where it is alone). 15 minutes
    of DTU scan 24 with 0: held-out PSNR 23.71 dB against 24.97-25.15 with 3 (the object alike,
    24.88 dB inside the masks; the scenery worse in 6 of the 7 views)."""


def fourier4(x: torch.Tensor, freqs: int) -> torch.Tensor:
    """(P, 4) -> (P, 4 + 8 * freqs) positional encoding with the identity."""
    scales = 2.0 ** torch.arange(freqs, device=x.device, dtype=x.dtype)
    xb = x[:, None, :] * scales[None, :, None]
    return torch.cat([x, xb.sin().flatten(1), xb.cos().flatten(1)], -1)


def contract(x: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's contraction of points with |x| >= 1 into the shell 1 <= |c| < 2."""
    r = x.norm(dim=-1, keepdim=True)
    return (2.0 - 1.0 / r) * x / r


class BackgroundNeRF(nn.Module):
    """``forward(points (P,3) with |x|>1, view_dir (P,3)) -> (density (P,), rgb (P,3))``."""

    def __init__(self, cfg: BackgroundConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = HashGrid(cfg.grid) if cfg.encoding == "hashgrid" else None
        in_dim = self.grid.out_dim if self.grid is not None else 4 + 8 * cfg.freqs
        dims = [in_dim] + [cfg.hidden] * cfg.layers
        trunk: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            trunk += [nn.Linear(a, b), nn.ReLU()]
        self.trunk = nn.Sequential(*trunk)
        self.density = nn.Linear(cfg.hidden, 1)
        self.color = nn.Sequential(
            nn.Linear(cfg.hidden + (cfg.view_degree + 1) ** 2, cfg.hidden // 2),
            nn.ReLU(),
            nn.Linear(cfg.hidden // 2, 3),
        )

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        if self.grid is not None:
            return self.grid((contract(points) * 0.25 + 0.5).clamp(0.0, 1.0))
        r = points.norm(dim=-1, keepdim=True)
        return fourier4(torch.cat([points / r, 1.0 / r], -1), self.cfg.freqs)

    def forward(self, points: torch.Tensor, view_dir: torch.Tensor):
        h = self.trunk(self.encode(points))
        density = torch.nn.functional.softplus(self.density(h)[:, 0])
        view = spherical_harmonics(view_dir, self.cfg.view_degree)
        rgb = torch.sigmoid(self.color(torch.cat([h, view], -1)))
        return density, rgb
