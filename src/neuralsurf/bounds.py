"""Bounds of numeric settings, declared with the field they bound and checked in one place.

``levels: int = setting(16, 1, 32)`` is a dataclass field whose metadata holds its range;
:func:`check_bounds` walks a (nested) config and refuses the first value outside its range,
and any float that is not finite, naming the setting. Configs are checked wherever one is
built: from ``--set`` overrides, on resume, when a finished run is opened.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from neuralsurf.errors import NeuralsurfError


@dataclass(frozen=True)
class Bounds:
    lo: float | None = None
    hi: float | None = None
    open_lo: bool = False  # lo itself is not allowed

    def describe(self) -> str:
        if self.hi is None:
            return f"{'above' if self.open_lo else 'at least'} {self.lo:g}"
        if self.lo is None:
            return f"at most {self.hi:g}"
        return f"in {'(' if self.open_lo else '['}{self.lo:g}, {self.hi:g}]"

    def holds(self, v: float) -> bool:
        if self.lo is not None and (v <= self.lo if self.open_lo else v < self.lo):
            return False
        return self.hi is None or v <= self.hi


def setting(default: Any, lo: float | None = None, hi: float | None = None, *, open_lo=False):
    """A dataclass field with a default and a range (applied to each item of a tuple)."""
    return dataclasses.field(default=default, metadata={"bounds": Bounds(lo, hi, open_lo)})


def check_bounds(cfg: Any, prefix: str = "") -> None:
    """Raise :class:`NeuralsurfError` for the first setting of ``cfg`` out of its range or
    not finite."""
    for f in dataclasses.fields(cfg):
        value, name = getattr(cfg, f.name), prefix + f.name
        if dataclasses.is_dataclass(value):
            check_bounds(value, name + ".")
            continue
        for v in value if isinstance(value, tuple) else (value,):
            if isinstance(v, bool) or not isinstance(v, int | float):
                continue
            if isinstance(v, float) and not math.isfinite(v):
                raise NeuralsurfError(f"setting '{name}' must be a finite number, got {v}")
            bounds = f.metadata.get("bounds")
            if bounds is not None and not bounds.holds(v):
                raise NeuralsurfError(f"setting '{name}' must be {bounds.describe()}, got {v}")
