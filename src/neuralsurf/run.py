"""Opening a finished (or interrupted) run folder for the mesh, render and eval commands."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from neuralsurf.data.spec import DataSpec
from neuralsurf.device import pick_device
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.field.model import NeuralSurface
from neuralsurf.render.occupancy import OccupancyGrid
from neuralsurf.render.renderer import FieldState
from neuralsurf.train.checkpoint import CHECKPOINT, load_checkpoint
from neuralsurf.train.config import TrainConfig, check, from_dict
from neuralsurf.train.field_state import build_model, field_state, resolutions_of
from neuralsurf.train.schedules import growth_of, step_values


@dataclass
class Run:
    """A trained model with what is needed to use it."""

    path: Path
    cfg: TrainConfig
    data: DataSpec
    model: NeuralSurface
    step: int
    to_world: np.ndarray  # (4, 4) normalised -> world
    background_color: torch.Tensor | None
    device: torch.device
    schedule_step: int | None = None  # where the schedules are (time-budget runs), else step

    def field_state(self) -> FieldState:
        res = resolutions_of(self.model)
        at = self.step if self.schedule_step is None else self.schedule_step
        values = step_values(self.cfg.schedule, at, res, growth_of(res))
        return field_state(self.model, self.cfg, values)

    def occupancy(self) -> OccupancyGrid | None:
        """An occupancy grid refreshed from the final SDF (faster renders), if the run used one."""
        res = self.cfg.sampling.occupancy_res
        if res <= 0:
            return None
        grid = OccupancyGrid(res, self.cfg.sampling.occupancy_margin, self.device)
        grid.update(self.sdf_fn())
        return grid

    def sdf_fn(self):
        state = self.field_state()

        def sdf(x: torch.Tensor) -> torch.Tensor:
            return self.model.sdf.sdf(x, state.level_mask)

        return sdf

    def color_fn(self):
        """Vertex colours: the colour network seen from the outside (view direction = -normal)."""
        state = self.field_state()

        def color(x: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
            _, feat = self.model.sdf(x, state.level_mask)
            return self.model.color(x, normal, -normal, feat, None)

        return color


def _first_problem(exc: RuntimeError) -> str:
    """The first line of detail of a ``load_state_dict`` error (it lists every mismatch)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    detail = lines[1] if len(lines) > 1 else lines[0] if lines else "unknown mismatch"
    more = f" (and {len(lines) - 2} more)" if len(lines) > 2 else ""
    return (detail[:200] + "..." if len(detail) > 200 else detail) + more


def open_run(path: Path | str, device: str = "auto", checkpoint: Path | str | None = None) -> Run:
    """Open a run folder (its ``checkpoint.pt``, or another checkpoint file of it)."""
    path = Path(path)
    if not path.is_dir():
        what = "it is a file" if path.exists() else "it does not exist"
        raise NeuralsurfError(f"{where(path)} is not a run folder ({what})")
    file = Path(checkpoint) if checkpoint else path / CHECKPOINT
    state = load_checkpoint(file)
    try:
        cfg = check(from_dict(TrainConfig, state["config"]))
        scene = state["scene"]
        model = build_model(cfg, scene["n_images"], scene["background"])
        data = DataSpec(**state["data"])
        step = int(state["step"])
        to_world = np.asarray(scene["to_world"], np.float64).reshape(4, 4)
        bg = scene["background_color"]
    except NeuralsurfError as exc:
        raise NeuralsurfError(
            f"checkpoint {where(file)} has a config this version cannot use: {exc}"
        ) from None
    except (KeyError, TypeError, ValueError) as exc:
        raise NeuralsurfError(
            f"checkpoint {where(file)} is incomplete or damaged: {type(exc).__name__} {exc}"
        ) from None
    dev = pick_device(device)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        raise NeuralsurfError(
            f"checkpoint {where(file)} does not match its config: {_first_problem(exc)}"
        ) from None
    model.to(dev).eval()
    return Run(
        path,
        cfg,
        data,
        model,
        step,
        to_world,
        None if bg is None else torch.tensor(bg, device=dev),
        dev,
        state.get("schedule_step"),
    )
