"""Why a training stops before its schedule ends: a signal (Ctrl-C, SIGTERM) or the time
budget. Every process stops at the same step, whichever saw the reason."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager

import torch

from neuralsurf.distributed import Group


class Stopping:
    def __init__(self, group: Group, device: torch.device):
        self.group, self.device = group, device
        self.signum: int | None = None

    @property
    def signalled(self) -> bool:
        """Whether a signal (Ctrl-C, SIGTERM) asked training to stop."""
        return self.signum is not None

    @contextmanager
    def catching_signals(self) -> Iterator[None]:
        """SIGINT and SIGTERM only note the request (the step in progress finishes)."""

        def note(signum, _frame) -> None:
            self.signum = signum

        old = {s: signal.signal(s, note) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    def reason(self, elapsed: float, budget: float | None, by_time: bool, step: int) -> str | None:
        """Why training stops before step ``step + 1``, if it does: ``elapsed`` seconds of
        a ``budget`` (seconds; ``by_time``: the budget is the schedule's)."""
        over = budget is not None and elapsed >= budget
        stop = self.group.sum([float(self.signalled), float(over)], self.device)
        if stop[0] > 0:
            name = signal.Signals(self.signum).name if self.signalled else "a signal"
            self.signum = self.signum or signal.SIGTERM
            return f"stopped by {name}"
        if stop[1] > 0:
            reason = f"time budget of {budget / 60.0:g} min reached"
            if by_time:
                reason += f" with the whole schedule done ({step} steps)"
            return reason
        return None
