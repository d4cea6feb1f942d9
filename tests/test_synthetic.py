"""Synthetic scenes: exact SDFs, sphere-traced views that agree with analytic geometry."""

import time

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from neuralsurf import NeuralsurfError, load_scene
from neuralsurf.data import synthetic
from neuralsurf.data.cameras import project
from neuralsurf.mesh import extract_mesh

NAMES = ["sphere", "torus", "thin"]


@pytest.fixture(scope="module")
def sphere_scene():
    return load_scene("synthetic:sphere", split="all")


def _pixels(width, height):
    rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    return torch.stack([cols, rows], -1).reshape(-1, 2)


def _ray_sphere(origins, dirs, radius):
    """Analytic first hit t of unit rays with a sphere at the origin; inf where they miss."""
    b = (origins * dirs).sum(-1)
    disc = b * b - ((origins * origins).sum(-1) - radius**2)
    t = -b - disc.clamp(min=0).sqrt()
    return torch.where((disc > 0) & (t > 0), t, torch.full_like(t, float("inf")))


def test_scene_arrays(sphere_scene):
    s = sphere_scene
    n = len(s)
    assert n == 32 and s.format == "synthetic"
    assert s.images.shape == (n, 64, 64, 3) and s.images.dtype == torch.float32
    assert s.images.min() >= 0 and s.images.max() <= 1
    assert s.masks.shape == (n, 64, 64) and s.masks.dtype == torch.bool
    assert s.K.shape == (n, 3, 3) and s.c2w.shape == (n, 4, 4)
    assert s.background == (1.0, 1.0, 1.0)
    assert torch.equal(s.to_world, torch.eye(4))
    assert s.normalization.rule == "format"
    # Background is exactly white; the object is shaded and textured, not flat.
    assert torch.all(s.images[~s.masks] == 1)
    fg = s.images[s.masks]
    assert fg.max() < 1 and fg.std(0).min() > 0.05


def test_splits_every_eighth_view_is_test():
    test = load_scene("synthetic:sphere?views=20&size=8", split="test")
    train = load_scene("synthetic:sphere?views=20&size=8", split="train")
    assert test.image_names == ["view_000", "view_008", "view_016"]
    assert len(train) == 17 and not set(train.image_names) & set(test.image_names)


def test_cameras_look_at_origin(sphere_scene):
    s = sphere_scene
    dist = s.c2w[:, :3, 3].norm(dim=-1)
    torch.testing.assert_close(dist, torch.full_like(dist, 2.7))
    for i in range(len(s)):
        uv, z = project(torch.zeros(1, 3), s.K[i], s.c2w[i])
        torch.testing.assert_close(uv[0], torch.tensor([32.0, 32.0]), atol=1e-4, rtol=0)
        assert z[0] > 0
    # Image "down" (+y) points against world +z, so no view is upside down.
    assert torch.all(s.c2w[:, 2, 1] <= 0)
    # Views cover the whole sphere of directions.
    assert s.c2w[:, 2, 3].min() < -2 and s.c2w[:, 2, 3].max() > 2


def test_sphere_silhouette_matches_analytic_hits(sphere_scene):
    s = sphere_scene
    pixels = _pixels(s.width, s.height)
    agree = 0
    for i in range(len(s)):
        o, d = s.rays(i, pixels)
        analytic = torch.isfinite(_ray_sphere(o, d, 0.5)).reshape(s.height, s.width)
        agree += (analytic == s.masks[i]).sum().item()
    assert agree / s.masks.numel() >= 0.999


def test_sphere_traced_depth_matches_analytic():
    geometry = synthetic.shape("sphere")
    c2w = torch.from_numpy(synthetic.fibonacci_cameras(5, 2.7)).float()
    K = torch.tensor([[60.0, 0, 24], [0, 60.0, 24], [0, 0, 1]])
    for m in c2w:
        view = synthetic.render(geometry.sdf, geometry.color, K, m, 48, 48)
        o, d = synthetic.camera_rays(K, m, _pixels(48, 48))
        t = _ray_sphere(o, d, 0.5).reshape(48, 48).numpy()
        hit = view.mask & np.isfinite(t)
        assert hit.sum() >= 0.99 * np.isfinite(t).sum()
        np.testing.assert_allclose(view.depth[hit], t[hit], atol=1e-3)
        assert np.all(np.isinf(view.depth[~view.mask]))


@pytest.mark.parametrize("name", NAMES)
def test_build_time(name):
    start = time.perf_counter()
    scene = load_scene(f"synthetic:{name}", split="all")
    scene.images  # noqa: B018 - every view rendered
    elapsed = time.perf_counter() - start
    assert len(scene) == 32 and scene.width == scene.height == 64
    # Measured 0.3-0.4 s alone on 2 cores; the bound only catches a real regression (e.g. a
    # per-pixel Python loop), not a busy machine.
    assert elapsed < 30.0, f"{name}: 32 views at 64x64 took {elapsed:.1f} s"


@pytest.mark.parametrize("name", NAMES)
def test_sdf_is_eikonal_and_bounded(name):
    geometry = synthetic.shape(name)
    gen = torch.Generator().manual_seed(0)
    p = (torch.rand(4096, 3, generator=gen, dtype=torch.float64) * 2 - 1).requires_grad_(True)
    f = geometry.sdf(p)
    assert f.shape == (4096,) and f.dtype == torch.float64
    (grad,) = torch.autograd.grad(f.sum(), p)
    # Autograd takes one branch at a crease, so |grad| = 1 at every sample.
    torch.testing.assert_close(grad.norm(dim=-1), torch.ones(4096, dtype=torch.float64))
    # Inside radius 0.8: the SDF is positive on that sphere.
    dirs = torch.randn(4096, 3, generator=gen, dtype=torch.float64)
    shell = 0.8 * dirs / dirs.norm(dim=-1, keepdim=True)
    assert geometry.sdf(shell).min() > 0
    colors = geometry.color(p.detach())
    assert colors.shape == (4096, 3) and colors.min() >= 0 and colors.max() <= 1


@pytest.mark.parametrize("name", NAMES)
def test_gt_mesh_lies_on_the_surface_and_sdf_is_exact_outside(name):
    geometry = synthetic.shape(name)
    resolution = 128
    voxel = 2.0 / (resolution - 1)
    gt = extract_mesh(geometry.sdf, ((-1.0,) * 3, (1.0,) * 3), resolution, progress=False)
    vertices, faces = gt.vertices, gt.faces
    assert vertices.dtype == np.float64 and vertices.shape[1] == 3
    assert faces.dtype == np.int64 and faces.shape[1] == 3 and faces.max() < len(vertices)
    assert np.abs(geometry.sdf(torch.from_numpy(vertices)).numpy()).max() < voxel
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.volume > 0  # faces point outwards
    # Outside the shape the SDF is the distance to the surface (mesh vertices sample it).
    gen = torch.Generator().manual_seed(1)
    q = torch.rand(2000, 3, generator=gen, dtype=torch.float64) * 2 - 1
    f = geometry.sdf(q).numpy()
    q, f = q.numpy()[f > 0.02], f[f > 0.02]
    nearest, _ = cKDTree(vertices).query(q)
    assert np.all(f <= nearest + 1e-3)
    assert np.all(f >= nearest - voxel)


def test_sphere_gt_mesh_volume():
    gt = extract_mesh(synthetic.shape("sphere").sdf, ((-1.0,) * 3, (1.0,) * 3), 96, progress=False)
    vertices, faces = gt.vertices, gt.faces
    volume = trimesh.Trimesh(vertices, faces, process=False).volume
    assert volume == pytest.approx(4 / 3 * np.pi * 0.5**3, rel=0.01)


def test_options():
    scene = load_scene("synthetic:torus?views=16&size=48", split="all")
    assert len(scene) == 16 and scene.images.shape == (16, 48, 48, 3)
    assert scene.K[0, 0, 2] == 24
    wide = synthetic.capture("torus?fov=90&distance=2")
    assert wide.K[0, 0, 0] == pytest.approx(32.0)
    assert np.linalg.norm(wide.c2w[:, :3, 3], axis=1) == pytest.approx(np.full(32, 2.0))
    assert synthetic.shape("synthetic:torus?views=4").name == "torus"
    assert len(load_scene("synthetic:", split="all", streaming=True)) == 32  # sphere by default


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("synthetic:cube", "unknown synthetic scene 'cube' (known: sphere, thin, torus)"),
        ("synthetic:torus?view=3", "bad option 'view=3'"),
        ("synthetic:torus?views", "bad option 'views'"),
        ("synthetic:torus?size=big", "option 'size' needs a number"),
        ("synthetic:torus?views=0", "must be positive"),
        ("synthetic:torus?distance=0.5", "distance must be > 1"),
    ],
)
def test_bad_names(spec, message):
    with pytest.raises(NeuralsurfError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_scene(spec)
