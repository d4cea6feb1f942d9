"""The run report: written from whatever a run folder holds, never failing on a torn file."""

from __future__ import annotations

import json

from neuralsurf.report import write_report


def test_the_report_leaves_out_what_is_missing_or_unreadable(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    losses = {"loss": 0.5, "rgb_l1": 0.4, "eikonal": 0.1, "curvature": 0.01, "psnr": 20.0}
    rows = [
        {"step": 5, **losses, "elapsed_s": 1.5, "it_per_s": 3.3},
        {"step": 10, **losses, "elapsed_s": 3.0, "it_per_s": 3.3},
        {"step": 10, "val_psnr": 18.5},
    ]
    (run / "log.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n{torn")
    (run / "config.json").write_text('{"preset": "neuralangelo-fa')  # killed mid-write
    (run / "metrics_geometry.json").write_text(json.dumps({"chamfer": 0.002}))
    (run / "metrics_images.json").write_text("[1, 2")
    report = write_report(run).read_text()
    assert "trained 10 steps" in report and "held-out view PSNR 18.50 dB" in report
    assert "## Metrics: geometry" in report and "| chamfer | 0.002 |" in report
    assert "Metrics: images" not in report
    summary = json.loads((run / "report.json").read_text())
    assert summary["config"] == {} and summary["preset"] is None
    assert set(summary["metrics"]) == {"geometry"}
