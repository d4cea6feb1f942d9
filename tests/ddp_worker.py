"""Run by test_distributed.py under torchrun: train a tiny run, then save this process's
parameters as OUT/rank{R}.pt.

    python -m torch.distributed.run --standalone --nproc_per_node N tests/ddp_worker.py \
        RUN OUT ITERATIONS
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from tiny import DDP_SCENE, ddp_config

from neuralsurf import distributed
from neuralsurf.data.spec import DataSpec
from neuralsurf.train.trainer import Trainer


def main() -> None:
    run, out, iterations = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    trainer = Trainer(ddp_config(iterations), DataSpec(DDP_SCENE), run)
    trainer.fit(progress=False)
    torch.save(trainer.model.state_dict(), out / f"rank{trainer.group.rank}.pt")
    distributed.shutdown(together=True)  # a rank tearing gloo down early can abort the other


if __name__ == "__main__":
    main()
