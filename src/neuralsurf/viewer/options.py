"""Command-line options of the viewer (``view``, ``fit --viewer``) and starting it for a
training; viser is imported only when a viewer is started."""

from __future__ import annotations

import argparse
import os

from neuralsurf.errors import NeuralsurfError

HOST_HELP = (
    "address to listen on (default 127.0.0.1: this machine only; over SSH use "
    "'ssh -L 8080:localhost:8080 HOST'). --host 0.0.0.0 serves every network this machine "
    "is on, WITHOUT AUTHENTICATION: anyone who can reach the port sees the run"
)


def add_viewer_options(p: argparse.ArgumentParser) -> None:
    """``--port`` and ``--host`` (of ``view`` and ``fit --viewer``)."""
    p.add_argument(
        "--port",
        type=int,
        default=8080,
        help="port of the viewer (default 8080; when busy, the next free one is used and "
        "printed; 0: any free port)",
    )
    p.add_argument("--host", default="127.0.0.1", help=HOST_HELP)


def check_port(port: int) -> None:
    if not 0 <= port <= 65535:
        raise NeuralsurfError(f"--port must be between 0 and 65535, got {port}")


def require_viser() -> None:
    try:
        import viser  # noqa: F401
    except ImportError:
        raise NeuralsurfError(
            "the viewer needs viser: pip install 'neuralsurf[viewer]' (or pip install viser)"
        ) from None


def announce(viewer) -> None:
    from neuralsurf.viewer.app import urls

    if viewer.requested_port not in (0, viewer.port):
        print(f"viewer: port {viewer.requested_port} is busy; using {viewer.port} instead")
    for line in urls(viewer.host, viewer.port):
        print(line, flush=True)


def check_viewer_options(args: argparse.Namespace) -> None:
    """``fit``'s viewer options, before anything is loaded."""
    if args.paused and not args.viewer:
        raise NeuralsurfError("--paused holds training for the viewer: it needs --viewer")
    if not args.viewer:
        return
    check_port(args.port)
    if args.nproc > 1 or int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise NeuralsurfError(
            "--viewer works with one training process: leave out --nproc (or run "
            "'neuralsurf view RUN' beside the training, which shows its checkpoints)"
        )
    require_viser()


def start_training_viewer(trainer, args: argparse.Namespace):
    """The viewer of a training (its ``between_steps`` goes to ``Trainer.fit``), announced."""
    from neuralsurf.viewer.training import TrainingViewer

    tv = TrainingViewer(trainer, host=args.host, port=args.port, paused=args.paused)
    announce(tv.viewer)
    return tv


def stop_training_viewer(tv) -> None:
    tv.close()
    g, stats = tv.gate, tv.viewer.stats
    print(
        f"viewer: {stats.renders} images ({stats.strips} strips) in {g.used_s:.1f} s taken "
        f"between steps ({g.jobs} jobs, {g.jobs - tv.paused_jobs} while training)"
    )
