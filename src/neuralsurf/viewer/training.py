"""``fit --viewer``: the viewer on the live trainer, its training controls, and the hook.

The trainer calls :meth:`TrainingViewer.between_steps` after every step (``Trainer.fit``'s
``between_steps``). Everything that touches the trainer happens there, on the training
thread, while no step runs: saving a checkpoint, pausing (the hook blocks), and running the
render thread's jobs on the model within the time budget of the
:class:`~neuralsurf.viewer.gate.StepGate`. The model is never copied and never read while a
step runs, so the training result is the same with and without the viewer.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from viser import uplot

from neuralsurf.train.trainer import Trainer
from neuralsurf.viewer.app import Viewer
from neuralsurf.viewer.gate import StepGate
from neuralsurf.viewer.render import ModelView

# The render shows newer weights at most this often: the weights change every step, and a
# still camera's full-size image is rendered again each time (192 px: 37k rays).
REFRESH_S = 10.0
# Status text and curves are sent at most this often: each update redraws the page, which on
# a browser without a GPU (software WebGL) costs a fair share of a core.
GUI_EVERY_S = 2.0
MAX_POINTS = 2000  # points per curve (older ones thinned out)


class TrainingViewer:
    """A :class:`~neuralsurf.viewer.app.Viewer` of a training run with its controls.

    ``share``: the fraction of wall-clock time the viewer may take from training (renders
    and meshes run only in that share, between steps); ``paused``: hold training after its
    first step until Resume is pressed.
    """

    def __init__(
        self,
        trainer: Trainer,
        host: str = "127.0.0.1",
        port: int = 8080,
        share: float = 0.04,
        paused: bool = False,
        max_side: int = 192,
    ):
        self.trainer = trainer
        self.gate = StepGate(share)
        self.paused = paused
        self._save = threading.Event()
        self._steps: list[float] = []
        self._loss: list[float] = []
        self._psnr: list[float] = []
        self._last_gui = 0.0
        self._last_refresh = 0.0
        self._last: dict = {}
        self.paused_jobs = 0
        self.viewer = Viewer(
            self._view,
            trainer.scene.to_world.numpy(),
            trainer.scene,
            host=host,
            port=port,
            max_side=max_side,
            mesh_resolution=64,
            rays_per_strip=1024,
            run=self.gate.run,
            device=trainer.device,
            title=f"neuralsurf: training {trainer.run_dir.name}",
        )
        self._controls()

    def _view(self) -> ModelView:
        t = self.trainer
        return ModelView(
            t.model, t.current_state(), t.cfg.sampling, t.bg_color, t.occupancy, t.step
        )

    def _controls(self) -> None:
        gui = self.viewer.server.gui
        with gui.add_folder("Training", order=-1):
            self.progress = gui.add_progress_bar(0.0, animated=False)
            self.text = gui.add_markdown("starting ...")
            self.pause_button = gui.add_button("Pause training" if not self.paused else "Resume")
            self.save_button = gui.add_button("Save checkpoint now")
            self.save_text = gui.add_markdown("")
            empty = (np.zeros(0), np.zeros(0))
            self.loss_plot = gui.add_uplot(
                empty,
                (uplot.Series(label="step"), uplot.Series(label="loss", stroke="#d9480f")),
                title="loss",
                aspect=2.0,
                scales={"y": uplot.Scale(distr=3)},
            )
            self.psnr_plot = gui.add_uplot(
                empty,
                (uplot.Series(label="step"), uplot.Series(label="PSNR (dB)", stroke="#1971c2")),
                title="PSNR (training rays)",
                aspect=2.0,
            )
        self.pause_button.on_click(self._toggle_pause)
        self.save_button.on_click(lambda _: self._save.set())

    def _toggle_pause(self, _event) -> None:
        self.paused = not self.paused
        self.pause_button.label = "Resume" if self.paused else "Pause training"

    # -- the hook (training thread, between steps) ----------------------------------------------
    def between_steps(self, trainer: Trainer, metrics: dict) -> None:
        if metrics:
            self._record(metrics)
        now = time.perf_counter()
        if now - self._last_refresh >= REFRESH_S:
            self._last_refresh = now
            self.viewer.model_changed()
        if self._save.is_set():
            self._save_now()
        if now - self._last_gui >= GUI_EVERY_S:
            self._update_gui()
        if self.paused:
            self._update_gui()
            print(f"viewer: training paused at step {trainer.step}", flush=True)
            before = self.gate.jobs
            # A signal (Ctrl-C, SIGTERM) ends the pause: the trainer then stops and saves.
            while self.paused and not trainer.signalled:
                self.gate.serve_for(0.1)
                if self._save.is_set():
                    self._save_now()
                if time.perf_counter() - self._last_gui >= GUI_EVERY_S:
                    self._update_gui()
            self.paused_jobs += self.gate.jobs - before
            print(f"viewer: training resumed at step {trainer.step}", flush=True)
            self._update_gui()
        self.gate.between_steps()

    def _save_now(self) -> None:
        self._save.clear()
        self.trainer.save()
        self.save_text.content = f"saved checkpoint at step {self.trainer.step}"
        print(f"viewer: saved checkpoint at step {self.trainer.step}", flush=True)

    def _record(self, m: dict) -> None:
        self._last = m
        self._steps.append(float(m["step"]))
        self._loss.append(float(m["loss"]))
        self._psnr.append(float(m["psnr"]))
        if len(self._steps) > MAX_POINTS:
            for series in (self._steps, self._loss, self._psnr):
                del series[1::2]

    def _update_gui(self) -> None:
        self._last_gui = time.perf_counter()
        t, m = self.trainer, self._last
        total = t.cfg.schedule.iterations
        self.progress.value = 100.0 * t.step / max(total, 1)
        state = "paused" if self.paused else "training"
        parts = [f"**{state}** · step {t.step} / {total}"]
        if m:
            parts.append(f"{m['it_per_s']:.1f} it/s")
            parts.append(f"loss {m['loss']:.4f} · PSNR {m['psnr']:.2f} dB")
            if levels := len(t.resolutions):
                parts.append(f"levels {m['active_levels']} / {levels}")
        parts.append(f"viewer {self.gate.used_s:.1f} s ({self.gate.jobs} jobs)")
        self.text.content = " · ".join(parts)
        if len(self._steps) >= 2:
            x = np.asarray(self._steps)
            self.loss_plot.data = (x, np.asarray(self._loss))
            self.psnr_plot.data = (x, np.asarray(self._psnr))

    def close(self) -> None:
        """Training has ended: no more jobs; the server stops."""
        self.gate.close()
        self.viewer.close()
