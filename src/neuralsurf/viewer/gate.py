"""Sharing a training model with a viewer thread without slowing training beyond a budget.

The trainer calls :meth:`StepGate.between_steps` after every step (``Trainer.fit``'s
``between_steps`` hook, run while no step runs). The viewer thread wraps every use of the
model (one strip of a render, one chunk of a mesh) in ``with gate.slice():``, which waits
until the trainer is between steps and has credit: the trainer earns ``share`` seconds of
credit per second of training and spends it on the slices it lets through, so the viewer
takes at most about ``share`` of the wall-clock time (plus one slice of overshoot). Training
and viewer never run at the same time: no copy of the weights, no contention for the cores,
and the training result does not change.

    >>> gate = StepGate(share=0.1)
    >>> gate.between_steps()  # in the trainer's hook; lets waiting slices through
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager


class GateClosed(Exception):
    """Training has ended: the model is no longer the viewer's to use."""


class StepGate:
    """A time-share gate between a trainer (one thread) and viewer threads.

    ``share``: the fraction of wall-clock time the viewer may take while training runs;
    ``max_credit_s``: credit saved up at most (after a long step, a slow render does not get
    to run for long in one go).
    """

    def __init__(self, share: float, max_credit_s: float = 0.5):
        if not 0 < share < 1:
            raise ValueError(f"share must be in (0, 1), got {share}")
        self.share = share
        self.max_credit_s = max_credit_s
        self._cond = threading.Condition()
        self._open = False
        self._busy = False
        self._closed = False
        self._waiting = 0
        self._started = 0
        self._credit = 0.0
        self._left_at: float | None = None
        self.used_s = 0.0  # time the viewer held the model
        self.slices = 0

    # -- viewer side --------------------------------------------------------------------------
    @contextmanager
    def slice(self):
        """Hold the model for one short piece of work; raises :class:`GateClosed` once
        training has ended."""
        with self._cond:
            self._waiting += 1
            self._cond.notify_all()
            try:
                while not (self._closed or (self._open and not self._busy)):
                    self._cond.wait()
            finally:
                self._waiting -= 1
            if self._closed:
                raise GateClosed
            self._busy = True
            self._started += 1
            self._cond.notify_all()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            with self._cond:
                self._busy = False
                self._credit -= dt
                self.used_s += dt
                self.slices += 1
                self._cond.notify_all()

    # -- trainer side -------------------------------------------------------------------------
    def between_steps(self) -> None:
        """Let waiting slices through while there is credit; the time since the trainer last
        left the gate (a step) earns ``share`` of itself."""
        now = time.perf_counter()
        with self._cond:
            if self._left_at is not None:
                self._credit = min(
                    self._credit + self.share * (now - self._left_at), self.max_credit_s
                )
            while self._waiting and self._credit > 0 and not self._closed:
                self._serve_one()
            self._open = False
        self._left_at = time.perf_counter()

    def serve_for(self, seconds: float) -> None:
        """While training is paused: let slices through for ``seconds``, without a budget."""
        deadline = time.perf_counter() + seconds
        with self._cond:
            self._open = True
            self._cond.notify_all()
            while not self._closed:
                left = deadline - time.perf_counter()
                if left <= 0 and not self._busy:
                    break
                self._cond.wait(max(left, 0.01) if not self._busy else None)
            self._open = False
            self._credit = 0.0
        self._left_at = time.perf_counter()

    def _serve_one(self) -> None:
        started = self._started
        self._open = True
        self._cond.notify_all()
        while self._started == started and self._waiting and not self._closed:
            self._cond.wait()
        self._open = False
        while self._busy:
            self._cond.wait()

    def close(self) -> None:
        """Training has ended: wait for a running slice, refuse every later one."""
        with self._cond:
            self._closed = True
            self._open = False
            self._cond.notify_all()
            while self._busy:
                self._cond.wait()
