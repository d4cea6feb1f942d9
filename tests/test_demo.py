"""``neuralsurf demo`` (the README's first command) runs end to end and scores its mesh."""

import json
import math

from neuralsurf.cli import main


def test_demo_fits_meshes_and_scores(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(
        [
            "demo",
            "-o",
            str(out),
            "--iterations",
            "8",
            "--quiet",
            "--shape",
            "sphere",  # the network starts as a sphere: its mesh is near, so scoring is quick
            "--set",
            "mesh_resolution=64",
            "--set",
            "rays_per_step=128",
            "--set",
            "val_every=100",  # the demo validates and checkpoints every quarter: not 4 times here
            "--set",
            "checkpoint_every=100",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "completed at step 8" in printed
    assert "Chamfer to the exact sphere" in printed
    metrics = json.loads((out / "metrics_geometry.json").read_text())
    assert math.isfinite(metrics["chamfer"]) and metrics["chamfer"] > 0
    assert 0.0 <= metrics["fscore"] <= 1.0
    for name in ("mesh.ply", "checkpoint.pt", "report.md", "config.json"):
        assert (out / name).is_file(), name
    # Every JSON file of the run is one document ending in a newline, whichever stage wrote it.
    written = sorted(out.glob("*.json"))
    assert {"config.json", "data.json", "metrics_geometry.json", "report.json"} <= {
        p.name for p in written
    }
    for path in written:
        text = path.read_text()
        assert text.endswith("}\n"), path.name
        json.loads(text)
