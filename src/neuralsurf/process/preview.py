"""``preview.png``: the bounding sphere's outline drawn over a few views, to check it by eye.

A sphere seen by a pinhole camera has as outline the circle where the cone from the camera
centre touches it: for camera centre ``o``, sphere centre ``c``, radius ``r`` and ``d = |c - o|``,
the circle has centre ``o + (c - o)(1 - r^2/d^2)`` and radius ``r sqrt(1 - r^2/d^2)`` in the
plane normal to ``c - o``. Its projection is the ellipse drawn here. SfM points are drawn as dots,
green inside the sphere and red outside, so a sphere that cuts the subject shows at a glance.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from neuralsurf.data.cameras import project
from neuralsurf.data.capture import Normalization
from neuralsurf.render.files import save_png

TILE_WIDTH = 480
OUTLINE = (255, 220, 0)
INSIDE, OUTSIDE = (40, 220, 60), (230, 40, 40)


def outline_points(center: np.ndarray, radius: float, eye: np.ndarray, n: int = 256):
    """(n, 3) world points of the sphere's outline seen from ``eye``, or None from inside it."""
    v = np.asarray(center, np.float64) - eye
    d = float(np.linalg.norm(v))
    if d <= radius:
        return None
    axis = v / d
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    k = 1.0 - (radius / d) ** 2
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)[:, None]
    return eye + v * k + radius * np.sqrt(k) * (np.cos(t) * e1 + np.sin(t) * e2)


def _project(points: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uv, z = project(torch.from_numpy(points), torch.from_numpy(K), torch.from_numpy(c2w))
    return uv.numpy(), z.numpy()


def draw_view(
    image: Image.Image,
    K: np.ndarray,
    c2w: np.ndarray,
    sphere: Normalization,
    points: np.ndarray,
    label: str,
) -> Image.Image:
    """One view with the sphere's outline, its centre, and the SfM points, scaled to a tile."""
    scale = TILE_WIDTH / image.width
    tile = image.convert("RGB").resize((TILE_WIDTH, max(1, round(image.height * scale))))
    draw = ImageDraw.Draw(tile)
    inside = np.linalg.norm(points - sphere.center, axis=1) <= sphere.radius
    uv, z = _project(points, K, c2w)
    for (u, v), front, ins in zip(uv * scale, z > 0, inside, strict=True):
        if front:
            draw.ellipse([u - 1.5, v - 1.5, u + 1.5, v + 1.5], fill=INSIDE if ins else OUTSIDE)
    ring = outline_points(sphere.center, sphere.radius, c2w[:3, 3])
    if ring is None:
        label += " (camera inside the sphere)"
    else:
        uv, z = _project(ring, K, c2w)
        uv = uv * scale
        for i in range(len(ring)):
            j = (i + 1) % len(ring)
            if z[i] > 0 and z[j] > 0:
                draw.line([tuple(uv[i]), tuple(uv[j])], fill=OUTLINE, width=2)
    (cu, cv), cz = (a[0] for a in _project(sphere.center[None].copy(), K, c2w))
    if cz > 0:
        cu, cv = cu * scale, cv * scale
        draw.line([(cu - 6, cv), (cu + 6, cv)], fill=OUTLINE, width=2)
        draw.line([(cu, cv - 6), (cu, cv + 6)], fill=OUTLINE, width=2)
    draw.rectangle([0, 0, 8 + 6 * len(label), 16], fill=(0, 0, 0))
    draw.text((4, 3), label, fill=(255, 255, 255))
    return tile


def pick_views(count: int, views: int = 4) -> list[int]:
    """Up to ``views`` indices spread evenly over ``count`` images."""
    return sorted({int(round(i)) for i in np.linspace(0, count - 1, min(views, count))})


def write_preview(
    path: Path,
    images: Sequence[Path],
    K: np.ndarray,
    c2w: np.ndarray,
    sphere: Normalization,
    points: np.ndarray,
    views: int = 4,
) -> None:
    """Tile ``views`` images (2 per row) with the sphere drawn on them into ``path`` (PNG).

    images: N paths; K: (N, 3, 3); c2w: (N, 4, 4) OpenCV; points: (M, 3) world.
    """
    tiles = []
    for i in pick_views(len(images), views):
        with Image.open(images[i]) as im:
            tiles.append(draw_view(im, K[i], c2w[i], sphere, points, images[i].name))
    cols = min(2, len(tiles))
    rows = -(-len(tiles) // cols)
    h = max(t.height for t in tiles)
    sheet = Image.new("RGB", (cols * TILE_WIDTH, rows * h))
    for k, t in enumerate(tiles):
        sheet.paste(t, ((k % cols) * TILE_WIDTH, (k // cols) * h))
    save_png(np.asarray(sheet), path)
