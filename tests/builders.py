"""What tests build: synthetic captures on disk, a tiny trained run, small models, and the
in-process CLI. Test modules import these from here, never from one another.

Captures are written from a :class:`Rig` (ground-truth OpenCV cameras), so a test can compare
what a loader read against the cameras that produced the files.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from PIL import Image
from tiny import tiny_config
from torch import nn

from neuralsurf.cli import main
from neuralsurf.data.spec import DataSpec
from neuralsurf.encoding.hashgrid import HashGridConfig
from neuralsurf.field.background import BackgroundConfig
from neuralsurf.field.color import ColorConfig
from neuralsurf.field.model import ModelConfig, NeuralSurface
from neuralsurf.field.sdf import SDFConfig
from neuralsurf.mesh import save_mesh
from neuralsurf.mesh.extract import Mesh
from neuralsurf.render.renderer import FieldState, SamplingConfig
from neuralsurf.train.trainer import Trainer

# -- cameras and captures -----------------------------------------------------------------


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world (4, 4) at ``eye`` looking at ``target`` (x right, y down)."""
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    m[:3, 3] = eye
    return m


@dataclass
class Rig:
    """Ground-truth cameras: K (N, 3, 3) pixel intrinsics, c2w (N, 4, 4) OpenCV, world frame."""

    K: np.ndarray
    c2w: np.ndarray
    width: int
    height: int

    def __len__(self) -> int:
        return len(self.c2w)

    def project(self, i: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (P, 3) -> continuous pixel (u, v) (P, 2) and depth (P,) in camera i."""
        r, t = self.c2w[i, :3, :3], self.c2w[i, :3, 3]
        cam = (points - t) @ r
        uvw = cam @ self.K[i].T
        return uvw[:, :2] / uvw[:, 2:], cam[:, 2]

    def unproject(self, i: int, uv: np.ndarray, depth: float) -> np.ndarray:
        """The world points (P, 3) at ``depth`` along the optical axis that project to uv (P, 2)."""
        d = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(self.K[i]).T
        return self.c2w[i, :3, 3] + depth * d @ self.c2w[i, :3, :3].T


def make_rig(
    n: int = 10,
    width: int = 24,
    height: int = 18,
    target=(0.0, 0.0, 0.0),
    distance: float = 4.0,
    K: np.ndarray | None = None,
) -> Rig:
    """n cameras on a wavy ring around ``target`` at ``distance``, all looking at it."""
    target = np.asarray(target, np.float64)
    c2w = []
    for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        elevation = 0.35 + 0.25 * np.sin(3 * a + k)
        d = np.array([np.cos(a) * np.cos(elevation), np.sin(a) * np.cos(elevation), 0.0])
        d[2] = np.sin(elevation)
        c2w.append(look_at(target + distance * d, target))
    if K is None:
        K = np.array([[30.0, 0.0, 11.3], [0.0, 32.0, 9.1], [0.0, 0.0, 1.0]])
    Ks = np.broadcast_to(K, (n, 3, 3)).copy()
    return Rig(Ks, np.stack(c2w), width, height)


def write_rgb(path: Path, width: int, height: int, seed: int = 0) -> np.ndarray:
    """A random 8-bit RGB PNG; returns the pixels (H, W, 3) uint8."""
    pixels = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).save(path)
    return pixels


def write_rgba(path: Path, width: int, height: int, seed: int = 0) -> np.ndarray:
    """A random 8-bit RGBA PNG with a mix of opaque, clear and partial alpha; (H, W, 4) uint8."""
    rng = np.random.default_rng(seed)
    pixels = rng.integers(0, 256, (height, width, 4), dtype=np.uint8)
    pixels[: height // 3, :, 3] = 0
    pixels[height // 3 : 2 * height // 3, :, 3] = 255
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels, "RGBA").save(path)
    return pixels


def opengl(c2w: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world -> OpenGL (what transforms.json stores): negate columns 1, 2."""
    out = c2w.copy()
    out[..., :3, 1:3] *= -1
    return out


def transforms_frames(rig: Rig, indices, folder: str = "images") -> list:
    return [
        {
            "file_path": f"{folder}/{i:03d}.png",
            "transform_matrix": opengl(rig.c2w[i]).tolist(),
        }
        for i in indices
    ]


def shared_intrinsics(rig: Rig) -> dict:
    K = rig.K[0]
    return {
        "fl_x": K[0, 0],
        "fl_y": K[1, 1],
        "cx": K[0, 2],
        "cy": K[1, 2],
        "w": rig.width,
        "h": rig.height,
    }


def write_images(root: Path, rig: Rig, n: int | None = None, seed: int = 0) -> None:
    """Random RGB images ``root/images/{i:03d}.png`` of a rig's first ``n`` views (seed + i)."""
    for i in range(len(rig) if n is None else n):
        write_rgb(root / "images" / f"{i:03d}.png", rig.width, rig.height, seed=seed + i)


def write_transforms_capture(
    root: Path,
    rig: Rig,
    splits: dict[str, list[int]] | None = None,
    intrinsics: dict | None = None,
    rgba: bool = False,
    per_frame: list[dict] | None = None,
    n: int | None = None,
    seed: int = 0,
    file: str = "transforms.json",
) -> Path:
    """A transforms capture of a rig's first ``n`` views (default all) in ``root``.

    ``splits``: None for one ``file``, else {"train": [indices], "test": [...]} written as
    ``transforms_{split}.json``. ``intrinsics``: the top-level keys (default the rig's shared
    fl_x fl_y cx cy w h). ``rgba``: RGBA images; ``per_frame``: keys added to frame i;
    ``seed``: image i is random with seed ``seed + i``.
    """
    n = len(rig) if n is None else n
    if rgba:
        for i in range(n):
            write_rgba(root / "images" / f"{i:03d}.png", rig.width, rig.height, seed=seed + i)
    else:
        write_images(root, rig, n, seed)
    top = shared_intrinsics(rig) if intrinsics is None else intrinsics
    groups = {"": range(n)} if splits is None else splits
    for split, indices in groups.items():
        frames = transforms_frames(rig, indices)
        if per_frame is not None:
            for frame, i in zip(frames, indices, strict=True):
                frame.update(per_frame[i])
        name = file if split == "" else f"transforms_{split}.json"
        (root / name).write_text(json.dumps({**top, "frames": frames}, indent=1))
    return root


def scale_matrix(center, radius: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] *= radius
    m[:3, 3] = center
    return m


def projection(K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """The 4x4-padded ``K [R | t]`` of a NeuS ``world_mat`` for an OpenCV camera-to-world."""
    w2c = np.linalg.inv(c2w)
    P = np.eye(4)
    P[:3, :4] = K @ w2c[:3, :4]
    return P


def write_neus_capture(
    root: Path,
    rig: Rig,
    scale_mat: np.ndarray,
    n_masks: int | None = None,
    masks: bool = True,
) -> Path:
    """A NeuS capture (``image/``, ``mask/``, ``cameras_sphere.npz``) of a rig in ``root``.

    World matrices are scaled by arbitrary factors (negative too), as P is only defined up to
    scale. ``n_masks`` writes fewer masks than images.
    """
    cams = {}
    for i in range(len(rig)):
        write_rgb(root / "image" / f"{i:06d}.png", rig.width, rig.height, seed=i)
        factor = (-1.0) ** i * (0.5 + i)
        # NeuS's K has its pixel centres at integer coordinates, half a pixel before ours.
        K = rig.K[i].copy()
        K[:2, 2] -= 0.5
        cams[f"world_mat_{i}"] = factor * projection(K, rig.c2w[i])
        cams[f"scale_mat_{i}"] = scale_mat
    np.savez(root / "cameras_sphere.npz", **cams)
    if masks:
        (root / "mask").mkdir()
        for i in range(len(rig) if n_masks is None else n_masks):
            m = neus_mask(rig.width, rig.height, i)
            Image.fromarray(np.repeat(m[..., None] * 255, 3, -1).astype(np.uint8)).save(
                root / "mask" / f"{i:03d}.png"
            )
    return root


def neus_mask(width: int, height: int, i: int) -> np.ndarray:
    """The bool (H, W) mask :func:`write_neus` writes for view i: a box that moves with i."""
    m = np.zeros((height, width), bool)
    m[2 + i % 3 : height - 3, 1 + i % 4 : width // 2 + i] = True
    return m


# -- a tiny trained run, and the CLI in-process -------------------------------------------

TINY_SCENE = "synthetic:torus?views=8&size=16"


def sphere_mesh() -> Mesh:
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    return Mesh(m.vertices, m.faces)


def train_tiny(folder: Path) -> Path:
    """A run of three steps on a tiny synthetic torus (its SDF is still the initial sphere,
    which has a surface to mesh), with a sphere as ``mesh.ply``."""
    run = folder / "run"
    Trainer(tiny_config(3), DataSpec(TINY_SCENE), run).fit(progress=False)
    save_mesh(sphere_mesh(), run / "mesh.ply")
    return run


def snapshot(*roots: Path) -> dict[Path, tuple]:
    """Every file and folder under roots, with size and modification time for files."""
    out = {}
    for root in roots:
        for p in [root, *root.rglob("*")]:
            st = p.stat()
            out[p] = ("dir",) if p.is_dir() else (st.st_size, st.st_mtime_ns)
    return out


def call(argv: list[str]) -> int:
    """The CLI in-process; argparse's usage errors exit through SystemExit."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


# -- small models for rendering -----------------------------------------------------------

TINY = ModelConfig(
    sdf=SDFConfig(
        grid=HashGridConfig(4, 2, 12, 8, 64, backend="torch"), hidden=32, layers=1, feature_dim=8
    ),
    color=ColorConfig(hidden=16, layers=1, sh_degree=3),
    background=BackgroundConfig(samples=8, freqs=4, hidden=16, layers=2),
)
SAMPLING = SamplingConfig(coarse=16, importance_rounds=2, importance=8)


def state(gradient_mode="tetra4", eps: float = 1.0 / 16) -> FieldState:
    return FieldState(torch.tensor([1.0, 1.0, 0.0, 0.0]), eps, 1.0, gradient_mode)


def tiny_model(background: bool = False, appearance: int = 0) -> NeuralSurface:
    torch.manual_seed(0)
    cfg = ModelConfig(
        sdf=TINY.sdf,
        color=ColorConfig(hidden=16, layers=1, appearance_dim=appearance),
        background=TINY.background,
    )
    return NeuralSurface(cfg, n_images=3, background=background)


class AnalyticSphere(nn.Module):
    """Stands in for the SDF network: exactly |x| - 0.5, and a zero feature."""

    def __init__(self, feature_dim: int):
        super().__init__()
        self.feature_dim = feature_dim
        self.grid = None

    def forward(self, x, level_mask=None, features=None):
        n = x.shape[0] if features is None else features
        return x.norm(dim=-1) - 0.5, x.new_zeros(n, self.feature_dim)

    def sdf(self, x, level_mask=None):
        return self.forward(x)[0]


def sphere_model() -> NeuralSurface:
    model = tiny_model()
    model.sdf = AnalyticSphere(TINY.sdf.feature_dim)
    with torch.no_grad():
        model.variance.fill_(0.7)  # inv_s = e^7 ~ 1100: a sharp surface
    return model
