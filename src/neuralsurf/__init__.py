"""neuralsurf: Neuralangelo-style neural surface reconstruction from photos to meshes."""

from __future__ import annotations

from typing import TYPE_CHECKING

from neuralsurf.errors import NeuralsurfError

if TYPE_CHECKING:
    from neuralsurf.data.load import load_scene
    from neuralsurf.data.scene import Scene

__all__ = ["NeuralsurfError", "Scene", "load_scene"]
__version__ = "0.1.0"


def __getattr__(name: str):
    # Loaded on first use: ``import neuralsurf.data.capture`` (or the CLI's --help) must not
    # pay for torch, which the scene model needs.
    if name == "load_scene":
        from neuralsurf.data.load import load_scene

        return load_scene
    if name == "Scene":
        from neuralsurf.data.scene import Scene

        return Scene
    raise AttributeError(f"module 'neuralsurf' has no attribute {name!r}")
