"""The neuralsurf CPU extension (C++/OpenMP), built on first use and cached; and the
process-wide CPU settings neuralsurf computes with (:func:`use_cpu_settings`): float32
denormals flushed in every compute thread, freed memory kept for reuse.

The extension (``csrc/``) is compiled with ``torch.utils.cpp_extension.load`` into PyTorch's
extension cache (``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``), so only
the first run pays the ~1 minute build. When no compiler is available its callers fall back
to pure PyTorch after one warning.
"""

from __future__ import annotations

import ctypes
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

SOURCES = [
    Path(__file__).parent / "csrc" / name
    for name in ("module.cpp", "hashgrid_cpu.cpp", "denormals.cpp")
]
_module = None
_failed: str | None = None
# glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4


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


def flush_denormals(on: bool = True) -> bool:
    """Treat float32 denormals (|x| < 1.2e-38) as zero, in this thread and in PyTorch's
    intra-op threads, for the rest of the process. Returns whether the CPU supports it.

    Softplus with beta = 100 (the SDF network's activation) turns every pre-activation below
    about -0.87 into denormals, which x86 CPUs compute 10-100x slower: on a trained SDF, 22 %
    of a CPU training step. Values that small change nothing in an SDF, a colour or a loss.
    Without the extension only this thread is set, and the intra-op threads created after it
    (they inherit the flags)."""
    ext = load_extension()
    if ext is not None:
        return bool(ext.flush_denormals(on))
    return torch.set_flush_denormal(on)


def keep_freed_memory() -> bool:
    """glibc: serve large blocks from the heap and keep up to 1 GiB of freed memory, for the
    rest of the process. Returns whether the C library took the settings.

    By default glibc maps every block over its threshold (at most 32 MiB) afresh and unmaps it
    when freed, so each step's large temporaries page-fault in anew (the hash table's gradient
    among them: 12 x 2^19 x 2 floats, 11 ms of faults where zeroing mapped memory takes 1 ms).
    On DTU at 400 px that was 78k faults a training step, 12 % of the CPU time in the kernel.
    Kept, they cost about 100 MB more peak memory there (1.37 -> 1.48 GB) and the steps run
    27 % faster."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (macOS, Windows)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return bool(mallopt(M_TRIM_THRESHOLD, 1 << 30)) and bool(mallopt(M_MMAP_MAX, 0))


def use_cpu_settings() -> None:
    """The process-wide settings neuralsurf computes with on a CPU: denormals flushed
    (:func:`flush_denormals`) and freed memory kept (:func:`keep_freed_memory`). The
    ``neuralsurf`` command applies them (:func:`cpu_settings`); the library never changes
    process-wide state by itself: call this before training or meshing from Python."""
    flush_denormals()
    keep_freed_memory()


@contextmanager
def cpu_settings() -> Iterator[None]:
    """:func:`use_cpu_settings` for a block; denormals are honoured again after it, so a
    program that runs a command in-process (the tests) gets its IEEE arithmetic back."""
    use_cpu_settings()
    try:
        yield
    finally:
        flush_denormals(False)
