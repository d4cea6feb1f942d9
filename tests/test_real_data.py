"""Checks on the real captures in ../shared/data: spot (GT mesh), dtu_scan24 (masks), fox
(distortion), and ``neuralsurf info`` on all three.

Images are read only where a check needs them (cameras come from ``check_images=False``
scenes), so the whole file runs in a few seconds.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from neuralsurf.cli import main
from neuralsurf.data.cameras import distort, project, undistort
from neuralsurf.data.load import load_capture
from neuralsurf.data.scene import build_scene


@pytest.fixture(scope="module")
def spot(shared_data):
    capture = load_capture(shared_data / "spot")
    return capture, build_scene(capture, split="train", check_images=False)


@pytest.fixture(scope="module")
def dtu(shared_data):
    capture = load_capture(shared_data / "dtu_scan24")
    return capture, build_scene(capture, split="all", downscale=4, check_images=False)


@pytest.fixture(scope="module")
def fox(shared_data):
    capture = load_capture(shared_data / "fox")
    return capture, build_scene(capture, split="all", check_images=False)


# --- spot: the GT mesh lands on the alpha of every training view ---------------------------


def test_spot_gt_mesh_projects_onto_alpha(spot, shared_data):
    capture, scene = spot
    assert len(scene) == 100 and (scene.width, scene.height) == (400, 400)
    assert scene.image_names[0] == "train/r_000.png"
    mesh = trimesh.load(shared_data / "spot" / "gt_mesh.ply", process=False)
    verts = scene.world_to_normalized(torch.from_numpy(np.asarray(mesh.vertices, np.float64)))
    # The cameras' sphere holds the whole object (the farthest vertex is at world radius 0.9).
    assert verts.norm(dim=-1).max() < 1.0
    worst = 1.0
    for i, name in enumerate(scene.image_names):
        uv, z = project(verts, scene.K[i].double(), scene.c2w[i].double())
        assert torch.all(z > 0), f"{name}: vertices behind the camera"
        col, row = uv.floor().long().unbind(-1)
        inside = (col >= 0) & (col < scene.width) & (row >= 0) & (row < scene.height)
        assert torch.all(inside), f"{name}: vertices outside the image"
        path = capture.image_paths[capture.splits["train"][i]]
        alpha = np.asarray(Image.open(path).getchannel("A"))
        hit = float((alpha[row.numpy(), col.numpy()] > 0).mean())
        worst = min(worst, hit)
        assert hit >= 0.995, f"{name}: only {hit:.2%} of the GT vertices land on alpha > 0"
    assert worst >= 0.995


def test_spot_flipped_v_is_detected(spot, shared_data):
    """Negative control: the same check with the image upside down fails clearly."""
    capture, scene = spot
    mesh = trimesh.load(shared_data / "spot" / "gt_mesh.ply", process=False)
    verts = scene.world_to_normalized(torch.from_numpy(np.asarray(mesh.vertices, np.float64)))
    uv, _ = project(verts, scene.K[0].double(), scene.c2w[0].double())
    col, row = uv.floor().long().unbind(-1)
    alpha = np.asarray(Image.open(capture.image_paths[0]).getchannel("A"))[::-1]
    assert (alpha[row.numpy(), col.numpy()] > 0).mean() < 0.95


def test_spot_scene_masks_and_background(spot, shared_data):
    capture, _ = spot
    scene = build_scene(capture, split="train", downscale=2, streaming=True)
    assert scene.has_masks and scene.background == (1.0, 1.0, 1.0)
    assert scene.normalization.rule == "cameras"
    np.testing.assert_allclose(scene.normalization.center, [0, 0, 0], atol=1e-3)
    for i in (0, 57):
        rgba = np.asarray(Image.open(capture.image_paths[i]), np.float32) / 255
        alpha = rgba[..., 3]
        frac = (alpha > 0.5).reshape(200, 2, 200, 2).mean(axis=(1, 3))
        mask = scene.mask(i).numpy()
        assert mask.shape == (200, 200)
        assert mask[frac > 0.5].all() and not mask[frac < 0.5].any()
        want = (rgba[..., :3] * alpha[..., None] + (1 - alpha[..., None])).reshape(
            200, 2, 200, 2, 3
        )
        np.testing.assert_allclose(scene.image(i).numpy(), want.mean(axis=(1, 3)), atol=1e-5)


# --- dtu_scan24: the sphere centre is in every view, near the mask centroid ----------------


def test_dtu_sphere_centre_is_near_every_mask_centroid(dtu, shared_data):
    capture, scene = dtu
    assert scene.normalization.rule == "format" and len(scene) == 49
    assert (scene.width, scene.height) == (400, 300)
    scale_mat = np.load(shared_data / "dtu_scan24" / "cameras_sphere.npz")["scale_mat_0"]
    np.testing.assert_allclose(scene.to_world.numpy(), scale_mat, rtol=1e-6)
    origin = torch.zeros(1, 3, dtype=torch.double)
    for i, mask_path in enumerate(capture.mask_paths):
        uv, z = project(origin, scene.K[i].double(), scene.c2w[i].double())
        u, v = uv[0].tolist()
        assert z[0] > 1.0, f"view {i}: the centre is not in front of the camera, outside the sphere"
        assert 0 <= u < scene.width and 0 <= v < scene.height, f"view {i}: centre at {u, v}"
        mask = np.asarray(Image.open(mask_path).convert("L")) > 127
        rows, cols = np.nonzero(mask)
        centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5]) / 4  # downscale 4
        err = np.abs(centroid - [u, v]) / [scene.width, scene.height]
        assert np.all(err < 0.15), f"view {i}: mask centroid {centroid} vs centre {u, v}"


def test_dtu_scene_mask_matches_the_file(dtu):
    capture, scene = dtu
    mask = scene.mask(5).numpy()
    assert mask.shape == (300, 400)
    full = np.asarray(Image.open(capture.mask_paths[5]).convert("RGB"), np.float32).mean(-1)
    frac = (full / 255 > 0.5).reshape(300, 4, 400, 4).mean(axis=(1, 3))
    assert mask[frac > 0.5].all() and not mask[frac < 0.5].any()
    assert 0.02 < mask.mean() < 0.98


# --- fox: distortion agrees with OpenCV ----------------------------------------------------


def fox_opencv(shared_data):
    meta = json.loads((shared_data / "fox" / "transforms.json").read_text())
    K = np.array([[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1]])
    dist = np.array([meta["k1"], meta["k2"], meta["p1"], meta["p2"], 0.0])
    return K, dist


def test_fox_distortion_matches_opencv_projection(fox, shared_data):
    capture, scene = fox
    K, dist = fox_opencv(shared_data)
    assert scene.distortion is not None and scene.distortion.shape == (67, 6)
    np.testing.assert_allclose(capture.distortion[0], [dist[0], dist[1], 0, 0, dist[2], dist[3]])
    np.testing.assert_allclose(capture.K[0], K)
    xs, ys = np.meshgrid(np.linspace(-0.4, 0.4, 9), np.linspace(-0.7, 0.7, 11))
    xy = np.stack([xs.ravel(), ys.ravel()], -1)
    want, _ = cv2.projectPoints(np.c_[xy, np.ones(len(xy))], np.zeros(3), np.zeros(3), K, dist)
    xy_d = distort(torch.from_numpy(xy), torch.from_numpy(capture.distortion[0]))
    got = xy_d.numpy() @ K[:2, :2].T + K[:2, 2]
    np.testing.assert_allclose(got, want[:, 0], atol=1e-6)
    # Through the scene's cameras: a camera-space point lands where OpenCV puts it.
    c2w = scene.c2w[3].double()
    points = torch.from_numpy(np.c_[xy, np.ones(len(xy))] * 2.0) @ c2w[:3, :3].T + c2w[:3, 3]
    uv, _ = project(points, scene.K[3].double(), c2w, scene.distortion[3].double())
    np.testing.assert_allclose(uv.numpy(), want[:, 0], atol=1e-3)


def test_fox_undistortion_matches_opencv(fox, shared_data):
    capture, scene = fox
    K, dist = fox_opencv(shared_data)
    us, vs = np.meshgrid(np.linspace(0, 1080, 10), np.linspace(0, 1920, 13))
    uv = np.stack([us.ravel(), vs.ravel()], -1)
    # OpenCV runs 5 fixed iterations by default; iterate to convergence for a reference.
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    want = cv2.undistortPoints(uv[:, None], K, dist, None, None, K, criteria)[:, 0]
    # cameras.undistort on normalised coordinates, in float64.
    xy_d = (uv - K[:2, 2]) / [K[0, 0], K[1, 1]]
    xy = undistort(torch.from_numpy(xy_d), torch.from_numpy(capture.distortion[0])).numpy()
    np.testing.assert_allclose(xy * [K[0, 0], K[1, 1]] + K[:2, 2], want, atol=0.01)
    # The scene's rays (float32), brought back into camera space.
    for i in (0, 40):
        _, d = scene.rays(i, torch.from_numpy(uv).float())
        cam = d.double() @ scene.c2w[i, :3, :3].double()
        got = (cam[:, :2] / cam[:, 2:]).numpy() * [K[0, 0], K[1, 1]] + K[:2, 2]
        np.testing.assert_allclose(got, want, atol=0.01)


def test_fox_normalisation(fox):
    """instant-NGP's unit cube (scale 0.33, offset 0.5) and its circumscribed sphere, grown
    because the scene extends past it (aabb_scale 4) as far as the nearest camera allows:
    the fox's snout lies 1.08 times the cube's circumscribed radius out (SfM points of its
    photos), and the cameras-only sphere (radius 0.90) held 1.5 % of those points."""
    capture, scene = fox
    assert scene.normalization.rule == "format"
    nearest = np.linalg.norm(capture.c2w[:, :3, 3], axis=1).min()
    assert scene.normalization.radius == pytest.approx(0.9 * nearest)
    assert scene.normalization.radius > 1.25 * 0.5 / 0.33 * 3**0.5
    np.testing.assert_allclose(scene.normalization.center, 0.0)
    assert torch.all(scene.c2w[:, :3, 3].norm(dim=-1) > 1.1)
    assert any("aabb_scale" in note for note in capture.notes)


# --- neuralsurf info ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "fmt", "views", "norm"),
    [
        ("spot", "transforms", "120 total: 100 train, 20 test", "cameras"),
        ("dtu_scan24", "neus", "49 total: 42 train, 7 test", "format"),
        ("fox", "transforms", "67 total: 58 train, 9 test", "format"),
    ],
)
def test_info_on_real_data(shared_data, capsys, name, fmt, views, norm):
    assert main(["info", str(shared_data / name)]) == 0
    out, err = capsys.readouterr()
    fields = {line.split(None, 1)[0]: line.split(None, 1)[1] for line in out.splitlines()}
    assert fields["format"].startswith(fmt)
    assert fields["views"].startswith(views)
    assert fields["normalisation"].startswith(norm)
    assert "radius" in fields["sphere"]
    assert "warning" not in fields, out
    assert err == ""
