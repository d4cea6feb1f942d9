"""Multi-process training with torchrun and the gloo backend, on CPU.

Two processes each render half of a step's rays; DDP averages their gradients. They must end
with identical parameters, equal to one process rendering all the rays, and a 2-process
checkpoint must resume in one process.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from tiny import DDP_SCENE, ddp_config, tiny_args

from neuralsurf.checkpoint import load_checkpoint
from neuralsurf.cli import main
from neuralsurf.data.spec import DataSpec
from neuralsurf.mesh import load_mesh
from neuralsurf.train.trainer import Trainer

WORKER = Path(__file__).with_name("ddp_worker.py")
STEPS = 6


def torchrun(nproc: int, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK")}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    cmd += [f"--nproc_per_node={nproc}", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def assert_close(a: dict, b: dict, rtol: float) -> None:
    """Every tensor equal up to ``rtol`` in norm: summing two halves of a batch rounds
    differently from summing it whole, and Adam's tiny eps lets the rounding grow slowly."""
    assert a.keys() == b.keys()
    for name in a:
        x, y = a[name].double(), b[name].double()
        rel = (x - y).norm().item() / max(x.norm().item(), 1e-12)
        assert rel <= rtol, f"{name}: relative difference {rel:.3g}"


def test_two_processes_match_one_and_resume_on_one(tmp_path):
    run2 = tmp_path / "run2"
    torchrun(2, str(WORKER), str(run2), str(tmp_path), str(STEPS))
    rank0 = torch.load(tmp_path / "rank0.pt")
    rank1 = torch.load(tmp_path / "rank1.pt")
    # (a) DDP keeps the processes in lockstep: bit-identical parameters.
    for name in rank0:
        assert torch.equal(rank0[name], rank1[name]), name
    assert load_checkpoint(run2 / "checkpoint.pt")["world"] == 2

    # (b) One process with the same total batch: the same steps up to float rounding.
    single = Trainer(ddp_config(STEPS), DataSpec(DDP_SCENE), tmp_path / "run1")
    single.fit(progress=False)
    assert_close(single.model.state_dict(), rank0, rtol=1e-4)
    log1 = (tmp_path / "run1" / "log.jsonl").read_text().splitlines()
    log2 = (run2 / "log.jsonl").read_text().splitlines()
    assert len(log1) == len(log2) == STEPS  # rank 0 alone wrote the log

    # (c) The 2-process checkpoint resumes in one process, and continuing to 2k steps gives
    # what one process gets in 2k steps.
    resumed = Trainer.resume(run2)
    assert resumed.step == STEPS
    resumed.cfg.schedule.iterations = 2 * STEPS
    resumed.fit(progress=False)
    straight = Trainer(ddp_config(2 * STEPS), DataSpec(DDP_SCENE), tmp_path / "run1b")
    straight.fit(progress=False)
    assert_close(straight.model.state_dict(), resumed.model.state_dict(), rtol=1e-3)
    assert all(torch.isfinite(p).all() for p in resumed.model.parameters())


def test_cli_nproc_launches_torchrun_and_rank0_writes(tmp_path, capfd):
    run = tmp_path / "run"
    args = ["fit", DDP_SCENE, "-o", str(run), "--iterations", "4", "--nproc", "2", "--quiet"]
    args += tiny_args("mesh_block=8")
    assert main(args) == 0
    out = capfd.readouterr().out
    assert "training on 2 processes (cpu): 64 rays per step in all, 32 per process" in out
    assert out.count("completed at step 4") == 1 and out.count("wrote ") == 1
    assert (run / "mesh.ply").read_bytes().startswith(b"ply")
    steps = [line for line in (run / "log.jsonl").read_text().splitlines() if '"loss"' in line]
    assert len(steps) == 4
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 4
    # Both processes marched half of the blocks each and rank 0 welded them: the same mesh
    # as one process extracting all blocks.
    single = tmp_path / "single.ply"
    assert main(["mesh", str(run), "--colors", "--block", "8", "-o", str(single)]) == 0
    split, whole = load_mesh(run / "mesh.ply"), load_mesh(single)
    assert len(whole.faces) > 0
    assert set(map(tuple, split.faces.tolist())) == set(map(tuple, whole.faces.tolist()))
    np.testing.assert_allclose(split.vertices, whole.vertices, atol=1e-6)
