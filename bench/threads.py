"""Throughput of trainings that share the machine: one alone, then N at once.

    python bench/threads.py [--copies 2] [--env OMP_WAIT_POLICY=ACTIVE] [--steps 40] \
        [-- extra bench/train_step.py arguments]

Runs ``bench/train_step.py`` once alone, then ``--copies`` of it at the same time, each with
``--env`` added to its environment, and reports every copy's it/s and their sum as a share
of the lone run's: users run a fit beside a mesh, an eval or a second scene.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

STEP = Path(__file__).with_name("train_step.py")


def run(copies: int, env: dict, steps: int, extra: list[str]) -> list[float]:
    with tempfile.TemporaryDirectory() as tmp:
        procs = []
        for i in range(copies):
            out = Path(tmp) / f"{i}.json"
            cmd = [sys.executable, str(STEP), "--steps", str(steps), "--json", str(out), *extra]
            procs.append((subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL), out))
        for p, _ in procs:
            if p.wait() != 0:
                raise SystemExit(f"train_step.py failed (exit {p.returncode})")
        return [json.loads(out.read_text())["it_per_s"] for _, out in procs]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--copies", type=int, default=2)
    p.add_argument("--env", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--json")
    p.add_argument("extra", nargs="*", help="arguments for train_step.py (after --)")
    args = p.parse_args()
    env = dict(os.environ)
    env.update(item.split("=", 1) for item in args.env)
    alone = run(1, env, args.steps, args.extra)[0]
    together = run(args.copies, env, args.steps, args.extra)
    share = sum(together) / alone
    print(
        f"env {args.env or 'default'}: alone {alone:.2f} it/s; {args.copies} at once "
        f"{', '.join(f'{v:.2f}' for v in together)} it/s: {share:.0%} of one alone in total"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"env": args.env, "alone": alone, "together": together, "share": share})
        )


if __name__ == "__main__":
    main()
