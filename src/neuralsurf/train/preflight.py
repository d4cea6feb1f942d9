"""Settings checked against the capture and the device before a training writes anything."""

from __future__ import annotations

import os

import torch

from neuralsurf.data.scene import Scene
from neuralsurf.encoding.hashgrid import HashGridConfig, level_resolutions, level_rows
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


def _hash_grids(cfg: TrainConfig) -> list[tuple[str, HashGridConfig]]:
    """The hash grids a run of ``cfg`` allocates, with their settings' names."""
    model = cfg.model
    grids = []
    if model.sdf.encoding == "hashgrid":
        grids.append(("model.sdf.grid", model.sdf.grid))
    if model.color.encoding == "hashgrid":
        grids.append(("model.color.grid", model.color.grid))
    if model.background.encoding == "hashgrid" and model.background.enabled is not False:
        grids.append(("model.background.grid", model.background.grid))
    return grids


def _rows(g: HashGridConfig) -> int:
    return sum(level_rows(level_resolutions(g), 2**g.log2_table))


def check_memory(cfg: TrainConfig, device: torch.device) -> None:
    """Refuse hash tables that cannot fit before allocating them: parameters, gradient and
    AdamW's two moments, four float32 copies of each (a hashed level holds 2^log2_table rows,
    a dense one its grid's vertices), for every grid of the run together; the message names
    each grid, the largest first."""
    sizes = [(4 * 4 * g.features * _rows(g), n, g) for n, g in _hash_grids(cfg)]
    if not sizes:
        return
    need = sum(size for size, _, _ in sizes)
    if device.type == "cuda":
        have = torch.cuda.get_device_properties(device).total_memory
    else:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > 0.8 * have:
        # The largest first: the one to lower first.
        parts = ", ".join(
            f"'{name}' {size / 2**30:.1f} GiB (levels {g.levels} x features {g.features} x "
            f"2^{g.log2_table} entries)"
            for size, name, g in sorted(sizes, key=lambda s: -s[0])
        )
        raise NeuralsurfError(
            f"the hash tables and their optimiser state need {need / 2**30:.1f} GiB, more than "
            f"80 % of this {device.type} device's {have / 2**30:.1f} GiB: {parts}; lower "
            "log2_table"
        )
