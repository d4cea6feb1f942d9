"""The complete neural surface: SDF network, colour network, background, and sharpness s."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from neuralsurf.bounds import setting
from neuralsurf.field.background import BackgroundConfig, BackgroundNeRF
from neuralsurf.field.color import ColorConfig, ColorNetwork
from neuralsurf.field.sdf import SDFConfig, SDFNetwork


@dataclass
class ModelConfig:
    """Settings of all networks."""

    sdf: SDFConfig = field(default_factory=SDFConfig)
    color: ColorConfig = field(default_factory=ColorConfig)
    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    init_variance: float = setting(0.3, -1, 1.5)
    """Initial s variance; the sharpness is ``inv_s = exp(10 * variance)`` (NeuS convention)."""


class NeuralSurface(nn.Module):
    """Holds the networks; rendering lives in :mod:`neuralsurf.render.renderer`."""

    def __init__(self, cfg: ModelConfig, n_images: int, background: bool):
        super().__init__()
        self.cfg = cfg
        self.sdf = SDFNetwork(cfg.sdf)
        self.color = ColorNetwork(cfg.color, cfg.sdf.feature_dim, n_images)
        self.background = BackgroundNeRF(cfg.background) if background else None
        self.variance = nn.Parameter(torch.tensor(float(cfg.init_variance)))

    def inv_s(self) -> torch.Tensor:
        return torch.exp(self.variance * 10.0).clamp(1e-6, 1e6)
