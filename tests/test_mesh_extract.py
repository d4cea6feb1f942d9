"""Block-wise marching cubes on analytic SDFs, mesh clean-up, and mesh file input/output."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import torch
import trimesh

from neuralsurf import atomic as atomic_io
from neuralsurf.errors import NeuralsurfError
from neuralsurf.eval.distance import point_to_mesh_distance
from neuralsurf.eval.metrics import sample_surface
from neuralsurf.mesh import (
    Mesh,
    PointCloud,
    crop_to_sphere,
    extract_mesh,
    keep_largest_component,
    load_geometry,
    load_mesh,
    save_mesh,
    transform,
)
from neuralsurf.mesh import io as mesh_io

BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def sphere(p: torch.Tensor, r: float = 0.6) -> torch.Tensor:
    return p.norm(dim=-1) - r


def torus(p: torch.Tensor, big: float = 0.55, small: float = 0.25) -> torch.Tensor:
    q = torch.stack([p[:, :2].norm(dim=-1) - big, p[:, 2]], -1)
    return q.norm(dim=-1) - small


def sphere_points(n: int, r: float = 0.6, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, 3))
    return r * x / np.linalg.norm(x, axis=1, keepdims=True)


def torus_points(n: int, seed: int = 0) -> np.ndarray:
    # Not area-uniform, but covering: enough for a completeness bound.
    u, v = np.random.default_rng(seed).uniform(0, 2 * np.pi, (2, n))
    ring = 0.55 + 0.25 * np.cos(v)
    return np.stack([ring * np.cos(u), ring * np.sin(u), 0.25 * np.sin(v)], -1)


def extract(fn, res: int, block: int = 128, **kw) -> Mesh:
    return extract_mesh(fn, BOX, res, block=block, progress=False, **kw)


def as_trimesh(m: Mesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(m.vertices, m.faces, process=False)


def surface_error(fn, exact_points: np.ndarray, mesh: Mesh) -> float:
    """Symmetric Chamfer to the exact surface: |sdf| on mesh samples (pred -> exact) and the
    distance from exact surface points to the mesh (exact -> pred)."""
    on_mesh = torch.from_numpy(sample_surface(mesh, 4000, seed=1)).float()
    acc = fn(on_mesh).abs().mean().item()
    comp = point_to_mesh_distance(exact_points, mesh).mean()
    return 0.5 * (acc + comp)


@pytest.mark.parametrize(
    ("fn", "points"),
    [(sphere, sphere_points(3000)), (torus, torus_points(3000))],
    ids=["sphere", "torus"],
)
def test_error_to_exact_surface_shrinks_with_resolution(fn, points):
    errors = {}
    for res in (32, 64):
        mesh = extract(fn, res, block=24)
        tm = as_trimesh(mesh)
        assert tm.is_watertight and tm.is_winding_consistent
        assert tm.volume > 0  # outward orientation
        cell = 2.0 / (res - 1)
        vertex_err = fn(torch.from_numpy(mesh.vertices).float()).abs().max().item()
        assert vertex_err < 0.05 * cell
        errors[res] = surface_error(fn, points, mesh)
        assert errors[res] < 0.1 * cell
    assert errors[64] < 0.5 * errors[32]


def canonical(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """Vertices sorted, and faces as sorted rows of vertex ranks, each rotated to start at its
    smallest rank (orientation kept)."""
    order = np.lexsort(mesh.vertices.T[::-1])
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    f = rank[mesh.faces]
    shift = f.argmin(1)
    f = np.stack([f[np.arange(len(f)), (shift + i) % 3] for i in range(3)], 1)
    return mesh.vertices[order], f[np.lexsort(f.T[::-1])]


@pytest.mark.parametrize("fn", [sphere, torus], ids=["sphere", "torus"])
def test_blockwise_equals_single_pass(fn):
    res = 45  # 44 cells: blocks of 16 leave a partial block on each axis
    single = extract(fn, res, block=128)
    for block in (16, 7):
        blocked = extract(fn, res, block=block)
        assert len(blocked.vertices) == len(single.vertices)
        v1, f1 = canonical(single)
        v2, f2 = canonical(blocked)
        np.testing.assert_array_equal(v1, v2)
        np.testing.assert_array_equal(f1, f2)
    tm = as_trimesh(single)
    assert tm.is_watertight
    assert len(np.unique(single.vertices, axis=0)) == len(single.vertices)


def test_seams_through_grid_samples_weld():
    # The sphere passes exactly through grid samples on block seams (r = 0.5 on a 0.05 grid).
    mesh = extract(lambda p: sphere(p.double(), 0.5).float(), 41, block=10)
    tm = as_trimesh(mesh)
    assert tm.is_watertight
    assert len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices)
    tri = mesh.vertices[mesh.faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert area.min() > 0


def test_level_and_empty_domain():
    mesh = extract(lambda p: p.norm(dim=-1), 33, block=8, level=0.5)
    assert np.allclose(np.linalg.norm(mesh.vertices, axis=1), 0.5, atol=0.01)
    empty = extract(lambda p: p.norm(dim=-1) + 1.0, 17, block=8)
    assert len(empty.faces) == 0 and len(empty.vertices) == 0


def test_no_colours_without_a_colour_network():
    assert extract(sphere, 17).colors is None


def test_memory_is_bounded_by_block_not_resolution():
    calls: list[int] = []

    def far(p: torch.Tensor) -> torch.Tensor:
        calls.append(len(p))
        return p.norm(dim=-1) + 1.0  # no surface: the output mesh stays empty

    peaks = {}
    for res in (65, 129):
        calls.clear()
        tracemalloc.start()
        extract(far, res, block=16, lipschitz=None)  # full evaluation of every block
        peaks[res] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert max(calls) == 17**3
        assert sum(calls) >= res**3
    # A 129^3 float32 grid alone would be 8.6 MB; one 17^3 block is about 20 kB.
    assert peaks[129] < 1_000_000
    assert peaks[129] < 2 * peaks[65]


def test_chunked_sdf_calls():
    sizes: list[int] = []

    def fn(p):
        sizes.append(len(p))
        return sphere(p)

    extract(fn, 70, block=100, lipschitz=None)  # one block of 70^3 = 343000 samples > 2^18
    assert max(sizes) == 1 << 18


def test_non_finite_sdf_is_an_error():
    with pytest.raises(NeuralsurfError, match="NaN"):
        extract(lambda p: torch.full((len(p),), float("nan")), 9)


def test_crop_to_sphere_drops_only_the_cube_corners():
    # A sphere inside the unit sphere is untouched; a blob in a cube corner (outside the unit
    # sphere, where training never samples) is dropped, and so is the part of a plane there.
    inner = extract(sphere, 33)
    np.testing.assert_array_equal(crop_to_sphere(inner).faces, inner.faces)

    def with_corner_blob(p: torch.Tensor) -> torch.Tensor:
        return torch.minimum(sphere(p), (p - 0.85).norm(dim=-1) - 0.1)

    both = extract(with_corner_blob, 65)
    cropped = crop_to_sphere(both)
    assert len(cropped.faces) < len(both.faces)
    assert np.linalg.norm(cropped.vertices, axis=1).max() < 0.7  # only the sphere is left
    np.testing.assert_allclose(
        sorted(np.linalg.norm(cropped.vertices, axis=1))[:10],
        sorted(np.linalg.norm(extract(sphere, 65).vertices, axis=1))[:10],
    )
    plane = crop_to_sphere(extract(lambda p: p[:, 2] - 0.2, 33))
    centroids = plane.vertices[plane.faces].mean(1)
    assert np.linalg.norm(centroids, axis=1).max() <= 1.0
    assert np.linalg.norm(centroids[:, :2], axis=1).max() > 0.9  # the disc reaches the sphere


def test_keep_largest_component_and_transform():
    big = extract(sphere, 33)
    small = transform(extract(lambda p: sphere(p, 0.3), 17), np.diag([0.3, 0.3, 0.3, 1.0]))
    both = Mesh(
        np.concatenate([big.vertices, small.vertices + 2]),
        np.concatenate([big.faces, small.faces + len(big.vertices)]),
    )
    kept = keep_largest_component(both)
    np.testing.assert_array_equal(kept.vertices, big.vertices)
    np.testing.assert_array_equal(kept.faces, big.faces)

    m = np.diag([2.0, 2.0, -2.0, 1.0])
    m[:3, 3] = (1, 2, 3)
    moved = transform(big, m)
    np.testing.assert_allclose(moved.vertices, big.vertices * [2, 2, -2] + [1, 2, 3])
    assert as_trimesh(moved).volume == pytest.approx(8 * as_trimesh(big).volume)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_save_load_round_trip(tmp_path, suffix):
    mesh = extract(sphere, 17)
    mesh.colors = np.random.default_rng(0).integers(0, 256, (len(mesh.vertices), 3))
    path = tmp_path / f"m{suffix}"
    save_mesh(mesh, path)
    back = load_mesh(path)
    assert back.faces.shape == mesh.faces.shape
    np.testing.assert_allclose(back.vertices[back.faces], mesh.vertices[mesh.faces], atol=1e-6)
    if suffix in (".ply", ".glb"):
        assert back.colors is not None
        np.testing.assert_array_equal(back.colors, mesh.colors)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_save_is_atomic(tmp_path, monkeypatch):
    mesh = extract(sphere, 9)
    path = tmp_path / "m.ply"
    path.write_bytes(b"old")

    def broken(_mesh):
        raise OSError("disk full")

    monkeypatch.setattr(mesh_io, "ply_bytes", broken)
    with pytest.raises(OSError):
        save_mesh(mesh, path)
    assert path.read_bytes() == b"old"

    monkeypatch.undo()
    real_replace = atomic_io.os.replace

    def failing_replace(src, dst):
        raise OSError("no")

    monkeypatch.setattr(atomic_io.os, "replace", failing_replace)
    with pytest.raises(NeuralsurfError, match="cannot write '.*m.ply': no"):
        save_mesh(mesh, path)
    monkeypatch.setattr(atomic_io.os, "replace", real_replace)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["m.ply"]
    with pytest.raises(NeuralsurfError, match="unknown format"):
        save_mesh(mesh, tmp_path / "m.xyz")


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(NeuralsurfError, match="nope.ply.*does not exist"):
        load_mesh(tmp_path / "nope.ply")
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(np.random.default_rng(0).bytes(2000))
    with pytest.raises(NeuralsurfError, match="garbage.ply"):
        load_mesh(garbage)
    text = tmp_path / "notes.obj"
    text.write_text("hello world\n")
    with pytest.raises(NeuralsurfError, match="notes.obj"):
        load_mesh(text)
    cloud = tmp_path / "cloud.ply"
    points = np.random.default_rng(0).normal(size=(50, 3))
    cloud.write_bytes(trimesh.PointCloud(points).export(file_type="ply"))
    with pytest.raises(NeuralsurfError, match="cloud.ply.*no faces"):
        load_mesh(cloud)
    geom = load_geometry(cloud)
    assert isinstance(geom, PointCloud)
    np.testing.assert_allclose(geom.points, points, atol=1e-6)
    empty = tmp_path / "empty.ply"
    save_mesh(Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64)), empty)
    with pytest.raises(NeuralsurfError, match="empty.ply"):
        load_geometry(empty)


def test_coarse_probe_skips_empty_blocks_without_changing_the_mesh():
    """The Lipschitz probe only skips blocks that cannot contain the surface: the mesh of an
    exact SDF is identical with and without it, and far fewer points are evaluated."""
    calls = {"points": 0}

    def counted(x):
        calls["points"] += x.shape[0]
        return x.norm(dim=-1) - 0.5

    bounds = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    with_probe = extract_mesh(counted, bounds, 97, block=16, progress=False)
    probed = calls["points"]
    calls["points"] = 0
    without = extract_mesh(counted, bounds, 97, block=16, progress=False, lipschitz=None)
    assert probed < 0.8 * calls["points"]
    np.testing.assert_array_equal(with_probe.vertices, without.vertices)
    np.testing.assert_array_equal(with_probe.faces, without.faces)


def test_narrow_band_evaluates_only_near_the_surface_and_keeps_the_mesh():
    """Inside a block, only the probe sub-cells the surface can cross are evaluated; the mesh
    equals the full evaluation's, here for a torus and a sphere (an SDF of slope 1.8, within
    the bound L = 2) crossing blocks of 32 cells in many ways."""
    calls = {"points": 0}

    def field(x):
        calls["points"] += x.shape[0]
        q = torch.stack([torch.linalg.norm(x[:, :2], dim=-1) - 0.5, x[:, 2]], -1)
        torus = torch.linalg.norm(q, dim=-1) - 0.15
        ball = torch.linalg.norm(x - torch.tensor([0.3, 0.2, 0.35]), dim=-1) - 0.3
        return 1.8 * torch.minimum(torus, ball)

    bounds = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    band = extract_mesh(field, bounds, 129, block=32, progress=False)
    evaluated = calls["points"]
    calls["points"] = 0
    full = extract_mesh(field, bounds, 129, block=32, progress=False, lipschitz=None)
    assert evaluated < 0.5 * calls["points"], (evaluated, calls["points"])
    assert len(full.faces) > 10_000
    np.testing.assert_array_equal(band.vertices, full.vertices)
    np.testing.assert_array_equal(band.faces, full.faces)
