"""The benchmarks' subprocesses (``neuralsurf fit``, Blender): a benchmark stopped with
SIGTERM or Ctrl-C passes the signal on to the command it is running and waits for it, so a
``fit`` saves its checkpoint and exits instead of training on, orphaned, after the benchmark
is gone (its parent's default SIGTERM ended the benchmark alone)."""

from __future__ import annotations

import signal
import subprocess
import sys


def run(cmd: list[str], **popen) -> int:
    """Run ``cmd`` to its end and return its exit status; when this process gets SIGTERM or
    SIGINT meanwhile, ``cmd`` gets it too, and once it has ended this process exits with
    128 + the signal's number."""
    got: list[int] = []
    proc = subprocess.Popen(cmd, **popen)

    def pass_on(signum, _frame) -> None:
        got.append(signum)
        if proc.poll() is None:
            proc.send_signal(signum)

    handled = (signal.SIGTERM, signal.SIGINT)
    before = {s: signal.signal(s, pass_on) for s in handled}
    try:
        status = proc.wait()
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)
    if got:
        print(f"{cmd[0]}: stopped by signal {got[0]}; it exited with status {status}", flush=True)
        sys.exit(128 + got[0])
    return status


def check(cmd: list[str], **popen) -> None:
    """:func:`run`, stopping this process with the command's status when it fails."""
    if (status := run(cmd, **popen)) != 0:
        sys.exit(f"{' '.join(cmd[:4])} ... failed with exit status {status}")
