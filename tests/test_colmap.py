"""COLMAP sparse-model loader: parity with transforms.json, projection, formats, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import neuralsurf
from neuralsurf.data import colmap
from neuralsurf.data.cameras import project
from neuralsurf.data.colmap import ColmapCamera, ColmapImage, ColmapModel, ColmapPoints
from neuralsurf.data.load import detect_format, load_capture
from neuralsurf.errors import NeuralsurfError

W, H = 16, 12
FX, FY, CX, CY = 20.0, 21.0, 8.2, 5.9


def ring_c2w(n: int, radius: float = 4.0, height: float = 1.0) -> np.ndarray:
    """(n, 4, 4) OpenCV cameras on a ring around the z axis, looking at the origin."""
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height])
        z = -eye / np.linalg.norm(eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        m = np.eye(4)
        m[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
        m[:3, 3] = eye
        out.append(m)
    return np.stack(out)


def write_images(folder: Path, names: list[str], size: tuple[int, int] = (W, H)) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for name in names:
        pixels = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / name)


def make_model(
    c2w: np.ndarray,
    camera: ColmapCamera | None = None,
    names: list[str] | None = None,
) -> ColmapModel:
    """One shared camera; image ids run backwards so loading must sort by name."""
    camera = camera or ColmapCamera(1, "PINHOLE", W, H, np.array([FX, FY, CX, CY]))
    names = names or [f"{i:03d}.png" for i in range(len(c2w))]
    images = {}
    for i, (m, name) in enumerate(zip(c2w, names, strict=True)):
        im = ColmapImage.from_c2w(len(c2w) - i, m, camera.id, name)
        im.xys = np.array([[1.5, 2.5], [3.25, 4.0]])
        im.point3d_ids = np.array([0, -1], np.int64)
        images[im.id] = im
    rng = np.random.default_rng(1)
    m = 20
    points = ColmapPoints(
        ids=np.arange(m, dtype=np.int64),
        xyz=rng.normal(size=(m, 3)) * 0.3,
        rgb=rng.integers(0, 255, (m, 3), dtype=np.uint8),
        error=rng.random(m),
        tracks=[np.array([[1, 0], [2, 0]], np.int32) for _ in range(m)],
    )
    return ColmapModel({camera.id: camera}, images, points)


def colmap_project(
    root: Path, model: ColmapModel, binary: bool = False, model_dir: str = "sparse/0"
) -> Path:
    write = colmap.write_binary_model if binary else colmap.write_text_model
    write(root / model_dir, model)
    write_images(root / "images", [im.name for im in model.images.values()])
    return root


def write_transforms(root: Path, c2w: np.ndarray) -> Path:
    names = [f"{i:03d}.png" for i in range(len(c2w))]
    write_images(root / "images", names)
    frames = []
    for name, m in zip(names, c2w, strict=True):
        gl = m.copy()
        gl[:3, 1:3] *= -1
        frames.append({"file_path": f"images/{name}", "transform_matrix": gl.tolist()})
    data = {"fl_x": FX, "fl_y": FY, "cx": CX, "cy": CY, "w": W, "h": H, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(data))
    return root


def test_colmap_matches_transforms_json(tmp_path: Path) -> None:
    c2w = ring_c2w(5)
    col = colmap_project(tmp_path / "colmap", make_model(c2w))
    tjs = write_transforms(tmp_path / "tjs", c2w)
    assert detect_format(col) == "colmap"
    a, b = load_capture(col), load_capture(tjs)
    assert a.format == "colmap" and a.names == b.names == [f"{i:03d}.png" for i in range(5)]
    assert (a.width, a.height) == (b.width, b.height) == (W, H)
    np.testing.assert_allclose(a.K, b.K, atol=1e-5)
    np.testing.assert_allclose(a.c2w, b.c2w, atol=1e-5)
    np.testing.assert_allclose(a.c2w, c2w, atol=1e-9)
    assert a.distortion is None
    assert a.frame_labels[0] == "image '000.png' of images.txt"
    assert a.points is not None and a.points.shape == (20, 3)

    kw = {"split": "all", "center": (0.1, -0.2, 0.05), "radius": 1.5}
    sa, sb = neuralsurf.load_scene(col, **kw), neuralsurf.load_scene(tjs, **kw)
    torch.testing.assert_close(sa.K, sb.K, atol=1e-5, rtol=0)
    torch.testing.assert_close(sa.c2w, sb.c2w, atol=1e-5, rtol=0)
    assert sa.images.shape == (5, H, W, 3)


def test_default_normalisation_runs(tmp_path: Path) -> None:
    scene = neuralsurf.load_scene(colmap_project(tmp_path, make_model(ring_c2w(6))))
    assert scene.normalization.rule == "cameras"
    np.testing.assert_allclose(scene.normalization.center, [0, 0, 0], atol=1e-6)


def test_projection_matches_hand_computation(tmp_path: Path) -> None:
    # Image a: R = I, t = (0, 0, 5): the camera sits at z = -5 looking along +z.
    # Image b: 90 degrees about y, R = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], same t.
    s = np.sqrt(0.5)
    cam = ColmapCamera(1, "PINHOLE", W, H, np.array([FX, FY, CX, CY]))
    opencv = ColmapCamera(2, "OPENCV", W, H, np.array([FX, FY, CX, CY, 0.1, 0.01, 0.001, 0.002]))
    empty = (np.zeros((0, 2)), np.zeros(0, np.int64))
    t = np.array([0.0, 0.0, 5.0])
    images = {
        1: ColmapImage(1, np.array([1.0, 0, 0, 0]), t, 1, "a.png", *empty),
        2: ColmapImage(2, np.array([s, 0, s, 0]), t, 1, "b.png", *empty),
        3: ColmapImage(3, np.array([1.0, 0, 0, 0]), t, 2, "c.png", *empty),
    }
    colmap.write_text_model(
        tmp_path / "sparse", ColmapModel({1: cam, 2: opencv}, images, ColmapPoints.empty())
    )
    write_images(tmp_path / "images", ["a.png", "b.png", "c.png"])
    cap = colmap.load(tmp_path)
    K = torch.from_numpy(cap.K)
    c2w = torch.from_numpy(cap.c2w)

    pts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0], [0.0, -1.0, 5.0]], dtype=torch.float64)
    uv, z = project(pts, K[0], c2w[0])
    # u = fx X/Z + cx, v = fy Y/Z + cy with camera coordinates p + t.
    expected = [[8.2, 5.9], [20 * 0.2 + 8.2, 21 * 0.1 + 5.9], [8.2, 21 * -0.1 + 5.9]]
    torch.testing.assert_close(uv, torch.tensor(expected, dtype=torch.float64))
    torch.testing.assert_close(z, torch.tensor([5.0, 5.0, 10.0], dtype=torch.float64))

    pts = torch.tensor([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    uv, z = project(pts, K[1], c2w[1])  # camera coordinates (0, 0, 6) and (1, 0, 5)
    torch.testing.assert_close(uv, torch.tensor([[8.2, 5.9], [12.2, 5.9]], dtype=torch.float64))
    torch.testing.assert_close(z, torch.tensor([6.0, 5.0], dtype=torch.float64))

    # OPENCV camera, normalised (x, y) = (0.2, 0.1): r2 = 0.05, radial = 1.005025,
    # xd = 0.2 radial + 2 p1 x y + p2 (r2 + 2 x^2) = 0.201305,
    # yd = 0.1 radial + p1 (r2 + 2 y^2) + 2 p2 x y = 0.1006525.
    assert cap.distortion is not None
    np.testing.assert_allclose(cap.distortion[2], [0.1, 0.01, 0, 0, 0.001, 0.002])
    np.testing.assert_allclose(cap.distortion[:2], 0)
    dist = torch.from_numpy(cap.distortion[2])
    uv, _ = project(torch.tensor([[1.0, 0.5, 0.0]], dtype=torch.float64), K[2], c2w[2], dist)
    expected = [[20 * 0.201305 + 8.2, 21 * 0.1006525 + 5.9]]
    torch.testing.assert_close(uv, torch.tensor(expected, dtype=torch.float64))


def test_binary_and_text_models_load_identically(tmp_path: Path) -> None:
    model = make_model(ring_c2w(4))
    model.cameras[1] = ColmapCamera(
        1, "OPENCV", W, H, np.array([FX, FY, CX, CY, 0.1, -0.02, 1e-3, -2e-3])
    )
    txt = colmap_project(tmp_path / "txt", model)
    bin_ = colmap_project(tmp_path / "bin", model, binary=True)
    assert (bin_ / "sparse/0/images.bin").is_file() and not (bin_ / "sparse/0/images.txt").exists()

    a, b = colmap.read_model(txt / "sparse/0"), colmap.read_model(bin_ / "sparse/0")
    for m in (a, b):
        assert m.cameras.keys() == model.cameras.keys() and m.images.keys() == model.images.keys()
        for key, cam in model.cameras.items():
            assert (m.cameras[key].model, m.cameras[key].width) == (cam.model, cam.width)
            np.testing.assert_array_equal(m.cameras[key].params, cam.params)
        for key, im in model.images.items():
            got = m.images[key]
            assert (got.name, got.camera_id) == (im.name, im.camera_id)
            for field in ("qvec", "tvec", "xys", "point3d_ids"):
                np.testing.assert_array_equal(getattr(got, field), getattr(im, field))
        for field in ("ids", "xyz", "rgb", "error"):
            np.testing.assert_array_equal(getattr(m.points, field), getattr(model.points, field))
        for got, want in zip(m.points.tracks, model.points.tracks, strict=True):
            np.testing.assert_array_equal(got, want)

    ca, cb = colmap.load(txt), colmap.load(bin_)
    assert ca.names == cb.names and ca.source == "sparse/0/images.txt"
    assert cb.frame_labels[1] == "image '001.png' of images.bin"
    for field in ("K", "c2w", "distortion", "points"):
        np.testing.assert_array_equal(getattr(ca, field), getattr(cb, field))


@pytest.mark.parametrize(
    ("model", "params", "K", "dist"),
    [
        ("SIMPLE_PINHOLE", [20, 8, 6], [20, 20, 8, 6], [0, 0, 0, 0, 0, 0]),
        ("PINHOLE", [20, 21, 8.2, 5.9], [20, 21, 8.2, 5.9], [0, 0, 0, 0, 0, 0]),
        ("SIMPLE_RADIAL", [20, 8, 6, 0.05], [20, 20, 8, 6], [0.05, 0, 0, 0, 0, 0]),
        ("RADIAL", [20, 8, 6, 0.05, -0.01], [20, 20, 8, 6], [0.05, -0.01, 0, 0, 0, 0]),
        (
            "OPENCV",
            [20, 21, 8.2, 5.9, 0.05, -0.01, 0.001, 0.002],
            [20, 21, 8.2, 5.9],
            [0.05, -0.01, 0, 0, 0.001, 0.002],
        ),
    ],
)
@pytest.mark.parametrize("binary", [False, True])
def test_camera_models(tmp_path: Path, model, params, K, dist, binary: bool) -> None:
    camera = ColmapCamera(7, model, W, H, np.array(params, np.float64))
    cap = colmap.load(colmap_project(tmp_path, make_model(ring_c2w(2), camera), binary))
    fx, fy, cx, cy = K
    np.testing.assert_allclose(
        cap.K, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])[None].repeat(2, 0)
    )
    if not any(dist):
        assert cap.distortion is None
    else:
        np.testing.assert_allclose(cap.distortion, np.array([dist] * 2))


def test_layouts(tmp_path: Path) -> None:
    model = make_model(ring_c2w(3))
    # sparse/ without a numbered subfolder (COLMAP's undistorter output), text.
    a = colmap_project(tmp_path / "a", model, model_dir="sparse")
    assert colmap.detect(a) and colmap.load(a).source == "sparse/images.txt"
    # Given the model folder itself: images two levels up for sparse/0, one level for sparse.
    b = colmap_project(tmp_path / "b", model, binary=True)
    assert colmap.detect(b / "sparse" / "0")
    assert len(colmap.load(b / "sparse" / "0").names) == 3
    assert len(colmap.load(a / "sparse").names) == 3
    # A bare model folder with its images in an explicit folder elsewhere.
    colmap.write_text_model(tmp_path / "model", model)
    write_images(tmp_path / "elsewhere", [im.name for im in model.images.values()])
    with pytest.raises(NeuralsurfError, match="no images folder"):
        colmap.load(tmp_path / "model")
    cap = colmap.load(tmp_path / "model", images_dir=tmp_path / "elsewhere")
    assert cap.image_paths[0] == tmp_path / "elsewhere" / "000.png"
    # Several models: sparse/0 is used and the others are mentioned.
    colmap.write_text_model(b / "sparse" / "1", model)
    assert any("sparse/ holds 2 models" in n for n in colmap.load(b).notes)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert not colmap.detect(empty) and not colmap.detect(tmp_path / "missing")


def test_missing_points_file_gives_no_points(tmp_path: Path) -> None:
    root = colmap_project(tmp_path, make_model(ring_c2w(3)))
    (root / "sparse/0/points3D.txt").unlink()
    cap = colmap.load(root)
    assert cap.points is None and any("no 3D points" in n for n in cap.notes)


@pytest.mark.parametrize("binary", [False, True])
def test_unsupported_camera_model(tmp_path: Path, binary: bool) -> None:
    params = np.array([FX, FY, CX, CY, 0.1, 0.0, 0.0, 0.0])
    camera = ColmapCamera(3, "OPENCV_FISHEYE", W, H, params)
    root = colmap_project(tmp_path, make_model(ring_c2w(2), camera), binary)
    name = "cameras.bin" if binary else "cameras.txt"
    with pytest.raises(NeuralsurfError, match=rf"{name}.*camera 3 .*OPENCV_FISHEYE"):
        load_capture(root)


@pytest.mark.parametrize("keep", [0, 4, 8, 30, -1])
def test_truncated_cameras_bin(tmp_path: Path, keep: int) -> None:
    root = colmap_project(tmp_path, make_model(ring_c2w(2)), binary=True)
    path = root / "sparse/0/cameras.bin"
    data = path.read_bytes()
    path.write_bytes(data[:keep])
    with pytest.raises(NeuralsurfError, match=r"cameras\.bin' is truncated"):
        load_capture(root)


def test_corrupt_binary_files(tmp_path: Path) -> None:
    root = colmap_project(tmp_path, make_model(ring_c2w(2)), binary=True)
    cams = root / "sparse/0/cameras.bin"
    good = cams.read_bytes()
    cams.write_bytes(b"\xff" * 8 + good[8:])  # a garbage camera count
    with pytest.raises(NeuralsurfError, match=r"cameras\.bin' is truncated or corrupt"):
        colmap.load(root)
    cams.write_bytes(good + b"\0")
    with pytest.raises(NeuralsurfError, match=r"cameras\.bin' is corrupt: 1 unexpected"):
        colmap.load(root)
    cams.write_bytes(good[:8] + good[8:12] + (99).to_bytes(4, "little") + good[16:])
    with pytest.raises(NeuralsurfError, match=r"cameras\.bin'.*unknown model id 99"):
        colmap.load(root)
    cams.write_bytes(good)
    images = root / "sparse/0/images.bin"
    images.write_bytes(images.read_bytes()[:-10])
    with pytest.raises(NeuralsurfError, match=r"images\.bin' is truncated"):
        colmap.load(root)
    colmap.write_binary_model(root / "sparse/0", make_model(ring_c2w(2)))
    points = root / "sparse/0/points3D.bin"
    points.write_bytes(points.read_bytes()[:100])
    with pytest.raises(NeuralsurfError, match=r"points3D\.bin' is truncated"):
        colmap.load(root)


def test_missing_images(tmp_path: Path) -> None:
    root = tmp_path / "project"
    colmap.write_text_model(root / "sparse/0", make_model(ring_c2w(2)))
    with pytest.raises(NeuralsurfError, match=r"sparse/0': no images folder"):
        load_capture(root)
    with pytest.raises(NeuralsurfError, match="the images folder does not exist"):
        colmap.load(root, images_dir=tmp_path / "nope")
    write_images(root / "images", ["000.png"])
    with pytest.raises(NeuralsurfError, match=r"image '001\.png' of images\.txt: no such file"):
        load_capture(root)


def test_bad_text_and_inconsistent_models(tmp_path: Path) -> None:
    root = colmap_project(tmp_path, make_model(ring_c2w(2)))
    cams = root / "sparse/0/cameras.txt"
    cams.write_text("# comment\n1 PINHOLE 16 12 20 21 8.2\n")
    with pytest.raises(NeuralsurfError, match=r"cameras\.txt' \(line 2\).*needs 4 parameters"):
        colmap.load(root)
    cams.write_text("1 PINHOLE 16 12 20 21 8.2 abc\n")
    with pytest.raises(NeuralsurfError, match=r"cameras\.txt' \(line 1\).*must be numbers"):
        colmap.load(root)
    cams.write_text("2 PINHOLE 16 12 20 21 8.2 5.9\n")
    with pytest.raises(NeuralsurfError, match=r"images\.txt'.*uses camera 1"):
        colmap.load(root)
    cams.write_text("1 PINHOLE 16 12 20 21 8.2 5.9\n2 PINHOLE 32 24 20 21 8.2 5.9\n")
    images = root / "sparse/0/images.txt"
    lines = images.read_text().splitlines()
    images.write_text("\n".join(lines).replace(" 1 001.png", " 2 001.png") + "\n")
    with pytest.raises(NeuralsurfError, match=r"cameras\.txt'.*different sizes.*32x24"):
        colmap.load(root)
