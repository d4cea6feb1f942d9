"""Argument-parsing helpers that several commands share: the scene options of every command
that loads a capture, and the checks of the mesh output options (``mesh``, ``fit``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from neuralsurf.errors import NeuralsurfError
from neuralsurf.mesh.io import SAVE_SUFFIXES
from neuralsurf.mesh.texture import check_texture_size


def add_scene_options(p: argparse.ArgumentParser) -> None:
    """Options shared by every command that loads a capture."""
    p.add_argument(
        "--format", default="auto", choices=["auto", "transforms", "neus", "colmap", "synthetic"]
    )
    p.add_argument("--downscale", type=int, default=1, help="integer image downscale factor")
    p.add_argument(
        "--holdout-every",
        type=int,
        default=8,
        help="formats without splits hold out every N-th view for 'test' (default 8)",
    )
    p.add_argument(
        "--center",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="bounding-sphere centre in world units (default: estimated)",
    )
    p.add_argument("--radius", type=float, help="bounding-sphere radius in world units")


def check_mesh_options(out: Path, texture: bool, texture_size: int, target_faces) -> None:
    """The one-line errors of bad output/decimation/texture options, before any work."""
    if out.suffix.lower() not in SAVE_SUFFIXES:
        raise NeuralsurfError(f"output '{out}' must end in {', '.join(SAVE_SUFFIXES)}")
    if target_faces is not None and target_faces < 1:
        raise NeuralsurfError(f"--target-faces must be at least 1, got {target_faces}")
    if texture:
        check_texture_size(texture_size)
        if out.suffix.lower() == ".ply":
            raise NeuralsurfError(
                f"--texture needs a .glb or .obj output, not '{out}': PLY carries vertex "
                "colours only"
            )
