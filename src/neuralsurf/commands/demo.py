"""``neuralsurf demo``: fit a built-in synthetic scene on CPU in minutes, with exact metrics.

No download: the scene is rendered by sphere tracing an analytic SDF, so the mesh can be
scored against the exact ground truth.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from neuralsurf.atomic import atomic_write_json, check_writable
from neuralsurf.data.spec import DataSpec
from neuralsurf.data.synthetic import shape as synthetic_shape
from neuralsurf.eval.metrics import evaluate_geometry
from neuralsurf.lock import folder_lock
from neuralsurf.mesh import extract_mesh, save_mesh
from neuralsurf.report import write_report
from neuralsurf.run import open_run
from neuralsurf.settings.config import apply_overrides, check_length
from neuralsurf.settings.presets import preset
from neuralsurf.train.trainer import Trainer


def demo_config(iterations: int):
    cfg = preset("neuralangelo-fast")
    cfg.schedule.iterations = iterations
    cfg.schedule.level_steps = max(1, iterations // 16)
    cfg.schedule.curvature_warmup = max(1, iterations // 10)
    cfg.val_every = max(1, iterations // 4)
    cfg.checkpoint_every = max(1, iterations // 4)
    cfg.mesh_resolution = 256
    return cfg


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="fit a built-in synthetic scene and score its mesh")
    p.add_argument("-o", "--output", default="runs/demo", help="run folder (default runs/demo)")
    p.add_argument("--shape", default="torus", choices=["sphere", "torus", "thin"])
    p.add_argument(
        "--iterations",
        type=int,
        default=1500,
        help="training steps (default 1500: the torus's hole opens, Chamfer 0.0030; 3000: "
        "0.0022 in twice the time)",
    )
    p.add_argument("--minutes", type=float, default=None, help="stop after this training time")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    run_dir = Path(args.output)
    check_length(args.minutes, args.iterations)
    cfg = apply_overrides(demo_config(args.iterations), args.set)
    check_writable(run_dir)
    with folder_lock(run_dir, "demo"):
        return _demo(args, cfg, run_dir)


def _demo(args: argparse.Namespace, cfg, run_dir: Path) -> int:
    data = DataSpec(f"synthetic:{args.shape}?views=32&size=64")
    trainer = Trainer(cfg, data, run_dir)
    summary = trainer.fit(minutes=args.minutes, progress=not args.quiet)
    if summary["interrupted"]:
        print(f"interrupted; continue with: neuralsurf fit --resume --output {run_dir}")
        return 130
    r = open_run(run_dir, cfg.device)
    mesh = r.mesh(
        cfg.mesh_resolution,
        cfg.mesh_block,
        colors=True,
        keep_largest=False,
        progress=not args.quiet,
    )
    save_mesh(mesh, run_dir / "mesh.ply")
    exact = synthetic_shape(args.shape).sdf
    gt = extract_mesh(exact, ((-1.0,) * 3, (1.0,) * 3), 256, progress=False)
    metrics = evaluate_geometry(mesh, gt, tau=0.01, samples=100_000)
    atomic_write_json(run_dir / "metrics_geometry.json", metrics.as_dict())
    report = write_report(run_dir)
    print(f"{summary['reason']} at step {summary['step']} ({summary['elapsed_s']:.0f} s)")
    print(
        f"mesh {run_dir / 'mesh.ply'}: {len(mesh.vertices)} vertices; Chamfer to the exact "
        f"{args.shape}: {metrics.chamfer:.5f} (accuracy {metrics.accuracy:.5f}, completeness "
        f"{metrics.completeness:.5f}), F-score@0.01 {metrics.fscore:.3f}"
    )
    print(f"report: {report}")
    return 0
