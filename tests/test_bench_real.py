"""``bench/real.py``'s split of a held-out view's error between the object, the scenery the
SDF renders and the scenery beyond the sphere: each region's PSNR and its shares add up."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "bench"))
import real  # noqa: E402  (bench/real.py)


def test_error_split_of_three_regions_with_known_errors():
    h, w = 4, 5
    gt = np.zeros((h, w, 3), np.float32)
    pred = gt.copy()
    mask = np.zeros((h, w), bool)
    mask[:2] = True  # the object: 10 pixels, error 0.1
    opacity = np.zeros((h, w), np.float32)
    opacity[2] = 1.0  # the scenery in the sphere: 5 pixels, error 0.2
    pred[:2] = 0.1
    pred[2] = 0.2
    pred[3] = 0.4  # beyond the sphere: 5 pixels, error 0.4
    split = real.error_split(pred, gt, mask, opacity)
    assert split["object"]["psnr"] == pytest.approx(20.0, abs=0.01)
    assert split["scenery_in_sphere"]["psnr"] == pytest.approx(-10 * math.log10(0.04), abs=0.01)
    assert split["beyond_sphere"]["psnr"] == pytest.approx(-10 * math.log10(0.16), abs=0.01)
    assert [split[r]["pixels"] for r in real.REGIONS] == [0.5, 0.25, 0.25]
    errors = [10 * 0.01, 5 * 0.04, 5 * 0.16]
    shares = [split[r]["error"] for r in real.REGIONS]
    assert shares == pytest.approx([e / sum(errors) for e in errors], abs=1e-4)


def test_a_region_without_pixels_is_none_and_a_perfect_render_has_no_error():
    gt = np.full((3, 3, 3), 0.5, np.float32)
    mask = np.ones((3, 3), bool)
    split = real.error_split(gt.copy(), gt, mask, np.ones((3, 3), np.float32))
    assert split["scenery_in_sphere"] is None and split["beyond_sphere"] is None
    assert split["object"]["pixels"] == 1.0 and split["object"]["error"] == 0.0
    assert split["object"]["psnr"] == 200.0  # the floor of the MSE, 1e-20: no inf


def test_saved_render_is_four_panels_wide(tmp_path):
    from PIL import Image

    gt = np.zeros((6, 8, 3), np.float32)
    path = tmp_path / "view.png"
    real.save_render(path, gt + 0.25, gt, np.ones((6, 8), np.float32))
    image = np.asarray(Image.open(path))
    assert image.shape == (6, 32, 3)
    assert image[0, 8] == pytest.approx([64, 64, 64], abs=1)  # the render, 0.25
    assert image[0, 16] == pytest.approx([255, 255, 255], abs=1)  # error 0.25 x 4
    assert image[0, 24] == pytest.approx([255, 255, 255], abs=1)  # opacity 1
