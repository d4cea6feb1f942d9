"""Settings that shrink neuralangelo-fast to milliseconds per step: as a config for tests
that build a Trainer (:func:`tiny_config`), and as ``--set`` items for command-line tests
(also read by the torchrun worker ``ddp_worker.py``)."""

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
    "sampling.coarse=16",
    "sampling.importance_rounds=1",
    "sampling.importance=8",
    "rays_per_step=64",
    "schedule.warmup=2",
    "schedule.init_active_levels=2",
    "log_every=1",
    "val_every=5",
    "mesh_resolution=32",
    "device=cpu",
]

DDP_SCENE = "synthetic:torus?views=8&size=24"

# Schedules that do not depend on the run's length (no decay milestones, no annealing), so
# that k steps then a resume to 2k equal 2k steps; occupancy on, for ragged samples per ray.
DDP_SET = [
    *TINY_SET,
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
    from neuralsurf.settings.config import apply_overrides
    from neuralsurf.settings.presets import preset

    cfg = apply_overrides(preset("neuralangelo-fast"), DDP_SET)
    cfg.schedule.iterations = iterations
    return cfg


def tiny_config(iterations: int = 30, **schedule):
    """neuralangelo-fast shrunk to a few milliseconds per step."""
    import dataclasses

    from neuralsurf.encoding.hashgrid import HashGridConfig
    from neuralsurf.field.color import ColorConfig
    from neuralsurf.render.renderer import SamplingConfig
    from neuralsurf.settings.presets import preset

    cfg = preset("neuralangelo-fast")
    cfg.model.sdf.grid = HashGridConfig(
        levels=4, features=2, log2_table=12, min_res=8, max_res=32, backend="torch"
    )
    cfg.model.sdf.hidden, cfg.model.sdf.feature_dim = 32, 16
    cfg.model.color = ColorConfig(hidden=32, layers=1, sh_degree=2)
    cfg.sampling = SamplingConfig(coarse=16, importance_rounds=1, importance=8)
    cfg.rays_per_step = 128
    cfg.schedule = dataclasses.replace(
        cfg.schedule,
        iterations=iterations,
        warmup=5,
        level_steps=10,
        init_active_levels=2,
        curvature_warmup=10,
        **schedule,
    )
    cfg.device = "cpu"
    cfg.log_every, cfg.val_every, cfg.checkpoint_every = 1, 0, 0
    cfg.mesh_resolution = 32
    return cfg
