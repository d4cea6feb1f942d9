"""Atomic checkpoints: write to a temporary file in the same folder, fsync, then rename.

A reader never sees a torn file: either the previous checkpoint or the new one exists under
the final name. Loading checks that the checkpoint belongs to a compatible configuration.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from neuralsurf.errors import NeuralsurfError, where

CHECKPOINT = "checkpoint.pt"


def atomic_write_bytes(path: Path, write) -> None:
    """Call ``write(file_object)`` on a temporary file, then move it to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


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
