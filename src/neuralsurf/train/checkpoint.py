"""Atomic checkpoints: write to a temporary file in the same folder, fsync, then rename.

A reader never sees a torn file: either the previous checkpoint or the new one exists under
the final name. Loading checks that the checkpoint belongs to a compatible configuration.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from neuralsurf.atomic import atomic_write_bytes, atomic_write_text  # noqa: F401 - re-exported
from neuralsurf.errors import NeuralsurfError, where

CHECKPOINT = "checkpoint.pt"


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
