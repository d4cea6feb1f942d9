"""Mesh quality versus training wall-clock: Chamfer to the ground truth every few minutes.

    python bench/quality.py [--data ../shared/data/spot] [--downscale 2] \
        [--preset neuralangelo-fast] [--minutes 15] [--points 5,10,15] [--resolution 256] \
        [--set key=value ...] [--output RUN] [--json out.json]

Runs ``neuralsurf fit --minutes M`` (the schedule laid over the budget; ``--iterations N``
for a fixed-step schedule stopped at the budget) with snapshots at the given minutes of
training time (points of that run, whose schedule is unfinished at them), then extracts a
mesh from every snapshot (and from the final checkpoint) and measures it against
``DATA/gt_mesh.ply``: Chamfer (mean of accuracy and completeness, world units) and F-score
at ``--tau``, for the mesh ``neuralsurf mesh`` writes (cropped to the bounding sphere) and
for its largest connected component. A point whose minute comes after training has
finished is the final checkpoint. ``--no-fit`` measures an existing run folder again.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from neuralsurf.checkpoint import CHECKPOINT
from neuralsurf.eval.metrics import evaluate_geometry
from neuralsurf.mesh import keep_largest_component, load_mesh
from neuralsurf.native import use_cpu_settings
from neuralsurf.run import open_run

sys.path.insert(0, str(Path(__file__).parent))
import children  # noqa: E402  (beside this file)


def measure(run_dir: Path, checkpoint: Path, gt, resolution: int, tau: float) -> dict:
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    r = open_run(run_dir, "cpu", checkpoint)
    t0 = time.perf_counter()
    mesh = r.mesh(resolution, 128, colors=False, keep_largest=False, progress=False)
    mesh_s = time.perf_counter() - t0
    whole = evaluate_geometry(mesh, gt, tau=tau)
    largest = evaluate_geometry(keep_largest_component(mesh), gt, tau=tau)
    return {
        "checkpoint": str(checkpoint),
        "step": int(state["step"]),
        "train_minutes": float(state["elapsed"]) / 60,
        "faces": len(mesh.faces),
        "mesh_s": mesh_s,
        "chamfer": whole.chamfer,
        "accuracy": whole.accuracy,
        "completeness": whole.completeness,
        "fscore": whole.fscore,
        "chamfer_largest": largest.chamfer,
        "fscore_largest": largest.fscore,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default=str(Path(__file__).parents[1] / "../shared/data/spot"))
    p.add_argument("--gt", help="ground-truth mesh (default DATA/gt_mesh.ply)")
    p.add_argument("--downscale", type=int, default=2)
    p.add_argument("--preset", default="neuralangelo-fast")
    p.add_argument("--minutes", type=float, default=15.0, help="the budget the schedule fills")
    p.add_argument("--iterations", type=int, help="fixed-step schedule, stopped at --minutes")
    p.add_argument("--points", default="5,10,15", help="minutes of training time to measure")
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--tau", type=float, default=0.01)
    p.add_argument("--set", action="append", default=[], help="config override for fit")
    p.add_argument("--output", help="run folder (default: a new folder under bench/runs/)")
    p.add_argument("--no-fit", action="store_true", help="measure the existing --output run")
    p.add_argument("--json")
    args = p.parse_args()
    use_cpu_settings()  # what the neuralsurf command applies

    points = [float(m) for m in args.points.split(",") if m]
    run_dir = Path(args.output or f"bench/runs/quality-{time.strftime('%Y%m%d-%H%M%S')}")
    snapshots = "[" + ",".join(f"{m:g}" for m in points) + "]"
    cmd = [sys.executable, "-m", "neuralsurf", "fit", args.data, "-o", str(run_dir)]
    cmd += ["--downscale", str(args.downscale), "--preset", args.preset]
    cmd += ["--minutes", f"{args.minutes:g}", "--no-mesh"]
    if args.iterations:
        cmd += ["--iterations", str(args.iterations)]
    cmd += ["--set", f"snapshot_minutes={snapshots}"]
    for s in args.set:
        cmd += ["--set", s]
    fit_wall = None
    if not args.no_fit:
        print(" ".join(cmd), flush=True)
        t0 = time.perf_counter()
        children.check(cmd)
        fit_wall = time.perf_counter() - t0

    gt = load_mesh(args.gt or Path(args.data) / "gt_mesh.ply")
    measured: dict[Path, dict] = {}  # a point after the end of training is the final checkpoint

    def measured_at(checkpoint: Path) -> dict:
        if checkpoint not in measured:
            measured[checkpoint] = measure(run_dir, checkpoint, gt, args.resolution, args.tau)
        return measured[checkpoint]

    rows = []
    for m in points:
        snap = run_dir / "snapshots" / f"min{m:g}.pt"
        rows.append({"minutes": m, **measured_at(snap if snap.exists() else run_dir / CHECKPOINT)})
        print(json.dumps(rows[-1]), flush=True)
    final = measured_at(run_dir / CHECKPOINT)
    rows.append({"minutes": final["train_minutes"], **final})

    head = f"{'min':>6} {'step':>6} {'chamfer':>9} {'acc':>8} {'comp':>8} {'F':>6}"
    print(f"\n{head} {'chamfer(lcc)':>12} {'F(lcc)':>7}   ({args.preset}, {args.data})")
    for r in rows:
        print(
            f"{r['minutes']:6.1f} {r['step']:6d} {r['chamfer']:9.5f} {r['accuracy']:8.5f} "
            f"{r['completeness']:8.5f} {r['fscore']:6.3f} {r['chamfer_largest']:12.5f} "
            f"{r['fscore_largest']:7.3f}"
        )
    result = {
        "preset": args.preset,
        "data": args.data,
        "downscale": args.downscale,
        "overrides": args.set,
        "resolution": args.resolution,
        "tau": args.tau,
        "fit_wall_s": fit_wall,
        "points": rows,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
