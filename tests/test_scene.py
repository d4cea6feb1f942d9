"""The scene model: transforms and NeuS loaders, splits, RGBA, normalisation, rays, downscale.

Every capture here is written from ground-truth OpenCV cameras (a :class:`conftest.Rig`), so
the checks are against the cameras that produced the files, not against the loader itself.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch
from builders import make_rig, neus_mask, projection, scale_matrix, write_rgb
from PIL import Image

from neuralsurf import NeuralsurfError, load_scene
from neuralsurf.data.cameras import project
from neuralsurf.data.load import load_capture
from neuralsurf.data.normalize import normalize
from neuralsurf.data.scene import build_scene

NGP_RADIUS = 0.5 / 0.33 * 3**0.5  # the circumscribed sphere of instant-NGP's default unit cube

POINTS = np.random.default_rng(7).uniform(-0.6, 0.6, (40, 3))  # world points near the origin


def scene_pixels(scene, i: int, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (P, 3) with the scene's camera i -> pixels (P, 2), depths (P,)."""
    pts = scene.world_to_normalized(torch.from_numpy(world))
    uv, z = project(pts, scene.K[i].double(), scene.c2w[i].double())
    return uv.numpy(), z.numpy()


def expected_normalized_c2w(c2w: np.ndarray, to_world: np.ndarray) -> np.ndarray:
    """World camera-to-world (N, 4, 4) in the frame ``world = to_world @ normalised``."""
    scale = np.cbrt(np.linalg.det(to_world[:3, :3]))
    out = np.linalg.inv(to_world) @ c2w
    out[:, :3, :3] *= scale
    return out


def grid(width: int, height: int) -> torch.Tensor:
    rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    return torch.stack([cols, rows], -1).reshape(-1, 2)


# --- transforms.json ----------------------------------------------------------------------


def test_transforms_cameras_match_the_rig(write_transforms):
    rig = make_rig()
    root = write_transforms(rig)
    cap = load_capture(root)
    assert cap.format == "transforms" and (cap.width, cap.height) == (rig.width, rig.height)
    assert cap.names == [f"{i:03d}.png" for i in range(len(rig))]
    np.testing.assert_allclose(cap.K, rig.K, atol=1e-5)
    np.testing.assert_allclose(cap.c2w, rig.c2w, atol=1e-5)
    assert cap.distortion is None

    scene = load_scene(root, split="all")
    assert len(scene) == len(rig) and scene.images.shape == (len(rig), rig.height, rig.width, 3)
    for i in range(len(rig)):
        uv, z = scene_pixels(scene, i, POINTS)
        want_uv, want_z = rig.project(i, POINTS)
        np.testing.assert_allclose(uv, want_uv, atol=1e-4)
        # Depths are in normalised units: world depth / radius.
        np.testing.assert_allclose(z * scene.normalization.radius, want_z, rtol=1e-5)


@pytest.mark.parametrize(
    ("aabb_scale", "distance", "radius"),
    [
        (1, 10.0, 1.0),  # the object fits the cube: its circumscribed sphere
        (4, 10.0, 1.5),  # the scene extends past it: grown, up to 1.5 times
        (4, 4.0, 0.9 * 4.0 / NGP_RADIUS),  # grown as far as the cameras' clearance allows
        (4, 2.5, 0.9 * 2.5 / NGP_RADIUS),  # cameras inside the cube's sphere: cut to clear them
    ],
)
def test_instant_ngp_region_of_interest(write_transforms, aabb_scale, distance, radius):
    """instant-NGP captures (``aabb_scale``) are normalised by NGP's unit cube (default scale
    0.33 and offset 0.5: centred on the origin), whose circumscribed sphere an unbounded
    scene's objects poke out of towards the cameras (the fox's snout does)."""
    root = write_transforms(make_rig(distance=distance))
    data = json.loads((root / "transforms.json").read_text())
    (root / "transforms.json").write_text(json.dumps(data | {"aabb_scale": aabb_scale}))
    norm = load_scene(root, split="all").normalization
    assert norm.rule == "format" and "instant-NGP unit cube" in norm.detail
    np.testing.assert_allclose(norm.center, 0.0, atol=1e-12)
    assert norm.radius == pytest.approx(radius * NGP_RADIUS)


def test_transforms_sphere_keys_set_the_normalised_frame(write_transforms, tmp_path):
    # Neuralangelo's sphere_center/sphere_radius (what 'neuralsurf process' writes) define
    # the frame, like a NeuS scale_mat; --center/--radius still override them.
    rig = make_rig()
    root = write_transforms(rig)
    data = json.loads((root / "transforms.json").read_text())
    data.update(sphere_center=[0.1, -0.2, 0.3], sphere_radius=1.7)
    (root / "transforms.json").write_text(json.dumps(data))
    norm = load_scene(root, split="all").normalization
    assert norm.rule == "format" and "sphere_center/radius of transforms.json" in norm.detail
    np.testing.assert_allclose(norm.center, [0.1, -0.2, 0.3])
    assert norm.radius == pytest.approx(1.7)
    user = load_scene(root, split="all", center=(0, 0, 0), radius=2.0).normalization
    assert user.radius == pytest.approx(2.0)
    for bad, message in [
        ({"sphere_center": [0, 0, 0], "sphere_radius": -1}, "'sphere_radius' must be a positive"),
        ({"sphere_center": [0, 0], "sphere_radius": 1}, "'sphere_center' must be 3 finite"),
        ({"sphere_radius": 1}, "go together"),
    ]:
        broken = {k: v for k, v in data.items() if not k.startswith("sphere_")} | bad
        (root / "transforms.json").write_text(json.dumps(broken))
        with pytest.raises(NeuralsurfError, match=message):
            load_capture(root)


def test_transforms_images_are_read_as_written(write_transforms):
    rig = make_rig(n=3)
    scene = load_scene(write_transforms(rig), split="all")
    for i in range(3):
        png = np.asarray(Image.open(scene.root / "images" / f"{i:03d}.png"), np.float32) / 255
        np.testing.assert_allclose(scene.image(i).numpy(), png, atol=1e-6)
    assert scene.masks is None and scene.background is None


@pytest.mark.parametrize("with_angle_y", [False, True])
def test_transforms_camera_angle_only(write_transforms, with_angle_y):
    width, height, angle_x, angle_y = 24, 18, 0.9, 0.8
    fx = 0.5 * width / math.tan(0.5 * angle_x)
    fy = 0.5 * height / math.tan(0.5 * angle_y) if with_angle_y else fx
    K = np.array([[fx, 0, width / 2], [0, fy, height / 2], [0, 0, 1]])
    rig = make_rig(n=4, width=width, height=height, K=K)
    intrinsics = {"camera_angle_x": angle_x}  # no w, h: the image size comes from the files
    if with_angle_y:
        intrinsics["camera_angle_y"] = angle_y
    cap = load_capture(write_transforms(rig, intrinsics=intrinsics))
    assert (cap.width, cap.height) == (width, height)
    np.testing.assert_allclose(cap.K, rig.K, atol=1e-5)
    scene = build_scene(cap, split="all")
    for i in range(len(rig)):
        np.testing.assert_allclose(
            scene_pixels(scene, i, POINTS)[0], rig.project(i, POINTS)[0], atol=1e-4
        )


def test_transforms_per_frame_intrinsics(write_transforms):
    rig = make_rig(n=5)
    per_frame = []
    for i in range(len(rig)):
        fx, fy, cx, cy = 25.0 + 2 * i, 27.0 + 3 * i, 10.5 + 0.4 * i, 8.0 + 0.3 * i
        rig.K[i] = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        per_frame.append({"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy})
    root = write_transforms(
        rig, intrinsics={"w": rig.width, "h": rig.height, "fl_x": 999.0}, per_frame=per_frame
    )
    cap = load_capture(root)
    np.testing.assert_allclose(cap.K, rig.K, atol=1e-5)  # per-frame values win over top-level
    scene = build_scene(cap, split="all")
    for i in range(len(rig)):
        np.testing.assert_allclose(
            scene_pixels(scene, i, POINTS)[0], rig.project(i, POINTS)[0], atol=1e-4
        )


def test_transforms_split_files(write_transforms):
    rig = make_rig(n=7)
    splits = {"train": [0, 2, 3, 5, 6], "test": [1, 4]}
    root = write_transforms(rig, splits=splits)
    kw = {"center": (0.0, 0.0, 0.0), "radius": 1.0}  # identity frame: compare c2w directly
    for split, indices in splits.items():
        scene = load_scene(root, split=split, **kw)
        assert scene.image_names == [f"{split}/{i:03d}.png" for i in indices]
        assert "format's own" in scene.split_rule
        np.testing.assert_allclose(scene.c2w.numpy(), rig.c2w[indices], atol=1e-5)
        for j, i in enumerate(indices):
            png = np.asarray(Image.open(root / "images" / f"{i:03d}.png"), np.float32) / 255
            np.testing.assert_allclose(scene.image(j).numpy(), png, atol=1e-6)
    assert len(load_scene(root, split="all", **kw)) == 7


def test_transforms_val_file_serves_as_test(write_transforms):
    rig = make_rig(n=5)
    root = write_transforms(rig, splits={"train": [0, 1, 2], "val": [3, 4]})
    scene = load_scene(root, split="test", center=(0, 0, 0), radius=1.0)
    assert len(scene) == 2
    np.testing.assert_allclose(scene.c2w.numpy(), rig.c2w[[3, 4]], atol=1e-5)


@pytest.mark.parametrize(("holdout_every", "test_views"), [(8, [0, 8]), (3, [0, 3, 6, 9])])
def test_transforms_without_splits_holds_out_views(write_transforms, holdout_every, test_views):
    rig = make_rig(n=10)
    root = write_transforms(rig)
    test = load_scene(root, split="test", holdout_every=holdout_every)
    train = load_scene(root, split="train", holdout_every=holdout_every)
    assert test.image_names == [f"{i:03d}.png" for i in test_views]
    train_views = [i for i in range(10) if i not in test_views]
    assert train.image_names == [f"{i:03d}.png" for i in train_views]
    assert str(holdout_every) in train.split_rule
    # Both splits share one normalised frame, so their cameras are the same cameras.
    torch.testing.assert_close(train.to_world, test.to_world)
    full = load_scene(root, split="all")
    torch.testing.assert_close(test.c2w, full.c2w[test_views])
    torch.testing.assert_close(train.c2w, full.c2w[train_views])


def test_rgba_is_composited_on_the_background_with_masks_from_alpha(write_transforms):
    rig = make_rig(n=3)
    root = write_transforms(rig, rgba=True)
    scene = load_scene(root, split="all")
    assert scene.has_masks and scene.background is not None
    bg = np.asarray(scene.background, np.float32)
    assert scene.masks.shape == (3, rig.height, rig.width) and scene.masks.dtype == torch.bool
    for i in range(3):
        rgba = np.asarray(Image.open(root / "images" / f"{i:03d}.png"), np.float32) / 255
        alpha = rgba[..., 3:]
        want = rgba[..., :3] * alpha + bg * (1 - alpha)
        np.testing.assert_allclose(scene.image(i).numpy(), want, atol=1e-6)
        np.testing.assert_array_equal(scene.mask(i).numpy(), alpha[..., 0] > 0.5)
    clear = scene.masks[:, : rig.height // 3]
    assert not clear.any()
    torch.testing.assert_close(
        scene.images[:, : rig.height // 3], torch.from_numpy(bg).expand(3, 6, rig.width, 3)
    )


# --- NeuS / IDR ---------------------------------------------------------------------------

NEUS_K = np.array([[30.0, 0.4, 11.3], [0.0, 32.0, 9.1], [0.0, 0.0, 1.0]])  # with a little skew


def test_neus_decomposes_world_mats(write_neus):
    rig = make_rig(n=6, target=(0.2, -0.1, 0.3), K=NEUS_K)
    S = scale_matrix((0.2, -0.1, 0.3), 1.7)
    root = write_neus(rig, S)
    cap = load_capture(root)
    assert cap.format == "neus" and (cap.width, cap.height) == (rig.width, rig.height)
    np.testing.assert_allclose(cap.K, rig.K, atol=1e-5)
    np.testing.assert_allclose(cap.c2w, rig.c2w, atol=1e-5)

    scene = load_scene(root, split="all")
    assert scene.normalization.rule == "format"
    np.testing.assert_allclose(scene.to_world.numpy(), S, atol=1e-5)
    np.testing.assert_allclose(scene.c2w.numpy(), expected_normalized_c2w(rig.c2w, S), atol=1e-5)
    rot = scene.c2w[:, :3, :3].double()
    torch.testing.assert_close(
        rot @ rot.transpose(1, 2),
        torch.eye(3, dtype=torch.double).expand(6, 3, 3),
        atol=1e-6,
        rtol=0,
    )
    for i in range(len(rig)):
        np.testing.assert_allclose(
            scene_pixels(scene, i, POINTS)[0], rig.project(i, POINTS)[0], atol=1e-4
        )
        # A point given in the normalised frame lands where its world image (S @ p) does.
        p_n = POINTS * 0.5
        uv, _ = project(torch.from_numpy(p_n), scene.K[i].double(), scene.c2w[i].double())
        world = p_n @ S[:3, :3].T + S[:3, 3]
        np.testing.assert_allclose(uv.numpy(), rig.project(i, world)[0], atol=1e-4)


def test_neus_pixel_rays_go_where_neus_casts_them(tmp_path):
    """NeuS casts the ray of pixel (i, j) through K^-1 (i, j, 1): its pixel centres are at
    integer coordinates, half a pixel before neuralsurf's, so the loader moves the principal
    point and the rays of every pixel stay NeuS's."""
    rig = make_rig(n=3, K=NEUS_K)
    K_neus = NEUS_K  # what the file holds, in NeuS's convention
    cams = {}
    for i in range(len(rig)):
        write_rgb(tmp_path / "image" / f"{i:06d}.png", rig.width, rig.height, seed=i)
        cams[f"world_mat_{i}"] = projection(K_neus, rig.c2w[i])
        cams[f"scale_mat_{i}"] = scale_matrix((0, 0, 0), 1.0)
    np.savez(tmp_path / "cameras_sphere.npz", **cams)
    cap = load_capture(tmp_path)
    np.testing.assert_allclose(cap.K[:, :2, 2], np.tile(NEUS_K[:2, 2] + 0.5, (3, 1)), atol=1e-6)
    scene = load_scene(tmp_path, split="all")
    cols, rows = np.meshgrid(np.arange(rig.width), np.arange(rig.height))
    pix = np.stack([cols.ravel(), rows.ravel()], -1)
    for i in range(len(rig)):
        _, d = scene.rays(i, torch.from_numpy(pix))
        cam = np.c_[pix, np.ones(len(pix))] @ np.linalg.inv(K_neus).T  # NeuS's ray, camera axes
        want = cam @ rig.c2w[i][:3, :3].T
        want /= np.linalg.norm(want, axis=-1, keepdims=True)
        np.testing.assert_allclose(d.double().numpy(), want, atol=1e-5)


def test_neus_images_masks_and_splits(write_neus):
    rig = make_rig(n=9, K=NEUS_K)
    root = write_neus(rig, scale_matrix((0, 0, 0), 1.0))
    scene = load_scene(root, split="all")
    assert scene.has_masks and scene.background is None
    for i in range(len(rig)):
        png = np.asarray(Image.open(root / "image" / f"{i:06d}.png"), np.float32) / 255
        np.testing.assert_allclose(scene.image(i).numpy(), png, atol=1e-6)
        np.testing.assert_array_equal(scene.mask(i).numpy(), neus_mask(rig.width, rig.height, i))
    test = load_scene(root, split="test")
    assert test.image_names == ["000000.png", "000008.png"]
    assert len(load_scene(root, split="train")) == 7


def test_neus_user_sphere_overrides_scale_mat(write_neus):
    rig = make_rig(n=4, K=NEUS_K)
    root = write_neus(rig, scale_matrix((0, 0, 0), 1.0))
    scene = load_scene(root, split="all", center=(0.5, 0.0, 0.0), radius=2.0)
    assert scene.normalization.rule == "user"
    np.testing.assert_allclose(scene.to_world.numpy(), scale_matrix((0.5, 0, 0), 2.0), atol=1e-6)


def test_neus_pairs_images_with_cameras_by_file_number(write_neus):
    """A view removed from a NeuS capture (image and mask) leaves every other view with its
    own world_mat: pairing is by the number in the file name, not by position."""
    rig = make_rig(n=6, K=NEUS_K)
    root = write_neus(rig, scale_matrix((0, 0, 0), 1.0))
    (root / "image" / "000002.png").unlink()
    (root / "mask" / "002.png").unlink()
    (root / "image" / ".000003.png").write_bytes(b"macOS resource fork")  # hidden: ignored
    cap = load_capture(root)
    assert cap.names == ["000000.png", "000001.png", "000003.png", "000004.png", "000005.png"]
    np.testing.assert_allclose(cap.c2w, rig.c2w[[0, 1, 3, 4, 5]], atol=1e-5)
    assert [p.name for p in cap.mask_paths] == [
        "000.png",
        "001.png",
        "003.png",
        "004.png",
        "005.png",
    ]
    assert any("world_mat_2" in note for note in cap.notes)


@pytest.mark.parametrize(
    "change, fragments",
    [
        (lambda root: (root / "mask" / "003.png").unlink(), ("mask", "'000003.png'", "view 3")),
        (
            lambda root: shutil.copy(root / "image" / "000003.png", root / "image" / "0003.png"),
            ("'000003.png'", "'0003.png'", "image 3"),
        ),
        (
            lambda root: (root / "image" / "000001.png").rename(root / "image" / "front.png"),
            ("front.png", "view number"),
        ),
        (
            lambda root: (root / "image" / "000001.png").rename(root / "image" / "000009.png"),
            ("world_mat_9", "000009.png"),
        ),
        (
            lambda root: (root / "image" / "000001.png").unlink(),
            ("mask", "'001.png'", "no image"),
        ),
    ],
    ids=[
        "missing mask",
        "repeated number",
        "unnumbered image",
        "image without camera",
        "mask without image",
    ],
)
def test_neus_refuses_images_and_cameras_that_do_not_correspond(write_neus, change, fragments):
    root = write_neus(make_rig(n=5, K=NEUS_K), scale_matrix((0, 0, 0), 1.0))
    change(root)
    with pytest.raises(NeuralsurfError) as err:
        load_capture(root)
    for fragment in fragments:
        assert fragment in str(err.value), (fragment, str(err.value))


# --- rays ---------------------------------------------------------------------------------


@pytest.mark.parametrize("user_sphere", [False, True])
def test_rays_pass_through_pixel_centres(write_transforms, user_sphere):
    rig = make_rig(n=4)
    kw = {"center": (0.1, 0.2, -0.1), "radius": 1.5} if user_sphere else {}
    scene = load_scene(write_transforms(rig), split="all", **kw)
    pixels = grid(rig.width, rig.height)
    for i in range(len(rig)):
        o, d = scene.rays(i, pixels)
        assert o.shape == d.shape == (len(pixels), 3)
        torch.testing.assert_close(d.norm(dim=-1), torch.ones(len(pixels)), atol=1e-6, rtol=0)
        centre = scene.world_to_normalized(torch.from_numpy(rig.c2w[i : i + 1, :3, 3]))
        torch.testing.assert_close(o.double(), centre.expand(len(pixels), 3), atol=1e-5, rtol=0)
        # The 3D point that projects to (i+0.5, j+0.5) lies on the ray through pixel (i, j).
        world = rig.unproject(i, pixels.numpy() + 0.5, depth=3.0)
        target = scene.world_to_normalized(torch.from_numpy(world))
        v = target - o.double()
        t = (v * d.double()).sum(-1)
        assert torch.all(t > 0)
        off_ray = (v - t[:, None] * d.double()).norm(dim=-1)
        assert off_ray.max() < 1e-5, off_ray.max()
        # Projection inverts ray generation.
        uv, _ = project(target, scene.K[i].double(), scene.c2w[i].double())
        np.testing.assert_allclose(uv.numpy(), pixels.numpy() + 0.5, atol=1e-4)


def test_rays_float_pixels_and_index_tensor(write_transforms):
    rig = make_rig(n=3)
    scene = load_scene(write_transforms(rig), split="all")
    pixels = grid(rig.width, rig.height)[::7]
    o_int, d_int = scene.rays(1, pixels)
    _, d_f = scene.rays(1, pixels.float() + 0.5)  # floats are used as given
    torch.testing.assert_close(d_f, d_int)
    idx = torch.tensor([0, 1, 2]).repeat_interleave(len(pixels))
    o, d = scene.rays(idx, pixels.repeat(3, 1))
    torch.testing.assert_close(d[len(pixels) : 2 * len(pixels)], d_int)
    torch.testing.assert_close(o[: len(pixels)], scene.c2w[0, :3, 3].expand(len(pixels), 3))


# --- downscale ----------------------------------------------------------------------------


def test_downscale_two_halves_sizes_and_intrinsics(write_transforms):
    K = np.array([[30.0, 0.0, 12.7], [0.0, 32.0, 8.3], [0.0, 0.0, 1.0]])
    rig = make_rig(n=4, width=25, height=18, K=K)  # odd width: the last column is cropped
    root = write_transforms(rig)
    full = load_scene(root, split="all")
    half = load_scene(root, split="all", downscale=2)
    assert (half.width, half.height, half.downscale) == (12, 9, 2)
    assert half.images.shape == (4, 9, 12, 3)
    want_K = full.K.clone()
    want_K[:, :2, :] /= 2
    torch.testing.assert_close(half.K, want_K)
    torch.testing.assert_close(half.c2w, full.c2w)
    for i in range(len(rig)):
        uv_full, _ = scene_pixels(full, i, POINTS)
        uv_half, _ = scene_pixels(half, i, POINTS)
        np.testing.assert_allclose(uv_half, uv_full / 2, atol=1e-4)
        np.testing.assert_allclose(uv_full, rig.project(i, POINTS)[0], atol=1e-4)
        # Each half-resolution pixel is the mean of its 2x2 block (crop at the far edge only)...
        block = full.image(i)[:18, :24].reshape(9, 2, 12, 2, 3).mean(dim=(1, 3))
        torch.testing.assert_close(half.image(i), block, atol=1e-6, rtol=0)
        # ...so its ray is the full-resolution ray through the block's centre.
        px = grid(12, 9)
        _, d_half = half.rays(i, px)
        _, d_full = full.rays(i, (2 * px + 1).float())
        torch.testing.assert_close(d_half, d_full, atol=1e-6, rtol=0)


def test_downscale_rgba_masks(write_transforms):
    rig = make_rig(n=2, width=24, height=18)
    root = write_transforms(rig, rgba=True)
    full, half = load_scene(root, split="all"), load_scene(root, split="all", downscale=2)
    assert half.masks.shape == (2, 9, 12)
    frac = full.masks.float().reshape(2, 9, 2, 12, 2).mean(dim=(2, 4))
    assert torch.all(half.masks[frac > 0.5]) and not torch.any(half.masks[frac < 0.5])


@pytest.mark.parametrize("factor", [0, -2, 1.5])
def test_downscale_must_be_a_positive_integer(write_transforms, factor):
    with pytest.raises(NeuralsurfError, match="downscale"):
        load_scene(write_transforms(make_rig(n=2)), downscale=factor)


# --- normalisation ------------------------------------------------------------------------


def sphere_points(n: int = 2000) -> np.ndarray:
    """Points spread over the unit sphere (Fibonacci lattice), (n, 3)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def test_object_centric_cameras_define_the_sphere(write_transforms):
    target = np.array([0.3, -0.2, 0.5])
    rig = make_rig(n=12, target=target, distance=4.0)
    root = write_transforms(rig)
    cap = load_capture(root)
    norm = normalize(cap)
    assert norm.rule == "cameras"
    np.testing.assert_allclose(norm.center, target, atol=1e-6)
    scene = load_scene(root, split="all")
    np.testing.assert_allclose(scene.normalization.center, target, atol=1e-6)
    assert torch.all(scene.c2w[:, :3, 3].norm(dim=-1) > 1.0)  # every camera outside
    # The unit sphere is the largest one every camera sees whole: inside each image, and a
    # slightly larger sphere leaves some view.
    surface = torch.from_numpy(sphere_points())
    worst = 0.0
    for i in range(len(scene)):
        for r, inside in ((1.0, True), (1.03, None)):
            uv, z = project(surface * r, scene.K[i].double(), scene.c2w[i].double())
            assert torch.all(z > 0)
            within = (
                (uv[:, 0] >= -1e-6)
                & (uv[:, 0] <= rig.width + 1e-6)
                & (uv[:, 1] >= -1e-6)
                & (uv[:, 1] <= rig.height + 1e-6)
            )
            if inside:
                assert torch.all(within), f"view {i}: the unit sphere leaves the image"
            else:
                worst = max(worst, float((~within).float().mean()))
    assert worst > 0, "a sphere 3% larger still fits every view: the radius is not tight"


def test_sphere_centre_with_noisy_axes(write_transforms):
    target = np.array([0.3, -0.2, 0.5])
    rig = make_rig(n=12, target=target, distance=4.0)
    rng = np.random.default_rng(3)
    for m in rig.c2w:  # tilt each camera by up to ~1 degree
        a = rng.normal(size=3) * 0.01
        skew = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        q, _ = np.linalg.qr(np.eye(3) + skew)
        q *= np.sign(np.diag(q))
        m[:3, :3] = q @ m[:3, :3]
    norm = normalize(load_capture(write_transforms(rig)))
    assert norm.rule == "cameras"
    assert np.linalg.norm(norm.center - target) < 0.15


def test_user_center_and_radius_are_honoured(write_transforms):
    rig = make_rig(n=8, target=(0.3, -0.2, 0.5))
    root = write_transforms(rig)
    auto = load_scene(root, split="all").normalization
    both = load_scene(root, split="all", center=(1.0, 2.0, 3.0), radius=2.5)
    assert both.normalization.rule == "user"
    np.testing.assert_allclose(both.to_world.numpy(), scale_matrix((1, 2, 3), 2.5), atol=1e-6)
    np.testing.assert_allclose(
        both.c2w.numpy(),
        expected_normalized_c2w(rig.c2w, scale_matrix((1, 2, 3), 2.5)),
        atol=1e-5,
    )
    only_c = load_scene(root, split="all", center=(1.0, 2.0, 3.0)).normalization
    assert only_c.rule == "user"
    np.testing.assert_allclose(only_c.center, [1, 2, 3])
    assert only_c.radius == pytest.approx(auto.radius)
    only_r = load_scene(root, split="all", radius=0.25).normalization
    assert only_r.rule == "user" and only_r.radius == pytest.approx(0.25)
    np.testing.assert_allclose(only_r.center, auto.center)


@pytest.mark.parametrize("radius", [0.0, -1.0, float("nan")])
def test_bad_user_radius_is_rejected(write_transforms, radius):
    with pytest.raises(NeuralsurfError, match="radius"):
        load_scene(write_transforms(make_rig(n=3)), center=(0, 0, 0), radius=radius)


def normalized_to_world(scene, points: torch.Tensor) -> torch.Tensor:
    """Normalised points (P, 3) in the input's world coordinates, by ``scene.to_world``."""
    m = scene.to_world.to(points.dtype)
    return points @ m[:3, :3].T + m[:3, 3]


def test_to_world_round_trip(write_transforms):
    rig = make_rig(n=6, target=(0.3, -0.2, 0.5))
    scene = load_scene(write_transforms(rig), split="all", center=(0.3, -0.2, 0.5), radius=1.7)
    world = torch.from_numpy(POINTS * 3)
    back = normalized_to_world(scene, scene.world_to_normalized(world))
    torch.testing.assert_close(back, world, atol=1e-6, rtol=0)
    # Normalised points are world points shifted and scaled by the sphere.
    torch.testing.assert_close(
        scene.world_to_normalized(world),
        (world - torch.tensor([0.3, -0.2, 0.5])) / 1.7,
        atol=1e-6,
        rtol=0,
    )
    # to_world takes the normalised cameras back to the world cameras.
    cams = normalized_to_world(scene, scene.c2w[:, :3, 3].double())
    np.testing.assert_allclose(cams.numpy(), rig.c2w[:, :3, 3], atol=1e-5)
    origin = normalized_to_world(scene, torch.zeros(1, 3, dtype=torch.double))
    np.testing.assert_allclose(origin[0].numpy(), [0.3, -0.2, 0.5], atol=1e-6)
