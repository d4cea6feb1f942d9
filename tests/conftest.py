"""Shared fixtures: the real test data in ../shared/data and tiny synthetic captures on disk.

The synthetic captures are written from a :class:`Rig` (ground-truth OpenCV cameras), so a test
can compare what a loader read against the cameras that produced the files.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` beside the repository; missing data is a failure, never a skip."""
    expected = ("spot", "dtu_scan24", "fox")
    missing = [name for name in expected if not (SHARED_DATA / name).is_dir()]
    if missing:
        pytest.fail(
            f"test data missing: {', '.join(missing)} not found in {SHARED_DATA} "
            "(the real captures must be in ../shared/data relative to the repository root)"
        )
    return SHARED_DATA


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


@pytest.fixture
def write_transforms(tmp_path: Path) -> Callable[..., Path]:
    """Write a transforms capture of a rig; returns its folder.

    ``splits``: None for one ``transforms.json``, else {"train": [indices], "test": [...]}
    written as ``transforms_{split}.json``. ``intrinsics``: the top-level keys (default the
    rig's shared fl_x fl_y cx cy w h). ``rgba``: write RGBA images.
    """

    def write(
        rig: Rig,
        name: str = "capture",
        splits: dict[str, list[int]] | None = None,
        intrinsics: dict | None = None,
        rgba: bool = False,
        per_frame: list[dict] | None = None,
    ) -> Path:
        root = tmp_path / name
        for i in range(len(rig)):
            path = root / "images" / f"{i:03d}.png"
            (write_rgba if rgba else write_rgb)(path, rig.width, rig.height, seed=i)
        top = shared_intrinsics(rig) if intrinsics is None else intrinsics
        groups = {"": range(len(rig))} if splits is None else splits
        for split, indices in groups.items():
            frames = transforms_frames(rig, indices)
            if per_frame is not None:
                for frame, i in zip(frames, indices, strict=True):
                    frame.update(per_frame[i])
            file = "transforms.json" if split == "" else f"transforms_{split}.json"
            (root / file).write_text(json.dumps({**top, "frames": frames}, indent=1))
        return root

    return write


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


@pytest.fixture
def write_neus(tmp_path: Path) -> Callable[..., Path]:
    """Write a NeuS capture (``image/``, ``mask/``, ``cameras_sphere.npz``); returns its folder.

    World matrices are scaled by arbitrary factors (negative too), as P is only defined up to
    scale. ``n_masks`` writes fewer masks than images.
    """

    def write(
        rig: Rig,
        scale_mat: np.ndarray,
        name: str = "neus",
        n_masks: int | None = None,
        masks: bool = True,
    ) -> Path:
        root = tmp_path / name
        cams = {}
        for i in range(len(rig)):
            write_rgb(root / "image" / f"{i:06d}.png", rig.width, rig.height, seed=i)
            factor = (-1.0) ** i * (0.5 + i)
            cams[f"world_mat_{i}"] = factor * projection(rig.K[i], rig.c2w[i])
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

    return write


def neus_mask(width: int, height: int, i: int) -> np.ndarray:
    """The bool (H, W) mask :func:`write_neus` writes for view i: a box that moves with i."""
    m = np.zeros((height, width), bool)
    m[2 + i % 3 : height - 3, 1 + i % 4 : width // 2 + i] = True
    return m


def pytest_terminal_summary(terminalreporter) -> None:
    """The bad-input catalogue's cases per command (test_catalogue.py), passed and failed."""
    counts: dict[str, list[int]] = {}
    for outcome, column in (("passed", 0), ("failed", 1)):
        for report in terminalreporter.stats.get(outcome, []):
            nodeid = getattr(report, "nodeid", "")
            if "test_catalogue.py::test_bad_input[" not in nodeid or report.when != "call":
                continue
            command = nodeid.split("[", 1)[1].split(":", 1)[0]
            counts.setdefault(command, [0, 0])[column] += 1
    if counts:
        parts = [
            f"{c} {p}" + (f" ({f} failed)" if f else "") for c, (p, f) in sorted(counts.items())
        ]
        terminalreporter.write_line("bad-input catalogue, cases per command: " + ", ".join(parts))
