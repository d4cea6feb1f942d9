"""The training configuration: one typed dataclass tree, JSON round trip, CLI overrides."""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from neuralsurf.errors import NeuralsurfError
from neuralsurf.field.model import ModelConfig
from neuralsurf.render.renderer import SamplingConfig
from neuralsurf.train.schedules import ScheduleConfig


@dataclass
class TrainConfig:
    """Everything a run needs besides the data path; written to ``RUN/config.json``."""

    preset: str = "neuralangelo-fast"
    """Name of the preset this configuration started from."""
    model: ModelConfig = field(default_factory=ModelConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    budget_minutes: float | None = None
    """Lay the whole schedule over this much training time (``fit --minutes M`` without
    ``--iterations``): at a fraction f of the budget every schedule (warm-up, hash levels,
    curvature, cos-annealing, learning-rate decay) is where it would be at step
    f x ``schedule.iterations``, however fast this machine steps, and training ends at the
    budget with all of it done. None: ``schedule.iterations`` steps."""
    rays_per_step: int = 512
    """Rays per optimisation step, drawn from all training images. With several processes
    (torchrun) this is the effective batch of all of them together: each renders its share."""
    downscale: int = 1
    """Integer image downscale factor."""
    seed: int = 0
    """Seed of every random number generator."""
    device: Literal["cpu", "cuda", "auto"] = "auto"
    """Where to train (``auto``: cuda when available)."""
    threads: int = 0
    """CPU threads for PyTorch (0: one per available core)."""
    log_every: int = 10
    """Steps between scalar logs (TensorBoard and log.jsonl)."""
    val_every: int = 500
    """Steps between validation renders of a held-out view (0: never)."""
    val_downscale: int = 2
    """Extra downscale of validation renders (they are for looking, not for metrics)."""
    checkpoint_every: int = 500
    """Steps between checkpoints (also written on Ctrl-C/SIGTERM and at the end)."""
    snapshot_minutes: tuple[float, ...] = ()
    """Also keep a copy of the checkpoint when the training time passes each of these
    (``RUN/snapshots/min{M}.pt``), e.g. for quality-versus-time curves."""
    render_chunk: int = 1024
    """Rays per chunk when rendering whole images."""
    mesh_resolution: int = 512
    """Marching-cubes resolution of the mesh written when training ends (0: no mesh)."""
    mesh_block: int = 128
    """Block size of the block-wise mesh extraction."""
    fault_patience: int = 5
    """Consecutive steps with a non-finite loss or gradient (each skipped) before training
    rolls back to the last checkpoint."""
    fault_lr_factor: float = 0.5
    """Learning-rate factor applied at each roll-back."""
    fault_max_rollbacks: int = 3
    """Roll-backs allowed before training stops with an error."""


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def _convert(value: Any, tp: Any, name: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise NeuralsurfError(
                f"setting '{name}' must be one of {list(typing.get_args(tp))}, got {value!r}"
            )
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, name)
            except NeuralsurfError as exc:
                errors.append(str(exc))
        raise NeuralsurfError(errors[0] if errors else f"bad value for '{name}'")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise NeuralsurfError(f"setting '{name}' must be a list, got {value!r}")
        (inner, *_rest) = typing.get_args(tp) or (Any,)
        return tuple(_convert(v, inner, name) for v in value)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise NeuralsurfError(f"setting '{name}' must be an object, got {value!r}")
        return from_dict(tp, value, name + ".")
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise NeuralsurfError(f"setting '{name}' must be true or false, got {value!r}")
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise NeuralsurfError(f"setting '{name}' must be a number, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise NeuralsurfError(f"setting '{name}' must be an integer, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise NeuralsurfError(f"setting '{name}' must be a string, got {value!r}")
    return value


def from_dict(cls: type, data: dict, prefix: str = "") -> Any:
    """Build a (nested) dataclass from a dict, checking names and types."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise NeuralsurfError(f"unknown setting '{prefix}{sorted(unknown)[0]}'")
    kwargs = {k: _convert(v, hints[k], prefix + k) for k, v in data.items()}
    return cls(**kwargs)


def apply_overrides(cfg: TrainConfig, overrides: list[str]) -> TrainConfig:
    """Apply ``dotted.name=value`` overrides (values parsed as JSON, else as strings)."""
    data = to_dict(cfg)
    for item in overrides:
        if "=" not in item:
            raise NeuralsurfError(f"--set expects name=value, got '{item}'")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = data
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise NeuralsurfError(f"unknown setting '{key}'")
            node = node[p]
        if parts[-1] not in node:
            raise NeuralsurfError(f"unknown setting '{key}'")
        node[parts[-1]] = value
    return check(from_dict(TrainConfig, data))


def check(cfg: TrainConfig) -> TrainConfig:
    """Reject counts and rates no run can use (a type check cannot: ``rays_per_step=-4`` is
    an integer), naming the setting; returns ``cfg``."""
    grid, sched = cfg.model.sdf.grid, cfg.schedule
    minimum = {
        "rays_per_step": (cfg.rays_per_step, 1),
        "downscale": (cfg.downscale, 1),
        "threads": (cfg.threads, 0),
        "log_every": (cfg.log_every, 1),
        "val_every": (cfg.val_every, 0),
        "val_downscale": (cfg.val_downscale, 1),
        "checkpoint_every": (cfg.checkpoint_every, 0),
        "render_chunk": (cfg.render_chunk, 1),
        "mesh_resolution": (cfg.mesh_resolution, 0),
        "mesh_block": (cfg.mesh_block, 4),
        "sampling.coarse": (cfg.sampling.coarse, 1),
        "sampling.importance_rounds": (cfg.sampling.importance_rounds, 0),
        "sampling.importance": (cfg.sampling.importance, 0),
        "sampling.occupancy_res": (cfg.sampling.occupancy_res, 0),
        "sampling.occupancy_every": (cfg.sampling.occupancy_every, 1),
        "model.sdf.grid.levels": (grid.levels, 0),
        "model.sdf.grid.features": (grid.features, 1),
        "model.sdf.grid.log2_table": (grid.log2_table, 1),
        "model.sdf.grid.min_res": (grid.min_res, 2),
        "model.sdf.grid.max_res": (grid.max_res, grid.min_res),
        "model.sdf.hidden": (cfg.model.sdf.hidden, 1),
        "model.sdf.layers": (cfg.model.sdf.layers, 1),
        "model.sdf.feature_dim": (cfg.model.sdf.feature_dim, 1),
        "model.color.hidden": (cfg.model.color.hidden, 1),
        "model.color.layers": (cfg.model.color.layers, 1),
        "model.background.samples": (cfg.model.background.samples, 1),
        "schedule.iterations": (sched.iterations, 1),
        "schedule.warmup": (sched.warmup, 0),
        "schedule.level_steps": (sched.level_steps, 1),
        "schedule.init_active_levels": (sched.init_active_levels, 1),
    }
    for name, (value, least) in minimum.items():
        if value < least:
            raise NeuralsurfError(f"setting '{name}' must be at least {least}, got {value}")
    if 0 < cfg.mesh_resolution < 8:
        raise NeuralsurfError(
            f"setting 'mesh_resolution' must be 0 (no mesh) or at least 8, got "
            f"{cfg.mesh_resolution}"
        )
    if cfg.budget_minutes is not None and not 0 < cfg.budget_minutes < 1e6:
        raise NeuralsurfError(
            f"setting 'budget_minutes' must be a positive number of minutes, got "
            f"{cfg.budget_minutes}"
        )
    if not sched.lr > 0:
        raise NeuralsurfError(f"setting 'schedule.lr' must be positive, got {sched.lr}")
    return cfg


def save_json(cfg: TrainConfig) -> str:
    return json.dumps(to_dict(cfg), indent=2)
