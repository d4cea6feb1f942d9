"""What training does about a step whose loss or gradient is not finite.

Such a step is skipped (the trainer leaves the parameters untouched) and logged; after
``fault_patience`` of them in a row, training rolls back to the last checkpoint with the
learning rate times ``fault_lr_factor``; after ``fault_max_rollbacks`` roll-backs it gives up
with an error. The trainer asks :func:`non_finite` and calls :meth:`FaultPolicy.after_step`
once per step.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch

from neuralsurf.distributed import Group
from neuralsurf.errors import NeuralsurfError


def non_finite(
    loss: torch.Tensor, parameters: Iterable[torch.nn.Parameter], group: Group, device
) -> bool:
    """Whether the loss or any gradient is NaN/inf, on any process."""
    grads = [p.grad for p in parameters if p.grad is not None]
    norms = torch._foreach_norm(grads) if grads else []
    bad = not bool(torch.isfinite(torch.stack([loss.detach(), *norms])).all())
    return group.sum([float(bad)], device)[0] > 0


class FaultPolicy:
    """Skip, roll back, give up; holds the learning-rate scale and the roll-back count a
    checkpoint keeps (``lr_scale``, ``rollbacks``)."""

    def __init__(self, patience: int, lr_factor: float, max_rollbacks: int):
        self.patience, self.lr_factor, self.max_rollbacks = patience, lr_factor, max_rollbacks
        self.lr_scale = 1.0
        self.rollbacks = 0
        self.in_a_row = 0

    def state(self) -> dict:
        return {"lr_scale": self.lr_scale, "rollbacks": self.rollbacks}

    def restore(self, state: dict) -> None:
        self.lr_scale = float(state.get("lr_scale", 1.0))
        self.rollbacks = int(state.get("rollbacks", 0))

    def after_step(
        self,
        step: int,
        fault: bool,
        roll_back: Callable[[], int],
        warn: Callable[[dict, str], None],
    ) -> bool:
        """Handle step ``step``'s outcome; True when it was a fault (the step counts for
        nothing). ``roll_back`` restores the last checkpoint and returns its step; ``warn``
        writes a row of ``log.jsonl`` and prints a warning (:meth:`RunFolder.warn`)."""
        if not fault:
            self.in_a_row = 0
            return False
        self.in_a_row += 1
        warn(
            {"step": step, "fault": "non-finite loss or gradient", "run": self.in_a_row},
            f"step {step}: non-finite loss or gradient, step skipped ({self.in_a_row} in a row)",
        )
        if self.in_a_row < self.patience:
            return True
        if self.rollbacks >= self.max_rollbacks:
            raise NeuralsurfError(
                f"training keeps producing non-finite values (step {step}, after "
                f"{self.rollbacks} roll-backs to the last checkpoint with a lower learning "
                "rate): the data or the settings are broken"
            )
        back_to = roll_back()
        self.lr_scale *= self.lr_factor
        self.rollbacks += 1
        self.in_a_row = 0
        warn(
            {"step": back_to, "rollback_from": step, "lr_scale": self.lr_scale},
            f"rolled back from step {step} to the checkpoint of step {back_to}; learning rate "
            f"x{self.lr_scale:g}",
        )
        return True
