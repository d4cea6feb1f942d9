"""The one set of settings that shrinks neuralangelo-fast to milliseconds per step, for every
test that trains: as ``--set`` items for command-line tests (:func:`tiny_args`, also read by
the torchrun worker ``ddp_worker.py``) and as a config for tests that build a Trainer
(:func:`tiny_config`)."""

TINY_SET = [
    "model.sdf.grid.levels=4",
    "model.sdf.grid.log2_table=12",
    "model.sdf.grid.min_res=8",
    "model.sdf.grid.max_res=32",
    "model.sdf.grid.backend=torch",
    "model.sdf.hidden=32",
    "model.sdf.feature_dim=16",
    "model.color.hidden=32",
    "model.color.layers=1",
    "model.color.grid.levels=4",
    "model.color.grid.log2_table=12",
    "model.color.grid.min_res=8",
    "model.color.grid.max_res=32",
    "model.color.grid.backend=torch",
    "sampling.coarse=16",
    "sampling.importance_rounds=1",
    "sampling.importance=8",
    "rays_per_step=64",
    "schedule.warmup=2",
    "schedule.init_active_levels=2",
    "schedule.level_steps=10",  # every level active by step 21
    "schedule.curvature_warmup=10",
    "log_every=1",
    "val_every=5",
    "mesh_resolution=32",
    "device=cpu",
]


def tiny_args(*extra: str) -> list[str]:
    """:data:`TINY_SET` and ``extra`` as ``--set`` arguments of a command."""
    return [a for item in (*TINY_SET, *extra) for a in ("--set", item)]


def tiny_config(iterations: int = 30, *extra: str):
    """:data:`TINY_SET` as a config of ``iterations`` steps, without validation renders or
    periodic checkpoints, then ``extra`` items (``key=value`` as for ``--set``)."""
    from neuralsurf.settings.config import apply_overrides
    from neuralsurf.settings.presets import preset

    items = [*TINY_SET, "val_every=0", "checkpoint_every=0", f"schedule.iterations={iterations}"]
    return apply_overrides(preset("neuralangelo-fast"), [*items, *extra])


DDP_SCENE = "synthetic:torus?views=8&size=24"

# Schedules that do not depend on the run's length (no decay milestones, no annealing), so
# that k steps then a resume to 2k equal 2k steps; occupancy on, for ragged samples per ray.
DDP_EXTRA = [
    "schedule.decay_at=[]",
    "schedule.anneal_end=0",
    "schedule.level_steps=3",
    "sampling.occupancy_res=16",
    "sampling.occupancy_every=4",
    "val_every=0",
    "checkpoint_every=0",
    "threads=1",  # bit-reproducible on CPU (multi-threaded scatter-adds are not)
]


def ddp_config(iterations: int):
    return tiny_config(iterations, *DDP_EXTRA)
