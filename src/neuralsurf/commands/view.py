"""``neuralsurf view RUN``: a finished or running run in a web viewer (viser)."""

from __future__ import annotations

import argparse
import signal
import time
from pathlib import Path

from neuralsurf.checkpoint import CHECKPOINT
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.viewer.options import add_viewer_options, announce, check_port, require_viser


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "view",
        help="open a run in a web viewer: cameras, mesh, and renders from any viewpoint",
        description="Serve a run in the browser (viser): the training cameras with "
        "thumbnails, the bounding sphere, a coarse mesh, and the model rendered from the "
        "browser's camera (RGB, normals or depth; small while the camera moves, refined when "
        "it stops). A running training's new checkpoints are picked up. Ctrl-C stops.",
    )
    p.add_argument("run", help="run folder written by 'neuralsurf fit'")
    add_viewer_options(p)
    p.add_argument(
        "--resolution",
        type=int,
        default=256,
        help="longer side of the refined render in pixels (default 256; also in the page)",
    )
    p.add_argument(
        "--mesh-resolution",
        type=int,
        default=128,
        choices=[64, 96, 128, 192, 256],
        help="marching-cubes samples per axis of the viewer's mesh (default 128)",
    )
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.set_defaults(func=run)


def _stamp(path: Path) -> tuple[int, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns, st.st_size


def run(args: argparse.Namespace) -> int:
    check_port(args.port)
    if not 64 <= args.resolution <= 1024:
        raise NeuralsurfError(f"--resolution must be between 64 and 1024, got {args.resolution}")
    require_viser()
    from neuralsurf.run import open_run
    from neuralsurf.viewer.app import Viewer
    from neuralsurf.viewer.source import RunSource, training_cameras

    run_dir = Path(args.run)
    ckpt = run_dir / CHECKPOINT
    # Stamped before the first load: a checkpoint renamed into place while the viewer starts
    # (stamped after it, it went unnoticed) is loaded at the first poll.
    stamp = _stamp(ckpt)
    r = open_run(run_dir, args.device)
    source = RunSource(r)
    scene = training_cameras(r)
    viewer = Viewer(
        source.view,
        r.to_world,
        scene,
        host=args.host,
        port=args.port,
        max_side=args.resolution,
        mesh_resolution=args.mesh_resolution,
        device=r.device,
        title=f"neuralsurf: {run_dir.name}",
    )
    announce(viewer)
    viewer.set_status(source.status())
    # Ctrl-C and SIGTERM stop the viewer, even where SIGINT came in ignored (a background
    # job of a non-interactive shell).
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.default_int_handler)
    meshed = False
    try:
        while True:
            time.sleep(0.5)
            if not meshed and viewer.stats.renders > 0:
                viewer.request_mesh()  # after the first image, which matters more
                meshed = True
            now = _stamp(ckpt)
            if now is None or now == stamp:
                continue
            time.sleep(0.5)  # checkpoints are renamed into place, but be safe with copies
            if _stamp(ckpt) != now:
                continue
            stamp = now
            try:
                source.set(open_run(run_dir, args.device))
            except NeuralsurfError as exc:
                print(f"viewer: cannot read the new checkpoint {where(ckpt)}: {exc}")
                continue
            viewer.model_changed()
            viewer.request_mesh()
            viewer.set_status(source.status())
            print(f"viewer: new checkpoint, step {source.step}", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    print("viewer: stopped")
    return 0
