"""Synthetic scenes (placeholder until the module lands)."""
from neuralsurf.errors import NeuralsurfError


def capture(name: str):
    raise NeuralsurfError("synthetic scenes not yet implemented")
