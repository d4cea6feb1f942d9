"""Chunked evaluation whose chunk size halves when the GPU runs out of memory.

Rendering a view and extracting a mesh evaluate the network on far more rays or points than
fit in memory at once, so they go chunk by chunk. A chunk size that fits one GPU can exhaust a
smaller one (or one shared with another job): instead of failing after minutes of work, the
chunk that ran out of memory is retried at half the size, with one message each time, until it
fits or a chunk of ``minimum`` still fails.

    >>> chunks = Chunks(4, "points")
    >>> chunks.map(lambda start, stop: list(range(start, stop)), 10)
    [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TypeVar

import torch

from neuralsurf.errors import NeuralsurfError

T = TypeVar("T")


class Chunks:
    """A chunk size, in ``unit`` (e.g. "rays"), that shrinks on out-of-memory and stays shrunk,
    so one object can serve many calls (every view of a render, every block of a mesh)."""

    def __init__(self, size: int, unit: str, minimum: int = 1):
        if size < 1 or minimum < 1:
            raise ValueError(f"chunk size and minimum must be positive, got {size}, {minimum}")
        self.size = size
        self.unit = unit
        self.minimum = minimum

    def map(self, fn: Callable[[int, int], T], total: int) -> list[T]:
        """``[fn(start, stop), ...]`` over consecutive slices covering ``range(total)``, each at
        most ``size`` long. ``fn`` must have no side effects that a retry would repeat."""
        out = []
        start = 0
        while start < total:
            stop = min(start + self.size, total)
            try:
                out.append(fn(start, stop))
                start = stop
                continue
            except torch.cuda.OutOfMemoryError:
                pass
            # Outside the except block: the traceback (and the tensors it holds) is released
            # before the cache is emptied.
            self._shrink(stop - start)
        return out

    def _shrink(self, failed: int) -> None:
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        if failed <= self.minimum:
            raise NeuralsurfError(
                f"out of GPU memory even with {failed} {self.unit} at a time: free GPU memory "
                "(is another process using it?) or run with --device cpu"
            )
        self.size = max(self.minimum, failed // 2)
        print(
            f"neuralsurf: out of GPU memory on {failed} {self.unit} at a time; "
            f"retrying with {self.size}",
            file=sys.stderr,
            flush=True,
        )
