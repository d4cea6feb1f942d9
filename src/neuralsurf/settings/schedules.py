"""Every training schedule as a pure ``step -> value`` function, in one place.

The trainer evaluates them once per step (:func:`step_values`) and applies the result in one
spot; nothing else changes settings during training.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from neuralsurf.bounds import setting
from neuralsurf.field.gradients import GradientMode


@dataclass
class ScheduleConfig:
    """Optimisation length, learning rate, coarse-to-fine and loss-weight schedules."""

    iterations: int = setting(500_000, 1, 100000000)
    """Training steps."""
    lr: float = setting(1e-3, 0, 1, open_lo=True)
    """Peak learning rate (AdamW)."""
    weight_decay: float = setting(1e-2, 0, 1)
    """AdamW weight decay."""
    warmup: int = setting(5_000, 0, None)
    """Linear learning-rate warm-up steps."""
    decay_at: tuple[float, ...] = setting((0.6, 0.8), 0, 1)
    """Fractions of training at which the learning rate is multiplied by ``decay_gamma``."""
    decay_gamma: float = setting(0.1, 0, 1, open_lo=True)
    """Learning-rate factor applied at each ``decay_at``."""
    gradient: GradientMode = "tetra4"
    """How SDF gradients and the Laplacian are computed."""
    progressive: bool = True
    """Coarse-to-fine: enable hash levels one by one (off: all levels from the start)."""
    init_active_levels: int = setting(4, 1, 32)
    """Hash levels active at step 0 (official: 4 for DTU, 8 for Tanks and Temples)."""
    level_steps: int = setting(5_000, 1, None)
    """Steps between enabling two levels."""
    eps_mode: Literal["level", "fixed"] = "level"
    """``level``: eps = 1 / resolution of the finest active level; ``fixed``: ``eps_fixed``."""
    eps_fixed: float = setting(1e-3, 0, 1, open_lo=True)
    """Finite-difference step when ``eps_mode`` is ``fixed``."""
    color_loss: Literal["l1", "mse"] = "l1"
    """The colour term: ``l1``, the mean absolute error (NeuS, the official code), or ``mse``,
    the mean squared error, what PSNR counts (instant-ngp, nerfacto)."""
    color_weight: float = setting(1.0, 0, 10000.0, open_lo=True)
    """Weight of the colour term (with ``mse``, 10 gives a colour error of 0.05 the pull L1
    gives it, so the eikonal and curvature weights keep their meaning)."""
    eikonal_weight: float = setting(0.1, 0, 10000.0)
    """Weight of the eikonal loss."""
    curvature_weight: float = setting(5e-4, 0, 10000.0)
    """Weight of the curvature loss (before warm-up and level decay)."""
    curvature_warmup: int = setting(5_000, 0, None)
    """Linear warm-up of the curvature weight."""
    anneal_end: float = setting(0.1, 0, 1)
    """Fraction of training over which the NeuS cos-annealing ratio goes from 0 to 1."""
    distortion_weight: float = setting(0.0, 0, 10000.0)
    """Weight of mip-NeRF 360's distortion loss on the background network's weights along each
    ray (over the disparity path of its samples, times the ray's transmittance past the
    object): it draws the scenery's density into surfaces rather than fog; 0 = off."""
    mask_weight: float = setting(0.0, 0, 10000.0)
    """Weight of the optional mask loss (binary cross-entropy on opacity); 0 = off. With it
    the background network is off and the colour loss counts the object's pixels alone (as
    NeuS's setting with masks): compare such runs by the PSNR inside the masks."""


@dataclass
class StepValues:
    """All scheduled quantities at one step."""

    lr_factor: float
    active_levels: int
    eps: float
    curvature_weight: float
    cos_anneal: float


def lr_factor(cfg: ScheduleConfig, step: int) -> float:
    """Linear warm-up to 1, then ``decay_gamma`` per passed ``decay_at`` milestone."""
    warm = min(1.0, (step + 1) / cfg.warmup) if cfg.warmup > 0 else 1.0
    passed = sum(step >= int(f * cfg.iterations) for f in cfg.decay_at)
    return warm * cfg.decay_gamma**passed


def active_levels(cfg: ScheduleConfig, step: int, levels: int) -> int:
    """Number of enabled hash levels (all of them when not progressive)."""
    if not cfg.progressive:
        return levels
    return min(levels, cfg.init_active_levels + step // max(cfg.level_steps, 1))


def finite_difference_eps(cfg: ScheduleConfig, active: int, resolutions: list[int]) -> float:
    """eps tied to the finest active level (``1 / resolution``), or fixed."""
    if cfg.eps_mode == "fixed" or not resolutions:
        return cfg.eps_fixed
    return 1.0 / resolutions[active - 1]


def curvature_weight(cfg: ScheduleConfig, step: int, active: int, growth: float) -> float:
    """Warm-up linearly, then divide by the level growth factor for every level enabled."""
    warm = min(1.0, step / cfg.curvature_warmup) if cfg.curvature_warmup > 0 else 1.0
    enabled = max(0, active - cfg.init_active_levels) if cfg.progressive else 0
    return cfg.curvature_weight * warm / growth**enabled


def cos_anneal(cfg: ScheduleConfig, step: int) -> float:
    """NeuS cos-annealing ratio: 0 -> 1 over ``anneal_end * iterations`` steps."""
    end = cfg.anneal_end * cfg.iterations
    return 1.0 if end <= 0 else min(1.0, step / end)


def step_values(
    cfg: ScheduleConfig, step: int, resolutions: list[int], growth: float
) -> StepValues:
    """Every schedule at ``step``. ``resolutions`` is empty for models without a hash grid."""
    levels = len(resolutions)
    active = active_levels(cfg, step, levels) if levels else 0
    return StepValues(
        lr_factor=lr_factor(cfg, step),
        active_levels=active,
        eps=finite_difference_eps(cfg, active, resolutions),
        curvature_weight=curvature_weight(cfg, step, active, growth),
        cos_anneal=cos_anneal(cfg, step),
    )


def growth_of(resolutions: list[int]) -> float:
    """Average growth factor between consecutive level resolutions."""
    if len(resolutions) < 2:
        return 1.0
    return math.exp(math.log(resolutions[-1] / resolutions[0]) / (len(resolutions) - 1))
