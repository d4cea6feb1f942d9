"""The fault policy on its own: skip, roll back with a lower learning rate, give up."""

from __future__ import annotations

import pytest

from neuralsurf.errors import NeuralsurfError
from neuralsurf.train.faults import FaultPolicy


def test_skips_then_rolls_back_then_gives_up():
    policy = FaultPolicy(patience=2, lr_factor=0.5, max_rollbacks=1)
    rows, texts, backs = [], [], []

    def warn(row: dict, text: str) -> None:
        rows.append(row)
        texts.append(text)

    def roll_back() -> int:
        backs.append(1)
        return 4

    def step(n: int, fault: bool) -> bool:
        return policy.after_step(n, fault, roll_back, warn)

    assert step(5, False) is False
    assert step(6, True) is True and not backs  # skipped, one in a row
    assert step(7, False) is False  # a good step resets the count
    assert step(8, True) and step(9, True)  # two in a row: roll back
    assert backs == [1] and policy.lr_scale == 0.5 and policy.rollbacks == 1
    assert rows[-1] == {"step": 4, "rollback_from": 9, "lr_scale": 0.5}
    assert texts[-1] == "rolled back from step 9 to the checkpoint of step 4; learning rate x0.5"
    assert texts[0] == "step 6: non-finite loss or gradient, step skipped (1 in a row)"
    assert step(5, True)
    with pytest.raises(NeuralsurfError, match="keeps producing non-finite values"):
        step(6, True)
    assert backs == [1]


def test_the_checkpoint_keeps_the_scale_and_the_count():
    policy = FaultPolicy(patience=1, lr_factor=0.25, max_rollbacks=3)
    policy.after_step(3, True, lambda: 0, lambda row, text: None)
    again = FaultPolicy(patience=1, lr_factor=0.25, max_rollbacks=3)
    again.restore(policy.state())
    assert (again.lr_scale, again.rollbacks) == (0.25, 1)
    assert FaultPolicy(1, 0.5, 1).state() == {"lr_scale": 1.0, "rollbacks": 0}
