"""COLMAP sparse models, read by pycolmap: ``cameras``, ``images`` and ``points3D`` as ``.bin``
or ``.txt``, with the ``rigs`` and ``frames`` files COLMAP 3.12 and later write beside them.

Layouts found by :func:`detect`: a project folder with ``sparse/0/`` (or ``sparse/``) and
``images/``, or a model folder itself, whose images are in ``images/`` inside it, ``../images``
beside it, or ``../../images`` for ``project/sparse/N``. Binary files are preferred over text
when both are present; a missing ``points3D`` file means a model without points.

pycolmap decodes every camera model COLMAP knows. It trusts the counts in a binary file, though:
a truncated or garbled file makes it read past the end, return zeros, or loop for minutes. So
:func:`check_binary` first checks that a binary file's records add up to its size, and any error
pycolmap raises becomes one line naming the file it comes from (:func:`read_model`).

COLMAP poses are world-to-camera (``R`` from the unit quaternion ``qvec = (w, x, y, z)``, then
``t``) in OpenCV axes, so ``c2w = [[R^T, -R^T t], [0, 1]]``. COLMAP's pixel convention (the
centre of the top-left pixel is (0.5, 0.5)) is the one neuralsurf uses, so principal points
are taken as they are. The camera models ray generation can trace and how their parameters map
to ``K`` and the ``(k1, k2, k3, k4, p1, p2)`` distortion vector of :mod:`neuralsurf.data.cameras`
(the others, fisheye ones included, are refused by name):

==============  =========================  ===========================
model           params                     distortion
==============  =========================  ===========================
SIMPLE_PINHOLE  f cx cy                    none
PINHOLE         fx fy cx cy                none
SIMPLE_RADIAL   f cx cy k                  k1 = k
RADIAL          f cx cy k1 k2              k1, k2
OPENCV          fx fy cx cy k1 k2 p1 p2    k1, k2, p1, p2
==============  =========================  ===========================

The format is documented at https://colmap.github.io/format.html.
"""

from __future__ import annotations

import re
import struct
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial.transform import Rotation

from neuralsurf.data.scene import Capture
from neuralsurf.errors import NeuralsurfError, where

SUPPORTED = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
# The files of a model in the order they depend on each other: each prefix reads on its own
# (the rest absent, or empty where pycolmap needs the file), which traces an error to a file.
FILES = ("cameras", "rigs", "frames", "images", "points3D")
NEEDED = ("cameras", "images", "points3D")
# pycolmap raises these for a file it cannot read (MemoryError: a garbage count it allocates).
_PYCOLMAP_ERRORS = (ValueError, IndexError, RuntimeError, MemoryError)


# COLMAP model id -> number of parameters, for every model this pycolmap knows.
NUM_PARAMS = {
    int(model): len(pycolmap.Camera.create_from_model_id(0, model, 1.0, 1, 1).params)
    for model in pycolmap.CameraModelId.__members__.values()
    if model != pycolmap.CameraModelId.INVALID
}


def registered(model: pycolmap.Reconstruction) -> list[pycolmap.Image]:
    """The images COLMAP posed (registered), sorted by name."""
    return sorted((im for im in model.images.values() if im.has_pose), key=lambda im: im.name)


def c2w(image: pycolmap.Image) -> np.ndarray:
    """(4, 4) camera-to-world, OpenCV axes, of a registered image (COLMAP stores the inverse)."""
    pose = image.cam_from_world()
    r = Rotation.from_quat(pose.rotation.quat).as_matrix()  # normalised first; x y z w
    m = np.eye(4)
    m[:3, :3] = r.T
    m[:3, 3] = -r.T @ np.array(pose.translation, np.float64)
    return m


def points_xyz(model: pycolmap.Reconstruction) -> np.ndarray:
    """The SfM points (M, 3) float64, in ``model.points3D`` order."""
    return np.array([p.xyz for p in model.points3D.values()], np.float64).reshape(-1, 3)


# --- finding the model ------------------------------------------------------------------------


def _model_ext(folder: Path) -> str | None:
    """The extension of the cameras and images files in ``folder`` (binary first), or None."""
    for ext in (".bin", ".txt"):
        if all((folder / f"{name}{ext}").is_file() for name in ("cameras", "images")):
            return ext
    return None


def find_model(path: Path) -> Path | None:
    """The model folder of a project (``sparse/0``, ``sparse``) or ``path`` itself, or None."""
    folders = (path / "sparse" / "0", path / "sparse", path)
    return next((folder for folder in folders if _model_ext(folder) is not None), None)


def detect(path: Path) -> bool:
    return find_model(path) is not None


def _images_dir(path: Path, model_dir: Path) -> Path:
    candidates = [path / "images"]
    if model_dir == path:
        candidates.append(path.parent / "images")
        if path.parent.name == "sparse":
            candidates.append(path.parent.parent / "images")
    found = next((c for c in candidates if c.is_dir()), None)
    if found is None:
        tried = ", ".join(where(c) for c in candidates)
        raise NeuralsurfError(
            f"{where(model_dir)}: no images folder for the COLMAP model (tried {tried}); "
            "pass the folder explicitly"
        )
    return found


# --- reading ---------------------------------------------------------------------------------


class _Records:
    """Steps over the records of a binary model file, checking only that their sizes add up."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as exc:
            raise NeuralsurfError(f"cannot read {where(path)}: {exc}") from None
        self.pos = 0

    def _need(self, size: int, what: str) -> None:
        if self.pos + size > len(self.data):
            raise NeuralsurfError(
                f"{where(self.path)} is truncated or corrupt: {what} needs {size} bytes at "
                f"offset {self.pos} but the file has {len(self.data)}"
            )

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        self._need(size, what)
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def skip(self, size: int, what: str) -> None:
        self._need(size, what)
        self.pos += size

    def count(self, min_size: int, what: str) -> int:
        """A record count, rejected when the rest of the file cannot hold that many records."""
        (n,) = self.take("<Q", f"the {what} count")
        self._need(n * min_size, f"{n} {what}s")
        return n

    def string(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise NeuralsurfError(
                f"{where(self.path)} is truncated or corrupt: {what} has no terminating NUL"
            )
        raw = self.data[self.pos : end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise NeuralsurfError(
                f"{where(self.path)} is corrupt: {what} is not valid UTF-8 ({raw[:40]!r})"
            ) from None

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise NeuralsurfError(
                f"{where(self.path)} is corrupt: {len(self.data) - self.pos} unexpected bytes "
                f"after the last record (offset {self.pos})"
            )


def _check_cameras(f: _Records) -> None:
    n = f.count(24, "camera")
    for i in range(n):
        what = f"camera {i + 1} of {n}"
        cam_id, model_id, _, _ = f.take("<iiQQ", what)
        if model_id not in NUM_PARAMS:
            raise NeuralsurfError(
                f"{where(f.path)}: camera {cam_id} has unknown model id {model_id} "
                "(corrupt file or a newer COLMAP)"
            )
        f.skip(8 * NUM_PARAMS[model_id], what)


def _check_rigs(f: _Records) -> None:
    n = f.count(8, "rig")
    for i in range(n):
        what = f"rig {i + 1} of {n}"
        _, sensors = f.take("<II", what)
        if sensors:
            f.skip(8, what)  # the reference sensor (type, id), posed by definition
        for _ in range(sensors - 1):
            f.skip(8, what)
            (has_pose,) = f.take("<B", what)
            if has_pose:
                f.skip(56, what)


def _check_frames(f: _Records) -> None:
    n = f.count(68, "frame")
    for i in range(n):
        what = f"frame {i + 1} of {n}"
        f.skip(64, what)
        (k,) = f.take("<I", what)
        f.skip(16 * k, f"the data ids of {what}")


def _check_images(f: _Records) -> None:
    n = f.count(73, "image")
    for i in range(n):
        what = f"image {i + 1} of {n}"
        f.skip(64, what)
        name = f.string(f"the name of {what}")
        (k,) = f.take("<Q", f"the keypoint count of image '{name}'")
        f.skip(24 * k, f"the keypoints of image '{name}'")


def _check_points(f: _Records) -> None:
    n = f.count(51, "point")
    for i in range(n):
        what = f"point {i + 1} of {n}"
        f.skip(43, what)
        (t,) = f.take("<Q", what)
        f.skip(8 * t, f"the track of {what}")


_CHECKS = {
    "cameras": _check_cameras,
    "rigs": _check_rigs,
    "frames": _check_frames,
    "images": _check_images,
    "points3D": _check_points,
}


def check_binary(path: Path) -> None:
    """Reject a binary model file (``cameras.bin``, ...) whose records do not fill it exactly."""
    f = _Records(path)
    _CHECKS[path.stem](f)
    f.finish()


def _read(folder: Path, ext: str, real: Sequence[str]) -> pycolmap.Reconstruction:
    """pycolmap's reading of the ``real`` files of ``folder``; the other needed files empty."""
    reconstruction = pycolmap.Reconstruction()
    with tempfile.TemporaryDirectory(prefix="neuralsurf-colmap-") as tmp:
        for name in FILES:
            staged = Path(tmp) / f"{name}{ext}"
            if name in real:
                staged.symlink_to((folder / f"{name}{ext}").resolve())
            elif name in NEEDED:
                staged.write_bytes(bytes(8) if ext == ".bin" else b"")  # a zero count
        if ext == ".bin":
            reconstruction.read_binary(tmp)
        else:
            reconstruction.read_text(tmp)
    return reconstruction


def _reason(exc: Exception, name: str) -> str:
    """pycolmap's message for a failure in the ``name`` file, in words where it is terse."""
    text = re.sub(r"^\[[\w.]+:\d+\]\s*", "", str(exc)).strip().removeprefix("Check failed: ")
    if isinstance(exc, MemoryError):
        return "a record count is garbage (corrupt file)"
    if "VerifyParams" in text:
        return "a camera has the wrong number of parameters for its model"
    if text == "Camera model does not exist":
        return "a camera has an unknown model (corrupt file or a newer COLMAP)"
    if text.startswith("line_stream"):
        return "a line has missing or non-numeric fields"
    if text.startswith("point2D.point3D_id == point3D_id"):
        return "a track names a keypoint that an image gives to another 3D point"
    rig = re.fullmatch(r"Rig with ID (\d+) does not exist", text)
    if rig and name == "images":
        # Without rigs and frames files each camera gets a rig of its own id.
        return f"an image uses camera {rig[1]}, which the cameras file does not have"
    return text


def _traced(folder: Path, ext: str, present: Sequence[str], exc: Exception) -> NeuralsurfError:
    """``exc`` of reading ``present`` as an error naming the first file whose reading fails,
    given the ones before it in :data:`FILES` order."""
    name = present[-1]
    for i, candidate in enumerate(present[:-1]):
        try:
            _read(folder, ext, present[: i + 1])
        except _PYCOLMAP_ERRORS as first:
            name, exc = candidate, first
            break
    path = folder / f"{name}{ext}"
    return NeuralsurfError(f"{where(path)}: COLMAP cannot read it: {_reason(exc, name)}")


def read_model(folder: Path) -> pycolmap.Reconstruction:
    """Read the model in ``folder`` (binary preferred); points3D may be missing (no points)."""
    ext = _model_ext(folder)
    if ext is None:
        raise NeuralsurfError(
            f"{where(folder)}: no COLMAP model (cameras.bin + images.bin or cameras.txt + "
            "images.txt)"
        )
    present = [name for name in FILES if (folder / f"{name}{ext}").is_file()]
    for name in present:
        path = folder / f"{name}{ext}"
        if ext == ".bin":
            check_binary(path)
        else:
            try:
                path.open("rb").close()
            except OSError as exc:
                raise NeuralsurfError(f"cannot read {where(path)}: {exc}") from None
    try:
        reconstruction = _read(folder, ext, present)
    except _PYCOLMAP_ERRORS as exc:
        raise _traced(folder, ext, present, exc) from None
    images_file = folder / f"images{ext}"
    for image_id, im in reconstruction.images.items():
        if not im.has_pose:
            continue  # an image COLMAP could not register: never used
        try:
            _ = im.name  # pycolmap decodes it on access
        except UnicodeDecodeError:
            raise NeuralsurfError(
                f"{where(images_file)}: the name of image {image_id} is not valid UTF-8"
            ) from None
    return reconstruction


# --- converting -------------------------------------------------------------------------------


def camera_intrinsics(camera: pycolmap.Camera, source: str) -> tuple[np.ndarray, np.ndarray]:
    """K (3, 3) and distortion (6,) ``k1 k2 k3 k4 p1 p2`` of a camera (see the module table)."""
    p = [float(v) for v in camera.params]
    p1 = p2 = 0.0
    model = camera.model.name
    match model:
        case "SIMPLE_PINHOLE" | "SIMPLE_RADIAL" | "RADIAL":
            fx = fy = p[0]
            cx, cy = p[1:3]
            k1, k2 = (p[3:] + [0.0, 0.0])[:2]
        case "PINHOLE" | "OPENCV":
            fx, fy, cx, cy = p[:4]
            k1, k2, p1, p2 = (p[4:] + [0.0] * 4)[:4]
        case _:
            raise NeuralsurfError(
                f"{where(source)}: camera {camera.camera_id} uses the {model} model, which "
                f"neuralsurf does not support (supported: {', '.join(SUPPORTED)}); "
                "'colmap image_undistorter' turns the images into PINHOLE ones"
            )
    if not np.all(np.isfinite(p)) or fx <= 0 or fy <= 0:
        raise NeuralsurfError(
            f"{where(source)}: camera {camera.camera_id} ({model}) needs finite parameters "
            f"and a positive focal length, got {p}"
        )
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, np.array([k1, k2, 0.0, 0.0, p1, p2])


def load(path: Path, images_dir: Path | None = None) -> Capture:
    """Load a COLMAP project folder or model folder; images sorted by name."""
    path = Path(path)
    model_dir = find_model(path)
    if model_dir is None:
        raise NeuralsurfError(
            f"{where(path)}: no COLMAP model (sparse/0/, sparse/ or the folder itself with "
            "cameras.bin + images.bin, or the .txt files)"
        )
    image_root = Path(images_dir) if images_dir is not None else _images_dir(path, model_dir)
    if not image_root.is_dir():
        raise NeuralsurfError(f"{where(image_root)}: the images folder does not exist")
    ext = _model_ext(model_dir)
    # find_model's folder is ``path`` or below it.
    cameras_file = str((model_dir / f"cameras{ext}").relative_to(path))
    images_file = str((model_dir / f"images{ext}").relative_to(path))
    model = read_model(model_dir)
    images = registered(model)
    if not images:
        raise NeuralsurfError(f"{where(images_file)}: the model has no registered images")

    notes = []
    if model_dir.parent.name == "sparse":
        others = [d for d in model_dir.parent.iterdir() if d != model_dir and _model_ext(d)]
        if others:
            notes.append(
                f"{model_dir.parent.name}/ holds {len(others) + 1} models; using "
                f"{model_dir.name}/ (the others: {', '.join(sorted(d.name for d in others))})"
            )
    if model.num_points3D() == 0:
        notes.append(f"{where(model_dir)}: the model has no 3D points")

    Ks, c2ws, dists, paths, labels = [], [], [], [], []
    sizes: dict[tuple[int, int], int] = {}
    for im in images:
        label = f"image '{im.name}' of {Path(images_file).name}"
        if im.camera_id not in model.cameras:
            raise NeuralsurfError(
                f"{where(images_file)}: {label} uses camera {im.camera_id}, which "
                f"{cameras_file} does not have"
            )
        cam = model.cameras[im.camera_id]
        K, dist = camera_intrinsics(cam, cameras_file)
        sizes.setdefault((cam.width, cam.height), cam.camera_id)
        qvec = np.roll(im.cam_from_world().rotation.quat, 1)  # w x y z, as the file has it
        if not np.all(np.isfinite(qvec)) or np.linalg.norm(qvec) < 1e-12:
            raise NeuralsurfError(
                f"{where(images_file)}: {label} has an invalid rotation qvec {qvec.tolist()}"
            )
        image_path = image_root / im.name
        if not image_path.is_file():
            raise NeuralsurfError(f"{label}: no such file {where(image_path)}")
        Ks.append(K)
        dists.append(dist)
        c2ws.append(c2w(im))
        paths.append(image_path)
        labels.append(label)
    if len(sizes) > 1:
        listed = ", ".join(f"{w}x{h} (camera {c})" for (w, h), c in sizes.items())
        raise NeuralsurfError(
            f"{where(cameras_file)}: cameras of different sizes ({listed}) are not supported"
        )
    ((width, height),) = sizes
    dist = np.stack(dists)
    return Capture(
        format="colmap",
        root=path,
        source=images_file,
        names=[im.name for im in images],
        image_paths=paths,
        K=np.stack(Ks),
        c2w=np.stack(c2ws),
        width=width,
        height=height,
        distortion=dist if np.any(dist != 0) else None,
        points=points_xyz(model) if model.num_points3D() else None,
        frame_labels=labels,
        notes=notes,
    )
