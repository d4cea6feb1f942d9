"""A model built from a config, and what the renderer needs of it at a step: the active hash
levels as a mask, eps, the cos-annealing ratio (from :func:`neuralsurf.settings.schedules.
step_values`). Shared by the trainer and by :mod:`neuralsurf.run` (finished runs)."""

from __future__ import annotations

import torch

from neuralsurf.data.scene import Scene
from neuralsurf.field.model import NeuralSurface
from neuralsurf.render.renderer import FieldState
from neuralsurf.settings.config import TrainConfig
from neuralsurf.settings.schedules import StepValues


def use_background(cfg: TrainConfig, scene: Scene) -> bool:
    """The background network is on unless the background is known or masks are used."""
    if cfg.model.background.enabled is not None:
        return cfg.model.background.enabled
    return scene.background is None and cfg.schedule.mask_weight == 0


def level_mask(model: NeuralSurface, active: int) -> torch.Tensor | None:
    grid = model.sdf.grid
    if grid is None:
        return None
    mask = torch.zeros(grid.cfg.levels, device=grid.table.device)
    mask[:active] = 1.0
    return mask


def resolutions_of(model: NeuralSurface) -> list[int]:
    return [] if model.sdf.grid is None else model.sdf.grid.resolutions.tolist()


def field_state(model: NeuralSurface, cfg: TrainConfig, values: StepValues) -> FieldState:
    return FieldState(
        level_mask(model, values.active_levels),
        values.eps,
        values.cos_anneal,
        cfg.schedule.gradient,
    )


def build_model(cfg: TrainConfig, n_images: int, background: bool) -> NeuralSurface:
    return NeuralSurface(cfg.model, n_images=n_images, background=background)
