"""Sharing a training model with a viewer without slowing training beyond a budget.

The viewer hands its work on the model (one strip of a render with its colours, one chunk of
a mesh, the encoding of an image) to the training thread: ``gate.run(job)`` waits while the
trainer, after every step (``Trainer.fit``'s ``between_steps`` hook), runs the waiting jobs as
long as it has credit. The trainer earns ``share`` seconds of credit per second of training
and spends it on the jobs it runs, so the viewer takes at most about ``share`` of the
wall-clock time (plus one job of overshoot). Training and viewer never run at the same time,
and a job runs with training's own intra-op threads: no second OpenMP team beside training's
(each of its spinning workers would hold a core training needs), no copy of the weights, and
the training result does not change.

    >>> gate = StepGate(share=0.1)
    >>> gate.between_steps()  # in the trainer's hook; runs waiting jobs
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


class GateClosed(Exception):
    """Training has ended: the model is no longer the viewer's to use."""


def call(job: Callable[[], T]) -> T:
    """No gate (a finished run): the job runs at once, on the caller's thread."""
    return job()


class _Job:
    def __init__(self, fn: Callable):
        self.fn = fn
        self.done = False
        self.result = None
        self.error: BaseException | None = None


class StepGate:
    """A time-share gate between a trainer (one thread) and viewer threads.

    ``share``: the fraction of wall-clock time the viewer may take while training runs;
    ``max_credit_s``: credit saved up at most (after a long step, slow jobs do not get to run
    for long in one go).
    """

    def __init__(self, share: float, max_credit_s: float = 0.5):
        if not 0 < share < 1:
            raise ValueError(f"share must be in (0, 1), got {share}")
        self.share = share
        self.max_credit_s = max_credit_s
        self._cond = threading.Condition()
        self._jobs: deque[_Job] = deque()
        self._closed = False
        self._credit = 0.0
        self._left_at: float | None = None
        self.used_s = 0.0  # time the viewer's jobs took
        self.jobs = 0  # jobs run

    # -- viewer side --------------------------------------------------------------------------
    def run(self, fn: Callable[[], T]) -> T:
        """``fn()`` run by the trainer between steps; its result, or its exception raised
        here. Raises :class:`GateClosed` once training has ended."""
        job = _Job(fn)
        with self._cond:
            if self._closed:
                raise GateClosed
            self._jobs.append(job)
            self._cond.notify_all()
            while not job.done:
                self._cond.wait()
        if job.error is not None:
            raise job.error
        return job.result

    # -- trainer side -------------------------------------------------------------------------
    def between_steps(self) -> None:
        """Run waiting jobs while there is credit; the time since the trainer last left the
        gate (a step) earns ``share`` of itself."""
        now = time.perf_counter()
        if self._left_at is not None:
            self._credit = min(self._credit + self.share * (now - self._left_at), self.max_credit_s)
        while self._credit > 0 and (dt := self._run_one()) is not None:
            self._credit -= dt
        self._left_at = time.perf_counter()

    def serve_for(self, seconds: float) -> None:
        """While training is paused: run jobs for ``seconds``, without a budget."""
        deadline = time.perf_counter() + seconds
        while (left := deadline - time.perf_counter()) > 0:
            self._run_one(wait=left)
        self._credit = 0.0
        self._left_at = time.perf_counter()

    def _run_one(self, wait: float = 0.0) -> float | None:
        """Run the oldest waiting job (waiting up to ``wait`` s for one); its time, or None."""
        with self._cond:
            if not self._jobs and wait > 0:
                self._cond.wait(wait)
            if not self._jobs:
                return None
            job = self._jobs.popleft()
        job.error = GateClosed()  # what the viewer gets if a signal interrupts the job
        t0 = time.perf_counter()
        try:
            job.result, job.error = job.fn(), None
        except Exception as exc:  # the viewer's failure, raised on the viewer's thread
            job.error = exc
        finally:
            dt = time.perf_counter() - t0
            with self._cond:
                job.done = True
                self.used_s += dt
                self.jobs += 1
                self._cond.notify_all()
        return dt

    def close(self) -> None:
        """Training has ended: every waiting and later job gets :class:`GateClosed`."""
        with self._cond:
            self._closed = True
            for job in self._jobs:
                job.error, job.done = GateClosed(), True
            self._jobs.clear()
            self._cond.notify_all()
