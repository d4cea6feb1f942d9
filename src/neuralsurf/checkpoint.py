"""Checkpoints: their layout, the random-number state they keep, and atomic writes.

A checkpoint is a dict: ``model`` and ``optimizer`` state dicts, ``step``, ``schedule_step``
(where the schedules are: a time-budget run's fraction of ``schedule.iterations``),
``elapsed`` (training seconds), ``lr_scale`` and ``rollbacks`` (fault roll-backs), ``world``
(processes), ``config`` (the :class:`TrainConfig` as a dict), ``data`` (the
:class:`DataSpec`), ``fingerprint`` (of the capture), ``scene`` (``n_images``, ``background``,
``background_color``, ``to_world``), ``occupancy`` (the grid's cells) and ``rng``
(:func:`rng_state`). The trainer writes it; :mod:`neuralsurf.run` reads what a finished
run needs (config, data, scene, model, step, schedule_step).

Writes go to a temporary file in the same folder, fsync, then rename: a reader never sees a
torn file, either the previous checkpoint or the new one exists under the final name.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from neuralsurf.atomic import atomic_write_bytes
from neuralsurf.errors import NeuralsurfError, where

CHECKPOINT = "checkpoint.pt"


def rng_state(generator: torch.Generator) -> dict[str, Any]:
    """Every random-number generator's state, for an exact resume."""
    return {
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
    }


def restore_rng(rng: dict[str, Any], generator: torch.Generator) -> None:
    torch.set_rng_state(rng["torch"])
    generator.set_state(rng["generator"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    try:
        atomic_write_bytes(path, lambda f: torch.save(state, f))
    except OSError as exc:
        raise NeuralsurfError(
            f"cannot write checkpoint {where(path)}: {exc.strerror or exc}"
        ) from None


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    if not path.is_file():
        raise NeuralsurfError(f"no checkpoint at {where(path)} (train with 'neuralsurf fit' first)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise NeuralsurfError(f"cannot read checkpoint {where(path)}: {exc}") from None
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise NeuralsurfError(f"{where(path)} is not a neuralsurf checkpoint")
    return state


def trained_steps(path: Path) -> int:
    """Steps a run folder's checkpoint has trained (0 for a run refused or killed before its
    first step, which a new ``fit`` may replace)."""
    try:
        return int(load_checkpoint(path).get("step", 1))
    except NeuralsurfError:
        return 1  # unreadable: never replace what we cannot read
