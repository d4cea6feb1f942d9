"""A benchmark stopped with SIGTERM passes it on to the ``fit`` it runs and waits for it
(``bench/children.py``): before, the benchmark died alone and its fit trained on, orphaned."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).parents[1] / "bench"

# The child: says it is ready, then on SIGTERM writes what a fit would (its checkpoint) and
# exits after a moment, as fit's handler does.
CHILD = """
import signal, sys, time
from pathlib import Path
out = Path(sys.argv[1])
def stop(signum, frame):
    time.sleep(0.5)
    out.write_text(f"saved after signal {signum}")
    sys.exit(0)
signal.signal(signal.SIGTERM, stop)
print("ready", flush=True)
while True:
    time.sleep(0.05)
"""

PARENT = """
import sys
sys.path.insert(0, sys.argv[1])
import children
children.check([sys.executable, "-c", sys.argv[2], sys.argv[3]])
print("measured", flush=True)  # a benchmark's measurement, which must not run
"""


def test_sigterm_reaches_the_child_which_finishes_before_the_parent(tmp_path):
    out = tmp_path / "checkpoint.txt"
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT, str(BENCH), CHILD, str(out)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert parent.stdout.readline().strip() == "ready"
    parent.send_signal(signal.SIGTERM)
    t0 = time.monotonic()
    rest, _ = parent.communicate(timeout=30)
    assert parent.returncode == 128 + signal.SIGTERM
    assert out.read_text() == f"saved after signal {int(signal.SIGTERM)}"  # the child saved
    assert time.monotonic() - t0 >= 0.4  # the parent waited for it
    assert "measured" not in rest and "stopped by signal" in rest


def test_a_failing_child_stops_the_benchmark_with_its_status(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", PARENT, str(BENCH), "import sys; sys.exit(3)", "x"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1 and "failed with exit status 3" in proc.stderr
    assert "measured" not in proc.stdout
