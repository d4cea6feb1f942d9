"""``load_scene``: detect a capture's format from its folder and build the scene model."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from neuralsurf.data import colmap, neus, synthetic, transforms
from neuralsurf.data.scene import Capture, Scene, Split, build_scene
from neuralsurf.errors import NeuralsurfError, where

Format = Literal["auto", "transforms", "neus", "colmap", "synthetic"]


def detect_format(path: Path) -> str:
    """The format of the capture at ``path``.

    ``path`` is a folder, a transforms ``.json``, or ``synthetic:NAME``.
    """
    if str(path).startswith("synthetic:"):
        return "synthetic"
    if not path.exists():
        raise NeuralsurfError(f"{where(path)} does not exist")
    for name, module in (("transforms", transforms), ("neus", neus), ("colmap", colmap)):
        if module.detect(path):
            return name
    raise NeuralsurfError(
        f"{where(path)} is not a capture neuralsurf knows: expected transforms*.json "
        "(instant-NGP/nerfstudio), cameras_sphere.npz (NeuS/IDR), or a COLMAP model "
        "(sparse/0/cameras.bin or .txt)"
    )


def load_capture(path: Path | str, format: Format = "auto") -> Capture:
    """Read a capture in its own world coordinates (see :class:`Capture`)."""
    path_str = str(path)
    path = Path(path)
    fmt = detect_format(path) if format == "auto" else format
    if fmt != "synthetic" and not path.exists():
        raise NeuralsurfError(f"{where(path)} does not exist")
    match fmt:
        case "transforms":
            return transforms.load(path)
        case "neus":
            if not neus.detect(path):
                raise NeuralsurfError(f"{where(path)}: no cameras_sphere.npz or cameras.npz")
            return neus.load(path)
        case "colmap":
            return colmap.load(path)
        case "synthetic":
            return synthetic.capture(path_str.removeprefix("synthetic:") or "sphere")
        case _:
            raise NeuralsurfError(f"unknown format '{fmt}'")


def load_scene(
    path: Path | str,
    split: Split = "train",
    downscale: int = 1,
    format: Format = "auto",
    holdout_every: int = 8,
    center: tuple[float, float, float] | None = None,
    radius: float | None = None,
    streaming: bool = False,
) -> Scene:
    """Load a capture as a :class:`Scene` in the normalised frame.

    ``path`` is a folder (format detected: transforms, NeuS/IDR, COLMAP), a transforms ``.json``
    file, or ``synthetic:NAME`` for a built-in analytic scene. Formats without their own splits
    hold out every ``holdout_every``-th view for ``"test"``. ``streaming`` loads images on
    demand instead of all at once.
    """
    if split not in ("train", "test", "all"):
        raise NeuralsurfError(f"unknown split '{split}' (expected train, test or all)")
    capture = load_capture(path, format)
    return build_scene(
        capture,
        split=split,
        downscale=downscale,
        holdout_every=holdout_every,
        center=center,
        radius=radius,
        streaming=streaming,
    )
