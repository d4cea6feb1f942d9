"""The training configuration: one typed dataclass tree, JSON round trip, CLI overrides."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import textwrap
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from neuralsurf.bounds import check_bounds, setting
from neuralsurf.errors import NeuralsurfError
from neuralsurf.field.model import ModelConfig
from neuralsurf.render.renderer import SamplingConfig
from neuralsurf.settings.schedules import ScheduleConfig


@dataclass
class TrainConfig:
    """Everything a run needs besides the data path; written to ``RUN/config.json``."""

    preset: str = "neuralangelo-fast"
    """Name of the preset this configuration started from."""
    model: ModelConfig = field(default_factory=ModelConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    budget_minutes: float | None = setting(None, 0, 1000000.0, open_lo=True)
    """Lay the whole schedule over this much training time (``fit --minutes M`` without
    ``--iterations``): at a fraction f of the budget every schedule (warm-up, hash levels,
    curvature, cos-annealing, learning-rate decay) is where it would be at step
    f x ``schedule.iterations``, however fast this machine steps, and training ends at the
    budget with all of it done. None: ``schedule.iterations`` steps."""
    rays_per_step: int = setting(512, 1, 131072)
    """Rays per optimisation step, drawn from all training images. With several processes
    (torchrun) this is the effective batch of all of them together: each renders its share."""
    pixel_sampling: Literal["uniform", "error"] = "uniform"
    """How a step's pixels are drawn from the training images: ``uniform`` over all of them,
    or ``error``: ``error_uniform_share`` of them uniformly and the rest in proportion to the
    colour error last seen in their tile of ``error_tile`` pixels (``train/pixels.py``)."""
    pixel_jitter: bool = False
    """Each training ray goes through a random point of its pixel instead of the pixel's
    centre (instant-ngp). A pixel's colour is the mean over its area; rays through the centres
    alone fit each training view's lattice of points and leave the texture between them, which
    other views see, to chance. 15 minutes of DTU scan 24 at 400 px (2026-12-25, once): 13953
    steps, held-out 24.18 dB, object 24.96, beside the default's 14407 steps, 24.54 and 25.20:
    not the default."""
    error_tile: int = setting(8, 1, 4096)
    """Tile size in pixels of the error map of ``pixel_sampling=error``."""
    error_uniform_share: float = setting(0.5, 0, 1)
    """Share of the rays of ``pixel_sampling=error`` drawn uniformly."""
    error_fade: tuple[float, ...] | None = setting(None, 0, 1000.0)
    """Epochs (rays drawn / training pixels) between which the error-driven share of
    ``pixel_sampling=error`` falls linearly to none; None (the default) never fades.
    On DTU at 60 minutes (0.75, 2) gave 26.33 dB held-out against 25.17 without a fade: the
    map's weight on the hard pixels fits the training views at the held-out ones' cost once
    every pixel has been drawn about once; but the demo's torus lost half its accuracy."""
    downscale: int = setting(1, 1, 1024)
    """Integer image downscale factor."""
    seed: int = setting(0, 0, 9223372036854775807)
    """Seed of every random number generator."""
    device: Literal["cpu", "cuda", "auto"] = "auto"
    """Where to train (``auto``: cuda when available)."""
    threads: int = setting(0, 0, 4096)
    """CPU threads for PyTorch. 0: one per available core, fewer while other processes keep
    cores busy (given back and taken again, see ``train/threads.py``); a fixed count keeps
    it, and 1 makes a CPU run bit-reproducible."""
    log_every: int = setting(10, 1, None)
    """Steps between scalar logs (TensorBoard and log.jsonl)."""
    val_every: int = setting(500, 0, None)
    """Steps between validation renders of a held-out view (0: never)."""
    val_downscale: int = setting(2, 1, 4096)
    """Extra downscale of validation renders (they are for looking, not for metrics)."""
    checkpoint_every: int = setting(500, 0, None)
    """Steps between checkpoints (also written on Ctrl-C/SIGTERM and at the end)."""
    snapshot_minutes: tuple[float, ...] = setting((), 0, 1000000.0, open_lo=True)
    """Also keep a copy of the checkpoint when the training time passes each of these
    (``RUN/snapshots/min{M}.pt``), e.g. for quality-versus-time curves."""
    render_chunk: int = setting(1024, 1, 16777216)
    """Rays per chunk when rendering whole images."""
    mesh_resolution: int = setting(512, 0, 8192)
    """Marching-cubes resolution of the mesh written when training ends (0: no mesh)."""
    mesh_block: int = setting(128, 4, 1024)
    """Block size of the block-wise mesh extraction."""
    fault_patience: int = setting(5, 1, 1000000)
    """Consecutive steps with a non-finite loss or gradient (each skipped) before training
    rolls back to the last checkpoint."""
    fault_lr_factor: float = setting(0.5, 0, 1, open_lo=True)
    """Learning-rate factor applied at each roll-back."""
    fault_max_rollbacks: int = setting(3, 0, 1000)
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
        for a in [a for a in args if a is not type(None)]:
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
    if tp in _SCALARS:
        what, accepted = _SCALARS[tp]
        # JSON's true and false are ints to Python: only a bool setting takes them.
        if isinstance(value, accepted) and (tp is bool or not isinstance(value, bool)):
            return float(value) if tp is float else value
        raise NeuralsurfError(f"setting '{name}' must be {what}, got {value!r}")
    return value


# What a scalar setting is called in an error, and the JSON values it takes.
_SCALARS = {
    bool: ("true or false", bool),
    float: ("a number", int | float),
    int: ("an integer", int),
    str: ("a string", str),
}


def from_dict(cls: type, data: dict, prefix: str = "") -> Any:
    """Build a (nested) dataclass from a dict, checking names and types."""
    hints = typing.get_type_hints(cls)
    if unknown := set(data) - {f.name for f in dataclasses.fields(cls)}:
        raise NeuralsurfError(f"unknown setting '{prefix}{sorted(unknown)[0]}'")
    return cls(**{k: _convert(v, hints[k], prefix + k) for k, v in data.items()})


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
        node[parts[-1]] = _merge(node[parts[-1]], value)
    return check(from_dict(TrainConfig, data))


def _merge(current: Any, value: Any) -> Any:
    """A partial object (``sampling={"coarse": 8}``) changes only the fields it names."""
    if isinstance(current, dict) and isinstance(value, dict):
        return {**current, **{k: _merge(current.get(k), v) for k, v in value.items()}}
    return value


def check(cfg: TrainConfig) -> TrainConfig:
    """Reject settings no run can use, naming the setting (a type check cannot:
    ``rays_per_step=-4`` is an integer): every field's range (declared with the field),
    finite floats, and the combinations that cannot work together; returns ``cfg``."""
    check_bounds(cfg)
    grid, sched = cfg.model.sdf.grid, cfg.schedule
    if grid.max_res < grid.min_res:
        raise NeuralsurfError(
            f"setting 'model.sdf.grid.max_res' must be at least min_res ({grid.min_res}), got "
            f"{grid.max_res}"
        )
    if 0 < cfg.mesh_resolution < 8:
        raise NeuralsurfError(
            f"setting 'mesh_resolution' must be 0 (no mesh) or at least 8, got "
            f"{cfg.mesh_resolution}"
        )
    fade = cfg.error_fade
    if fade is not None and (len(fade) != 2 or fade[0] > fade[1]):
        raise NeuralsurfError(
            "setting 'error_fade' must be two epochs (start, end) with start <= end, got "
            f"{list(cfg.error_fade)}"
        )
    if bad_skip := [k for k in cfg.model.sdf.skips if not 0 < k < cfg.model.sdf.layers]:
        raise NeuralsurfError(
            f"setting 'model.sdf.skips' names hidden layer {bad_skip[0]}, but the layers that "
            f"can receive the input again are 1..{cfg.model.sdf.layers - 1}"
        )
    if (
        sched.gradient == "analytical"
        and cfg.model.sdf.encoding == "hashgrid"
        and grid.backend in ("cpp", "triton")
    ):
        raise NeuralsurfError(
            f"setting 'model.sdf.grid.backend'='{grid.backend}' has no second derivative, which "
            "schedule.gradient='analytical' needs (the eikonal loss differentiates the "
            "gradient): use backend 'auto' or 'torch'"
        )
    return cfg


def check_length(minutes: float | None, iterations: int | None) -> None:
    """The ``--minutes`` and ``--iterations`` of fit and demo: positive and finite."""
    if minutes is not None and not 0 < minutes < 1e6:
        raise NeuralsurfError(f"--minutes must be positive and finite, got {minutes}")
    if iterations is not None and not 0 < iterations <= 10**8:
        raise NeuralsurfError(f"--iterations must be between 1 and 10^8, got {iterations}")


def _field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (the string literal that follows it)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def describe_settings(cfg: Any, prefix: str = "") -> list[str]:
    """One line per setting of ``cfg`` (a preset): name, value, range, and its docstring."""
    lines = []
    docs = _field_docs(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            lines += describe_settings(value, f"{prefix}{f.name}.")
            continue
        bounds = f.metadata.get("bounds")
        rng = f" ({bounds.describe()})" if bounds is not None else ""
        lines.append(f"{prefix}{f.name} = {json.dumps(value)}{rng}: {docs.get(f.name, '')}")
    return lines
