"""Structure from motion with pycolmap: SIFT features, matching, incremental mapping, undistortion.

Each stage is one function over files (a COLMAP database, image folders, model folders), so the
pipeline can report progress between them and a test can run any of them alone. All images
share one camera (``SIMPLE_RADIAL``: focal length, principal point and one radial coefficient,
COLMAP's default and the most robust to estimate), which holds for a video and for photos from
one camera at one zoom. Matching is exhaustive (every pair) or sequential (each image with its
10 neighbours in name order, more at quadratic distances; no vocabulary tree is needed).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pycolmap

from neuralsurf.cores import available_cores
from neuralsurf.errors import NeuralsurfError

Matcher = Literal["exhaustive", "sequential", "auto"]
CAMERA_MODEL = "SIMPLE_RADIAL"
# Above this many photos, exhaustive matching (n^2 / 2 pairs) takes too long on a CPU.
EXHAUSTIVE_MAX_IMAGES = 100
SEQUENTIAL_OVERLAP = 10
# The second mapping attempt's inlier thresholds (COLMAP's defaults: 100 to start a model, 30
# to register an image). Small images have a few hundred features, and a weak first pair then
# leaves too few points to register the rest at the default thresholds.
RELAXED_INIT_INLIERS = 50
RELAXED_POSE_INLIERS = 15


@contextlib.contextmanager
def colmap_log(verbose: bool) -> Iterator[None]:
    """Show COLMAP's own log only when ``verbose`` (errors are always shown)."""
    logging = pycolmap.logging
    previous = logging.minloglevel
    logging.minloglevel = 0 if verbose else 2
    try:
        yield
    finally:
        logging.minloglevel = previous


def choose_matcher(matcher: Matcher, n_images: int, from_video: bool) -> tuple[str, str]:
    """The matcher to run and why: ``auto`` is sequential for videos and large photo sets."""
    if matcher != "auto":
        return matcher, "as asked"
    if from_video:
        return "sequential", "auto: video frames are in time order"
    if n_images > EXHAUSTIVE_MAX_IMAGES:
        return "sequential", f"auto: more than {EXHAUSTIVE_MAX_IMAGES} photos, in name order"
    return "exhaustive", f"auto: at most {EXHAUSTIVE_MAX_IMAGES} photos"


def extract_features(
    database: Path,
    image_dir: Path,
    names: Sequence[str],
    on_image: Callable[[int], None] | None = None,
    chunk: int = 8,
) -> None:
    """SIFT features of ``names`` (in ``image_dir``) into ``database``, one shared camera.

    Images go in chunks so ``on_image(count)`` can report progress; the first chunk creates
    the camera and the others reuse it.
    """
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = available_cores()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = CAMERA_MODEL
    for start in range(0, len(names), chunk):
        part = list(names[start : start + chunk])
        pycolmap.extract_features(
            database,
            image_dir,
            image_names=part,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=options,
        )
        if start == 0:
            with contextlib.closing(pycolmap.Database.open(database)) as db:
                reader.existing_camera_id = db.read_all_cameras()[0].camera_id
        if on_image is not None:
            on_image(len(part))


def match_features(database: Path, matcher: Literal["exhaustive", "sequential"]) -> None:
    """Match features between image pairs and keep the geometrically verified matches."""
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = available_cores()
    match matcher:
        case "exhaustive":
            pycolmap.match_exhaustive(database, matching_options=options)
        case "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = SEQUENTIAL_OVERLAP
            pairing.loop_detection = False  # needs a vocabulary tree file
            pycolmap.match_sequential(database, matching_options=options, pairing_options=pairing)
        case _:
            raise NeuralsurfError(f"unknown matcher '{matcher}' (exhaustive or sequential)")


@dataclass
class Model:
    """The largest model incremental mapping found, written to ``folder``."""

    folder: Path
    registered: list[str]  # names of the registered images
    models: int  # how many separate models mapping produced (more than 1: a split capture)
    points: int


def map_images(
    database: Path,
    image_dir: Path,
    out: Path,
    on_image: Callable[[], None] | None = None,
    relaxed: bool = False,
    seed: int = 0,
) -> Model | None:
    """Incremental mapping; the largest model, or None when no two images could start one.

    ``on_image()`` is called each time the mapper tries to register one more image.
    ``relaxed`` lowers the inlier thresholds (see :data:`RELAXED_POSE_INLIERS`).
    """
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = available_cores()
    options.random_seed = seed
    if relaxed:
        options.mapper.init_min_num_inliers = RELAXED_INIT_INLIERS
        options.mapper.abs_pose_min_num_inliers = RELAXED_POSE_INLIERS
    out.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(
        database, image_dir, out, options, next_image_callback=on_image
    )
    if not models:
        return None
    key, best = max(models.items(), key=lambda kv: kv[1].num_reg_images())
    names = sorted(best.images[i].name for i in best.reg_image_ids())
    return Model(out / str(key), names, len(models), best.num_points3D())


def undistort(model_dir: Path, image_dir: Path, out: Path) -> None:
    """Undistort the images of a model to a pinhole camera: ``out/images``, ``out/sparse``.

    COLMAP crops the undistorted images so no pixel lies outside the original image.
    """
    pycolmap.undistort_images(out, model_dir, image_dir, output_type="COLMAP")
