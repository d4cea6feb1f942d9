"""The Triton hash-grid kernels: parity with the reference under Triton's CPU interpreter, and
the fallback to the reference where they cannot run.

The parity checks live in tests/triton_parity.py and run in a subprocess with
``TRITON_INTERPRET=1``, which must be set before the kernels are defined (this process may
already have imported Triton). On a GPU the same script runs compiled:
``python tests/triton_parity.py --device cuda`` (bench/gpu_check.sh).
"""

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import torch

from neuralsurf.encoding import triton as triton_encoding
from neuralsurf.encoding.hashgrid import HashGrid, HashGridConfig, hash_encode
from neuralsurf.settings.config import apply_overrides
from neuralsurf.settings.presets import preset

PARITY = Path(__file__).with_name("triton_parity.py")


def test_kernels_match_the_reference_under_the_interpreter():
    env = {**os.environ, "TRITON_INTERPRET": "1"}
    proc = subprocess.run(
        [sys.executable, str(PARITY), "--device", "cpu"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    report = proc.stdout + proc.stderr
    assert proc.returncode == 0, report
    passed = re.search(r"(\d+) of (\d+) checks passed on cpu", proc.stdout)
    assert passed and passed[1] == passed[2] and int(passed[2]) >= 20, report


def test_triton_backend_falls_back_to_the_reference_with_one_warning(monkeypatch):
    # Triton missing: the import of the kernels fails, as it would on a machine without it.
    monkeypatch.setitem(sys.modules, "triton", None)
    monkeypatch.delitem(sys.modules, "neuralsurf.encoding.triton_kernels", raising=False)
    monkeypatch.setattr(triton_encoding, "_kernels", None)
    monkeypatch.setattr(triton_encoding, "_usable", {})
    grid = HashGrid(HashGridConfig(3, 2, 10, 4, 16, backend="triton"))
    x = torch.rand(9, 3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        outs = [grid(x), grid(x)]
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1 and "Triton hash-grid kernel cannot run on cpu" in messages[0]
    ref = hash_encode(x, grid.table, grid.resolutions, grid.dense, grid.offsets)
    for out in outs:
        torch.testing.assert_close(out, ref, rtol=0, atol=0)


def test_triton_is_a_backend_setting():
    cfg = apply_overrides(preset("neuralangelo-fast"), ["model.sdf.grid.backend=triton"])
    assert cfg.model.sdf.grid.backend == "triton"
