"""Full training-step throughput for a preset: it/s, rays/s, samples/s, peak memory.

    python bench/train_step.py --preset neuralangelo-fast [--data synthetic:torus] \
        [--set model.sdf.grid.backend=torch] [--steps 20] [--json out.json]

Steps run after a warm-up (which also lets the occupancy grid settle); samples/s counts the
SDF evaluations of the final pass (samples x taps) of the rays that were sampled.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

from neuralsurf.data.spec import DataSpec
from neuralsurf.native import use_cpu_settings
from neuralsurf.settings.config import apply_overrides
from neuralsurf.settings.presets import preset
from neuralsurf.train.trainer import Trainer

TAPS = {"tetra4": 5, "central6": 7, "analytical": 1}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="neuralangelo-fast")
    p.add_argument("--data", default="synthetic:torus?views=32&size=64")
    p.add_argument("--downscale", type=int, default=1)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--json")
    args = p.parse_args()
    use_cpu_settings()  # what the neuralsurf command applies
    cfg = apply_overrides(preset(args.preset), args.set)
    cfg.downscale = args.downscale
    # The grid starts pruning within the warm-up, as it did before it had a warm-up of its own.
    cfg.sampling.occupancy_warmup = min(cfg.sampling.occupancy_warmup, args.warmup // 2)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, DataSpec(args.data), Path(tmp) / "run")
        for _ in range(args.warmup):
            trainer.train_step()
            trainer.step += 1
        samples = 0.0
        t0 = time.perf_counter()
        for _ in range(args.steps):
            m = trainer.train_step()
            trainer.step += 1
            per_ray = cfg.sampling.coarse + cfg.sampling.importance_rounds * cfg.sampling.importance
            samples += m["sampled_rays"] * per_ray * TAPS[cfg.schedule.gradient]
        dt = time.perf_counter() - t0
    result = {
        "preset": args.preset,
        "data": args.data,
        "overrides": args.set,
        "it_per_s": args.steps / dt,
        "rays_per_s": args.steps * cfg.rays_per_step / dt,
        "samples_per_s": samples / dt,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    for k, v in result.items():
        print(f"{k:14s} {v:.2f}" if isinstance(v, float) else f"{k:14s} {v}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
