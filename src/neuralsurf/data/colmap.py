"""COLMAP sparse models (placeholder until the loader lands)."""
from pathlib import Path

from neuralsurf.errors import NeuralsurfError


def detect(path: Path) -> bool:
    return False


def load(path: Path):
    raise NeuralsurfError("COLMAP loader not yet implemented")
