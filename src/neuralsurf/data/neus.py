"""NeuS / IDR captures: ``cameras_sphere.npz`` (or ``cameras.npz``), ``image/``, ``mask/``.

For view i, ``world_mat_i`` is the 3x4 projection ``K [R | t]`` (padded to 4x4) in the world
frame and ``scale_mat_i`` maps the unit sphere onto the region of interest
(``world = scale_mat @ normalised``), so it defines the normalised frame directly.

NeuS and IDR cast the ray of pixel (i, j) through the integer point (i, j) of ``K``: their
pixel centres are at integer coordinates (OpenCV's convention, and DTU's calibration's).
neuralsurf puts a pixel's centre at (i + 0.5, j + 0.5), so the loader moves the principal
point by half a pixel (:data:`PIXEL_CENTRE`); without it every ray is half a pixel off at full
resolution.
"""

from __future__ import annotations

import re
import zipfile
import zlib
from pathlib import Path

import numpy as np
import scipy.linalg

from neuralsurf.data.capture import Capture, Normalization, similarity_parts
from neuralsurf.data.images import read_image
from neuralsurf.errors import NeuralsurfError, where

CAMERA_FILES = ("cameras_sphere.npz", "cameras.npz")
IMAGE_DIRS = ("image", "images")
SUFFIXES = {".png", ".jpg", ".jpeg"}
PIXEL_CENTRE = 0.5
"""Where the format's K puts the centre of the top-left pixel, in neuralsurf's coordinates
(whose top-left pixel covers [0, 1) x [0, 1)): the principal point moves by this much."""


def detect(path: Path) -> bool:
    return path.is_dir() and any((path / f).is_file() for f in CAMERA_FILES)


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a 3x4 projection ``K [R | t]`` into K (3, 3) and camera-to-world (4, 4), OpenCV."""
    M = P[:, :3]
    if np.linalg.det(M) < 0:  # P is defined up to scale; pick the sign with det(R) = +1
        P, M = -P, -M
    K, R = scipy.linalg.rq(M)
    signs = np.diag(np.sign(np.diag(K)))
    K, R = K @ signs, signs @ R
    center = -np.linalg.solve(M, P[:, 3])
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = center
    return K / K[2, 2], c2w


def _similarity(m, label: str) -> np.ndarray:
    """Check that ``m`` is world = s R p + t (s > 0, R a rotation): a valid normalised frame."""
    try:
        m = np.asarray(m, np.float64)
    except (TypeError, ValueError):
        raise NeuralsurfError(f"{label} is not numeric") from None
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise NeuralsurfError(f"{label} must be a finite 4x4 matrix (got shape {m.shape})")
    if similarity_parts(m) is None:
        raise NeuralsurfError(
            f"{label} is not a similarity (uniform positive scale, rotation, translation)"
        )
    return m


def _list_images(folder: Path) -> list[Path]:
    """Image files of a folder, without hidden ones (``.DS_Store``, macOS ``._000.png``)."""
    return sorted(
        p for p in folder.iterdir() if p.suffix.lower() in SUFFIXES and not p.name.startswith(".")
    )


def _numbered(paths: list[Path], folder: Path, what: str) -> dict[int, Path]:
    """``{view number: file}`` from the last run of digits of each file name (``000012.png``
    is view 12, as the format means it): the files must be numbered, each number once."""
    out: dict[int, Path] = {}
    for p in paths:
        digits = re.findall(r"\d+", p.stem)
        if not digits:
            raise NeuralsurfError(
                f"{where(p)}: {what} file names must carry the view number (e.g. 000012.png) "
                "to be paired with world_mat_12"
            )
        i = int(digits[-1])
        if i in out:
            raise NeuralsurfError(
                f"{where(folder)}: '{out[i].name}' and '{p.name}' are both {what} {i}"
            )
        out[i] = p
    return out


def load(path: Path) -> Capture:
    cam_file = next(path / f for f in CAMERA_FILES if (path / f).is_file())
    image_dir = next((path / d for d in IMAGE_DIRS if (path / d).is_dir()), None)
    if image_dir is None:
        raise NeuralsurfError(
            f"{where(path)}: no 'image/' or 'images/' folder beside {cam_file.name}"
        )
    images = _list_images(image_dir)
    if not images:
        raise NeuralsurfError(f"{where(image_dir)}: no images (.png/.jpg) in the folder")
    try:
        cams = dict(np.load(cam_file))
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise NeuralsurfError(f"cannot read {where(cam_file)}: {exc}") from None
    by_number = _numbered(images, image_dir, "image")
    numbers = sorted(by_number)
    cameras = {int(k[len("world_mat_") :]) for k in cams if re.fullmatch(r"world_mat_\d+", k)}
    without = [i for i in numbers if i not in cameras]
    if without:
        raise NeuralsurfError(
            f"{where(cam_file)}: no 'world_mat_{without[0]}' for image "
            f"'{by_number[without[0]].name}' ({len(numbers)} images, {len(cameras)} cameras; "
            "images are paired with cameras by the number in their file name)"
        )
    notes = []
    unused = sorted(cameras - set(numbers))
    if unused:
        notes.append(
            f"{len(unused)} camera(s) of {cam_file.name} have no image and are not used "
            f"(world_mat_{unused[0]}{', ...' if len(unused) > 1 else ''})"
        )
    images = [by_number[i] for i in numbers]
    mask_paths = None
    mask_dir = path / "mask"
    if mask_dir.is_dir():
        masks = _numbered(_list_images(mask_dir), mask_dir, "mask")
        lacking = [i for i in numbers if i not in masks]
        if lacking:
            raise NeuralsurfError(
                f"{where(mask_dir)}: no mask for image '{by_number[lacking[0]].name}' "
                f"(view {lacking[0]}; {len(masks)} masks for {len(images)} images)"
            )
        extra = sorted(set(masks) - set(numbers))
        if extra:
            raise NeuralsurfError(
                f"{where(mask_dir)}: mask '{masks[extra[0]].name}' (view {extra[0]}) has no "
                f"image in {where(image_dir)}"
            )
        mask_paths = [masks[i] for i in numbers]
    height, width = read_image(images[0], f"view {numbers[0]} of {cam_file.name}").shape[:2]

    # Every view of a NeuS capture carries the same scale matrix; take the first view's.
    scale_key = next((k for k in (f"scale_mat_{numbers[0]}", "scale_mat_0") if k in cams), None)
    Ks, c2ws = [], []
    for i in numbers:
        try:
            world = np.asarray(cams[f"world_mat_{i}"], np.float64)
        except (TypeError, ValueError):
            raise NeuralsurfError(f"{where(cam_file)}: 'world_mat_{i}' is not numeric") from None
        if world.shape not in ((3, 4), (4, 4)):
            raise NeuralsurfError(
                f"{where(cam_file)}: 'world_mat_{i}' has shape {world.shape}, expected 4x4 or 3x4"
            )
        if not np.all(np.isfinite(world)):
            raise NeuralsurfError(f"{where(cam_file)}: 'world_mat_{i}' contains NaN or inf")
        if abs(np.linalg.det(world[:3, :3])) < 1e-12:
            raise NeuralsurfError(f"{where(cam_file)}: 'world_mat_{i}' is singular")
        K, c2w = decompose_projection(world[:3, :4])
        K[:2, 2] += PIXEL_CENTRE  # decompose_projection returns K with K[2, 2] = 1
        Ks.append(K)
        c2ws.append(c2w)
    region = None
    if scale_key is not None:
        scale_mat = _similarity(cams[scale_key], f"{where(cam_file)}: '{scale_key}'")
        region = Normalization("format", scale_mat, f"{scale_key} of {cam_file.name}")
    return Capture(
        format="neus",
        root=path,
        source=cam_file.name,
        names=[p.name for p in images],
        image_paths=images,
        K=np.stack(Ks),
        c2w=np.stack(c2ws),
        width=width,
        height=height,
        mask_paths=mask_paths,
        region=region,
        frame_labels=[f"view {i} of {cam_file.name}" for i in numbers],
        notes=notes,
    )
