"""COLMAP sparse-model loader: parity with transforms.json, projection, formats, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image

import neuralsurf
from neuralsurf.data import colmap
from neuralsurf.data.cameras import project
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


def camera(model: str = "PINHOLE", params=(FX, FY, CX, CY), camera_id: int = 1):
    return pycolmap.Camera(model=model, width=W, height=H, params=list(params), camera_id=camera_id)


def make_model(
    c2w: np.ndarray,
    cam: pycolmap.Camera | None = None,
    names: list[str] | None = None,
) -> pycolmap.Reconstruction:
    """One shared camera; image ids run backwards so loading must sort by name.

    Every image sees the 20 points at its keypoints 0..19; keypoint 20 is not triangulated.
    """
    cam = cam or camera()
    names = names or [f"{i:03d}.png" for i in range(len(c2w))]
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    rng = np.random.default_rng(1)
    m = 20
    for i, (pose, name) in enumerate(zip(c2w, names, strict=True)):
        image = pycolmap.Image(name=name, camera_id=cam.camera_id, image_id=len(c2w) - i)
        keypoints = rng.random((m + 1, 2)) * (W, H)
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in keypoints])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.linalg.inv(pose)[:3]))
    for k in range(m):
        track = pycolmap.Track()
        for image_id in rec.images:
            track.add_element(image_id, k)
        rgb = rng.integers(0, 255, 3, dtype=np.uint8)
        rec.add_point3D(rng.normal(size=3) * 0.3, track, rgb)
    return rec


def write_model(
    folder: Path, rec: pycolmap.Reconstruction, binary: bool = False, legacy: bool = False
) -> None:
    """Write with pycolmap; ``legacy`` drops the rigs and frames files COLMAP 3.12 added."""
    folder.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(folder)
    if legacy:
        for name in ("rigs", "frames"):
            (folder / f"{name}{'.bin' if binary else '.txt'}").unlink()


def colmap_project(
    root: Path,
    model: pycolmap.Reconstruction,
    binary: bool = False,
    model_dir: str = "sparse/0",
    legacy: bool = False,
) -> Path:
    write_model(root / model_dir, model, binary, legacy)
    write_images(root / "images", sorted(im.name for im in model.images.values()))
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
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera())
    opencv = (FX, FY, CX, CY, 0.1, 0.01, 0.001, 0.002)
    rec.add_camera_with_trivial_rig(camera("OPENCV", opencv, camera_id=2))
    t = np.array([0.0, 0.0, 5.0])
    for image_id, xyzw, camera_id, name in (
        (1, [0, 0, 0, 1.0], 1, "a.png"),
        (2, [0, s, 0, s], 1, "b.png"),
        (3, [0, 0, 0, 1.0], 2, "c.png"),
    ):
        image = pycolmap.Image(name=name, camera_id=camera_id, image_id=image_id)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array(xyzw)), t)
        rec.add_image_with_trivial_frame(image, pose)
    write_model(tmp_path / "sparse", rec)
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


@pytest.mark.parametrize("legacy", [False, True])
def test_binary_and_text_models_load_identically(tmp_path: Path, legacy: bool) -> None:
    # legacy: the layout before COLMAP 3.12, without rigs and frames files.
    c2w = ring_c2w(4)
    model = make_model(c2w, camera("OPENCV", (FX, FY, CX, CY, 0.1, -0.02, 1e-3, -2e-3)))
    txt = colmap_project(tmp_path / "txt", model, legacy=legacy)
    bin_ = colmap_project(tmp_path / "bin", model, binary=True, legacy=legacy)
    assert (bin_ / "sparse/0/images.bin").is_file() and not (bin_ / "sparse/0/images.txt").exists()
    assert (bin_ / "sparse/0/rigs.bin").exists() != legacy

    for m in (colmap.read_model(txt / "sparse/0"), colmap.read_model(bin_ / "sparse/0")):
        images = colmap.registered(m)
        assert [im.name for im in images] == [f"{i:03d}.png" for i in range(4)]
        for i, im in enumerate(images):
            np.testing.assert_allclose(colmap.c2w(im), c2w[i], atol=1e-12)
        np.testing.assert_array_equal(
            colmap.points_xyz(m), [model.points3D[i].xyz for i in m.points3D]
        )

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
    cam = camera(model, params, camera_id=7)
    cap = colmap.load(colmap_project(tmp_path, make_model(ring_c2w(2), cam), binary))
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
    write_model(tmp_path / "model", model)
    write_images(tmp_path / "elsewhere", [im.name for im in model.images.values()])
    with pytest.raises(NeuralsurfError, match="no images folder"):
        colmap.load(tmp_path / "model")
    cap = colmap.load(tmp_path / "model", images_dir=tmp_path / "elsewhere")
    assert cap.image_paths[0] == tmp_path / "elsewhere" / "000.png"
    # Several models: sparse/0 is used and the others are mentioned.
    write_model(b / "sparse" / "1", model)
    assert any("sparse/ holds 2 models" in n for n in colmap.load(b).notes)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert not colmap.detect(empty) and not colmap.detect(tmp_path / "missing")


def test_missing_points_file_gives_no_points(tmp_path: Path) -> None:
    root = colmap_project(tmp_path, make_model(ring_c2w(3)))
    (root / "sparse/0/points3D.txt").unlink()
    cap = colmap.load(root)
    assert cap.points is None and any("no 3D points" in n for n in cap.notes)


@pytest.mark.parametrize("model", [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"])
@pytest.mark.parametrize("binary", [False, True])
def test_every_pycolmap_camera_model_loads_or_is_refused_by_name(
    tmp_path: Path, model: str, binary: bool
) -> None:
    # The hand-written reader took SIMPLE_DIVISION (id 12) and later models for corrupt files.
    cam = pycolmap.Camera.create_from_model_id(
        3, pycolmap.CameraModelId.__members__[model], FX, W, H
    )
    root = colmap_project(tmp_path, make_model(ring_c2w(2), cam), binary)
    if model in colmap.SUPPORTED:
        np.testing.assert_allclose(load_capture(root).K[0], cam.calibration_matrix())
    else:
        name = "cameras.bin" if binary else "cameras.txt"
        with pytest.raises(NeuralsurfError, match=rf"{name}': camera 3 uses the {model} model"):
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
    write_model(root / "sparse/0", make_model(ring_c2w(2)), binary=True)
    # pycolmap itself would read this one for minutes (garbage track lengths past the end).
    points = root / "sparse/0/points3D.bin"
    points.write_bytes(points.read_bytes()[:100])
    with pytest.raises(NeuralsurfError, match=r"points3D\.bin' is truncated"):
        colmap.load(root)
    for name in ("rigs", "frames"):
        write_model(root / "sparse/0", make_model(ring_c2w(2)), binary=True)
        path = root / f"sparse/0/{name}.bin"
        path.write_bytes(path.read_bytes()[:-1])
        with pytest.raises(NeuralsurfError, match=rf"{name}\.bin' is truncated"):
            colmap.load(root)
    write_model(root / "sparse/0", make_model(ring_c2w(2)), binary=True)
    images.write_bytes(images.read_bytes().replace(b"001.png", b"\xff01.png"))
    with pytest.raises(NeuralsurfError, match=r"images\.bin' is corrupt: the name of .* UTF-8"):
        colmap.load(root)


def test_missing_images(tmp_path: Path) -> None:
    root = tmp_path / "project"
    write_model(root / "sparse/0", make_model(ring_c2w(2)))
    with pytest.raises(NeuralsurfError, match=r"sparse/0': no images folder"):
        load_capture(root)
    with pytest.raises(NeuralsurfError, match="the images folder does not exist"):
        colmap.load(root, images_dir=tmp_path / "nope")
    write_images(root / "images", ["000.png"])
    with pytest.raises(NeuralsurfError, match=r"image '001\.png' of images\.txt: no such file"):
        load_capture(root)


def test_bad_text_and_inconsistent_models(tmp_path: Path) -> None:
    # Hand-edited text models, in the layout before COLMAP 3.12 (no rigs and frames files).
    root = colmap_project(tmp_path, make_model(ring_c2w(2)), legacy=True)
    cams = root / "sparse/0/cameras.txt"
    bad_params = r"cameras\.txt': COLMAP cannot read it: a camera has the wrong number of param"
    cams.write_text("# comment\n1 PINHOLE 16 12 20 21 8.2\n")
    with pytest.raises(NeuralsurfError, match=bad_params):
        colmap.load(root)
    cams.write_text("1 PINHOLE 16 12 20 21 8.2 abc\n")
    with pytest.raises(NeuralsurfError, match=bad_params):
        colmap.load(root)
    cams.write_text("1 PINHOLE\n")
    with pytest.raises(NeuralsurfError, match=r"cameras\.txt'.*missing or non-numeric fields"):
        colmap.load(root)
    cams.write_text("1 NOT_A_MODEL 16 12 20 21 8.2 5.9\n")
    with pytest.raises(NeuralsurfError, match=r"cameras\.txt'.*unknown model"):
        colmap.load(root)
    cams.write_text("2 PINHOLE 16 12 20 21 8.2 5.9\n")
    with pytest.raises(NeuralsurfError, match=r"images\.txt'.*an image uses camera 1, which"):
        colmap.load(root)
    cams.write_text("1 PINHOLE 16 12 20 21 8.2 5.9\n2 PINHOLE 32 24 20 21 8.2 5.9\n")
    images = root / "sparse/0/images.txt"
    good = images.read_text()
    images.write_text(good.replace(" 1 001.png", " 2 001.png"))
    with pytest.raises(NeuralsurfError, match=r"cameras\.txt'.*different sizes.*32x24"):
        colmap.load(root)
    images.write_text(good.replace(" 1 001.png", " one 001.png"))
    with pytest.raises(NeuralsurfError, match=r"images\.txt'.*missing or non-numeric fields"):
        colmap.load(root)
    first, *rest = (line for line in good.splitlines() if line and not line.startswith("#"))
    zero = " ".join([first.split()[0], "0 0 0 0", *first.split()[5:]])
    images.write_text("\n".join([zero, *rest]) + "\n")
    with pytest.raises(NeuralsurfError, match=r"images\.txt'.*invalid rotation qvec \[0"):
        colmap.load(root)
    images.write_text(good)
    points = root / "sparse/0/points3D.txt"
    tracks = points.read_text()
    points.write_text(tracks + "99 0 0 0 1 2 3 0.5 7 0\n")
    with pytest.raises(NeuralsurfError, match=r"points3D\.txt': .*Image with ID 7 does not exist"):
        colmap.load(root)
    points.write_text(tracks + "99 0 0 0 1 2 3 0.5 1 0\n")  # keypoint 0 of image 1 sees point 1
    with pytest.raises(NeuralsurfError, match=r"points3D\.txt': .*gives to another 3D point"):
        colmap.load(root)
