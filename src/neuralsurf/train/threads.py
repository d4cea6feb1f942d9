"""How many intra-op threads a CPU training uses while other work shares the machine.

PyTorch's OpenMP threads spin-wait between parallel regions, which is what makes one
training fast alone (2 cores: 14 it/s with 2 threads, 9.5 with 1) and what makes two at once
slow: each process's waiting threads burn the cores the other needs (measured with
``bench/threads.py``: two 2-thread trainings at once reached 61-79 % of one alone in total,
two 1-thread trainings 204 %). Turning the spinning off (``OMP_WAIT_POLICY=PASSIVE``) costs
25 % alone. So the trainer keeps the spinning and gives threads back instead: every few
seconds :class:`ThreadShare` measures how many cores the rest of the machine is busy on
(``/proc/stat`` minus this process's own CPU time) and uses the cores that are left.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import torch

from neuralsurf.cores import available_cores

STAT = Path("/proc/stat")


def machine_busy_seconds(stat: Path = STAT) -> float | None:
    """CPU seconds every core of the machine has spent busy since boot (steal included: a
    core the hypervisor took is not ours either), or None where ``/proc/stat`` is missing or
    describes more cores than this process may run on (a container on a larger host: the
    other tenants' load is not ours to avoid)."""
    try:
        lines = stat.read_text().splitlines()
    except OSError:
        return None
    if sum(line.startswith("cpu") for line in lines) - 1 != available_cores():
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = (
        int(v) for v in lines[0].split()[1:9]
    )
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def threads_for(cores: int, others: float, most: int) -> int:
    """Threads to run with when the rest of the machine keeps ``others`` cores busy."""
    return max(1, min(most, int(cores - others + 0.5)))


class ThreadShare:
    """Adjusts ``torch.set_num_threads`` to the cores other processes leave free.

    ``tick()`` is cheap (a clock read) and is called once per training step; every
    ``every`` seconds it measures, and a new thread count is applied once two measurements
    in a row agree on it (a short burst elsewhere does not make it flip).
    """

    def __init__(self, most: int, every: float = 2.0, stat: Path = STAT):
        self.most, self.every, self.stat = most, every, stat
        self.cores = available_cores()
        self.threads = most
        self.enabled = most > 1 and machine_busy_seconds(stat) is not None
        self._wanted: int | None = None
        self._mark = self._sample() if self.enabled else None

    def _sample(self) -> tuple[float, float, float]:
        return time.monotonic(), machine_busy_seconds(self.stat) or 0.0, time.process_time()

    def tick(self) -> int | None:
        """The new thread count when it changed, else None."""
        if not self.enabled or time.monotonic() - self._mark[0] < self.every:
            return None
        now = self._sample()
        wall = now[0] - self._mark[0]
        others = max(0.0, (now[1] - self._mark[1]) - (now[2] - self._mark[2])) / wall
        self._mark = now
        wanted = threads_for(self.cores, others, self.most)
        agreed, self._wanted = wanted == self._wanted, wanted
        if not agreed or wanted == self.threads:
            return None
        self.threads = wanted
        torch.set_num_threads(wanted)
        return wanted


def training_threads(threads: int, device: torch.device, local_world: int) -> ThreadShare | None:
    """Set a training's intra-op threads: ``threads`` when given (> 0), a share of the cores
    per process under torchrun on a CPU; alone on a CPU (``threads=0``) every core, given
    back while other work keeps some busy: the returned :class:`ThreadShare` (else None)."""
    if threads > 0:
        torch.set_num_threads(threads)
        return None
    if device.type != "cpu":
        return None
    if local_world > 1:
        torch.set_num_threads(max(1, available_cores() // local_world))
        return None
    return ThreadShare(available_cores())
