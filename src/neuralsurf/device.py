"""Choosing the torch device a command computes on."""

from __future__ import annotations

import torch

from neuralsurf.errors import NeuralsurfError


def pick_device(name: str, index: int = 0) -> torch.device:
    """``auto``: cuda when available; ``index``: the GPU of this process (torchrun's
    LOCAL_RANK)."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise NeuralsurfError("--device cuda was asked for but no CUDA device is available")
    return torch.device("cuda", index) if name == "cuda" else torch.device(name)
