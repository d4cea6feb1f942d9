"""UV textures baked from a neural field: xatlas unwrap, per-texel shading, seam fill.

For every texel of the atlas, the surface point under it (barycentric on its triangle in the UV
plane) is moved onto the SDF's zero level set with a Newton step (a decimated mesh lies a
little off it), its normal is the SDF gradient there, and its colour is the colour network's
at that point, normal and a view direction (:data:`ViewMode`). Texels within
:data:`MARGIN` texels outside a triangle are shaded at the nearest point of it, so bilinear
filtering at a chart's border reads surface colours; every other empty texel is filled by
pull-push (averages of ever coarser levels), so no mip level mixes black into a chart.

The texture is baked in bands of rows of at most ``band_texels`` texels: the working memory is
that of one band, whatever the texture size; only the uint8 texture itself grows with it.

Conventions: ``uv`` has u to the right and v up (OBJ and trimesh), so the texture's row 0 is at
v = 1; pixel coordinates of the UV plane are ``(u * S, (1 - v) * S)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import xatlas
from scipy.ndimage import map_coordinates, minimum_filter
from tqdm import tqdm

from neuralsurf.chunks import Chunks
from neuralsurf.data.capture import in_image
from neuralsurf.errors import NeuralsurfError
from neuralsurf.mesh.extract import Mesh, SdfFn, transform

RadianceFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""radiance_fn(points (P, 3), unit normals (P, 3), view directions (P, 3)) -> rgb (P, 3) in
[0, 1]; a view direction points from the eye to the surface, as along a camera ray."""

ViewMode = Literal["normal", "cameras"]
"""The view direction each texel is shaded with: ``normal``, looking straight at the surface
(along -normal, what vertex colours use); ``cameras``, the mean direction of the training
cameras that see the point (per vertex of the mesh, interpolated over each face), which is
how the photos saw it; a point no camera sees falls back to ``normal``."""

MIN_SIZE = 16
MAX_SIZE = 8192
MARGIN = 1.5  # texels: bilinear filtering reads texel centres up to sqrt(2) texels outside
PADDING = 2  # texels between charts (xatlas), so margins of different charts rarely meet
CHUNK = 1 << 16  # texels shaded at a time (the SDF sees 4 taps of each)
TETRA = np.array([[1, -1, -1], [-1, -1, 1], [-1, 1, -1], [1, 1, 1]], np.float32) / np.sqrt(3)


@dataclass
class TexturedMesh:
    """A mesh with a UV texture. vertices: (V, 3) float64; faces: (F, 3) int64; uv: (V, 2)
    float64 in [0, 1], u right, v up; texture: (S, S, 3) uint8, row 0 at v = 1.

    A vertex on a seam between charts appears once per chart (same position, other uv)."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray

    def transformed(self, matrix: np.ndarray) -> TexturedMesh:
        """Mapped by a 4x4 affine matrix (faces flipped when it mirrors); uv and texture kept."""
        m = transform(Mesh(self.vertices, self.faces), matrix)
        return TexturedMesh(m.vertices, m.faces, self.uv.copy(), self.texture)


@dataclass
class Cameras:
    """Pinhole cameras in the mesh's frame: K (N, 3, 3) pixel intrinsics, c2w (N, 4, 4)
    camera-to-world with OpenCV axes (x right, y down, z forward)."""

    K: np.ndarray
    c2w: np.ndarray
    width: int
    height: int


def check_texture_size(size: int) -> None:
    """A one-line error unless ``size`` is a power of two in [MIN_SIZE, MAX_SIZE]: checked
    before anything is allocated."""
    if size < MIN_SIZE or size > MAX_SIZE or size & (size - 1):
        raise NeuralsurfError(
            f"--texture-size must be a power of two from {MIN_SIZE} to {MAX_SIZE}, got {size} "
            f"({MAX_SIZE}^2 is already {MAX_SIZE**2 * 3 / 2**20:.0f} MiB of texture)"
        )


def unwrap(
    vertices: np.ndarray, faces: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """xatlas charts packed into one square atlas of about ``size`` texels.

    Returns vmap (V',) indices into ``vertices`` of each new vertex, faces (F, 3) into the new
    vertices (same order as ``faces``), and uv (V', 2) in [0, 1] with v down (xatlas's rows).
    """
    atlas = xatlas.Atlas()
    atlas.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = size
    pack.padding = PADDING
    pack.bilinear = True
    atlas.generate(pack_options=pack)
    if atlas.atlas_count != 1:
        raise NeuralsurfError(f"xatlas packed the charts into {atlas.atlas_count} atlases, not 1")
    vmap, new_faces, uv = atlas[0]
    return vmap.astype(np.int64), new_faces.astype(np.int64), uv.astype(np.float64)


@dataclass
class Coverage:
    """Pixels covered by triangles: pixel (T,) flat index ``y * width + x``; face (T,);
    bary (T, 3) barycentric coordinates of the shaded point (on the triangle); inside (T,)
    whether the pixel centre itself is inside (else it is within the margin)."""

    pixel: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    inside: np.ndarray


def _closest_on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30)
    return a + np.clip(t, 0.0, 1.0)[:, None] * ab


def rasterize(
    xy: np.ndarray,
    width: int,
    rows: tuple[int, int],
    margin: float = 0.0,
    unique: bool = True,
    max_candidates: int = 1 << 21,
) -> Coverage:
    """The pixels of rows ``[rows[0], rows[1])`` (of ``width`` columns) whose centres lie
    inside a triangle, or within ``margin`` pixels of one. ``unique``: each pixel once, given
    to the nearest triangle (a UV atlas); else once per triangle covering it (for a z-buffer).

    xy: (F, 3, 2) triangle corners in pixel units (pixel (x, y) spans [x, x+1) x [y, y+1)).
    Faces whose area is zero in the plane cover nothing. Each face's bounding box is tested in
    chunks of at most ``max_candidates`` (pixel, face) pairs, so memory stays bounded.
    """
    r0, r1 = rows
    lo = np.maximum(np.ceil(xy.min(1) - margin - 0.5).astype(np.int64), [0, r0])
    hi = np.minimum(np.floor(xy.max(1) + margin - 0.5).astype(np.int64), [width - 1, r1 - 1])
    e1 = xy[:, 1] - xy[:, 0]
    e2 = xy[:, 2] - xy[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    nx = hi[:, 0] - lo[:, 0] + 1
    ny = hi[:, 1] - lo[:, 1] + 1
    keep = np.nonzero((nx > 0) & (ny > 0) & (np.abs(det) > 1e-12))[0]

    def barycentric(q: np.ndarray, f: np.ndarray) -> np.ndarray:
        d = q - xy[f, 0]
        l1 = (d[:, 0] * e2[f, 1] - d[:, 1] * e2[f, 0]) / det[f]
        l2 = (e1[f, 0] * d[:, 1] - e1[f, 1] * d[:, 0]) / det[f]
        return np.stack([1 - l1 - l2, l1, l2], 1)

    counts = nx[keep] * ny[keep]
    ends = np.cumsum(counts)
    # (pixel, face, bary, dist) of each chunk, after an empty one
    parts = [(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0))]
    start_idx, done = 0, 0
    while start_idx < len(keep):
        stop_idx = max(start_idx + 1, int(np.searchsorted(ends, done + max_candidates, "right")))
        n = counts[start_idx:stop_idx]
        f = np.repeat(keep[start_idx:stop_idx], n)
        local = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        px = lo[f, 0] + local % nx[f]
        py = lo[f, 1] + local // nx[f]
        p = np.stack([px + 0.5, py + 0.5], 1)
        bary = barycentric(p, f)
        dist = np.zeros(len(f))
        out = bary.min(1) < -1e-9
        if margin > 0 and out.any():
            q, tri = p[out], xy[f[out]]
            near = [_closest_on_segment(q, tri[:, i], tri[:, (i + 1) % 3]) for i in range(3)]
            gaps = np.stack([np.linalg.norm(q - c, axis=1) for c in near], 1)
            best = gaps.argmin(1)
            c = np.stack(near, 1)[np.arange(len(q)), best]
            dist[out] = gaps.min(1)
            b = np.clip(barycentric(c, f[out]), 0.0, 1.0)
            bary[out] = b / b.sum(1, keepdims=True)
        ok = ~out | (dist <= margin) if margin > 0 else ~out
        parts.append((py[ok] * width + px[ok], f[ok], bary[ok], dist[ok]))
        done = int(ends[stop_idx - 1])
        start_idx = stop_idx
    pixel, face, bary, dist = map(np.concatenate, zip(*parts, strict=True))
    if unique:
        first = _nearest(pixel, dist)
        pixel, face, bary, dist = pixel[first], face[first], bary[first], dist[first]
    return Coverage(pixel, face, bary, dist == 0)


def _nearest(pixel: np.ndarray, key: np.ndarray) -> np.ndarray:
    """Indices of the entry with the smallest ``key`` for each distinct pixel, by pixel."""
    order = np.lexsort((key, pixel))
    return order[np.unique(pixel[order], return_index=True)[1]]


def project_and_normal(
    sdf_fn: SdfFn, points: torch.Tensor, h: float, steps: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """Points (P, 3) moved onto the zero level set by ``steps`` Newton steps, and the unit SDF
    gradients there (P, 3), both from 4-tap tetrahedral differences with step ``h`` (the value
    is the taps' mean, exact to O(h^2)). A step is at most 4 h long, so a point far from the
    surface cannot jump across a thin part."""
    taps = torch.from_numpy(TETRA).to(points) * h

    def value_and_gradient(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        v = sdf_fn((x[:, None, :] + taps[None]).reshape(-1, 3)).reshape(-1, 4).float()
        grad = (v[:, :, None] * taps[None]).sum(1) * (3.0 / (4.0 * h * h))
        return v.mean(1), grad

    x = points
    for _ in range(steps):
        f, g = value_and_gradient(x)
        step = f[:, None] * g / g.square().sum(1, keepdim=True).clamp_min(1e-12)
        norm = step.norm(dim=1, keepdim=True)
        x = x - step * (4 * h / norm.clamp_min(4 * h))
    _, g = value_and_gradient(x)
    return x, g / g.norm(dim=1, keepdim=True).clamp_min(1e-12)


def shade(
    points: np.ndarray,
    sdf_fn: SdfFn,
    radiance_fn: RadianceFn,
    h: float,
    view_dirs: np.ndarray | None = None,
    project_steps: int = 1,
    device: torch.device | str = "cpu",
    chunks: Chunks | None = None,
) -> np.ndarray:
    """Colours (P, 3) float32 in [0, 1] of surface points (P, 3) from the field, in chunks.

    view_dirs: (P, 3) directions (zero rows: none), or None: along -normal everywhere."""
    chunks = chunks or Chunks(CHUNK, "points")

    def chunk(start: int, stop: int) -> np.ndarray:
        x = torch.from_numpy(points[start:stop].astype(np.float32)).to(device)
        x, n = project_and_normal(sdf_fn, x, h, project_steps)
        d = -n
        if view_dirs is not None:
            v = torch.from_numpy(view_dirs[start:stop].astype(np.float32)).to(device)
            length = v.norm(dim=1, keepdim=True)
            d = torch.where(length > 1e-6, v / length.clamp_min(1e-6), d)
        rgb = radiance_fn(x, n, d)
        return rgb.detach().float().clamp(0, 1).cpu().numpy()

    with torch.no_grad():
        parts = chunks.map(chunk, len(points))
    return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)


def _project(cameras: Cameras, i: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (P, 3) -> pixel coordinates (P, 2) and depth along the optical axis (P,)."""
    r, t = cameras.c2w[i, :3, :3], cameras.c2w[i, :3, 3]
    cam = (points - t) @ r
    uvw = cam @ cameras.K[i].T
    z = cam[:, 2]
    return uvw[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None], z


def _fragments(
    vertices: np.ndarray, faces: np.ndarray, cameras: Cameras, i: int, w: int, h: int
) -> tuple[np.ndarray, Coverage, np.ndarray]:
    """Camera i's view drawn at w x h pixels: the faces in front of it (F', 3) (faces with a
    corner behind the camera are left out: the cameras look at the object from outside it),
    every pixel each covers, and per covered pixel and corner ``bary / z`` (T, 3)."""
    uv, z = _project(cameras, i, vertices)
    uv = uv * np.array([w / cameras.width, h / cameras.height])
    tri = faces[np.all(z[faces] > 1e-6, axis=1)]
    cov = rasterize(uv[tri], w, (0, h), unique=False)
    # Perspective-correct interpolation: 1/z is linear in screen space.
    return tri, cov, cov.bary / z[tri[cov.face]]


def depth_map(
    vertices: np.ndarray, faces: np.ndarray, cameras: Cameras, i: int, scale: float = 1.0
) -> np.ndarray:
    """The depth (H', W') of the nearest surface along camera i's pixels (inf: none), at
    ``scale`` times the cameras' resolution."""
    w, h = max(1, round(cameras.width * scale)), max(1, round(cameras.height * scale))
    _, cov, inv_z = _fragments(vertices, faces, cameras, i, w, h)
    depth = np.full(w * h, np.inf)
    np.minimum.at(depth, cov.pixel, 1.0 / inv_z.sum(1))
    return depth.reshape(h, w)


def camera_view_dirs(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    cameras: Cameras,
    max_side: int = 320,
    tolerance: float = 0.01,
) -> np.ndarray:
    """For each vertex (V, 3) with outward normals (V, 3): the mean unit direction (V, 3) from
    the cameras that see it to it (zero where none does).

    A camera sees a vertex when the vertex is in its image, faces it (normal towards the
    camera) and is not behind the mesh: its depth is within ``tolerance`` (relative) of the
    mesh's depth map there, drawn at most ``max_side`` pixels on a side.
    """
    scale = min(1.0, max_side / max(cameras.width, cameras.height))
    total = np.zeros_like(vertices)
    for i in range(len(cameras.c2w)):
        depth = depth_map(vertices, faces, cameras, i, scale)
        h, w = depth.shape
        uv, z = _project(cameras, i, vertices)
        pix = np.floor(uv * np.array([w / cameras.width, h / cameras.height])).astype(np.int64)
        inside = in_image(pix, z, w, h)
        ray = vertices - cameras.c2w[i, :3, 3]
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
        seen = inside & (np.einsum("ij,ij->i", normals, ray) < 0)  # and facing the camera
        # The nearest surface around the vertex's pixel: the vertex itself is drawn there, but
        # possibly into the neighbouring pixel.
        near = minimum_filter(depth, size=3, mode="nearest")
        near = near[np.clip(pix[:, 1], 0, h - 1), np.clip(pix[:, 0], 0, w - 1)]
        seen &= z <= near * (1 + tolerance)
        total[seen] += ray[seen]
    length = np.linalg.norm(total, axis=1, keepdims=True)
    return np.where(length > 1e-9, total / np.maximum(length, 1e-9), 0.0)


def fill_empty(texture: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """The texture (S, S, 3) uint8 with every texel where ``filled`` (S, S) is False replaced
    by pull-push: the mean of the filled texels of the smallest enclosing 2^k block that has
    any. Memory: one float32 copy at half resolution and smaller."""
    if filled.all() or not filled.any():
        return texture
    levels: list[tuple[np.ndarray, np.ndarray]] = []
    col = texture.astype(np.float32) * filled[..., None]
    w = filled.astype(np.float32)

    def pool(a: np.ndarray) -> np.ndarray:  # sums of 2x2 blocks (an odd last row/column dropped)
        h2, w2 = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
        return a[:h2:2, :w2:2] + a[1:h2:2, :w2:2] + a[:h2:2, 1:w2:2] + a[1:h2:2, 1:w2:2]

    def up(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:  # 2x, edge-padded to shape
        a = np.repeat(np.repeat(a, 2, 0), 2, 1)
        return np.pad(a, ((0, shape[0] - a.shape[0]), (0, shape[1] - a.shape[1]), (0, 0)), "edge")

    while col.shape[0] > 1 and col.shape[1] > 1:
        col, w = pool(col), pool(w)
        levels.append((col, w))
    mean = levels[-1][0] / np.maximum(levels[-1][1], 1e-12)[..., None]
    for col, w in reversed(levels[:-1]):
        mean = np.where(
            w[..., None] > 0, col / np.maximum(w, 1e-12)[..., None], up(mean, col.shape)
        )
    pulled = up(mean, texture.shape)
    out = texture.copy()
    out[~filled] = np.round(np.clip(pulled[~filled], 0, 255)).astype(np.uint8)
    return out


def bake_texture(
    mesh: Mesh,
    sdf_fn: SdfFn,
    radiance_fn: RadianceFn,
    size: int = 2048,
    h: float = 1.0 / 512,
    view: ViewMode = "normal",
    cameras: Cameras | None = None,
    project_steps: int = 1,
    device: torch.device | str = "cpu",
    band_texels: int = 1 << 20,
    progress: bool = True,
) -> TexturedMesh:
    """A UV-textured copy of ``mesh`` (in the field's frame) with a ``size`` x ``size`` texture
    shaded from the field.

    sdf_fn: (P, 3) -> (P,) negative inside, called under no_grad; radiance_fn: see
    :data:`RadianceFn`; h: the finite-difference step of the normals (the renderer's eps, so
    texels see the normals the colour network was trained with); view: :data:`ViewMode`
    (``cameras`` needs ``cameras``); project_steps: Newton steps onto the level set (0 shades
    the mesh's own points). Texels are shaded ``band_texels`` at most at a time.
    """
    check_texture_size(size)
    if len(mesh.faces) == 0:
        raise NeuralsurfError("cannot texture a mesh without faces")
    if view == "cameras" and cameras is None:
        raise ValueError("view='cameras' needs the cameras")
    vmap, faces, uv = unwrap(mesh.vertices, mesh.faces, size)
    vertices = mesh.vertices[vmap]
    vertex_dirs = None
    match view:
        case "normal":
            pass
        case "cameras":
            normals = vertex_normals(sdf_fn, mesh.vertices, h, device)
            vertex_dirs = camera_view_dirs(mesh.vertices, mesh.faces, normals, cameras)[vmap]
        case _:
            raise ValueError(f"unknown view mode {view!r}")
    xy = uv[faces] * size
    texture = np.zeros((size, size, 3), np.uint8)
    filled = np.zeros((size, size), bool)
    band = max(1, band_texels // size)
    chunks = Chunks(CHUNK, "points")
    row_lo = np.floor(xy[:, :, 1].min(1) - MARGIN)
    row_hi = np.ceil(xy[:, :, 1].max(1) + MARGIN)
    for r0 in tqdm(range(0, size, band), desc="baking texture", unit="band", disable=not progress):
        r1 = min(size, r0 + band)
        near = np.nonzero((row_hi >= r0) & (row_lo < r1))[0]
        cov = rasterize(xy[near], size, (r0, r1), MARGIN)
        if len(cov.pixel) == 0:
            continue
        tri = faces[near[cov.face]]
        points = np.einsum("tk,tkj->tj", cov.bary, vertices[tri])
        dirs = None if vertex_dirs is None else np.einsum("tk,tkj->tj", cov.bary, vertex_dirs[tri])
        rgb = shade(points, sdf_fn, radiance_fn, h, dirs, project_steps, device, chunks)
        texture.reshape(-1, 3)[cov.pixel] = np.round(rgb * 255).astype(np.uint8)
        filled.reshape(-1)[cov.pixel] = True
    out_uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1)
    return TexturedMesh(vertices, faces, out_uv, fill_empty(texture, filled))


def vertex_normals(
    sdf_fn: SdfFn, vertices: np.ndarray, h: float, device: torch.device | str = "cpu"
) -> np.ndarray:
    """Unit SDF gradients (V, 3) float64 at vertices (V, 3), as texels get them
    (:func:`project_and_normal` without the projection)."""
    chunks = Chunks(CHUNK, "points")

    def chunk(start: int, stop: int) -> np.ndarray:
        x = torch.from_numpy(vertices[start:stop].astype(np.float32)).to(device)
        return project_and_normal(sdf_fn, x, h, steps=0)[1].cpu().numpy()

    with torch.no_grad():
        return np.concatenate(chunks.map(chunk, len(vertices))).astype(np.float64)


def vertex_colors(
    mesh: Mesh,
    sdf_fn: SdfFn,
    radiance_fn: RadianceFn,
    h: float = 1.0 / 512,
    project_steps: int = 1,
    device: torch.device | str = "cpu",
) -> Mesh:
    """The mesh with vertex colours shaded from the field as texels are (view along -normal)."""
    rgb = shade(mesh.vertices, sdf_fn, radiance_fn, h, None, project_steps, device)
    return Mesh(mesh.vertices, mesh.faces, np.round(rgb * 255).astype(np.uint8))


def render_textured(
    mesh: TexturedMesh, cameras: Cameras, i: int, background=(1.0, 1.0, 1.0)
) -> np.ndarray:
    """Camera i's view (H, W, 3) float32 in [0, 1] of a textured mesh: a z-buffer, perspective
    correct uv, bilinear texture lookup (no mipmaps). For previews in reports."""
    w, h = cameras.width, cameras.height
    tri, cov, inv_z = _fragments(mesh.vertices, mesh.faces, cameras, i, w, h)
    depth = 1.0 / inv_z.sum(1)
    first = _nearest(cov.pixel, depth)
    corners = tri[cov.face[first]]
    weights = inv_z[first] * depth[first, None]
    uv = np.einsum("tk,tkj->tj", weights, mesh.uv[corners])
    image = np.full((h * w, 3), background, np.float32)
    image[cov.pixel[first]] = _bilinear(mesh.texture, uv)
    return image.reshape(h, w, 3)


def _bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    s_h, s_w = texture.shape[:2]
    x = np.clip(uv[:, 0] * s_w - 0.5, 0, s_w - 1)
    y = np.clip((1.0 - uv[:, 1]) * s_h - 0.5, 0, s_h - 1)
    taps = [map_coordinates(texture[..., c], [y, x], output=np.float64, order=1) for c in range(3)]
    return np.stack(taps, 1) / 255.0
