"""Presets: named :class:`TrainConfig` objects (override any field with ``--set``).

- ``neuralangelo``: the official settings (DESIGN.md section 1), for GPUs: 500k steps.
- ``neuralangelo-fast``: our default for a 2-core CPU: 3000 schedule steps, or the schedule
  laid over ``fit --minutes M``; the final pass evaluates only the samples that carry weight
  (``sampling.prune_weight``), half of each step's rays go where the colour error is
  (``pixel_sampling``), the learning rate decays late and the background has NeuS's 32 samples
  and 10 frequencies, evaluated only behind rays the object does not hide; 2 rounds of 8
  importance samples; the occupancy grid refreshed every 64 steps; renders leave out the
  samples that carry no weight (``sampling.render_prune_weight``); the colour network reads a
  hash grid of its own, its levels capped at twice the training pixels' footprint
  (``model.color.grid_cap``). With that grid (2026-12-25): 10 minutes of Spot at 200 px: 8807
  steps, Chamfer 0.00096; 15 minutes of DTU scan 24 at 400 px: 11000 and 11138 steps, held-out
  PSNR 25.41 and 25.81 dB on its 7 held-out views (object 26.19 and 26.06); 15 minutes of the
  fox: 8962 steps, 28.24 dB on 3 held-out views.
- ``ag``, ``ag-p``, ``ng``, ``ng-p``: the paper's ablations (analytical/numerical gradients,
  with/without progressive levels) on top of ``neuralangelo-fast`` so each runs on a CPU;
  ``ng-p`` is ``neuralangelo-fast`` itself.
- ``neus``: the NeuS baseline: positional-encoding MLP (8x256, skip at 4), analytical
  gradients, no hash grid.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from neuralsurf.encoding.hashgrid import HashGridConfig
from neuralsurf.errors import NeuralsurfError
from neuralsurf.field.background import BackgroundConfig
from neuralsurf.field.color import ColorConfig
from neuralsurf.field.model import ModelConfig
from neuralsurf.field.sdf import SDFConfig
from neuralsurf.render.renderer import SamplingConfig
from neuralsurf.settings.config import TrainConfig
from neuralsurf.settings.schedules import ScheduleConfig


def neuralangelo() -> TrainConfig:
    return TrainConfig(
        preset="neuralangelo",
        model=ModelConfig(
            sdf=SDFConfig(
                grid=HashGridConfig(levels=16, features=8, log2_table=22, min_res=32, max_res=2048),
                hidden=256,
                layers=1,
                feature_dim=256,
            ),
            color=ColorConfig(hidden=256, layers=4, sh_degree=3, appearance_dim=8),
            background=BackgroundConfig(samples=32, hidden=256, layers=8),
        ),
        sampling=SamplingConfig(coarse=64, importance_rounds=4, importance=16),
        schedule=ScheduleConfig(
            iterations=500_000,
            warmup=5_000,
            level_steps=5_000,
            init_active_levels=4,
            curvature_warmup=5_000,
            anneal_end=0.1,
        ),
        rays_per_step=512,
        val_every=5_000,
        checkpoint_every=10_000,
        mesh_resolution=2048,
    )


def neuralangelo_fast() -> TrainConfig:
    return TrainConfig(
        preset="neuralangelo-fast",
        model=ModelConfig(
            sdf=SDFConfig(
                grid=HashGridConfig(levels=12, features=2, log2_table=19, min_res=16, max_res=512),
                hidden=64,
                layers=1,
                feature_dim=64,
            ),
            # The colour network reads a hash grid of its own, 6 levels from 128 to 1024, capped
            # at twice the training pixels' footprint (``grid_cap``). 15 min of DTU scan 24 at
            # 400 px (2026-12-25, side by side, all 6 levels kept): 11000 and 11138 steps,
            # held-out 25.41 and 25.81 dB, object 26.19 and 26.06, SSIM 0.858 and 0.860 against
            # 14407 steps, 24.54, object 25.20, SSIM 0.817 without; the fox 15 min 28.24 dB
            # (all 6 kept); Spot 10 min, its 4 levels to 446: Chamfer 0.00096. Without the cap
            # the demo's torus (64 px) closed its hole with a disc the grid painted: Chamfer
            # 0.02148 against 0.0033; with its 128 level alone (the cap's choice) 0.00331.
            color=ColorConfig(
                hidden=64,
                layers=2,
                sh_degree=3,
                appearance_dim=0,
                encoding="hashgrid",
                grid=HashGridConfig(levels=6, features=2, log2_table=19, min_res=128, max_res=1024),
                grid_cap=2.0,
            ),
            # 15 min of DTU scan 24 at 400 px, all 7 held-out views: 25.15 and 25.00 dB with 32
            # samples and 10 frequencies (two runs), 24.36 with 16 and 6, 24.28 with 64 and 10:
            # before, the scenery beyond the sphere (the table's far edge) held 37-59 % of the
            # error in 4 of the 7 views.
            background=BackgroundConfig(samples=32, hidden=64, layers=3, freqs=10),
        ),
        # The background is not evaluated behind what the object hides: 11 % faster steps at
        # the end of a 15-minute DTU run (156 against 138 ms), colours within 1e-3.
        # 8 importance samples a round, not 16: 44-75 % more steps in the same minutes
        # (2026-12-24: DTU 15 min 8929 against 6178-6500 steps, object 25.23 against
        # 25.01-25.11 dB; fox 15 min 27.90 against 27.34; Spot 10 min Chamfer 0.00096).
        # Renders leave out the samples below 1e-5: validations, eval and the viewer twice as
        # fast (DTU's 7 held-out views: 65 against 128 s, PSNR within 0.002 dB). The grid is
        # refreshed every 64 steps: 7 % faster late DTU steps, the fox 27.84 against 27.90 dB.
        # 16 coarse samples over the occupied span, not 32: 18-23 % more steps (2026-12-24
        # evening, DTU 15 min: 13163 and 13761 against 11149 steps; held-out 25.65 and 25.03
        # against 24.96 dB, object 25.38 and 25.49 against 25.26, SSIM 0.824 and 0.823
        # against 0.811; fox 27.98 dB; evaluations 30 % faster).
        sampling=SamplingConfig(
            coarse=16,
            importance_rounds=2,
            importance=8,
            occupancy_res=64,
            occupancy_every=64,
            prune_weight=1e-3,
            render_prune_weight=1e-5,
            background_cutoff=1e-3,
        ),
        schedule=ScheduleConfig(
            iterations=3_000,
            lr=1e-2,
            weight_decay=1e-2,
            # Short runs learn most at the full rate: 15 min of DTU at 400 px, held-out PSNR
            # 24.50 dB decaying at 80 % and 95 % against 24.26 at 60 % and 80 %.
            decay_at=(0.8, 0.95),
            warmup=100,
            level_steps=150,
            init_active_levels=4,
            curvature_warmup=300,
            anneal_end=0.1,
        ),
        # 15 min of DTU scan 24 at 400 px: held-out PSNR 26.28 dB against 24.50 uniformly.
        pixel_sampling="error",
        rays_per_step=512,
        # A validation render counts as training time: 6.6 s each late in a 15-minute DTU run
        # (200x150 px); every 500 steps, they and the checkpoints took 66 s of its 900.
        val_every=1000,
        checkpoint_every=500,
        mesh_resolution=512,
    )


def _variant(name: str, **schedule) -> Callable[[], TrainConfig]:
    def make() -> TrainConfig:
        cfg = neuralangelo_fast()
        return dataclasses.replace(
            cfg, preset=name, schedule=dataclasses.replace(cfg.schedule, **schedule)
        )

    return make


def neus() -> TrainConfig:
    cfg = neuralangelo_fast()
    return dataclasses.replace(
        cfg,
        preset="neus",
        model=dataclasses.replace(
            cfg.model,
            sdf=SDFConfig(
                encoding="fourier",
                fourier_freqs=6,
                hidden=256,
                layers=8,
                skips=(4,),
                feature_dim=256,
            ),
            color=ColorConfig(hidden=256, layers=4, sh_degree=3),
        ),
        schedule=dataclasses.replace(
            cfg.schedule, gradient="analytical", progressive=False, lr=5e-4, curvature_weight=0.0
        ),
    )


PRESETS: dict[str, Callable[[], TrainConfig]] = {
    "neuralangelo": neuralangelo,
    "neuralangelo-fast": neuralangelo_fast,
    "ag": _variant("ag", gradient="analytical", progressive=False),
    "ag-p": _variant("ag-p", gradient="analytical", progressive=True),
    "ng": _variant(
        "ng", gradient="tetra4", progressive=False, eps_mode="fixed", eps_fixed=1.0 / 512
    ),
    "ng-p": _variant("ng-p"),
    "neus": neus,
}


def preset(name: str) -> TrainConfig:
    """The preset called ``name``."""
    if name not in PRESETS:
        raise NeuralsurfError(f"unknown preset '{name}' (known: {', '.join(PRESETS)})")
    return PRESETS[name]()
