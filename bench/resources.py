"""Memory and disk a run needs: peak RSS of ``fit`` and ``mesh``, checkpoint, run and mesh sizes.

    python bench/resources.py [--data ../shared/data/spot] [--preset neuralangelo-fast] \
        [--downscale 4] [--iterations 200] [--resolutions 128 256 512] \
        [--fit-downscale 2] [--fit-iterations 100] [--workdir DIR] [--json out.json]

Each figure comes from running the real command in a child process and reading that child's
own peak resident set size from ``os.wait4`` (the kernel's ``ru_maxrss``), so nothing of this
script's memory is counted. Steps:

1. ``import torch, neuralsurf.cli``: the interpreter's floor, included in every figure below.
2. ``fit`` on ``--data`` at ``--downscale`` for ``--iterations`` steps (``--no-mesh``): the run
   the mesh figures use; its checkpoint and run-folder sizes.
3. ``fit`` at ``--fit-downscale`` for ``--fit-iterations`` steps: the peak of training on
   larger images (the images are held in memory as float32, so this grows with pixels).
4. ``mesh RUN --resolution R`` for each R: peak RSS, time, faces and the PLY's size.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MB = 2**20


def run_child(argv: list[str]) -> dict:
    """Run ``argv`` and return wall time, peak RSS (MiB) and stdout, from the child's rusage."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({proc.returncode}):\n{stderr[-2000:]}")
    # Linux reports ru_maxrss in KiB, macOS in bytes.
    peak = usage.ru_maxrss / (MB if sys.platform == "darwin" else 1024)
    return {"wall_s": wall, "peak_rss_mb": peak, "stdout": stdout}


def folder_size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def neuralsurf(*args: str) -> list[str]:
    return [sys.executable, "-m", "neuralsurf", *args]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared/data/spot"))
    p.add_argument("--preset", default="neuralangelo-fast")
    p.add_argument("--downscale", type=int, default=4)
    p.add_argument("--iterations", type=int, default=200)
    p.add_argument("--resolutions", type=int, nargs="+", default=[128, 256, 512])
    p.add_argument("--fit-downscale", type=int, default=2)
    p.add_argument("--fit-iterations", type=int, default=100)
    p.add_argument("--workdir", help="keep the runs and meshes here (default: a temporary folder)")
    p.add_argument("--json", help="also write the figures to this file")
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.workdir or tmp)
        work.mkdir(parents=True, exist_ok=True)
        rows = []

        base = run_child([sys.executable, "-c", "import torch, neuralsurf.cli"])
        rows.append({"step": "import torch + neuralsurf", **base})

        def fit_row(downscale: int, iterations: int) -> tuple[Path, dict]:
            run = work / f"run_ds{downscale}"
            fit = run_child(
                neuralsurf(
                    "fit", args.data, "-o", str(run), "--preset", args.preset,
                    "--downscale", str(downscale), "--iterations", str(iterations),
                    "--no-mesh", "--quiet",
                )
            )  # fmt: skip
            return run, {
                "step": f"fit ds {downscale}, {iterations} it",
                **fit,
                "checkpoint_mb": (run / "checkpoint.pt").stat().st_size / MB,
                "run_folder_mb": folder_size(run) / MB,
            }

        run, row = fit_row(args.downscale, args.iterations)
        rows.append(row)
        rows.append(fit_row(args.fit_downscale, args.fit_iterations)[1])

        for res in args.resolutions:
            out = work / f"mesh_{res}.ply"
            m = run_child(neuralsurf("mesh", str(run), "--resolution", str(res), "-o", str(out)))
            faces = re.search(r"(\d+) faces", m["stdout"])
            rows.append(
                {
                    "step": f"mesh --resolution {res}",
                    **m,
                    "faces": int(faces.group(1)) if faces else None,
                    "mesh_mb": out.stat().st_size / MB,
                }
            )

    print(f"{args.preset} on {args.data}")
    print(f"{'step':<28}{'peak RSS':>11}{'time':>9}{'checkpoint':>12}{'run folder':>12}"
          f"{'faces':>10}{'mesh file':>11}")  # fmt: skip
    for r in rows:

        def mb(key: str, r=r) -> str:
            return f"{r[key]:.1f} MB" if key in r else "-"

        print(
            f"{r['step']:<28}{r['peak_rss_mb']:>8.0f} MB{r['wall_s']:>8.1f}s"
            f"{mb('checkpoint_mb'):>12}{mb('run_folder_mb'):>12}"
            f"{r.get('faces') or '-':>10}{mb('mesh_mb'):>11}"
        )
    if args.json:
        record = {
            "preset": args.preset,
            "data": args.data,
            "rows": [{k: v for k, v in r.items() if k != "stdout"} for r in rows],
        }
        Path(args.json).write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
