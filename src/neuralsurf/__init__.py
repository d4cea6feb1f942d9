"""neuralsurf: Neuralangelo-style neural surface reconstruction from photos to meshes."""

from neuralsurf.data.load import load_scene
from neuralsurf.data.scene import Scene
from neuralsurf.errors import NeuralsurfError

__all__ = ["NeuralsurfError", "Scene", "load_scene"]
__version__ = "0.1.0"
