"""Multi-process scaling: it/s and rays/s of ``neuralsurf fit`` with 1, 2, ... processes.

    python bench/scaling.py [--nproc 1,2] [--data synthetic:torus?views=32&size=64] \
        [--preset neuralangelo-fast] [--iterations 120] [--skip 40] [--device cpu] \
        [--set key=value ...] [--json out.json]

Each run trains ``--iterations`` steps with the same effective batch (``rays_per_step`` in
all, split over the processes); it/s is measured from the training log after ``--skip``
warm-up steps. On CPU the processes share the machine's cores (torch threads = cores /
processes), so this measures the overhead of gradient synchronisation more than a speed-up;
on N GPUs each process has its own.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import children  # noqa: E402  (beside this file)


def measure(nproc: int, args: argparse.Namespace) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "neuralsurf", "fit", args.data, "-o", str(run)]
        cmd += ["--preset", args.preset, "--iterations", str(args.iterations), "--no-mesh"]
        cmd += ["--quiet", "--nproc", str(nproc), "--device", args.device]
        cmd += ["--set", "val_every=0", "--set", "checkpoint_every=0", "--set", "log_every=10"]
        for s in args.set:
            cmd += ["--set", s]
        children.check(cmd, stdout=subprocess.DEVNULL)
        rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
        cfg = json.loads((run / "config.json").read_text())
    rows = [r for r in rows if "loss" in r and r["step"] > args.skip]
    first, last = rows[0], rows[-1]
    it_s = (last["step"] - first["step"]) / (last["elapsed_s"] - first["elapsed_s"])
    return {
        "nproc": nproc,
        "rays_per_step": cfg["rays_per_step"],
        "it_per_s": it_s,
        "rays_per_s": it_s * cfg["rays_per_step"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--nproc", default="1,2")
    p.add_argument("--data", default="synthetic:torus?views=32&size=64")
    p.add_argument("--preset", default="neuralangelo-fast")
    p.add_argument("--iterations", type=int, default=120)
    p.add_argument("--skip", type=int, default=40)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--json")
    args = p.parse_args()
    results = [measure(int(n), args) for n in args.nproc.split(",")]
    base = results[0]["it_per_s"]
    print(f"{'procs':>5} {'rays/step':>9} {'it/s':>7} {'rays/s':>8} {'vs 1':>6}   ({args.device})")
    for r in results:
        print(
            f"{r['nproc']:5d} {r['rays_per_step']:9d} {r['it_per_s']:7.2f} "
            f"{r['rays_per_s']:8.0f} {r['it_per_s'] / base:6.2f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"device": args.device, "runs": results}, indent=2))


if __name__ == "__main__":
    main()
