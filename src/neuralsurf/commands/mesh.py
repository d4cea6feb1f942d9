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
    colorize,
    crop_to_sphere,
    decimate,
    extract_mesh,
    keep_largest_component,
    save_mesh,
    texture,
    transform,
)
from neuralsurf.mesh.bake import PREVIEW, preview
from neuralsurf.mesh.decimate import check_target_faces
from neuralsurf.mesh.texture import check_texture_size
from neuralsurf.train.run import Run, open_run

MESH_SUFFIXES = (".ply", ".obj", ".glb")


class NoSurfaceError(NeuralsurfError):
    """The SDF has no zero level set in the region meshed."""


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
        "itself grows with resolution^2. Formats: .ply carries vertex colours (--colors); "
        ".obj and .glb carry vertex colours, or with --texture a UV texture (.glb embeds it; "
        ".obj writes NAME.mtl and NAME.png beside it). --target-faces decimates the mesh "
        "first; colours and textures are then computed from the field at the new surface.",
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
    p.add_argument(
        "--target-faces",
        type=int,
        metavar="N",
        help="decimate to about N faces (quadric error, fast-simplification)",
    )
    p.add_argument(
        "--texture",
        action="store_true",
        help="UV-unwrap (xatlas) and bake a texture from the colour network (.glb or .obj)",
    )
    p.add_argument(
        "--texture-size",
        type=int,
        default=2048,
        help="texture side in texels, a power of two (default 2048)",
    )
    p.add_argument(
        "--texture-view",
        choices=["normal", "cameras"],
        default="normal",
        help="view direction of the bake: along -normal (default), or the mean of the "
        "training cameras that see each point (the same within 0.01 dB on Spot, 13%% slower)",
    )
    p.add_argument(
        "-o",
        "--output",
        help="output file (.ply, .obj, .glb); default RUN/mesh.ply, RUN/mesh.glb with --texture",
    )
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
        raise NoSurfaceError(
            f"the SDF of run '{run.path}' has no zero level set inside the bounding sphere "
            "(training failed or has barely started)"
        )
    if keep_largest:
        mesh = keep_largest_component(mesh)
    return transform(mesh, run.to_world)


def check_mesh_options(out: Path, texture: bool, texture_size: int, target_faces) -> None:
    """The one-line errors of bad output/decimation/texture options, before any work."""
    if out.suffix.lower() not in MESH_SUFFIXES:
        raise NeuralsurfError(f"output '{out}' must end in {', '.join(MESH_SUFFIXES)}")
    if target_faces is not None and target_faces < 1:
        raise NeuralsurfError(f"--target-faces must be at least 1, got {target_faces}")
    if texture:
        check_texture_size(texture_size)
        if out.suffix.lower() == ".ply":
            raise NeuralsurfError(
                f"--texture needs a .glb or .obj output, not '{out}': PLY carries vertex "
                "colours only"
            )


def write_textured(r: Run, mesh: Mesh, target_faces: int, size: int, progress: bool) -> Path:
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
    return out


def run(args: argparse.Namespace) -> int:
    default = "mesh.glb" if args.texture else "mesh.ply"
    out = Path(args.output) if args.output else Path(args.run) / default
    check_mesh_options(out, args.texture, args.texture_size, args.target_faces)
    r = open_run(args.run, args.device, args.checkpoint)
    resolution = r.cfg.mesh_resolution if args.resolution is None else args.resolution
    check_writable(out.parent)
    t0 = time.perf_counter()
    later = args.texture or args.target_faces is not None  # colours after decimation
    mesh = run_mesh(
        r,
        resolution,
        args.block,
        args.colors and not later,
        args.keep_largest,
        crop=not args.no_crop,
    )
    if args.target_faces is not None:
        check_target_faces(args.target_faces, len(mesh.faces))
    if args.texture:
        t1 = time.perf_counter()
        mesh = texture(
            r, mesh, args.target_faces, args.texture_size, args.texture_view, progress=True
        )
        print(f"textured in {time.perf_counter() - t1:.1f} s ({args.texture_size}^2 texels)")
        if out.resolve().parent == r.path.resolve():
            preview(r, mesh, r.path / PREVIEW)
    elif args.target_faces is not None:
        mesh = (
            colorize(r, mesh, args.target_faces)
            if args.colors
            else decimate(mesh, args.target_faces)
        )
    save_mesh(mesh, out)
    ext = np.ptp(mesh.vertices, axis=0)
    print(
        f"wrote {out}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, extent "
        f"{ext[0]:.4g} x {ext[1]:.4g} x {ext[2]:.4g} (world units), resolution {resolution}, "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return 0
