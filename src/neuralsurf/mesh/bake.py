"""A trained run's colours baked onto a mesh (vertex colours or a UV texture), in world units.

The mesh is taken back into the run's normalised frame, where the field lives, shaded there
(:mod:`neuralsurf.mesh.texture`), and mapped to the capture's world coordinates again.

    >>> from neuralsurf.mesh import save_mesh, texture
    >>> from neuralsurf.run import open_run
    >>> save_mesh(texture(open_run("runs/x"), target_faces=100_000), "runs/x/mesh.glb")
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from neuralsurf.errors import NeuralsurfError
from neuralsurf.mesh.decimate import decimate
from neuralsurf.mesh.extract import Mesh, crop_to_sphere, extract_mesh, transform
from neuralsurf.mesh.texture import (
    Cameras,
    TexturedMesh,
    ViewMode,
    bake_texture,
    check_texture_size,
    render_textured,
)
from neuralsurf.render.files import save_png

if TYPE_CHECKING:
    from neuralsurf.run import Run

# Measured on Spot (bench/texture.py, 100k faces, 2048^2): "cameras" and "normal" score the
# same within 0.01 dB at the 20 test views, and "normal" textures 13 % faster (54 vs 63 s).
DEFAULT_VIEW: ViewMode = "normal"


def training_cameras(run: Run) -> Cameras:
    """The cameras the run was trained on, in its normalised frame (images are not read)."""
    scene = run.data.load("train", run.cfg.downscale, streaming=True)
    return Cameras(scene.K.double().numpy(), scene.c2w.double().numpy(), scene.width, scene.height)


def _local(run: Run, mesh: Mesh | None, resolution: int | None, progress: bool) -> Mesh:
    """``mesh`` (world coordinates) in the run's normalised frame, or the run's own surface."""
    if mesh is not None:
        return transform(mesh, np.linalg.inv(run.to_world))
    res = resolution or run.cfg.mesh_resolution
    local = extract_mesh(
        run.sdf_fn(), ((-1.0,) * 3, (1.0,) * 3), res, progress=progress, device=run.device
    )
    local = crop_to_sphere(local)
    if len(local.faces) == 0:
        raise NeuralsurfError(f"the SDF of run '{run.path}' has no zero level set to texture")
    return local


def texture(
    run: Run,
    mesh: Mesh | None = None,
    target_faces: int | None = None,
    size: int = 2048,
    view: ViewMode = DEFAULT_VIEW,
    resolution: int | None = None,
    progress: bool = True,
) -> TexturedMesh:
    """A UV-textured mesh of a run, in the capture's world coordinates.

    mesh: the surface to texture, in world coordinates (default: the run's own, extracted at
    ``resolution``, default the run's ``mesh_resolution``); target_faces: decimate it first;
    size: the texture's side in texels (a power of two); view: see
    :data:`~neuralsurf.mesh.texture.ViewMode`.
    """
    check_texture_size(size)
    local = _local(run, mesh, resolution, progress)
    if target_faces is not None:
        local = decimate(local, target_faces)
    textured = bake_texture(
        local,
        run.sdf_fn(),
        run.radiance_fn(),
        size,
        h=run.field_state().eps,
        view=view,
        cameras=training_cameras(run) if view == "cameras" else None,
        device=run.device,
        progress=progress,
    )
    return textured.transformed(run.to_world)


def colorize(run: Run, mesh: Mesh, target_faces: int | None = None) -> Mesh:
    """``mesh`` (world coordinates), decimated to ``target_faces`` if given, with vertex
    colours from the run's field (computed after decimation, at the new vertices)."""
    local = transform(mesh, np.linalg.inv(run.to_world))
    if target_faces is not None:
        local = decimate(local, target_faces)
    return transform(run.shade(local), run.to_world)


PREVIEW = "mesh_texture.png"  # in a run folder; the report shows it


def preview(run: Run, mesh: TexturedMesh, path: Path | str) -> Path:
    """A PNG of the first held-out photo (a training photo when there are none) beside the
    textured mesh (world coordinates) drawn from that photo's camera."""
    try:
        scene = run.data.load("test", run.cfg.downscale, streaming=True)
    except NeuralsurfError:
        scene = run.data.load("train", run.cfg.downscale, streaming=True)
    cams = Cameras(scene.K.double().numpy(), scene.c2w.double().numpy(), scene.width, scene.height)
    local = mesh.transformed(np.linalg.inv(run.to_world))
    background = (1.0, 1.0, 1.0) if scene.background is None else scene.background
    drawn = render_textured(local, cams, 0, background)
    both = np.concatenate([scene.image(0).numpy(), drawn], 1)
    save_png(np.round(np.clip(both, 0, 1) * 255).astype(np.uint8), Path(path))
    return Path(path)
