"""The one scene model every stage uses, and the step that turns a loader's capture into it.

A loader (``transforms.py``, ``neus.py``, ``colmap.py``, ``synthetic.py``) returns a
:class:`Capture` in the input's own world coordinates with OpenCV camera axes; :func:`build_scene`
chooses the normalised frame (region of interest inside the unit sphere), selects the split,
downscales, and checks every image against its intrinsics.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from neuralsurf.data import images as imio
from neuralsurf.data.cameras import camera_rays, check_poses
from neuralsurf.data.capture import Capture, Normalization
from neuralsurf.data.normalize import normalize
from neuralsurf.errors import NeuralsurfError, where

Split = Literal["train", "test", "all"]


@dataclass
class Scene:
    """Posed images in the normalised frame (region of interest inside the unit sphere).

    ``K`` (N, 3, 3) are pixel intrinsics after downscaling; ``c2w`` (N, 4, 4) camera-to-world in
    OpenCV axes in the normalised frame; ``to_world`` (4, 4) maps normalised points to the
    input's world coordinates (meshes are exported with it). ``background`` is the colour RGBA
    images were composited on, or None when the background is real scenery.
    """

    format: str
    root: Path
    split: Split
    image_names: list[str]
    K: torch.Tensor
    c2w: torch.Tensor
    to_world: torch.Tensor
    width: int
    height: int
    distortion: torch.Tensor | None
    background: tuple[float, float, float] | None
    normalization: Normalization
    split_rule: str
    has_masks: bool
    downscale: int
    notes: list[str]
    _load: Callable[[int], tuple[np.ndarray, np.ndarray | None]] = field(repr=False)
    streaming: bool = False
    _cache: OrderedDict = field(default_factory=OrderedDict, repr=False)
    _images: torch.Tensor | None = field(default=None, repr=False)
    _masks: torch.Tensor | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.image_names)

    def _frame(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        item = self._load(i)
        self._cache[i] = item
        if self.streaming and len(self._cache) > 8:
            self._cache.popitem(last=False)
        return item

    def image(self, i: int) -> torch.Tensor:
        """Image i as float32 (H, W, 3) in [0, 1]."""
        if self._images is not None:
            return self._images[i]
        return torch.from_numpy(self._frame(i)[0])

    def mask(self, i: int) -> torch.Tensor | None:
        """Mask i as bool (H, W), or None when the scene has no masks."""
        if self._masks is not None:
            return self._masks[i]
        m = self._frame(i)[1]
        return None if m is None else torch.from_numpy(m)

    @property
    def images(self) -> torch.Tensor:
        """All images, (N, H, W, 3) float32. Loads everything (avoid with ``streaming``)."""
        if self._images is None:
            self._images = torch.stack([self.image(i) for i in range(len(self))])
            self._cache.clear()
        return self._images

    @property
    def masks(self) -> torch.Tensor | None:
        """All masks, (N, H, W) bool, or None."""
        if not self.has_masks:
            return None
        if self._masks is None:
            self._masks = torch.stack([self.mask(i) for i in range(len(self))])
        return self._masks

    def rays(
        self, image_index: int | torch.Tensor, pixels: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Origins and unit directions (P, 3) in the normalised frame.

        image_index: an int or (P,) long; pixels: (P, 2) integer (col, row) — centres at +0.5 —
        or float continuous pixel coordinates.
        """
        idx = torch.as_tensor(image_index, dtype=torch.long)
        if idx.dim() == 0:
            idx = idx.expand(pixels.shape[0])
        dist = None if self.distortion is None else self.distortion[idx]
        return camera_rays(self.K[idx], self.c2w[idx], pixels, dist)

    def pixel_footprint(self) -> float:
        """The resolution of a grid over the unit sphere's cube [-1, 1]^3 whose cells are one
        pixel wide at the front of the sphere: 2 f / (d - 1), with f the focal length in pixels
        and d the camera's distance from the centre, the median over the cameras (infinite
        where the camera is inside the sphere: it can come as close to the surface as it likes).
        """
        f = 0.5 * (self.K[:, 0, 0] + self.K[:, 1, 1]).double()
        d = self.c2w[:, :3, 3].double().norm(dim=-1)
        inside = torch.full_like(f, float("inf"))
        return float(torch.where(d > 1, 2 * f / (d - 1).clamp_min(1e-12), inside).median())

    def world_to_normalized(self, points: torch.Tensor) -> torch.Tensor:
        """Map world points (P, 3) into the normalised frame."""
        inv = torch.linalg.inv(self.to_world.double())
        return (points.double() @ inv[:3, :3].T + inv[:3, 3]).to(points.dtype)


def select_split(capture: Capture, split: Split, holdout_every: int) -> tuple[list[int], str]:
    """Indices of the frames in ``split`` and a description of the rule used."""
    n = len(capture.names)
    if split == "all":
        rule = "all views"
        if capture.splits:
            rule += f" (the format's splits: {', '.join(sorted(capture.splits))})"
        return list(range(n)), rule
    if capture.splits:
        name = "val" if split == "test" and split not in capture.splits else split
        if name not in capture.splits:
            raise NeuralsurfError(
                f"{where(capture.root)}: the capture has no '{split}' split "
                f"(it has {', '.join(sorted(capture.splits))})"
            )
        return capture.splits[name], f"the format's own '{name}' split"
    if holdout_every <= 0:
        raise NeuralsurfError(f"holdout_every must be positive, got {holdout_every}")
    test = [i for i in range(n) if i % holdout_every == 0]
    train = [i for i in range(n) if i % holdout_every != 0] or test
    idx = train if split == "train" else test
    return idx, f"every {holdout_every}th view held out for 'test' (views 0, {holdout_every}, …)"


def build_scene(
    capture: Capture,
    split: Split = "train",
    downscale: int = 1,
    holdout_every: int = 8,
    center: tuple[float, float, float] | None = None,
    radius: float | None = None,
    streaming: bool = False,
    check_images: bool = True,
) -> Scene:
    """Normalise, split, downscale and check a capture. See :class:`Scene`."""
    if downscale < 1 or int(downscale) != downscale:
        raise NeuralsurfError(f"downscale must be a positive integer, got {downscale}")
    if capture.width < downscale or capture.height < downscale:
        raise NeuralsurfError(
            f"{where(capture.root)}: --downscale {downscale} leaves no pixels of its "
            f"{capture.width}x{capture.height} images"
        )
    check_poses(capture.c2w, capture.names, capture.source)
    norm = normalize(capture, center=center, radius=radius)
    idx, rule = select_split(capture, split, holdout_every)
    if not idx:
        raise NeuralsurfError(f"{where(capture.source)}: the '{split}' split has no views")
    if capture.mask_paths is not None and len(capture.mask_paths) < len(capture.names):
        raise NeuralsurfError(
            f"{where(capture.root)}: {len(capture.mask_paths)} masks for "
            f"{len(capture.names)} images (every image needs a mask)"
        )
    inv = np.linalg.inv(norm.to_world)
    c2w = np.stack([inv @ capture.c2w[i] for i in idx])
    c2w[:, :3, :3] *= norm.radius  # undo the similarity's scale: rotations stay orthonormal
    K = capture.K[idx].copy()
    K[:, :2, :] /= downscale
    width, height = capture.width // downscale, capture.height // downscale
    labels = capture.frame_labels or [f"frame {i}" for i in range(len(capture.names))]
    has_masks = capture.mask_paths is not None or capture.pixel_masks
    background = capture.background

    def load(j: int) -> tuple[np.ndarray, np.ndarray | None]:
        i = idx[j]
        if capture.pixels is not None:
            rgb, mask = capture.pixels(i)
        else:
            arr = imio.read_image(capture.image_paths[i], labels[i])
            if arr.shape[0] != capture.height or arr.shape[1] != capture.width:
                raise NeuralsurfError(
                    f"image {where(capture.image_paths[i], labels[i])} is "
                    f"{arr.shape[1]}x{arr.shape[0]} but {capture.source} says "
                    f"{capture.width}x{capture.height}"
                )
            mask = None
            if arr.shape[-1] == 4:
                rgb = imio.composite(arr, capture.alpha_background)
                if background is not None:  # alpha in every image: it is the mask
                    mask = arr[..., 3] > 0.5
            elif arr.shape[-1] == 1:
                rgb = np.repeat(arr, 3, -1)
            else:
                rgb = arr
            if capture.mask_paths is not None:
                mask = imio.read_mask(capture.mask_paths[i], f"mask of {labels[i]}")
                if mask.shape != (capture.height, capture.width):
                    raise NeuralsurfError(
                        f"mask {where(capture.mask_paths[i])} is {mask.shape[1]}x"
                        f"{mask.shape[0]} but its image is {capture.width}x{capture.height}"
                    )
        rgb = imio.resize(rgb, downscale).astype(np.float32)
        if mask is not None:
            mask = imio.resize(mask[..., None].astype(np.float32), downscale)[..., 0] > 0.5
        return np.ascontiguousarray(rgb), mask

    notes = list(capture.notes)
    if capture.pixels is None and capture.image_paths:
        # One rule for the whole capture (every split), from the images' headers: with alpha
        # in every image the alpha is the mask and the background is known; with alpha in
        # only some, each RGBA image is still composited on the background colour, but there
        # are no masks and the background is scenery to model.
        alpha = [imio.has_alpha(p, lab) for p, lab in zip(capture.image_paths, labels, strict=True)]
        if all(alpha):
            background = capture.alpha_background
            has_masks = True
        elif any(alpha):
            first = capture.names[alpha.index(True)]
            notes.append(
                f"{sum(alpha)} of {len(alpha)} images have alpha (e.g. '{first}'): they are "
                f"composited on {capture.alpha_background}; no masks (those need alpha in every "
                "image) and the background is modelled"
            )
    scene = Scene(
        format=capture.format,
        root=capture.root,
        split=split,
        image_names=[capture.names[i] for i in idx],
        K=torch.from_numpy(K).float(),
        c2w=torch.from_numpy(c2w).float(),
        to_world=torch.from_numpy(norm.to_world).float(),
        width=width,
        height=height,
        distortion=None
        if capture.distortion is None
        else torch.from_numpy(capture.distortion[idx]).float(),
        background=background,
        normalization=norm,
        split_rule=rule,
        has_masks=has_masks,
        downscale=downscale,
        notes=notes,
        _load=load,
        streaming=streaming,
    )
    if check_images and not streaming:
        scene.images  # noqa: B018 - load now so a bad image fails here, not mid-training
    return scene
