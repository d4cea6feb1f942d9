"""The neuralsurf CPU extension (C++/OpenMP), built on first use and cached; and what uses
it beyond the hash grid: flushing float32 denormals in every compute thread.

The extension (``csrc/``) is compiled with ``torch.utils.cpp_extension.load`` into PyTorch's
extension cache (``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``), so only
the first run pays the ~1 minute build. When no compiler is available its callers fall back
to pure PyTorch after one warning.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import torch

SOURCES = [
    Path(__file__).parent / "csrc" / name
    for name in ("module.cpp", "hashgrid_cpu.cpp", "denormals.cpp")
]
_module = None
_failed: str | None = None


def load_extension():
    """The compiled module, or None (after one warning) when it cannot be built."""
    global _module, _failed
    if _module is not None or _failed is not None:
        return _module
    try:
        from torch.utils.cpp_extension import load

        _module = load(
            name="neuralsurf_cpu",
            sources=[str(s) for s in SOURCES],
            extra_cflags=["-O3", "-fopenmp"],
            extra_ldflags=["-fopenmp"],
            verbose=os.environ.get("NEURALSURF_BUILD_VERBOSE") == "1",
        )
    except Exception as exc:  # noqa: BLE001 - any build failure means: use pure PyTorch
        _failed = str(exc).strip().splitlines()[-1] if str(exc).strip() else repr(exc)
        warnings.warn(
            f"neuralsurf: the C++ CPU extension could not be built ({_failed}); "
            "using the pure-PyTorch hash grid (slower)",
            RuntimeWarning,
            stacklevel=2,
        )
    return _module


def flush_denormals() -> bool:
    """Treat float32 denormals (|x| < 1.2e-38) as zero, in this thread and in PyTorch's
    intra-op threads, for the rest of the process. Returns whether the CPU supports it.

    Softplus with beta = 100 (the SDF network's activation) turns every pre-activation below
    about -0.87 into denormals, which x86 CPUs compute 10-100x slower: on a trained SDF, 22 %
    of a CPU training step. Values that small change nothing in an SDF, a colour or a loss.
    Without the extension only this thread is set, and the intra-op threads created after it
    (they inherit the flags)."""
    ext = load_extension()
    if ext is not None:
        return bool(ext.flush_denormals(True))
    return torch.set_flush_denormal(True)
