"""``neuralsurf mesh RUN``: block-wise marching cubes of a trained SDF, in world coordinates."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from neuralsurf.atomic import check_writable
from neuralsurf.distributed import Group
from neuralsurf.errors import NeuralsurfError
from neuralsurf.mesh import (
    Mesh,
    crop_to_sphere,
    extract_mesh,
    keep_largest_component,
    save_mesh,
    transform,
)
from neuralsurf.train.run import Run, open_run

MESH_SUFFIXES = (".ply", ".obj", ".glb")


def memory_bound_mb(block: int) -> float:
    """Upper bound of the extractor's working memory besides the output mesh (MiB).

    One block's samples (3 float32 coordinates + 1 float64 value per sample, (block+1)^3
    samples), plus the network's activations for a chunk of at most 2^18 points (bounded by
    the chunk, not the resolution).
    """
    return (block + 1) ** 3 * (12 + 8 + 8) / 2**20


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "mesh",
        help="extract the surface of a trained run as a triangle mesh",
        description="Marching cubes of the SDF zero level set, computed block by block: the "
        "working memory is bounded by --block (about (block+1)^3 x 28 bytes, 55 MiB at 128, "
        "plus the network on chunks of 2^18 points), whatever --resolution; the output mesh "
        "itself grows with resolution^2.",
    )
    p.add_argument("run", help="run folder written by 'neuralsurf fit'")
    p.add_argument(
        "--resolution",
        type=int,
        default=None,
        help="grid samples per axis over the bounding sphere's cube (default: the "
        "run's mesh_resolution)",
    )
    p.add_argument("--block", type=int, default=128, help="cells per axis of one block")
    p.add_argument("--colors", action="store_true", help="vertex colours from the colour network")
    p.add_argument(
        "--keep-largest", action="store_true", help="keep only the largest connected component"
    )
    p.add_argument(
        "--no-crop",
        action="store_true",
        help="keep the surface in the corners of the cube outside the bounding sphere (never "
        "seen in training, so usually spurious)",
    )
    p.add_argument("-o", "--output", help="output file (.ply, .obj, .glb); default RUN/mesh.ply")
    p.add_argument(
        "--checkpoint",
        help="use this checkpoint file instead of RUN/checkpoint.pt (e.g. RUN/snapshots/min10.pt)",
    )
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.set_defaults(func=run)


def run_mesh(
    run: Run,
    resolution: int,
    block: int,
    colors: bool,
    keep_largest: bool,
    progress: bool = True,
    group: Group | None = None,
    crop: bool = True,
) -> Mesh | None:
    """Extract a run's surface in the input's world coordinates (None on the processes of a
    ``group`` other than rank 0, which share the blocks). ``crop``: only the part inside the
    bounding sphere, the region the run models (:func:`crop_to_sphere`)."""
    if resolution < 8 or resolution > 8192:
        raise NeuralsurfError(f"--resolution must be between 8 and 8192, got {resolution}")
    if block < 4 or block > 1024:
        raise NeuralsurfError(f"--block must be between 4 and 1024, got {block}")
    mesh = extract_mesh(
        run.sdf_fn(),
        ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
        resolution,
        block=block,
        color_fn=run.color_fn() if colors else None,
        progress=progress,
        device=run.device,
        group=group,
    )
    if mesh is None:
        return None
    if crop:
        mesh = crop_to_sphere(mesh)
    if len(mesh.faces) == 0:
        raise NeuralsurfError(
            f"the SDF of run '{run.path}' has no zero level set inside the bounding sphere "
            "(training failed or has barely started)"
        )
    if keep_largest:
        mesh = keep_largest_component(mesh)
    return transform(mesh, run.to_world)


def run(args: argparse.Namespace) -> int:
    out = Path(args.output) if args.output else Path(args.run) / "mesh.ply"
    if out.suffix.lower() not in MESH_SUFFIXES:
        raise NeuralsurfError(f"output '{out}' must end in {', '.join(MESH_SUFFIXES)}")
    r = open_run(args.run, args.device, args.checkpoint)
    resolution = r.cfg.mesh_resolution if args.resolution is None else args.resolution
    check_writable(out.parent)
    t0 = time.perf_counter()
    mesh = run_mesh(
        r, resolution, args.block, args.colors, args.keep_largest, crop=not args.no_crop
    )
    save_mesh(mesh, out)
    ext = np.ptp(mesh.vertices, axis=0)
    print(
        f"wrote {out}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, extent "
        f"{ext[0]:.4g} x {ext[1]:.4g} x {ext[2]:.4g} (world units), resolution {resolution}, "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return 0
