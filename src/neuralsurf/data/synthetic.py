"""Built-in analytic scenes (``synthetic:NAME``): exact SDF shapes rendered by sphere tracing.

Each shape is an exact signed distance function (negative inside) with a procedural albedo,
shaded Lambertian under one fixed light plus ambient, on a white background. The world frame
is the normalised frame: every shape lies within radius 0.8 of the origin and the region of
interest is the unit sphere, so meshes and SDFs need no transform to compare with the truth.

Names take options after ``?``, e.g. ``synthetic:torus?views=16&size=48``:

- ``views``: number of cameras on a Fibonacci sphere (default 32);
- ``size``: image width and height in pixels (default 64);
- ``fov``: horizontal field of view in degrees (default 45);
- ``distance``: camera distance from the origin (default 2.7).

Every 8th view (0, 8, ...) is the ``test`` split, the rest ``train``. Views are rendered on
first use and cached; masks are the pixels whose centre ray hits the surface.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from neuralsurf.data.cameras import camera_rays, look_at
from neuralsurf.data.capture import Capture, Normalization
from neuralsurf.errors import NeuralsurfError

PointFunction = Callable[[torch.Tensor], torch.Tensor]

BACKGROUND = (1.0, 1.0, 1.0)
LIGHT = (0.35, -0.45, 0.82)  # direction towards the light, world z up
AMBIENT = 0.35
TEST_EVERY = 8


@dataclass(frozen=True)
class SyntheticShape:
    """An analytic shape: exact SDF and albedo, both ``(P, 3) -> (P,)`` / ``(P, 3)``."""

    name: str
    description: str
    sdf: PointFunction  # (P, 3) -> (P,), negative inside, |grad| = 1 away from creases
    color: PointFunction  # (P, 3) -> (P, 3) albedo in [0, 1]


def _sphere_sdf(p: torch.Tensor, center=(0.0, 0.0, 0.0), radius: float = 0.5) -> torch.Tensor:
    return (p - p.new_tensor(center)).norm(dim=-1) - radius


def _torus_sdf(p: torch.Tensor, rotation: torch.Tensor, major: float, minor: float):
    local = p @ rotation.to(p)  # world -> torus frame (rows times R = R^T p), axis = local z
    ring = torch.stack([local[:, :2].norm(dim=-1) - major, local[:, 2]], -1)
    return ring.norm(dim=-1) - minor


def _box_sdf(p: torch.Tensor, center, half, rounding: float = 0.0) -> torch.Tensor:
    q = (p - p.new_tensor(center)).abs() - (p.new_tensor(half) - rounding)
    outside = q.clamp(min=0).norm(dim=-1)
    inside = q.max(dim=-1).values.clamp(max=0)
    return outside + inside - rounding


def _capsule_sdf(p: torch.Tensor, a, b, radius: float) -> torch.Tensor:
    a, b = p.new_tensor(a), p.new_tensor(b)
    pa, ba = p - a, b - a
    h = ((pa @ ba) / (ba @ ba)).clamp(0, 1)
    return (pa - h[:, None] * ba).norm(dim=-1) - radius


def _bands(directions, frequency: float, phases) -> PointFunction:
    """Smooth colour stripes: channel c = 0.5 + 0.35 sin(2 pi f (p . a_c) + phi_c)."""
    dirs = torch.tensor(directions, dtype=torch.float64)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    phase = torch.tensor(phases, dtype=torch.float64)

    def color(p: torch.Tensor) -> torch.Tensor:
        arg = 2 * math.pi * frequency * (p @ dirs.to(p).T) + phase.to(p)
        return 0.5 + 0.35 * torch.sin(arg)

    return color


# Rotation by 28 degrees about x, then 17 degrees about z (extrinsic "xz"): (3, 3) float64.
_TORUS_TILT = torch.from_numpy(Rotation.from_euler("xz", (28.0, 17.0), degrees=True).as_matrix())


def _thin_sdf(p: torch.Tensor) -> torch.Tensor:
    body = _sphere_sdf(p, (0.0, 0.0, 0.1), 0.32)
    plate = _box_sdf(p, (0.0, 0.0, -0.15), (0.6, 0.42, 0.02))
    rod = _capsule_sdf(p, (0.1, 0.05, 0.2), (0.3, 0.2, 0.62), 0.02)
    return torch.minimum(torch.minimum(body, plate), rod)


_SHAPES: dict[str, SyntheticShape] = {
    s.name: s
    for s in (
        SyntheticShape(
            "sphere",
            "sphere of radius 0.5 at the origin",
            _sphere_sdf,
            _bands([(1, 0.2, 0), (0, 1, 0.3), (0.3, 0, 1)], 2.0, (0.0, 1.3, 2.6)),
        ),
        SyntheticShape(
            "torus",
            "torus R=0.45 r=0.15 at the origin, axis tilted 28 deg about x and 17 deg about z",
            lambda p: _torus_sdf(p, _TORUS_TILT, 0.45, 0.15),
            _bands([(1, 0.5, 0), (0.2, 1, 0.5), (0.5, 0, 1)], 2.5, (0.4, 2.0, 3.5)),
        ),
        SyntheticShape(
            "thin",
            "sphere r=0.32 on a 0.04-thick plate 1.2 x 0.84, with a rod of diameter 0.04",
            _thin_sdf,
            _bands([(1, 0.3, 0.2), (0.3, 1, 0), (0, 0.4, 1)], 3.0, (1.0, 0.2, 4.0)),
        ),
    )
}


@dataclass(frozen=True)
class SyntheticOptions:
    """Camera rig of a synthetic scene (see the module docstring)."""

    views: int = 32  # cameras on a Fibonacci sphere
    size: int = 64  # image width and height in pixels
    fov: float = 45.0  # horizontal field of view, degrees
    distance: float = 2.7  # camera distance from the origin


def parse(spec: str) -> tuple[str, SyntheticOptions]:
    """Split ``NAME?key=value&...`` into a shape name and options; reject anything unknown."""
    name, _, query = spec.partition("?")
    name = name.strip() or "sphere"
    if name not in _SHAPES:
        raise NeuralsurfError(
            f"unknown synthetic scene '{name}' (known: {', '.join(sorted(_SHAPES))})"
        )
    kinds = {"views": int, "size": int, "fov": float, "distance": float}
    values: dict[str, int | float] = {}
    for item in filter(None, query.split("&")):
        key, eq, text = item.partition("=")
        if key not in kinds or not eq:
            raise NeuralsurfError(
                f"synthetic:{spec}: bad option '{item}' (expected key=value with key one of "
                f"{', '.join(kinds)})"
            )
        try:
            values[key] = kinds[key](text)
        except ValueError:
            raise NeuralsurfError(
                f"synthetic:{spec}: option '{key}' needs a number, got '{text}'"
            ) from None
    opts = SyntheticOptions(**values)
    if opts.views < 1 or opts.size < 1:
        raise NeuralsurfError(f"synthetic:{spec}: views and size must be positive")
    if not 1.0 <= opts.fov <= 170.0:
        raise NeuralsurfError(f"synthetic:{spec}: fov must be in [1, 170] degrees")
    if opts.distance <= 1.0:
        raise NeuralsurfError(f"synthetic:{spec}: distance must be > 1 (outside the unit sphere)")
    return name, opts


def shape(name: str) -> SyntheticShape:
    """The exact shape of scene ``name`` (options after ``?`` are accepted and ignored)."""
    base, _ = parse(name.removeprefix("synthetic:"))
    return _SHAPES[base]


def fibonacci_cameras(views: int, distance: float, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(N, 4, 4) OpenCV camera-to-world matrices on a Fibonacci sphere, looking at the origin.

    Image "up" (-y) is the projection of world ``up``; no camera sits exactly on the poles.
    """
    i = np.arange(views) + 0.5
    z = 1 - 2 * i / views
    phi = i * math.pi * (3 - math.sqrt(5))
    r = np.sqrt(1 - z * z)
    eye = distance * np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    c2w = np.tile(np.eye(4), (views, 1, 1))
    c2w[:, :3, :3] = look_at(eye, np.zeros(3), np.asarray(up, dtype=np.float64))
    c2w[:, :3, 3] = eye
    return c2w


@dataclass
class RenderedView:
    """One view by sphere tracing: rgb (H, W, 3) float32, mask (H, W) bool, depth (H, W)."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray  # ray length to the surface, inf where the ray misses


def sphere_trace(
    sdf: PointFunction,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    iterations: int = 128,
    rel_eps: float = 1e-4,
    bound: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """March rays (P, 3) with unit ``dirs`` through an exact SDF confined to radius ``bound``.

    Rays start where they enter the bounding sphere and stop once ``|f| < rel_eps * t``
    (converged: a hit) or once they leave it. Only still-marching rays are evaluated, so
    the cost follows the silhouette, not ``P * iterations``. Returns ``t`` (P,) and hit (P,).
    """
    b = (origins * dirs).sum(-1)
    disc = b * b - ((origins * origins).sum(-1) - bound * bound)
    t_far = -b + disc.clamp(min=0).sqrt()
    t = (-b - disc.clamp(min=0).sqrt()).clamp(min=0)
    hit = torch.zeros_like(t, dtype=torch.bool)
    active = torch.nonzero((disc > 0) & (t_far > 0)).squeeze(-1)
    for _ in range(iterations):
        if active.numel() == 0:
            break
        ta = t[active]
        f = sdf(origins[active] + ta[:, None] * dirs[active])
        done = f.abs() < rel_eps * ta
        hit[active[done]] = True
        ta = ta + f
        t[active] = ta
        active = active[~done & (ta < t_far[active])]
    return t, hit


def render(
    sdf: PointFunction,
    color: PointFunction,
    K: torch.Tensor,
    c2w: torch.Tensor,
    width: int,
    height: int,
) -> RenderedView:
    """Render one camera (K (3, 3), c2w (4, 4), OpenCV axes) at pixel centres."""
    rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    pixels = torch.stack([cols, rows], -1).reshape(-1, 2)
    origins, dirs = camera_rays(K, c2w, pixels)
    t, hit = sphere_trace(sdf, origins, dirs)
    rgb = torch.tensor(BACKGROUND, dtype=origins.dtype).expand(len(t), 3).clone()
    if hit.any():
        points = (origins[hit] + t[hit, None] * dirs[hit]).detach().requires_grad_(True)
        with torch.enable_grad():
            (normals,) = torch.autograd.grad(sdf(points).sum(), points)
        normals = normals / normals.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        light = torch.tensor(LIGHT, dtype=points.dtype)
        light = light / light.norm()
        shade = AMBIENT + (1 - AMBIENT) * (normals @ light).clamp(min=0)
        rgb[hit] = (color(points.detach()) * shade[:, None]).clamp(0, 1)
    depth = torch.where(hit, t, torch.full_like(t, math.inf))
    return RenderedView(
        rgb=rgb.reshape(height, width, 3).numpy().astype(np.float32),
        mask=hit.reshape(height, width).numpy(),
        depth=depth.reshape(height, width).numpy(),
    )


def capture(name: str) -> Capture:
    """The capture of built-in scene ``name`` (``sphere``, ``torus``, ``thin``, with options)."""
    base, opts = parse(name)
    geometry = _SHAPES[base]
    focal = 0.5 * opts.size / math.tan(math.radians(opts.fov) / 2)
    K = np.tile(
        np.array([[focal, 0, opts.size / 2], [0, focal, opts.size / 2], [0, 0, 1.0]]),
        (opts.views, 1, 1),
    )
    c2w = fibonacci_cameras(opts.views, opts.distance)
    # Render with the same float32 cameras the Scene hands out, so masks match scene.rays.
    K32, c2w32 = torch.from_numpy(K).float(), torch.from_numpy(c2w).float()

    # Bounded, so a streaming Scene over a large rig does not keep every view alive.
    @functools.lru_cache(maxsize=64)
    def pixels(i: int) -> tuple[np.ndarray, np.ndarray]:
        view = render(geometry.sdf, geometry.color, K32[i], c2w32[i], opts.size, opts.size)
        return view.rgb, view.mask

    source = f"synthetic:{name}"
    test = list(range(0, opts.views, TEST_EVERY))
    train = [i for i in range(opts.views) if i % TEST_EVERY] or test
    return Capture(
        format="synthetic",
        root=Path(source),
        source=source,
        names=[f"view_{i:03d}" for i in range(opts.views)],
        image_paths=[],
        K=K,
        c2w=c2w,
        width=opts.size,
        height=opts.size,
        splits={"train": train, "test": test},
        region=Normalization.sphere((0.0, 0.0, 0.0), 1.0, "format", "synthetic scene"),
        frame_labels=[f"view {i} of {source}" for i in range(opts.views)],
        pixels=pixels,
        background=BACKGROUND,
        pixel_masks=True,
        notes=[f"{geometry.description}; {opts.views} views {opts.size}x{opts.size}"],
    )
