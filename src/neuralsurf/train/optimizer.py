"""The optimiser: AdamW over every parameter, in the fastest implementation the device has."""

from __future__ import annotations

import torch

from neuralsurf.settings.schedules import ScheduleConfig


def adamw_implementation(device: torch.device) -> dict:
    """``{"fused": True}`` where fused AdamW runs on ``device`` (several times faster on large
    hash tables: one pass over the parameters instead of one per operation), else foreach."""
    try:
        torch.optim.AdamW([torch.zeros(1, device=device, requires_grad=True)], fused=True)
        return {"fused": True}
    except (RuntimeError, TypeError):
        return {"foreach": True}


def make_adamw(parameters, schedule: ScheduleConfig, implementation: dict) -> torch.optim.AdamW:
    """Neuralangelo's AdamW (betas 0.9/0.99, eps 1e-15); the trainer sets the learning rate
    every step."""
    return torch.optim.AdamW(
        parameters,
        lr=schedule.lr,
        weight_decay=schedule.weight_decay,
        betas=(0.9, 0.99),
        eps=1e-15,
        **implementation,
    )


def use_implementation(optimizer: torch.optim.Optimizer, implementation: dict) -> None:
    """After loading a state dict: the implementation is this machine's choice, not the
    checkpoint's (one saved before the fused one was used, or on another device, brings its
    own)."""
    for group in optimizer.param_groups:
        group["fused"] = implementation.get("fused")
        group["foreach"] = implementation.get("foreach")
