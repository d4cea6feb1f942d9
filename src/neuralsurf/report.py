"""The run report: ``RUN/report.md`` and ``RUN/report.json``, what a user opens first.

It gathers the settings, the loss and PSNR curves (``report_curves.png``), thumbnails of the
latest validation render and of any renders, mesh statistics, and every metrics file a
command wrote into the run (``metrics_*.json``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from neuralsurf.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text
from neuralsurf.mesh.bake import PREVIEW as TEXTURE_PREVIEW

METRICS_GLOB = "metrics_*.json"
LOG = "log.jsonl"  # one JSON object per logged step or event, written by training
FINAL = ("loss", "rgb_l1", "eikonal", "curvature", "psnr", "inv_s", "it_per_s", "rays_per_s")


def log_rows(path: Path) -> list[dict]:
    """The JSON objects of a ``log.jsonl`` (a line torn by a kill is skipped: the rest of the
    log is still good)."""
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict):
            rows.append(row)
    return rows


def _json_file(path: Path) -> dict:
    """A JSON object written into the run, or {} where it is missing or unreadable."""
    try:
        value = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return value if isinstance(value, dict) else {}


def plot_curves(train: list[dict], val: list[dict], path: Path) -> bool:
    if not train:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["step"] for r in train])
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    for ax, keys in zip(axes[:2], (("loss", "rgb_l1"), ("eikonal", "curvature")), strict=True):
        for key in keys:
            ax.plot(steps, [r[key] for r in train], label=key)
        ax.set_yscale("log")
    ax = axes[2]
    ax.plot(steps, [r["psnr"] for r in train], label="train batch", alpha=0.6)
    if val:
        ax.plot([r["step"] for r in val], [r["val_psnr"] for r in val], "o-", label="held-out view")
    for ax, title in zip(axes, ("loss", "regularisers", "PSNR (dB)"), strict=True):
        ax.set_xlabel("step")
        ax.set_title(title)
        ax.legend()
    fig.tight_layout()
    atomic_write_bytes(path, lambda f: fig.savefig(f, format="png", dpi=90))
    plt.close(fig)
    return True


def mesh_stats(path: Path) -> dict | None:
    if not path.is_file():
        return None
    import trimesh

    m = trimesh.load(path, process=False, force="mesh")
    return {
        "file": path.name,
        "vertices": int(len(m.vertices)),
        "faces": int(len(m.faces)),
        "watertight": bool(m.is_watertight),
        "components": int(len(m.split(only_watertight=False)))
        if len(m.faces) < 2_000_000
        else None,
        "extent": [float(v) for v in np.ptp(m.vertices, axis=0)],
        "area": float(m.area),
    }


def write_report(run_dir: Path) -> Path:
    """(Re)write the report of a run folder; returns the path of ``report.md``."""
    run_dir = Path(run_dir)
    rows = log_rows(run_dir / LOG)
    # Training and validation rows; fault, roll-back and warning rows are events, not points.
    train, val = [r for r in rows if "loss" in r], [r for r in rows if "val_psnr" in r]
    cfg, data = _json_file(run_dir / "config.json"), _json_file(run_dir / "data.json")
    has_plot = plot_curves(train, val, run_dir / "report_curves.png")
    mesh = mesh_stats(run_dir / "mesh.ply")
    metrics = {p.stem.removeprefix("metrics_"): _json_file(p) for p in run_dir.glob(METRICS_GLOB)}
    metrics = {name: m for name, m in sorted(metrics.items()) if m}
    val_images = sorted((run_dir / "val").glob("*.png"))  # no folder: no files
    renders = sorted((run_dir / "render").glob("*_rgb.png"))[:3]
    last = train[-1] if train else {}
    summary = {
        "data": data,
        "preset": cfg.get("preset"),
        "steps": last.get("step"),
        "elapsed_s": last.get("elapsed_s"),
        "final": {k: last.get(k) for k in FINAL},
        "val_psnr": [(r["step"], r["val_psnr"]) for r in val],
        "mesh": mesh,
        "metrics": metrics,
        "config": cfg,
    }
    atomic_write_json(run_dir / "report.json", summary)
    lines = [f"# neuralsurf run `{run_dir.name}`", ""]
    lines += [f"- data: `{data.get('path', '?')}`", f"- preset: `{cfg.get('preset', '?')}`"]
    if last:
        lines += [
            f"- trained {last['step']} steps in {last.get('elapsed_s', 0) / 60:.1f} min "
            f"({last.get('it_per_s', 0):.2f} it/s, {last.get('rays_per_s', 0):.0f} rays/s "
            "at the end)",
            f"- final batch loss {last['loss']:.4f}, PSNR {last.get('psnr', float('nan')):.2f} "
            f"dB, sharpness inv_s {last.get('inv_s', float('nan')):.0f}",
        ]
    lines += [f"- {r['note']}" for r in rows if "note" in r]
    lines += [f"- **warning**: {r['warning']}" for r in rows if "warning" in r]
    if val:
        lines.append(f"- held-out view PSNR {val[-1]['val_psnr']:.2f} dB at step {val[-1]['step']}")
    lines.append("")
    if has_plot:
        lines += ["## Curves", "", "![curves](report_curves.png)", ""]
    if val_images:
        rel = val_images[-1].relative_to(run_dir)
        lines += [
            "## Latest validation render",
            "",
            "ground truth | rgb | normals | depth",
            "",
            f"![validation]({rel})",
            "",
        ]
    if renders:
        lines += ["## Renders", ""] + [f"![{p.stem}]({p.relative_to(run_dir)})" for p in renders]
        lines.append("")
    if mesh:
        lines += [
            "## Mesh",
            "",
            "| file | vertices | faces | watertight | components | extent (world) |",
            "|---|---|---|---|---|---|",
            f"| {mesh['file']} | {mesh['vertices']} | {mesh['faces']} | {mesh['watertight']} "
            f"| {mesh['components']} | {' x '.join(f'{v:.3g}' for v in mesh['extent'])} |",
            "",
        ]
    if (run_dir / TEXTURE_PREVIEW).is_file():
        lines += [
            "## Textured mesh",
            "",
            "held-out photo | `mesh.glb` drawn from its camera (z-buffer, bilinear texture, "
            "no lighting)",
            "",
            f"![textured mesh]({TEXTURE_PREVIEW})",
            "",
        ]
    for name, m in metrics.items():
        lines += [f"## Metrics: {name}", "", "| metric | value |", "|---|---|"]
        lines += [f"| {k} | {v:.6g} |" for k, v in m.items() if isinstance(v, int | float)]
        lines.append("")
    lines += ["## Settings", "", "```json", json.dumps(cfg, indent=2), "```", ""]
    atomic_write_text(run_dir / "report.md", "\n".join(lines))
    return run_dir / "report.md"
