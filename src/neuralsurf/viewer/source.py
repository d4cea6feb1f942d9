"""The model a viewer draws for a run folder (``neuralsurf view``), and the run's cameras."""

from __future__ import annotations

import threading

from neuralsurf.data.scene import Scene
from neuralsurf.errors import NeuralsurfError
from neuralsurf.run import Run
from neuralsurf.viewer.render import ModelView


def training_cameras(run: Run) -> Scene | None:
    """The run's training split (cameras; images are read when a thumbnail needs them), or
    None, with a note, when its data cannot be read any more (moved, another machine)."""
    try:
        return run.data.load("train", run.cfg.downscale)
    except NeuralsurfError as exc:
        print(f"viewer: showing the model without its cameras: {exc}")
        return None


class RunSource:
    """A finished (or checkpointed) run; :meth:`set` swaps in a newer checkpoint."""

    def __init__(self, run: Run):
        self._lock = threading.Lock()
        self.set(run)

    def set(self, run: Run) -> None:
        # The occupancy grid skips empty space: renders are several times faster with it.
        view = ModelView(
            run.model,
            run.field_state(),
            run.cfg.sampling,
            run.background_color,
            run.occupancy(),
            run.step,
        )
        with self._lock:
            self.run, self._view = run, view

    @property
    def step(self) -> int:
        return self._view.step

    def view(self) -> ModelView:
        with self._lock:
            return self._view

    def status(self) -> str:
        r = self.run
        levels = r.field_state().level_mask
        active = "" if levels is None else f" · {int(levels.sum())}/{len(levels)} levels"
        return f"**{r.path.name}** · step {r.step} / {r.cfg.schedule.iterations}{active}"
