"""A CPU training gives cores back to other work on the machine, and takes them again."""

from __future__ import annotations

import torch

from neuralsurf.cores import available_cores
from neuralsurf.train.threads import ThreadShare, machine_busy_seconds, threads_for


def write_stat(path, busy_ticks: int, cores: int) -> None:
    lines = [f"cpu  {busy_ticks} 0 0 1000 0 0 0 0 0 0"]
    lines += [f"cpu{i} 0 0 0 0 0 0 0 0 0 0" for i in range(cores)]
    path.write_text("\n".join(lines + ["intr 0"]) + "\n")


def test_threads_for_leaves_the_busy_cores_to_the_others():
    assert threads_for(2, 0.0, 2) == 2
    assert threads_for(2, 0.3, 2) == 2
    assert threads_for(2, 1.0, 2) == 1
    assert threads_for(2, 5.0, 2) == 1  # never fewer than one
    assert threads_for(16, 4.2, 8) == 8  # never more than asked


def test_a_larger_host_than_ours_is_not_measured(tmp_path):
    stat = tmp_path / "stat"
    write_stat(stat, 100, available_cores() + 3)
    assert machine_busy_seconds(stat) is None
    assert not ThreadShare(2, stat=stat).enabled


def test_gives_a_core_back_while_another_process_is_busy_and_takes_it_again(tmp_path):
    stat = tmp_path / "stat"
    cores = available_cores()
    write_stat(stat, 0, cores)
    before = torch.get_num_threads()
    share = ThreadShare(2, every=0.0, stat=stat)
    assert share.enabled
    try:
        busy = 0
        seen = []
        for _ in range(2):  # the others keep every core busy: two readings agree, then 1
            busy += 10**9
            write_stat(stat, busy, cores)
            seen.append(share.tick())
        assert seen == [None, 1] and torch.get_num_threads() == 1
        seen = [share.tick() for _ in range(2)]  # the machine is idle again
        assert seen == [None, 2] and torch.get_num_threads() == 2
        assert share.tick() is None  # no change, nothing to do
    finally:
        torch.set_num_threads(before)
