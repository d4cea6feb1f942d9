"""Decimation, UV textures baked from a field, and the textured file formats.

The bake is checked on an analytic sphere whose colour is a known function of position: a
render of the textured mesh must show that function. Files are read back by trimesh and
pygltflib, not by our own code; the commands are run end to end on a tiny trained run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pygltflib
import pytest
import torch
import trimesh
from builders import look_at
from PIL import Image
from tiny import tiny_args

from neuralsurf.cli import main
from neuralsurf.errors import NeuralsurfError
from neuralsurf.mesh import Mesh, decimate, extract_mesh, load_mesh, save_mesh
from neuralsurf.mesh.texture import (
    Cameras,
    TexturedMesh,
    bake_texture,
    camera_view_dirs,
    check_texture_size,
    fill_empty,
    project_and_normal,
    rasterize,
    render_textured,
    vertex_colors,
)

SCENE = "synthetic:sphere?views=8&size=24"


def sphere_sdf(x: torch.Tensor) -> torch.Tensor:
    return x.norm(dim=1) - 0.5


def stripes(x: torch.Tensor, normal=None, view_dir=None) -> torch.Tensor:
    """A colour that varies over the surface, so a wrong uv or texel shows."""
    return torch.stack(
        [
            0.5 + 0.5 * torch.sin(12 * x[:, 0]),
            0.5 + 0.5 * torch.cos(9 * x[:, 1]),
            (x[:, 2] + 0.5).clamp(0, 1),
        ],
        1,
    )


@pytest.fixture(scope="module")
def sphere() -> Mesh:
    dense = extract_mesh(sphere_sdf, ((-1.0,) * 3, (1.0,) * 3), 48, progress=False)
    return decimate(dense, 1500)


@pytest.fixture(scope="module")
def baked(sphere) -> TexturedMesh:
    return bake_texture(sphere, sphere_sdf, stripes, size=128, h=1 / 256, progress=False)


def camera(eye, width=96, height=80) -> Cameras:
    K = np.array([[90.0, 0.0, width / 2], [0.0, 90.0, height / 2], [0.0, 0.0, 1.0]])
    return Cameras(K[None], look_at(eye)[None], width, height)


def sphere_truth(cams: Cameras) -> tuple[np.ndarray, np.ndarray]:
    """The analytic sphere's colours (H, W, 3) and hit mask (H, W) seen by camera 0."""
    ys, xs = np.mgrid[0 : cams.height, 0 : cams.width] + 0.5
    pix = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3)
    d = pix @ np.linalg.inv(cams.K[0]).T @ cams.c2w[0, :3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = cams.c2w[0, :3, 3]
    b = d @ o
    disc = b * b - (o @ o - 0.25)
    t = -b - np.sqrt(np.maximum(disc, 0))
    rgb = stripes(torch.from_numpy(o + t[:, None] * d)).numpy()
    return rgb.reshape(cams.height, cams.width, 3), (disc > 0).reshape(cams.height, cams.width)


def test_decimate_reaches_target_and_keeps_shape(sphere):
    dense = extract_mesh(sphere_sdf, ((-1.0,) * 3, (1.0,) * 3), 48, progress=False)
    assert len(dense.faces) > 5000
    assert 1400 <= len(sphere.faces) <= 1500
    radius = np.linalg.norm(sphere.vertices, axis=1)
    assert np.abs(radius - 0.5).max() < 0.01
    with pytest.raises(NeuralsurfError, match="at least 1"):
        decimate(dense, 0)
    with pytest.raises(NeuralsurfError, match="more than the mesh"):
        decimate(dense, len(dense.faces) + 1)


def test_rasterize_one_triangle():
    xy = np.array([[[1.0, 1.0], [9.0, 1.0], [1.0, 9.0]]])
    cov = rasterize(xy, 12, (0, 12))
    centres = np.stack([cov.pixel % 12 + 0.5, cov.pixel // 12 + 0.5], 1)
    # Inside exactly when x >= 1, y >= 1 and x + y <= 10 (centres on an edge count).
    expected = [(x + 0.5, y + 0.5) for y in range(12) for x in range(12)]
    expected = [p for p in expected if p[0] >= 1 and p[1] >= 1 and p[0] + p[1] <= 10]
    assert cov.inside.all() and sorted(map(tuple, centres)) == sorted(expected)
    np.testing.assert_allclose(np.einsum("tk,kj->tj", cov.bary, xy[0]), centres, atol=1e-9)

    wide = rasterize(xy, 12, (0, 12), margin=1.5)
    assert len(np.unique(wide.pixel)) == len(wide.pixel) > len(cov.pixel)
    outside = ~wide.inside
    assert outside.any() and (wide.bary[outside] >= 0).all()
    np.testing.assert_allclose(wide.bary.sum(1), 1.0)
    # A margin texel is shaded at the triangle's nearest point, within the margin.
    near = np.einsum("tk,kj->tj", wide.bary[outside], xy[0])
    c = np.stack([wide.pixel[outside] % 12 + 0.5, wide.pixel[outside] // 12 + 0.5], 1)
    assert (np.linalg.norm(near - c, axis=1) <= 1.5 + 1e-9).all()

    # Two triangles over one pixel: once each without ``unique`` (for a z-buffer).
    both = rasterize(np.concatenate([xy, xy]), 12, (0, 12), unique=False)
    assert len(both.pixel) == 2 * len(cov.pixel)


def test_projection_onto_level_set_and_normals():
    x = torch.tensor([[0.51, 0.0, 0.0], [0.0, -0.49, 0.0], [0.29, 0.29, 0.29]])
    p, n = project_and_normal(sphere_sdf, x, h=1 / 256, steps=1)
    np.testing.assert_allclose(p.norm(dim=1).numpy(), 0.5, atol=1e-4)
    np.testing.assert_allclose(n.numpy(), (p / p.norm(dim=1, keepdim=True)).numpy(), atol=1e-4)
    far = torch.tensor([[0.9, 0.0, 0.0]])
    moved = project_and_normal(sphere_sdf, far, h=1 / 256, steps=1)[0]
    assert abs(0.9 - float(moved[0, 0]) - 4 / 256) < 1e-6  # a step is at most 4 h


def test_vertex_colours_from_sdf_normals():
    dense = extract_mesh(sphere_sdf, ((-1.0,) * 3, (1.0,) * 3), 33, progress=False)
    mesh = vertex_colors(dense, sphere_sdf, lambda x, n, d: (n + 1) / 2, h=1 / 256)
    assert mesh.colors is not None and mesh.colors.shape == (len(mesh.vertices), 3)
    assert mesh.colors.dtype == np.uint8
    expected = (mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True) + 1) / 2
    assert np.abs(mesh.colors / 255.0 - expected).max() < 0.02


def test_fill_empty_keeps_every_mip_level_free_of_black():
    texture = np.zeros((32, 32, 3), np.uint8)
    filled = np.zeros((32, 32), bool)
    texture[5:9, 3:20] = (200, 100, 50)
    filled[5:9, 3:20] = True
    out = fill_empty(texture, filled)
    assert (out == (200, 100, 50)).all()  # one chart: every texel, so every mip, is its colour
    texture[20:30, 20:30] = (0, 50, 250)
    filled[20:30, 20:30] = True
    out = fill_empty(texture, filled)
    np.testing.assert_array_equal(out[filled], texture[filled])
    assert out.reshape(-1, 3).sum(1).min() >= 150  # no black texel left anywhere


def test_baked_texture_shows_the_field(baked):
    assert baked.texture.shape == (128, 128, 3) and baked.uv.shape == (len(baked.vertices), 2)
    assert 0 <= baked.uv.min() and baked.uv.max() <= 1
    for eye in ([1.5, 1.0, 1.2], [-1.4, 0.3, -1.1]):
        cams = camera(eye)
        image = render_textured(baked, cams, 0)
        truth, hit = sphere_truth(cams)
        # Pixels whose ray hits both the analytic sphere and the faceted mesh.
        both = hit & (image != 1.0).any(-1)
        assert both.sum() > 0.9 * hit.sum()
        err = np.abs(image - truth)[both]
        assert err.mean() < 0.02, err.mean()


def test_camera_view_dirs_see_only_unoccluded_vertices():
    ball = extract_mesh(sphere_sdf, ((-1.0,) * 3, (1.0,) * 3), 32, progress=False)
    front = Mesh(ball.vertices * 0.6 + [1.0, 0, 0], ball.faces)
    back = Mesh(ball.vertices * 0.6 + [-1.0, 0, 0], ball.faces)
    vertices = np.concatenate([front.vertices, back.vertices])
    faces = np.concatenate([front.faces, back.faces + len(front.vertices)])
    normals = np.concatenate([ball.vertices, ball.vertices]) / 0.5
    cams = camera([4.0, 0.0, 0.0])
    dirs = camera_view_dirs(vertices, faces, normals, cams)
    pole = np.argmax(front.vertices[:, 0])
    np.testing.assert_allclose(dirs[pole], [-1, 0, 0], atol=0.05)
    # The back ball's pole faces the camera but is hidden behind the front ball.
    hidden = len(front.vertices) + np.argmax(back.vertices[:, 0])
    assert np.all(dirs[hidden] == 0)
    # Vertices facing away are not seen either.
    assert np.all(dirs[np.argmin(front.vertices[:, 0])] == 0)


def test_view_from_cameras_bakes_like_normal_for_view_independent_colour(sphere):
    cams = camera([3.0, 0.5, 0.4])
    tm = bake_texture(sphere, sphere_sdf, stripes, 64, 1 / 256, "cameras", cams, progress=False)
    ref = bake_texture(sphere, sphere_sdf, stripes, 64, 1 / 256, progress=False)
    np.testing.assert_array_equal(tm.texture, ref.texture)


def test_glb_loads_back_with_texture_and_validates(baked, tmp_path):
    path = tmp_path / "sphere.glb"
    save_mesh(baked, path)
    scene = trimesh.load(path, process=False)
    geom = next(iter(scene.geometry.values()))
    assert geom.visual.kind == "texture"
    assert len(geom.vertices) == len(baked.vertices) and len(geom.faces) == len(baked.faces)
    np.testing.assert_allclose(geom.visual.uv, baked.uv, atol=1e-6)
    image = np.asarray(geom.visual.material.baseColorTexture.convert("RGB"))
    np.testing.assert_array_equal(image, baked.texture)

    gltf = pygltflib.GLTF2().load(str(path))
    assert gltf.asset.version == "2.0"
    assert len(gltf.meshes) == 1 and len(gltf.meshes[0].primitives) == 1
    prim = gltf.meshes[0].primitives[0]
    position = gltf.accessors[prim.attributes.POSITION]
    assert position.count == len(baked.vertices) and position.type == "VEC3"
    assert position.min is not None and position.max is not None
    assert gltf.accessors[prim.attributes.TEXCOORD_0].count == len(baked.vertices)
    assert gltf.accessors[prim.indices].count == 3 * len(baked.faces)
    material = gltf.materials[prim.material]
    assert "KHR_materials_unlit" in material.extensions
    assert "KHR_materials_unlit" in gltf.extensionsUsed
    texture = gltf.textures[material.pbrMetallicRoughness.baseColorTexture.index]
    assert gltf.images[texture.source].mimeType == "image/png"
    assert gltf.samplers[texture.sampler].minFilter == pygltflib.LINEAR_MIPMAP_LINEAR
    for view in gltf.bufferViews:
        assert view.byteOffset + view.byteLength <= gltf.buffers[view.buffer].byteLength
    # Our own reader takes the geometry back too.
    assert len(load_mesh(path).faces) == len(baked.faces)


def test_obj_writes_mtl_and_png_and_loads_back(baked, tmp_path):
    path = tmp_path / "sphere.obj"
    save_mesh(baked, path)
    assert (tmp_path / "sphere.mtl").is_file() and (tmp_path / "sphere.png").is_file()
    mtl = (tmp_path / "sphere.mtl").read_text()
    assert "map_Kd sphere.png" in mtl and "Kd 1 1 1" in mtl
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "sphere.png")), baked.texture)
    geom = trimesh.load(path, process=False, force="mesh")
    assert geom.visual.kind == "texture" and len(geom.faces) == len(baked.faces)
    image = geom.visual.material.image
    assert image is not None and image.size == (128, 128)


def test_ply_cannot_carry_a_texture(baked, tmp_path):
    with pytest.raises(NeuralsurfError, match="PLY carries vertex colours"):
        save_mesh(baked, tmp_path / "sphere.ply")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("size", [0, 8, 1000, 3 << 10, 1 << 14, 1 << 40])
def test_texture_size_refused(size):
    with pytest.raises(NeuralsurfError, match="power of two"):
        check_texture_size(size)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A tiny run fitted with --texture: RUN/mesh.glb and its preview in the report."""
    out = tmp_path_factory.mktemp("textured") / "run"
    args = ["fit", SCENE, "-o", str(out), "--iterations", "10", "--quiet"]
    args += ["--texture", "--target-faces", "400", "--texture-size", "64"]
    args += tiny_args()
    assert main(args) == 0
    return out


def test_fit_texture_writes_glb_and_report(run):
    scene = trimesh.load(run / "mesh.glb", process=False)
    geom = next(iter(scene.geometry.values()))
    assert geom.visual.kind == "texture" and len(geom.faces) <= 400
    assert geom.visual.material.baseColorTexture.size == (64, 64)
    assert "![textured mesh](mesh_texture.png)" in (run / "report.md").read_text()
    preview = np.asarray(Image.open(run / "mesh_texture.png"))
    assert preview.shape == (24, 48, 3)
    drawn = preview[:, 24:].astype(int)
    assert (np.abs(drawn - 255).sum(-1) > 30).sum() > 20  # the mesh is drawn, not just white


def test_mesh_command_decimates_colours_and_textures(run, tmp_path, capsys):
    dense = load_mesh(run / "mesh.ply")
    out = tmp_path / "small.ply"
    assert main(["mesh", str(run), "--target-faces", "300", "--colors", "-o", str(out)]) == 0
    small = load_mesh(out)
    assert len(small.faces) <= 300 < len(dense.faces) and small.colors is not None
    obj = tmp_path / "t.obj"
    args = ["mesh", str(run), "--texture", "--target-faces", "300", "--texture-size", "32"]
    assert main([*args, "-o", str(obj), "--texture-view", "normal"]) == 0
    assert "textured in" in capsys.readouterr().out
    geom = trimesh.load(obj, process=False, force="mesh")
    assert geom.visual.kind == "texture" and geom.visual.material.image.size == (32, 32)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["small.ply", "t.mtl", "t.obj", "t.png"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--target-faces", "0"], "--target-faces must be at least 1"),
        (["--target-faces", "100000000"], "more than the mesh's"),
        (["--texture", "--texture-size", "1000"], "power of two"),
        (["--texture", "--texture-size", str(1 << 30)], "power of two"),
        (["--texture", "-o", "{tmp}/x.ply"], "--texture needs a .glb or .obj"),
    ],
)
def test_mesh_bad_options_one_line_exit_2(run, tmp_path, capsys, extra, message):
    before = sorted(p.name for p in run.iterdir())
    extra = [a.replace("{tmp}", str(tmp_path)) for a in extra]
    assert main(["mesh", str(run), *extra]) == 2
    err = capsys.readouterr().err
    lines = [x for x in err.replace("\r", "\n").splitlines() if x.strip()]
    # Only the progress bar of the extraction may come before the one line.
    assert lines[-1].startswith("neuralsurf: ") and message in lines[-1], err
    assert all(x.startswith("marching cubes") for x in lines[:-1]), err
    assert sorted(p.name for p in run.iterdir()) == before and not list(tmp_path.iterdir())


def test_fit_refuses_bad_texture_size_before_training(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["fit", SCENE, "-o", str(out), "--texture", "--texture-size", "300"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "power of two" in err and err.count("\n") == 1
    assert not out.exists() or not list(out.iterdir())
