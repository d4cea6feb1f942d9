"""What render and eval write from a trained run (tiny synthetic run)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from tiny import tiny_config

from neuralsurf.cli import main
from neuralsurf.data.spec import DataSpec
from neuralsurf.train.trainer import Trainer

SCENE = "synthetic:torus?views=9&size=16"


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("trained") / "run"
    Trainer(tiny_config(3), DataSpec(SCENE), folder).fit(progress=False)
    return folder


def test_render_orbit_writes_what_was_asked_for(run, tmp_path):
    out = tmp_path / "orbit"
    assert main(["render", str(run), "--orbit", "2", "--what", "depth", "-o", str(out)]) == 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["orbit_0000_depth.png", "orbit_0001_depth.png"]  # it wrote rgb + normal
    assert [p.stem for p in out.glob("orbit_*") if p.suffix != ".png"] == ["orbit_depth"]


def test_eval_images_scores_each_view_once(run, monkeypatch):
    import neuralsurf.commands.eval as eval_command

    calls = []
    real = eval_command.psnr
    monkeypatch.setattr(eval_command, "psnr", lambda a, b: calls.append(1) or real(a, b))
    assert main(["eval", str(run), "--images", "--max-views", "2"]) == 0
    assert len(calls) == 2  # it was 4: once per view, then again for the mean


def test_eval_images_scores_the_object_inside_the_masks(run, tmp_path, monkeypatch):
    """The synthetic capture has masks: each view and the mean get the PSNR inside them, the
    one `psnr_inside` gives for that view's render and photo."""
    import neuralsurf.commands.eval as eval_command

    seen = []
    real = eval_command.psnr_inside
    monkeypatch.setattr(
        eval_command, "psnr_inside", lambda a, b, m: seen.append(real(a, b, m)) or seen[-1]
    )
    out = tmp_path / "images.json"
    assert main(["eval", str(run), "--images", "--max-views", "2", "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    assert [row["psnr_object"] for row in record["per_view"]] == seen and len(seen) == 2
    assert record["psnr_object"] == pytest.approx(sum(seen) / 2)
    assert all(row["psnr_object"] != row["psnr"] for row in record["per_view"])


def test_render_never_reaches_the_trainer(run, tmp_path):
    """``render`` opens a run through :mod:`neuralsurf.run` (the settings, the checkpoint, the
    model at its last step): no module of ``train/`` is loaded, not even its package."""
    out = tmp_path / "views"
    argv = ["render", str(run), "--max-views", "1", "--what", "rgb", "-o", str(out)]
    code = f"""
import argparse, sys
import neuralsurf.commands.render as render
p = argparse.ArgumentParser()
render.add_parser(p.add_subparsers())
args = p.parse_args({argv!r})
assert args.func(args) == 0
print("loaded:", " ".join(sorted(m for m in sys.modules if m.startswith("neuralsurf."))))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert len(list(out.glob("*_rgb.png"))) == 1
    (line,) = [line for line in proc.stdout.splitlines() if line.startswith("loaded:")]
    loaded = set(line.split()[1:])
    assert {"neuralsurf.run", "neuralsurf.checkpoint", "neuralsurf.settings.config"} <= loaded
    assert not [m for m in loaded if m.startswith("neuralsurf.train")], loaded


def test_eval_images_of_a_capture_smaller_than_the_ssim_window(tmp_path, capsys):
    """SSIM's 11-pixel window does not fit 8-pixel images: no SSIM (said, and null in the
    JSON), the PSNR as always, and no traceback."""
    folder = tmp_path / "run"
    Trainer(tiny_config(2), DataSpec("synthetic:torus?views=9&size=8"), folder).fit(progress=False)
    out = tmp_path / "images.json"
    assert main(["eval", str(folder), "--images", "--max-views", "2", "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["ssim"] is None and [row["ssim"] for row in record["per_view"]] == [None] * 2
    assert all(row["psnr"] > 0 for row in record["per_view"])
    assert "SSIM n/a" in capsys.readouterr().out
