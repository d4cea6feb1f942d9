"""Where a run's training data comes from, as stored in its checkpoint and ``data.json``."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuralsurf.data.load import load_scene
from neuralsurf.data.scene import Scene


@dataclass
class DataSpec:
    """Where the training data comes from (stored in the checkpoint for later commands)."""

    path: str
    format: str = "auto"
    holdout_every: int = 8
    center: tuple[float, float, float] | None = None
    radius: float | None = None

    def __post_init__(self) -> None:
        # Absolute, so that a run resumed (or meshed, rendered) from another working folder
        # reads the same capture, not whatever lies at the same relative path there.
        if not self.path.startswith("synthetic:") and self.path:
            self.path = str(Path(self.path).expanduser().absolute())

    def load(self, split: str, downscale: int, streaming: bool = False) -> Scene:
        """The capture's ``split`` (``streaming``: images read when asked for)."""
        return load_scene(
            self.path,
            split=split,
            downscale=downscale,
            format=self.format,
            holdout_every=self.holdout_every,
            center=self.center,
            radius=self.radius,
            streaming=streaming,
        )


def fingerprint(scene: Scene) -> str:
    """A hash of what a run learns from: image names, size, cameras and the normalised frame.
    A resumed run refuses a capture whose fingerprint changed."""
    h = hashlib.sha256()
    h.update(json.dumps([scene.image_names, scene.width, scene.height]).encode())
    for t in (scene.K, scene.c2w, scene.to_world):
        h.update(np.round(t.double().numpy(), 6).tobytes())
    return h.hexdigest()[:16]
