"""``neuralsurf mesh RUN``: block-wise marching cubes of a trained SDF, in world coordinates."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from neuralsurf.atomic import check_writable
from neuralsurf.commands.options import check_mesh_options
from neuralsurf.mesh import colorize, decimate, save_mesh, texture
from neuralsurf.mesh.bake import PREVIEW, preview
from neuralsurf.mesh.decimate import check_target_faces
from neuralsurf.run import open_run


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


def run(args: argparse.Namespace) -> int:
    default = "mesh.glb" if args.texture else "mesh.ply"
    out = Path(args.output) if args.output else Path(args.run) / default
    check_mesh_options(out, args.texture, args.texture_size, args.target_faces)
    r = open_run(args.run, args.device, args.checkpoint)
    resolution = r.cfg.mesh_resolution if args.resolution is None else args.resolution
    check_writable(out.parent)
    t0 = time.perf_counter()
    later = args.texture or args.target_faces is not None  # colours after decimation
    mesh = r.mesh(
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
