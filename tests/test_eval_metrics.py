"""Point-to-mesh distance, surface metrics, view culling, image metrics and ``neuralsurf eval``."""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from skimage.metrics import structural_similarity

from neuralsurf import cli
from neuralsurf.commands import eval as eval_cmd
from neuralsurf.errors import NeuralsurfError
from neuralsurf.eval.cull import cull_points
from neuralsurf.eval.distance import point_to_mesh_distance
from neuralsurf.eval.image import PSNR_CAP, lpips_or_none, psnr, psnr_inside, ssim
from neuralsurf.eval.metrics import evaluate_geometry, sample_surface
from neuralsurf.mesh import Mesh, PointCloud, save_mesh


def reference_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Brute force by another route: (P, T) distances as the smaller of the distance to the
    plane (when the projection falls inside) and the distances to the three edges."""
    p = p[:, None, :]
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]
    best = np.full(p.shape[:2], np.inf)
    for s, e in ((a, b), (b, c), (c, a)):
        se = e - s
        den = (se * se).sum(-1)
        t = np.clip(((p - s) * se).sum(-1) / np.where(den > 0, den, 1), 0, 1)
        best = np.minimum(best, np.linalg.norm(p - (s + t[..., None] * se), axis=-1))
    n = np.cross(b - a, c - a)
    nn = (n * n).sum(-1)
    h = ((p - a) * n).sum(-1) / np.where(nn > 0, nn, 1)
    q = p - h[..., None] * n
    inside = np.broadcast_to(nn > 0, h.shape).copy()
    for s, e in ((a, b), (b, c), (c, a)):
        inside &= (np.cross(e - s, q - s) * n).sum(-1) >= 0
    plane = np.abs(h) * np.sqrt(nn)
    return np.where(inside, np.minimum(best, plane), best)


def random_mesh(rng: np.random.Generator, nv: int = 40, nf: int = 120) -> Mesh:
    v = rng.normal(size=(nv, 3))
    v[:3] = v[3]  # triangles with repeated corners
    v[5] = 0.5 * (v[6] + v[7])  # and collinear ones
    f = rng.integers(0, nv, (nf, 3))
    f[:4] = [[5, 6, 7], [0, 1, 2], [0, 1, 9], [6, 6, 8]]
    return Mesh(v, f)


def test_distance_hand_cases():
    mesh = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), [[0, 1, 2]])
    cases = {
        (0.2, 0.2, 0.7): 0.7,  # face
        (-1.0, -1.0, 0.0): math.sqrt(2),  # vertex A
        (2.0, -0.5, 1.0): math.sqrt(2.25),  # vertex B
        (0.5, -2.0, 0.0): 2.0,  # edge AB
        (1.0, 1.0, 0.0): math.sqrt(0.5),  # edge BC
    }
    d = point_to_mesh_distance(np.array(list(cases)), mesh)
    np.testing.assert_allclose(d, list(cases.values()), atol=1e-15)
    assert point_to_mesh_distance(np.zeros((0, 3)), mesh).shape == (0,)
    with pytest.raises(NeuralsurfError, match="no faces"):
        point_to_mesh_distance(np.zeros((1, 3)), Mesh(mesh.vertices, np.zeros((0, 3))))


@pytest.mark.parametrize("seed", range(4))
def test_point_to_mesh_distance_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    mesh = random_mesh(rng)
    if seed % 2:  # very different triangle sizes: one huge, many tiny
        mesh.vertices[10] *= 30
        mesh.vertices[20:] *= 0.05
    points = np.concatenate([rng.normal(size=(400, 3)) * 2, sample_surface(mesh, 100, seed)])
    expected = reference_distance(points, mesh.vertices[mesh.faces]).min(1)
    # Rounding only: the huge triangle puts coordinates near 60.
    np.testing.assert_allclose(point_to_mesh_distance(points, mesh), expected, atol=1e-10)


def test_point_to_mesh_distance_dense_mesh():
    ico = trimesh.creation.icosphere(subdivisions=4)
    mesh = Mesh(ico.vertices, ico.faces)
    rng = np.random.default_rng(0)
    points = rng.uniform(-1.5, 1.5, (300, 3))
    expected = reference_distance(points, mesh.vertices[mesh.faces]).min(1)
    np.testing.assert_allclose(point_to_mesh_distance(points, mesh), expected, atol=1e-12)


def test_sample_surface_is_area_uniform():
    # Two triangles, one with three times the area of the other.
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [8, 0, 0], [5, 1, 0]])
    mesh = Mesh(v, [[0, 1, 2], [3, 4, 5]])
    pts = sample_surface(mesh, 40000, seed=3)
    assert np.mean(pts[:, 0] > 4) == pytest.approx(0.75, abs=0.01)
    assert np.allclose(point_to_mesh_distance(pts, mesh), 0, atol=1e-12)
    np.testing.assert_array_equal(pts, sample_surface(mesh, 40000, seed=3))


def grid_plane(n: int = 20, z: float = 0.0) -> Mesh:
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.full(n * n, z)], 1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    i = i.ravel()
    f = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return Mesh(v, f)


def icosphere(radius: float = 1.0) -> Mesh:
    ico = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return Mesh(ico.vertices, ico.faces)


def test_mesh_against_itself():
    mesh = icosphere()
    m = evaluate_geometry(mesh, mesh, tau=0.001, samples=8000)
    assert m.chamfer < 1e-6 and m.accuracy < 1e-6 and m.completeness < 1e-6
    assert m.fscore == 1.0 and m.precision == 1.0 and m.recall == 1.0
    json.dumps(m.as_dict())


def test_shifted_plane_and_sphere():
    d = 0.003
    m = evaluate_geometry(grid_plane(), grid_plane(z=d), tau=0.01, samples=5000)
    assert m.accuracy == pytest.approx(d, rel=1e-9)
    assert m.completeness == pytest.approx(d, rel=1e-9)
    assert m.fscore == 1.0
    assert evaluate_geometry(grid_plane(), grid_plane(z=d), tau=0.002, samples=5000).fscore == 0

    d = 0.02
    m = evaluate_geometry(icosphere(1.0 + d), icosphere(1.0), tau=0.05, samples=8000)
    assert m.chamfer == pytest.approx(d, abs=5e-4)
    assert m.accuracy == pytest.approx(d, abs=5e-4)


def test_point_cloud_ground_truth_and_max_dist():
    mesh = icosphere()
    cloud = PointCloud(sample_surface(mesh, 50000, seed=5))
    m = evaluate_geometry(mesh, cloud, tau=0.03, samples=50000)
    assert m.completeness < 1e-9  # GT points lie on the mesh
    spacing = math.sqrt(4 * math.pi / 50000)
    assert m.accuracy < 0.6 * spacing  # pred samples are about half a spacing from a GT point
    assert m.n_gt == 50000 and m.fscore == 1.0
    assert evaluate_geometry(mesh, cloud, samples=10000).n_gt == 10000  # seeded subset

    blob = icosphere(0.1)
    blob.vertices += 5.0
    with_outlier = Mesh(
        np.concatenate([mesh.vertices, blob.vertices]),
        np.concatenate([mesh.faces, blob.faces + len(mesh.vertices)]),
    )
    plain = evaluate_geometry(with_outlier, mesh, samples=8000)
    assert plain.accuracy > 0.01
    clipped = evaluate_geometry(with_outlier, mesh, samples=8000, max_dist=0.5)
    assert clipped.accuracy < 1e-6 and clipped.n_pred_excluded > 0
    assert clipped.precision == plain.precision < 1.0
    kept = evaluate_geometry(with_outlier, mesh, samples=8000, keep=lambda p: p[:, 0] < 3)
    assert kept.accuracy < 1e-6 and kept.n_pred < 8000
    with pytest.raises(NeuralsurfError, match="max_dist"):
        evaluate_geometry(blob, mesh, samples=100, max_dist=0.5)


def test_cull_points():
    K = torch.tensor([[[100.0, 0, 50], [0, 100, 50], [0, 0, 1]]]).expand(2, 3, 3)
    c2w = torch.eye(4).repeat(2, 1, 1)
    c2w[1, :3, 3] = torch.tensor([0.2, 0, 0])
    points = np.array([[0, 0, 1.0], [0, 0, -1], [10, 0, 1], [0.3, 0, 1], [-0.3, 0, 1]])
    np.testing.assert_array_equal(
        cull_points(points, K, c2w, 100, 100), [True, False, False, True, True]
    )
    masks = torch.zeros(2, 100, 100, dtype=torch.bool)
    masks[:, :, 25:] = True  # u >= 25
    # (-0.3, 0, 1): u = 20 in camera 0 (off its mask), u = 0 in camera 1 (off): culled.
    # (0.3, 0, 1): u = 80 in camera 0, u = 60 in camera 1: kept.
    np.testing.assert_array_equal(
        cull_points(points, K, c2w, 100, 100, masks=masks), [True, False, False, True, False]
    )
    masks[1, :, 28:32] = False  # (0, 0, 1) lands on u = 30 in camera 1: off that mask
    assert not cull_points(points[:1], K, c2w, 100, 100, masks=masks)[0]


def test_psnr_and_ssim():
    rng = np.random.default_rng(0)
    a = rng.random((40, 50, 3))
    assert psnr(a, a) == PSNR_CAP and math.isfinite(psnr(a, a))
    json.dumps({"psnr": psnr(a, a)})
    b = np.clip(a + 0.1, 0, 1)
    b[a > 0.9] = a[a > 0.9] - 0.1
    assert psnr(a, b) == pytest.approx(20.0, abs=1e-6)
    smooth = np.cumsum(np.cumsum(rng.random((48, 60, 3)), 0), 1)
    smooth /= smooth.max()
    for x, y in ((a, b), (smooth, np.clip(smooth + 0.05 * rng.normal(size=smooth.shape), 0, 1))):
        expected = structural_similarity(
            x,
            y,
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
            data_range=1.0,
            channel_axis=-1,
        )
        assert ssim(x, y) == pytest.approx(expected, abs=1e-3)
        assert ssim(torch.from_numpy(x).float(), torch.from_numpy(y).float()) == pytest.approx(
            expected, abs=1e-3
        )
    assert ssim(a, a) == pytest.approx(1.0)


def test_psnr_inside_counts_the_masked_pixels_only():
    rng = np.random.default_rng(1)
    a = rng.random((30, 40, 3))
    mask = np.zeros((30, 40), bool)
    mask[5:20, 10:30] = True
    b = a.copy()
    b[mask] = np.clip(a[mask] + 0.1, 0, 1)
    b[a > 0.9] = a[a > 0.9] - 0.1  # every pixel inside the mask is off by 0.1
    b[~mask] = rng.random(((~mask).sum(), 3))  # the scenery: anything
    assert psnr_inside(a, b, mask) == pytest.approx(20.0, abs=1e-6)
    assert psnr_inside(a, b, torch.from_numpy(mask)) == pytest.approx(20.0, abs=1e-6)
    assert psnr(a, b) < 15.0
    assert psnr_inside(a, b, np.zeros_like(mask)) is None
    assert psnr_inside(a, b, None) is None


def test_lpips_is_none_without_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "lpips", None)  # import lpips -> ImportError
    a = np.zeros((16, 16, 3))
    assert lpips_or_none(a, a) is None


def run_cli(monkeypatch, argv):
    assert eval_cmd in cli.COMMANDS  # registered in the real CLI
    return cli.main(argv)


def test_eval_parser_registers_standalone():
    parser = argparse.ArgumentParser()
    eval_cmd.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["eval", "m.ply", "--gt", "g.ply", "--max-dist", "0.2"])
    assert args.max_dist == 0.2 and args.tau == 0.01 and args.func is eval_cmd.run


def test_eval_command(tmp_path, monkeypatch, capsys):
    pred, gt = tmp_path / "pred.ply", tmp_path / "gt.obj"
    save_mesh(grid_plane(z=0.004), pred)
    save_mesh(grid_plane(), gt)
    out = tmp_path / "res" / "metrics.json"
    argv = ["eval", str(pred), "--gt", str(gt), "--samples", "3000", "--json", str(out)]
    assert run_cli(monkeypatch, argv) == 0
    printed = capsys.readouterr().out
    assert "chamfer" in printed and "f-score" in printed
    record = json.loads(out.read_text())
    assert record["chamfer"] == pytest.approx(0.004, rel=1e-5)
    assert record["fscore"] == 1.0 and record["gt_kind"] == "mesh"
    assert sorted(p.name for p in out.parent.iterdir()) == ["metrics.json"]

    assert run_cli(monkeypatch, ["eval", str(pred), "--gt", str(tmp_path / "missing.ply")]) == 2
    assert "missing.ply" in capsys.readouterr().err
    assert run_cli(monkeypatch, ["eval", str(pred), "--gt", str(gt), "--tau", "0"]) == 2


def write_capture(root, size: int = 32) -> None:
    """Four cameras on a ring of radius 4 around the origin, looking at it (OpenGL axes),
    with a narrow field of view: they see the unit ball but nothing at z = 3."""
    root.mkdir()
    frames = []
    for i, angle in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False)):
        pos = 4 * np.array([np.cos(angle), np.sin(angle), 0.0])
        back = pos / np.linalg.norm(pos)
        up = np.array([0.0, 0, 1])
        right = np.cross(up, back)
        m = np.eye(4)
        m[:3, :3] = np.stack([right, up, back], 1)
        m[:3, 3] = pos
        Image.fromarray(np.full((size, size, 3), 128, np.uint8)).save(root / f"{i}.png")
        frames.append({"file_path": f"{i}.png", "transform_matrix": m.tolist()})
    meta = {"fl_x": size, "fl_y": size, "w": size, "h": size, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta))


def test_eval_command_culls_to_the_views(tmp_path, monkeypatch):
    write_capture(tmp_path / "cap")
    ball = icosphere(0.5)
    blob = icosphere(0.3)
    blob.vertices += [0.0, 0.0, 3.0]
    pred = Mesh(
        np.concatenate([ball.vertices, blob.vertices]),
        np.concatenate([ball.faces, blob.faces + len(ball.vertices)]),
    )
    save_mesh(pred, tmp_path / "pred.ply")
    save_mesh(ball, tmp_path / "gt.ply")
    base = [
        "eval",
        str(tmp_path / "pred.ply"),
        "--gt",
        str(tmp_path / "gt.ply"),
        "--samples",
        "4000",
    ]
    assert run_cli(monkeypatch, [*base, "--json", str(tmp_path / "all.json")]) == 0
    assert (
        run_cli(
            monkeypatch,
            [*base, "--cull", str(tmp_path / "cap"), "--json", str(tmp_path / "c.json")],
        )
        == 0
    )
    everything = json.loads((tmp_path / "all.json").read_text())
    culled = json.loads((tmp_path / "c.json").read_text())
    assert everything["accuracy"] > 0.1
    assert culled["accuracy"] < 1e-6 and culled["n_pred"] < everything["n_pred"]
    assert culled["n_gt"] == 4000  # the whole ball is in view


def test_precision_and_recall_do_not_depend_on_max_dist():
    """With tau above max_dist, precision and recall once came from a distance search
    bounded by max_dist, which knew only that farther samples were farther (a surface 0.5
    away, tau 0.5: precision 0.988 with a bound of 0.1). They must equal the unbounded ones;
    only the means leave far samples out."""
    fine = trimesh.creation.icosphere(subdivisions=6, radius=1.0)
    coarse = trimesh.creation.icosphere(subdivisions=3, radius=1.5)  # 0.48-0.5 from `fine`
    near = trimesh.creation.icosphere(subdivisions=3, radius=1.0)  # within max_dist
    both = trimesh.util.concatenate([near, coarse])
    gt, pred = Mesh(fine.vertices, fine.faces), Mesh(both.vertices, both.faces)
    exact = evaluate_geometry(pred, gt, tau=0.495, samples=4000)
    bounded = evaluate_geometry(pred, gt, tau=0.495, samples=4000, max_dist=0.1)
    assert 0.2 < exact.precision < 0.95  # samples on both sides of tau
    assert bounded.precision == exact.precision and bounded.recall == exact.recall
    assert bounded.n_pred_excluded > 0  # the far ones are left out of the means only


def test_ssim_or_none_is_ssim_where_the_window_fits():
    from neuralsurf.eval.image import ssim, ssim_or_none

    g = np.random.default_rng(0)
    a, b = g.random((12, 16, 3)), g.random((12, 16, 3))
    assert ssim_or_none(a, b) == ssim(a, b)
    assert ssim_or_none(a[:10], b[:10]) is None  # 10 rows: the 11-pixel window does not fit
