"""The SDF network: hash features (or positional encoding) + xyz -> MLP -> SDF and a feature.

Geometric initialisation (Atzmon & Lipman, SAL) makes the initial SDF approximately that of a
sphere of radius ``init_radius``; the first layer's columns that read the encoding start at
zero so the initial shape comes from xyz alone. ``inside_out`` flips the sign (indoor scenes:
the camera is inside the surface).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from neuralsurf.bounds import setting
from neuralsurf.encoding.hashgrid import HashGrid, HashGridConfig


@dataclass
class SDFConfig:
    """Settings of the SDF network."""

    encoding: Literal["hashgrid", "fourier"] = "hashgrid"
    """``hashgrid`` (Neuralangelo) or ``fourier`` positional encoding (the NeuS baseline)."""
    grid: HashGridConfig = field(default_factory=HashGridConfig)
    """Hash-grid settings (when ``encoding`` is ``hashgrid``)."""
    fourier_freqs: int = setting(6, 1, 16)
    """Frequencies of the positional encoding (when ``encoding`` is ``fourier``)."""
    hidden: int = setting(256, 1, 4096)
    """Width of the hidden layers."""
    layers: int = setting(1, 1, 32)
    """Number of hidden layers (official Neuralangelo: 1; NeuS: 8)."""
    skips: tuple[int, ...] = ()
    """Hidden layers that also receive the network input (NeuS: (4,))."""
    feature_dim: int = setting(256, 1, 4096)
    """Size of the feature vector passed to the colour network."""
    softplus_beta: float = setting(100.0, 0, 10000.0, open_lo=True)
    """Sharpness of the softplus activation."""
    init_radius: float = setting(0.5, 0, 1, open_lo=True)
    """Radius of the sphere the geometric initialisation produces."""
    inside_out: bool = False
    """Flip the SDF sign (for indoor scenes seen from inside)."""


def fourier_encode(x: torch.Tensor, freqs: int) -> torch.Tensor:
    """NeRF positional encoding without the identity: (P, 3) -> (P, 6 * freqs)."""
    scales = (2.0 ** torch.arange(freqs, device=x.device, dtype=x.dtype)) * math.pi
    xb = x[:, None, :] * scales[None, :, None]  # (P, F, 3)
    return torch.cat([xb.sin(), xb.cos()], -1).reshape(x.shape[0], -1)


class SDFNetwork(nn.Module):
    """``forward(x (P,3) in the normalised frame, level_mask) -> (sdf (P,), feature (P, D))``."""

    def __init__(self, cfg: SDFConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = HashGrid(cfg.grid) if cfg.encoding == "hashgrid" else None
        enc_dim = self.grid.out_dim if self.grid is not None else 6 * cfg.fourier_freqs
        self.in_dim = 3 + enc_dim
        dims = [self.in_dim] + [cfg.hidden] * cfg.layers + [1 + cfg.feature_dim]
        self.linears = nn.ModuleList(
            nn.Linear(a + (self.in_dim if i in cfg.skips else 0), b)
            for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True))
        )
        self.act = nn.Softplus(beta=cfg.softplus_beta)
        self._geometric_init()

    def _geometric_init(self) -> None:
        sign = -1.0 if self.cfg.inside_out else 1.0
        with torch.no_grad():
            for i, lin in enumerate(self.linears):
                out_dim, in_dim = lin.weight.shape
                if i == len(self.linears) - 1:
                    nn.init.normal_(lin.weight, mean=sign * math.sqrt(math.pi / in_dim), std=1e-4)
                    nn.init.constant_(lin.bias, -sign * self.cfg.init_radius)
                else:
                    nn.init.normal_(lin.weight, 0.0, math.sqrt(2.0 / out_dim))
                    nn.init.zeros_(lin.bias)
                    if i == 0:
                        lin.weight[:, 3:] = 0.0
                    elif i in self.cfg.skips:  # the re-injected encoding starts silent too
                        lin.weight[:, -(self.in_dim - 3) :] = 0.0

    def encode(self, x: torch.Tensor, level_mask: torch.Tensor | None) -> torch.Tensor:
        if self.grid is not None:
            return self.grid((x + 1.0) * 0.5, level_mask)
        return fourier_encode(x, self.cfg.fourier_freqs)

    def forward(
        self, x: torch.Tensor, level_mask: torch.Tensor | None = None, features: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """SDF (P,) at every point, and the feature of the first ``features`` points only
        (None: all): the finite-difference taps need no feature, and its columns are most of
        the last layer's work."""
        inp = torch.cat([x, self.encode(x, level_mask)], -1)
        h = inp
        for i, lin in enumerate(self.linears[:-1]):
            if i in self.cfg.skips:
                h = torch.cat([h, inp], -1) / math.sqrt(2.0)
            h = self.act(lin(h))
        last = self.linears[-1]
        if features is None:
            out = last(h)
            return out[:, 0], out[:, 1:]
        head = last(h[:features])
        tail = nn.functional.linear(h[features:], last.weight[:1], last.bias[:1])
        return torch.cat([head[:, 0], tail[:, 0]]), head[:, 1:]

    def sdf(self, x: torch.Tensor, level_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.forward(x, level_mask)[0]
