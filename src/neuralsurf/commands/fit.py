"""``neuralsurf fit DATA --output RUN``: train a neural surface and write its mesh."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from neuralsurf import distributed
from neuralsurf.atomic import check_writable
from neuralsurf.commands.options import add_scene_options, check_mesh_options
from neuralsurf.data.spec import DataSpec
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.lock import folder_lock
from neuralsurf.mesh import Mesh, save_mesh, texture
from neuralsurf.mesh.bake import PREVIEW, preview
from neuralsurf.report import write_report
from neuralsurf.run import NoSurfaceError, Run, open_run
from neuralsurf.settings.config import apply_overrides, check_length, describe_settings
from neuralsurf.settings.presets import PRESETS, preset
from neuralsurf.train.trainer import Trainer
from neuralsurf.viewer.options import (
    add_viewer_options,
    check_viewer_options,
    start_training_viewer,
    stop_training_viewer,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="train a neural surface on a capture")
    p.add_argument(
        "data",
        nargs="?",
        help="capture folder, transforms .json, or synthetic:NAME (not needed with --resume)",
    )
    p.add_argument("--output", "-o", help="run folder (required, except with --list-settings)")
    p.add_argument(
        "--preset",
        default="neuralangelo-fast",
        choices=list(PRESETS),
        help="settings to start from (default: neuralangelo-fast)",
    )
    p.add_argument(
        "--iterations",
        type=int,
        help="training steps (the learning-rate decay and cos-annealing are fractions of it; "
        "schedule.level_steps is not)",
    )
    p.add_argument(
        "--minutes",
        type=float,
        help="train for this many minutes: the whole schedule (warm-up, levels, decay) is laid "
        "over them; with --iterations, stop cleanly at this time instead",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --output")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="where to train")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override any setting, e.g. --set model.sdf.grid.levels=12 "
        "(see RUN/config.json for the names)",
    )
    p.add_argument("--no-mesh", action="store_true", help="do not write RUN/mesh.ply at the end")
    p.add_argument(
        "--list-settings",
        action="store_true",
        help="print every setting of --preset that --set can change (name, value, range, "
        "what it does) and exit",
    )
    p.add_argument(
        "--texture",
        action="store_true",
        help="also write RUN/mesh.glb: the mesh decimated to --target-faces with a UV texture "
        "baked from the colour network (see 'neuralsurf mesh --help')",
    )
    p.add_argument(
        "--target-faces",
        type=int,
        default=100_000,
        metavar="N",
        help="faces of the textured mesh (default 100000; fewer when the mesh has fewer)",
    )
    p.add_argument(
        "--texture-size", type=int, default=2048, help="texture side, a power of two (2048)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--nproc",
        type=int,
        default=1,
        help="train with this many processes on this machine (one per GPU, or CPU processes "
        "with gloo): runs 'torchrun --standalone --nproc_per_node N -m neuralsurf fit ...'",
    )
    p.add_argument(
        "--viewer",
        action="store_true",
        help="watch training in a web viewer (viser; prints its URL): curves, the render "
        "updating, pause/resume, save a checkpoint, extract the mesh; its work takes at most "
        "about 4%% of the training time (a browser on the same machine costs more)",
    )
    p.add_argument(
        "--paused",
        action="store_true",
        help="with --viewer: hold training after its first step until Resume is pressed",
    )
    add_viewer_options(p)
    add_scene_options(p)
    p.set_defaults(func=run)


def launch(nproc: int, argv: list[str]) -> int:
    """Run this same fit command under torchrun with ``nproc`` processes."""
    rest, args = [], iter(argv)
    for a in args:
        if a == "--nproc":
            next(args, None)  # its value
        elif not a.startswith("--nproc="):
            rest.append(a)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    cmd += [f"--nproc_per_node={nproc}", "-m", "neuralsurf", *rest]
    return subprocess.call(cmd)


def run(args: argparse.Namespace) -> int:
    if args.list_settings:
        print("\n".join(describe_settings(apply_overrides(preset(args.preset), args.set))))
        return 0
    if not args.output:
        raise NeuralsurfError("fit needs --output RUN, the run folder to write")
    if args.nproc < 1 or args.nproc > 1024:
        raise NeuralsurfError(f"--nproc must be between 1 and 1024, got {args.nproc}")
    check_viewer_options(args)
    if args.nproc > 1 and "WORLD_SIZE" not in os.environ:
        return launch(args.nproc, args.argv)
    try:
        code = _fit(args)
    except BaseException:
        distributed.shutdown()
        raise
    distributed.shutdown(together=True)
    return code


# Options a resumed run takes from its checkpoint: given with --resume they would be ignored.
RUN_OPTIONS = (
    "--set",
    "--device",
    "--preset",
    "--downscale",
    "--format",
    "--center",
    "--radius",
    "--holdout-every",
)


def _given(argv: list[str], option: str) -> bool:
    return any(a == option or a.startswith(option + "=") for a in argv)


def _fit(args: argparse.Namespace) -> int:
    run_dir = Path(args.output)
    check_length(args.minutes, args.iterations)
    check_writable(run_dir)
    if args.texture:
        check_mesh_options(run_dir / "mesh.glb", True, args.texture_size, args.target_faces)
    if args.resume:
        if ignored := [o for o in RUN_OPTIONS if _given(args.argv, o)]:
            raise NeuralsurfError(
                f"--resume continues a run with its own settings: {ignored[0]} cannot be "
                "combined with it (only --iterations and --minutes can)"
            )
    if os.environ.get("RANK", "0") != "0":
        return _train(args, run_dir)  # rank 0 holds the run folder's lock for all processes
    with folder_lock(run_dir, "fit"):
        return _train(args, run_dir)


def write_textured(r: Run, mesh: Mesh, target_faces: int, size: int, progress: bool) -> None:
    """RUN/mesh.glb: ``mesh`` (world coordinates) decimated to ``target_faces`` (when it has
    more) and textured, and its preview RUN/mesh_texture.png beside a held-out photo."""
    t0 = time.perf_counter()
    target = target_faces if target_faces < len(mesh.faces) else None
    textured = texture(r, mesh, target, size, progress=progress)
    out = r.path / "mesh.glb"
    save_mesh(textured, out)
    preview(r, textured, r.path / PREVIEW)
    print(
        f"wrote {out}: {len(textured.faces)} faces, {size}^2 texture, "
        f"{time.perf_counter() - t0:.1f} s"
    )


def _train(args: argparse.Namespace, run_dir: Path) -> int:
    if args.resume:
        trainer = Trainer.resume(run_dir)
        if args.data and DataSpec(args.data).path != trainer.data.path:
            raise NeuralsurfError(
                f"--resume continues run {where(run_dir)} on its own capture "
                f"'{trainer.data.path}', not '{args.data}': leave DATA out"
            )
        budget = trainer.cfg.budget_minutes
        if budget is not None and (
            args.iterations is not None or args.minutes not in (None, budget)
        ):
            raise NeuralsurfError(
                f"run {where(run_dir)} lays its schedule over {budget:g} minutes and resumes "
                "to that budget: leave --iterations and --minutes out"
            )
        if args.iterations is not None:
            trainer.cfg.schedule.iterations = args.iterations
    else:
        if not args.data:
            raise NeuralsurfError("fit needs a DATA path (or --resume with an existing run)")
        cfg = apply_overrides(preset(args.preset), args.set)
        cfg.downscale = args.downscale
        if args.iterations is not None:
            cfg.schedule.iterations = args.iterations
            cfg.budget_minutes = None  # --iterations N: N steps, whatever --set said
        elif args.minutes is not None:
            cfg.budget_minutes = args.minutes
        if args.device:
            cfg.device = args.device
        data = DataSpec(
            args.data,
            args.format,
            args.holdout_every,
            tuple(args.center) if args.center else None,
            args.radius,
        )
        trainer = Trainer(cfg, data, run_dir)
    watch = start_training_viewer(trainer, args) if args.viewer else None
    try:
        summary = trainer.fit(
            minutes=args.minutes,
            progress=not args.quiet,
            between_steps=[watch.between_steps] if watch else [],
        )
    finally:
        if watch is not None:
            stop_training_viewer(watch)
    main = trainer.group.main
    last = summary["last"]
    if main:
        print(
            f"{summary['reason']} at step {summary['step']} after {summary['elapsed_s']:.0f} s"
            + (
                f": loss {last['loss']:.4f}, psnr {last['psnr']:.2f} dB, "
                f"{last['it_per_s']:.2f} it/s"
                if last
                else ""
            )
        )
    if summary["interrupted"]:
        if main:
            print(f"checkpoint saved; continue with: neuralsurf fit --resume --output {run_dir}")
        return 130
    if not args.no_mesh and trainer.cfg.mesh_resolution > 0:
        trainer.group.barrier()  # rank 0 has written the final checkpoint
        r = open_run(run_dir, str(trainer.device))
        try:
            mesh = r.mesh(
                trainer.cfg.mesh_resolution,
                trainer.cfg.mesh_block,
                colors=True,
                keep_largest=False,
                progress=not args.quiet and main,
                group=trainer.group,
            )
        except NoSurfaceError as exc:
            if main:
                write_report(run_dir)
            raise NeuralsurfError(
                f"{exc}; the trained run is kept (look at {where(run_dir / 'val')}): check the "
                f"bounding sphere with 'neuralsurf info {trainer.data.path}' (for your own "
                "photos, the preview.png of 'neuralsurf process') or set it with --center and "
                f"--radius, or train on with 'neuralsurf fit --resume -o {run_dir} "
                "--iterations N'"
            ) from None
        if mesh is not None:
            save_mesh(mesh, run_dir / "mesh.ply")
            print(
                f"wrote {run_dir / 'mesh.ply'}: {len(mesh.vertices)} vertices, "
                f"{len(mesh.faces)} faces"
            )
            if args.texture:
                write_textured(r, mesh, args.target_faces, args.texture_size, not args.quiet)
    if main:
        print(f"report: {write_report(run_dir)}")
    return 0
