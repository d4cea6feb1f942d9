"""Settings checked against the capture and the device before a training writes anything."""

from __future__ import annotations

import os

import torch

from neuralsurf.data.scene import Scene
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.settings.config import TrainConfig


def check_processes(cfg: TrainConfig, world: int) -> None:
    """Every process renders the same share of a step's rays."""
    if cfg.rays_per_step % world:
        raise NeuralsurfError(
            f"rays_per_step={cfg.rays_per_step} must be a multiple of the number of "
            f"processes ({world})"
        )


def check_fits(cfg: TrainConfig, scene: Scene, val_scene: Scene) -> None:
    """Settings that depend on the capture: its training views (``scene``) and the view
    validation renders (``val_scene``)."""
    weight = cfg.schedule.mask_weight
    if weight > 0 and not scene.has_masks:
        # Without this the run would train with the background network off (masks replace it)
        # and nothing to tell the object from the scenery.
        raise NeuralsurfError(
            f"setting 'schedule.mask_weight'={weight} needs a mask for each training view, and "
            f"{where(scene.root)} has no masks: leave it at 0"
        )
    w, h = val_scene.width // cfg.val_downscale, val_scene.height // cfg.val_downscale
    if cfg.val_every > 0 and (w < 1 or h < 1):
        raise NeuralsurfError(
            f"setting 'val_downscale'={cfg.val_downscale} leaves nothing of the "
            f"{val_scene.width}x{val_scene.height} validation view (at most "
            f"{min(val_scene.width, val_scene.height)})"
        )


def check_memory(cfg: TrainConfig, device: torch.device) -> None:
    """Refuse a hash table that cannot fit before allocating it: parameters, gradient and
    AdamW's two moments, four float32 copies (an upper bound: dense levels use less)."""
    grid = cfg.model.sdf.grid
    if cfg.model.sdf.encoding != "hashgrid":
        return
    need = 4 * 4 * grid.levels * grid.features * 2**grid.log2_table
    if device.type == "cuda":
        have = torch.cuda.get_device_properties(device).total_memory
    else:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > 0.8 * have:
        raise NeuralsurfError(
            f"settings 'model.sdf.grid' (levels {grid.levels} x features {grid.features} x "
            f"2^{grid.log2_table} entries) need {need / 2**30:.1f} GiB for the hash table and its "
            f"optimiser state, more than this {device.type} device's {have / 2**30:.1f} GiB: "
            "lower log2_table"
        )
