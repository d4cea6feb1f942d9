"""What a training writes into its run folder, besides the checkpoint.

``config.json`` (every setting) and ``data.json`` (the capture and its fingerprint) at the
start, ``log.jsonl`` (one JSON object per logged step or event, easy to plot), TensorBoard
event files in ``tb/``, validation renders in ``val/``. Under torchrun only the main process
writes: the others get a folder whose writes do nothing. :class:`StepLog` turns a step's
metrics into its row of the log, and keeps the progress bar.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from neuralsurf.atomic import atomic_write_json, atomic_write_text, problem
from neuralsurf.data.spec import DataSpec
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.render.files import save_png
from neuralsurf.render.image import to_uint8
from neuralsurf.report import LOG, log_rows
from neuralsurf.settings.config import TrainConfig, to_dict


def log_row(metrics: dict) -> dict[str, float]:
    """A step's metrics as numbers for the log, with the batch PSNR from its MSE."""
    out = {k: float(v) for k, v in metrics.items() if k != "mse"}
    mse = float(metrics["mse"])
    out["psnr"] = -10.0 * math.log10(max(mse, 1e-10)) if math.isfinite(mse) else float("nan")
    return out


class RunFolder:
    def __init__(self, path: Path, main: bool = True):
        self.path, self.main = path, main
        self._log = None
        self._tb = None

    def open(self, cfg: TrainConfig, data: DataSpec, fingerprint: str, step: int) -> None:
        """Create the folder (or continue one at checkpoint step ``step``: the leftovers of
        a crash after it are dropped) and write the settings and the capture."""
        if not self.main:
            return
        self.path.mkdir(parents=True, exist_ok=True)
        self._clean_leftovers(step)
        atomic_write_json(self.path / "config.json", to_dict(cfg))
        described = {**to_dict(data), "fingerprint": fingerprint}
        atomic_write_json(self.path / "data.json", described)
        from torch.utils.tensorboard import SummaryWriter

        self._tb = SummaryWriter(str(self.path / "tb"), purge_step=step or None)
        self._log = open(self.path / LOG, "a")  # noqa: SIM115 - closed in close()

    def _clean_leftovers(self, step: int) -> None:
        """Temporary files of interrupted atomic writes, and log lines beyond the checkpoint
        being resumed (or torn by the crash)."""
        for tmp in [*self.path.glob(".*.tmp*"), *self.path.glob("snapshots/.*.tmp*")]:
            tmp.unlink(missing_ok=True)
        log = self.path / LOG
        if not log.exists():
            return
        kept = [row for row in log_rows(log) if row.get("step", 0) <= step]
        atomic_write_text(log, "".join(json.dumps(row) + "\n" for row in kept))

    def log(self, row: dict) -> None:
        """One row of ``log.jsonl``, flushed."""
        if self._log is None:
            return
        try:
            self._log.write(json.dumps(row) + "\n")
            self._log.flush()
        except OSError as exc:
            raise NeuralsurfError(
                f"cannot write {where(self.path / LOG)}: {problem(exc)}"
            ) from None

    def warn(self, row: dict, text: str) -> None:
        """A warning: its row of ``log.jsonl`` and, on the main process, a line on stderr."""
        self.log(row)
        if self.main:
            tqdm.write(f"warning: {text}", file=sys.stderr)

    def note(self, row: dict, text: str) -> None:
        """A choice the run made: its row of ``log.jsonl`` and, on the main process, a line."""
        self.log(row)
        if self.main:
            tqdm.write(text)

    def curves(self, metrics: dict[str, float], step: int) -> None:
        """A logged step's numbers, as TensorBoard scalars ``train/NAME``."""
        if self._tb is not None:
            for k, v in metrics.items():
                if k != "step":
                    self._tb.add_scalar(f"train/{k}", v, step)

    def validation(self, step: int, row: torch.Tensor, psnr: float) -> None:
        """The validation image (H, W, 3) in [0, 1] as ``val/STEP.png`` and in TensorBoard."""
        if not self.main:
            return
        out_dir = self.path / "val"
        out_dir.mkdir(exist_ok=True)
        save_png(to_uint8(row), out_dir / f"{step:07d}.png")
        if self._tb is not None:
            self._tb.add_image("val/gt_rgb_normal_depth", row.permute(2, 0, 1), step)
            self._tb.add_scalar("val/psnr", psnr, step)

    def snapshot(self, minutes: float) -> Path:
        return self.path / "snapshots" / f"min{minutes:g}.pt"

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._tb is not None:
            self._tb.flush()
            self._tb.close()
            self._tb = None


class StepLog:
    """The steps logged (every ``log_every`` and the first): their row in ``log.jsonl`` and
    TensorBoard with the speed since the last one, and the progress bar over the schedule."""

    def __init__(self, folder: RunFolder, cfg: TrainConfig, schedule_step: int, show: bool):
        self.folder, self.cfg = folder, cfg
        by_time = cfg.budget_minutes is not None
        self.bar = tqdm(
            total=cfg.schedule.iterations,
            initial=schedule_step,
            disable=not show,
            dynamic_ncols=True,
            desc=f"fit (schedule over {cfg.budget_minutes:g} min)" if by_time else "fit",
        )
        self.window_t, self.window_steps = time.perf_counter(), 0
        self.last: dict[str, float] = {}

    def tick(self) -> None:
        """A step was taken (a skipped one too: it took its time)."""
        self.window_steps += 1

    def row(self, metrics: dict, step: int, schedule_step: int, elapsed: float) -> dict:
        """Step ``step``'s row, written, if the step is logged; else ``{}``."""
        if step % self.cfg.log_every and step != 1:
            return {}
        row = log_row(metrics)
        now = time.perf_counter()
        row["it_per_s"] = self.window_steps / max(now - self.window_t, 1e-9)
        row["rays_per_s"] = row["it_per_s"] * self.cfg.rays_per_step
        self.window_t, self.window_steps = now, 0
        row["step"] = step
        row["schedule_step"] = schedule_step
        row["lr_factor"] = row["lr"] / self.cfg.schedule.lr
        row["elapsed_s"] = elapsed
        self.folder.log(row)
        self.folder.curves(row, step)
        self.bar.set_postfix(
            loss=f"{row['loss']:.4f}", psnr=f"{row['psnr']:.2f}", it_s=f"{row['it_per_s']:.2f}"
        )
        self.last = row
        return row

    def moved(self, schedule_step: int, restarted: bool = False) -> None:
        """The bar at ``schedule_step`` (``restarted``: after a roll-back)."""
        if restarted:
            self.bar.reset(total=self.cfg.schedule.iterations)
        self.bar.update(schedule_step - self.bar.n)

    def close(self) -> None:
        self.bar.close()
