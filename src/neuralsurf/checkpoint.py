"""Checkpoints: their layout, the random-number state they keep, and atomic writes.

A checkpoint is the dict :meth:`Checkpoint.pack` writes and :func:`read_checkpoint` reads
back: ``model`` and ``optimizer`` state dicts, ``step``, ``schedule_step`` (where the
schedules are: a time-budget run's fraction of ``schedule.iterations``), ``elapsed``
(training seconds), ``lr_scale`` and ``rollbacks`` (fault roll-backs), ``world``
(processes), ``config`` (the :class:`TrainConfig` as a dict), ``data`` (the
:class:`DataSpec`), ``fingerprint`` (of the capture), ``scene`` (``n_images``,
``background``, ``background_color``, ``to_world``), ``occupancy`` (the grid's cells),
``rng`` (:func:`rng_state`) and ``error_map`` (the pixel sampler's, or None). The trainer
writes it; :mod:`neuralsurf.run` and the trainer's resume and roll-back read it.

Writes go to a temporary file in the same folder, fsync, then rename: a reader never sees a
torn file, either the previous checkpoint or the new one exists under the final name.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from neuralsurf.atomic import atomic_write_bytes
from neuralsurf.data.spec import DataSpec
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.settings.config import TrainConfig, check, from_dict, to_dict

CHECKPOINT = "checkpoint.pt"


@dataclass
class Checkpoint:
    """What a checkpoint holds: enough to open a finished run (the settings, the capture, the
    model's weights and frame), and what an exact resume needs besides."""

    cfg: TrainConfig
    data: DataSpec
    model: dict[str, torch.Tensor]  # the model's state dict
    step: int
    n_images: int
    background: bool  # whether the model has a background network
    background_color: list[float] | None  # the capture's known background, if any
    to_world: np.ndarray  # (4, 4) normalised -> world
    schedule_step: int | None = None  # where the schedules are (time-budget runs), else step
    fingerprint: str | None = None
    optimizer: dict[str, Any] | None = None
    elapsed: float = 0.0
    faults: dict[str, Any] = field(default_factory=dict)  # FaultPolicy.state()
    world: int = 1
    occupancy: torch.Tensor | None = None  # the grid's occupied cells
    rng: dict[str, Any] | None = None  # rng_state()
    error_map: dict[str, Any] | None = None  # ErrorMap.state() of pixel_sampling=error

    def check_capture(self, fingerprint: str, run_dir: Path) -> None:
        """Refuse to resume on a capture other than the one trained on (``fingerprint``:
        :func:`neuralsurf.data.spec.fingerprint` of the capture found now)."""
        if self.fingerprint not in (None, fingerprint):
            raise NeuralsurfError(
                f"the capture at {where(self.data.path)} is not the one run {where(run_dir)} "
                "was trained on (its images, sizes or cameras differ): restore it, or start a "
                "new run"
            )

    def pack(self) -> dict[str, Any]:
        """The dict that is saved."""
        return {
            "model": self.model,
            "optimizer": self.optimizer,
            "step": self.step,
            "schedule_step": self.schedule_step,
            "elapsed": self.elapsed,
            **self.faults,
            "world": self.world,
            "config": to_dict(self.cfg),
            "data": to_dict(self.data),
            "fingerprint": self.fingerprint,
            "scene": {
                "n_images": self.n_images,
                "background": self.background,
                "background_color": self.background_color,
                "to_world": self.to_world.tolist(),
            },
            "occupancy": self.occupancy,
            "rng": self.rng,
            "error_map": self.error_map,
        }


def read_checkpoint(path: Path) -> Checkpoint:
    """The checkpoint file ``path``, its settings checked as any config is."""
    state = load_checkpoint(path)
    try:
        scene = state["scene"]
        return Checkpoint(
            cfg=check(from_dict(TrainConfig, state["config"])),
            data=DataSpec(**state["data"]),
            model=state["model"],
            step=int(state["step"]),
            n_images=scene["n_images"],
            background=scene["background"],
            background_color=scene["background_color"],
            to_world=np.asarray(scene["to_world"], np.float64).reshape(4, 4),
            schedule_step=state.get("schedule_step"),
            fingerprint=state.get("fingerprint"),
            optimizer=state.get("optimizer"),
            elapsed=float(state.get("elapsed", 0.0)),
            faults={k: state[k] for k in ("lr_scale", "rollbacks") if k in state},
            world=int(state.get("world", 1)),
            occupancy=state.get("occupancy"),
            rng=state.get("rng"),
            error_map=state.get("error_map"),
        )
    except NeuralsurfError as exc:
        raise NeuralsurfError(
            f"checkpoint {where(path)} has a config this version cannot use: {exc}"
        ) from None
    except (KeyError, TypeError, ValueError) as exc:
        raise NeuralsurfError(
            f"checkpoint {where(path)} is incomplete or damaged: {type(exc).__name__} {exc}"
        ) from None


def load_weights(path: Path, target: torch.nn.Module | torch.optim.Optimizer, weights) -> None:
    """``target.load_state_dict(weights)`` (of checkpoint ``path``), refused in one line when
    they do not fit."""
    try:
        target.load_state_dict(weights)
    except (RuntimeError, ValueError, KeyError, TypeError) as exc:
        raise NeuralsurfError(
            f"checkpoint {where(path)} does not match its config: {_first_problem(exc)}"
        ) from None


def _first_problem(exc: Exception) -> str:
    """The first line of detail of a ``load_state_dict`` error (it lists every mismatch)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    detail = lines[1] if len(lines) > 1 else lines[0] if lines else "unknown mismatch"
    more = f" (and {len(lines) - 2} more)" if len(lines) > 2 else ""
    return (detail[:200] + "..." if len(detail) > 200 else detail) + more


def rng_state(generator: torch.Generator) -> dict[str, Any]:
    """Every random-number generator's state, for an exact resume."""
    return {
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
    }


def restore_rng(rng: dict[str, Any], generator: torch.Generator) -> None:
    torch.set_rng_state(rng["torch"])
    generator.set_state(rng["generator"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """``state`` written atomically (a failed write is one line naming the file)."""
    atomic_write_bytes(path, lambda f: torch.save(state, f))


def load_checkpoint(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise NeuralsurfError(f"no checkpoint at {where(path)} (train with 'neuralsurf fit' first)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise NeuralsurfError(f"cannot read checkpoint {where(path)}: {exc}") from None
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise NeuralsurfError(f"{where(path)} is not a neuralsurf checkpoint")
    return state


def refuse_a_trained_run(run_dir: Path) -> None:
    """A new run must not replace one that has trained; a run refused or killed before its
    first step (a checkpoint at step 0) may be replaced, one that cannot be read may not."""
    path = run_dir / CHECKPOINT
    if not path.exists():
        return
    try:
        steps = int(load_checkpoint(path).get("step", 1))
    except NeuralsurfError:
        steps = 1
    if steps > 0:
        raise NeuralsurfError(
            f"{where(run_dir)} already holds a run: pass --resume to continue it, "
            "or choose another --output"
        )
