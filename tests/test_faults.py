"""Faults: SIGKILL at random moments (also mid-checkpoint) then --resume, SIGTERM, and
non-finite losses (skipped steps, roll-back to the last checkpoint, a clear stop)."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tiny import TINY_SET, tiny_args, tiny_config

from neuralsurf.checkpoint import load_checkpoint
from neuralsurf.data.spec import DataSpec
from neuralsurf.errors import NeuralsurfError
from neuralsurf.train.trainer import Trainer

SCENE = "synthetic:sphere?views=8&size=24"
# A larger table makes every checkpoint write take a while, so kills land inside writes; one
# thread makes training bit-reproducible (multi-threaded CPU scatter-adds are not).
KILL_SET = [
    *TINY_SET,
    "model.sdf.grid.log2_table=17",
    "val_every=0",
    "checkpoint_every=2",
    "threads=1",
]
ITERATIONS = 40


def fit_process(run: Path, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "neuralsurf", "fit", "-o", str(run), "--quiet", "--no-mesh"]
    cmd += ["--iterations", str(ITERATIONS), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def logged_steps(run: Path) -> list[int]:
    path = run / "log.jsonl"
    if not path.exists():
        return []
    steps = []
    for line in path.read_text().splitlines():
        try:
            steps.append(json.loads(line)["step"])
        except (json.JSONDecodeError, KeyError):
            pass  # a line torn by the kill
    return steps


def temporaries(run: Path) -> list[Path]:
    return list(run.glob(".checkpoint.pt.*"))


def wait_for(cond, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert proc.poll() is None, f"fit ended early: {proc.communicate()[1][-2000:]}"
        assert time.monotonic() < end, "timed out"
        time.sleep(0.0005)


@pytest.mark.faults
def test_sigkill_anywhere_then_resume_loses_at_most_one_interval(tmp_path):
    rng = random.Random(1234)
    run = tmp_path / "run"
    sets = [a for item in KILL_SET for a in ("--set", item)]
    proc = fit_process(run, SCENE, *sets)
    kills = []  # (kind, logged step at the kill, checkpoint step afterwards)
    plan = ["step", "checkpoint", "step", "checkpoint", "checkpoint"]
    for kind in plan:
        start = max(logged_steps(run), default=0)
        if kind == "step":  # a random moment a few steps on
            target = start + rng.randint(1, 5)
            wait_for(lambda t=target: max(logged_steps(run), default=0) >= t, proc)
            time.sleep(rng.uniform(0, 0.05))
        else:  # while a checkpoint's temporary file is being written
            wait_for(
                lambda s=start: max(logged_steps(run), default=0) > s and temporaries(run), proc
            )
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        torn = bool(temporaries(run))
        at_kill = max(logged_steps(run), default=0)
        ckpt = load_checkpoint(run / "checkpoint.pt")  # never torn: loads
        assert at_kill - ckpt["step"] <= 2, (at_kill, ckpt["step"])  # one checkpoint interval
        kills.append((kind, at_kill, ckpt["step"], torn))
        proc = fit_process(run, "--resume")
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-2000:]
    assert f"completed at step {ITERATIONS}" in out
    assert any(torn for *_, torn in kills), f"no kill landed inside a checkpoint write: {kills}"
    assert not temporaries(run)  # leftovers of torn writes are cleaned on resume
    # Resumed runs continue exactly: bit for bit the parameters of a run never killed.
    steps = logged_steps(run)
    assert steps == list(range(1, ITERATIONS + 1)), "each step logged once, in order"
    ref = tmp_path / "ref"
    ref_proc = fit_process(ref, SCENE, *sets)
    assert ref_proc.wait(timeout=300) == 0
    a = load_checkpoint(run / "checkpoint.pt")["model"]
    b = load_checkpoint(ref / "checkpoint.pt")["model"]
    for name in a:
        assert torch.equal(a[name], b[name]), name
    print("kills (kind, logged step, checkpoint step, torn temporary left):", kills)


def test_sigterm_writes_a_final_checkpoint(tmp_path):
    run = tmp_path / "run"
    sets = tiny_args("checkpoint_every=1000")
    proc = fit_process(run, SCENE, *sets)
    wait_for(lambda: max(logged_steps(run), default=0) >= 3, proc)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "stopped by SIGTERM" in out and "--resume" in out
    step = load_checkpoint(run / "checkpoint.pt")["step"]
    assert step >= 3 and step == max(logged_steps(run))


def poison(trainer: Trainer, steps: set[int] | None) -> None:
    """Make the targets of the batches of ``steps`` (1-based, each poisoned once; None: every
    step) NaN."""
    clean, step = trainer.images, trainer.train_step

    def poisoned_step():
        if steps is None or trainer.step + 1 in steps:
            if steps is not None:
                steps.discard(trainer.step + 1)
            trainer.images = torch.full_like(clean, float("nan"))
        try:
            return step()
        finally:
            trainer.images = clean

    trainer.train_step = poisoned_step


def finite(trainer: Trainer) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in trainer.model.parameters())


def test_a_nan_step_is_skipped_and_logged(tmp_path, capsys):
    trainer = Trainer(tiny_config(12, "checkpoint_every=4"), DataSpec(SCENE), tmp_path / "run")
    poison(trainer, {6, 7})
    trainer.fit(progress=False)
    assert trainer.step == 12 and finite(trainer) and trainer.faults.lr_scale == 1.0
    rows = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "fault" in r] == [6, 7]
    err = capsys.readouterr().err
    assert "step 6: non-finite loss or gradient, step skipped (1 in a row)" in err
    # A skipped step leaves every parameter untouched.
    trainer2 = Trainer(tiny_config(12), DataSpec(SCENE), tmp_path / "run2")
    poison(trainer2, None)
    snapshot_before = {k: v.clone() for k, v in trainer2.model.state_dict().items()}
    metrics = trainer2.train_step()
    assert metrics["fault"] == 1.0
    for k, v in trainer2.model.state_dict().items():
        assert torch.equal(v, snapshot_before[k]), k


def test_repeated_faults_roll_back_with_a_lower_learning_rate(tmp_path, capsys):
    cfg = tiny_config(20, "checkpoint_every=5", "fault_patience=3")
    trainer = Trainer(cfg, DataSpec(SCENE), tmp_path / "run")
    poison(trainer, {8, 9, 10})  # three in a row at steps 8-10: back to the step-5 checkpoint
    trainer.fit(progress=False)
    assert trainer.step == 20 and trainer.faults.rollbacks == 1 and trainer.faults.lr_scale == 0.5
    assert finite(trainer)
    rows = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    back = [r for r in rows if "rollback_from" in r]
    assert back == [{"step": 5, "rollback_from": 10, "lr_scale": 0.5}]
    assert "rolled back from step 10 to the checkpoint of step 5" in capsys.readouterr().err
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["lr_scale"] == 0.5 and state["step"] == 20
    assert all(torch.isfinite(v).all() for v in state["model"].values())


def test_faults_that_never_stop_end_in_a_clear_error(tmp_path):
    cfg = tiny_config(50, "checkpoint_every=5", "fault_patience=2", "fault_max_rollbacks=2")
    trainer = Trainer(cfg, DataSpec(SCENE), tmp_path / "run")
    poison(trainer, None)
    with pytest.raises(NeuralsurfError, match="keeps producing non-finite values"):
        trainer.fit(progress=False)
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["step"] == 0  # the start checkpoint, never overwritten with NaNs
    assert all(torch.isfinite(v).all() for v in state["model"].values())
