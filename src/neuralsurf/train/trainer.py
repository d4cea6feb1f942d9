"""The training loop: rays from all images, schedules applied in one spot, logs, checkpoints.

The checkpoint (``checkpoint.pt``, :mod:`neuralsurf.checkpoint`) is written atomically
at the start, every ``checkpoint_every`` steps, on Ctrl-C/SIGTERM and at the end; the rest of
the run folder by :mod:`neuralsurf.train.run_folder`. A step whose loss or gradient is not
finite is skipped, and repeated ones roll back (:mod:`neuralsurf.train.faults`). Under
torchrun every process renders its share of the step's rays and rank 0 alone writes files
(:mod:`neuralsurf.distributed`).
"""

from __future__ import annotations

import random
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from neuralsurf import distributed
from neuralsurf.checkpoint import (
    CHECKPOINT,
    load_checkpoint,
    restore_rng,
    rng_state,
    save_checkpoint,
    trained_steps,
)
from neuralsurf.data.spec import DataSpec, fingerprint
from neuralsurf.device import pick_device
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.field.model import NeuralSurface
from neuralsurf.render.occupancy import OccupancyGrid
from neuralsurf.render.renderer import FieldState, render_rays
from neuralsurf.settings.config import TrainConfig, check, from_dict, save_json, to_dict
from neuralsurf.settings.field_state import (
    build_model,
    field_state,
    resolutions_of,
    use_background,
)
from neuralsurf.settings.schedules import growth_of, step_values
from neuralsurf.train import losses
from neuralsurf.train.faults import FaultPolicy
from neuralsurf.train.optimizer import adamw_implementation, make_adamw, use_implementation
from neuralsurf.train.pixels import ErrorMap
from neuralsurf.train.preflight import check_fits, check_memory
from neuralsurf.train.run_folder import RunFolder, log_row
from neuralsurf.train.threads import training_threads
from neuralsurf.train.validation import held_out_scene, validation_view
from neuralsurf.train.watch import SurfaceWatch


class RayRenderer(torch.nn.Module):
    """:func:`render_rays` as a module call, so that DistributedDataParallel sees the forward
    pass whose backward it synchronises."""

    def __init__(self, model: NeuralSurface):
        super().__init__()
        self.model = model

    def forward(self, rays_o: torch.Tensor, rays_d: torch.Tensor, **kwargs):
        return render_rays(self.model, rays_o, rays_d, **kwargs)


class Trainer:
    """Owns the scene, the model, the optimiser and the run folder.

    ``Trainer(cfg, data, run_dir)`` starts a run; :meth:`Trainer.resume` continues one.
    """

    @classmethod
    def resume(cls, run_dir: Path) -> Trainer:
        """The run in ``run_dir`` where its checkpoint left it: its own settings and
        capture, the optimiser, the schedules, the random state."""
        state = load_checkpoint(run_dir / CHECKPOINT)
        cfg = check(from_dict(TrainConfig, state["config"]))
        return cls(cfg, DataSpec(**state["data"]), run_dir, _state=state)

    def __init__(self, cfg: TrainConfig, data: DataSpec, run_dir: Path, *, _state=None):
        self.run_dir = run_dir
        ckpt_path = run_dir / CHECKPOINT
        state = _state
        if state is None and ckpt_path.exists() and trained_steps(ckpt_path) > 0:
            raise NeuralsurfError(
                f"{where(run_dir)} already holds a run: pass --resume to continue it, "
                "or choose another --output"
            )
        self.cfg, self.data = cfg, data
        self.group = distributed.from_env(cfg.device)
        if cfg.rays_per_step % self.group.world:
            raise NeuralsurfError(
                f"rays_per_step={cfg.rays_per_step} must be a multiple of the number of "
                f"processes ({self.group.world})"
            )
        self.device = pick_device(cfg.device, self.group.local_rank)
        self.thread_share = training_threads(cfg.threads, self.device, self.group.local_world)
        self._seed(cfg.seed)
        self.scene = data.load("train", cfg.downscale)
        self.val_scene = held_out_scene(data, cfg.downscale, self.group.main)
        check_fits(cfg, self.val_scene or self.scene)
        self.fingerprint = fingerprint(self.scene)
        if state is not None and state.get("fingerprint") not in (None, self.fingerprint):
            raise NeuralsurfError(
                f"the capture at {where(data.path)} is not the one run {where(run_dir)} was "
                "trained on (its images, sizes or cameras differ): restore it, or start a new "
                "run"
            )
        self.background = use_background(cfg, self.scene)
        check_memory(cfg, self.device)
        self.model = build_model(cfg, len(self.scene), self.background).to(self.device)
        self._adam_impl = adamw_implementation(self.device)  # resume and roll-back reuse it
        self.optimizer = make_adamw(self.model.parameters(), cfg.schedule, self._adam_impl)
        self.images = self.scene.images.to(self.device)
        self.masks = None if self.scene.masks is None else self.scene.masks.to(self.device)
        self.bg_color = (
            None
            if self.scene.background is None
            else torch.tensor(self.scene.background, device=self.device)
        )
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.resolutions = resolutions_of(self.model)
        self.growth = growth_of(self.resolutions)
        self.occupancy = None
        if cfg.sampling.occupancy_res > 0:
            self.occupancy = OccupancyGrid(
                cfg.sampling.occupancy_res, cfg.sampling.occupancy_margin, self.device
            )
        self.error_map = None
        if cfg.pixel_sampling == "error":
            s = self.scene
            self.error_map = ErrorMap(
                len(s), s.width, s.height, cfg.error_tile, cfg.error_uniform_share
            )
        self.step = 0
        self.elapsed = 0.0
        self.faults = FaultPolicy(cfg.fault_patience, cfg.fault_lr_factor, cfg.fault_max_rollbacks)
        self.folder = RunFolder(run_dir, self.group.main)
        if state is not None:
            self._restore(state)
        self.renderer: torch.nn.Module = RayRenderer(self.model)
        if self.group.active:
            self.renderer = torch.nn.parallel.DistributedDataParallel(
                self.renderer,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
            )
        self._stop_signal: int | None = None

    @property
    def lr_scale(self) -> float:
        """Learning-rate factor of the fault roll-backs so far."""
        return self.faults.lr_scale

    @property
    def rollbacks(self) -> int:
        return self.faults.rollbacks

    # -- state -----------------------------------------------------------------------------
    @staticmethod
    def _seed(seed: int) -> None:
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)

    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "schedule_step": self.schedule_step(),
            "elapsed": self.elapsed,
            **self.faults.state(),
            "world": self.group.world,
            "config": to_dict(self.cfg),
            "data": to_dict(self.data),
            "fingerprint": self.fingerprint,
            "scene": {
                "n_images": len(self.scene),
                "background": self.background,
                "background_color": self.scene.background,
                "to_world": self.scene.to_world.tolist(),
            },
            "occupancy": None if self.occupancy is None else self.occupancy.occupied.cpu(),
            "rng": rng_state(self.generator),
            "error_map": None if self.error_map is None else self.error_map.state(),
        }

    def _load_weights(self, state: dict) -> None:
        """Parameters, optimiser state, step and occupancy grid of a checkpoint."""
        try:
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, ValueError, KeyError) as exc:
            raise NeuralsurfError(
                f"checkpoint {where(self.run_dir / CHECKPOINT)} does not match its config: {exc}"
            ) from None
        use_implementation(self.optimizer, self._adam_impl)
        self.step = int(state["step"])
        if self.occupancy is not None and state.get("occupancy") is not None:
            self.occupancy.occupied = state["occupancy"].to(self.device)

    def _restore(self, state: dict) -> None:
        """Everything of a checkpoint, for an exact resume."""
        self._load_weights(state)
        self.elapsed = float(state["elapsed"])
        self.faults.restore(state)
        restore_rng(state["rng"], self.generator)
        if self.error_map is not None and state.get("error_map") is not None:
            self.error_map.restore(state["error_map"])

    def save(self) -> None:
        if self.group.main:
            save_checkpoint(self.run_dir / CHECKPOINT, self.state_dict())

    def roll_back(self) -> int:
        """Return to the last checkpoint (for :class:`FaultPolicy`), and to its step; the
        batch generator goes on, so the steps are redone on fresh rays."""
        self.group.barrier()  # rank 0 has finished any checkpoint it was writing
        self._load_weights(load_checkpoint(self.run_dir / CHECKPOINT))
        return self.step

    # -- one step --------------------------------------------------------------------------
    def sample_batch(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """This process's share of the step's random pixels of random training images:
        image index (r,), pixels (r, 2) (col, row), rows (r,), and the rays' jitter keys (r,).

        Every process draws the whole batch from the same generator and keeps its slice, so
        the rays of a step (and their jitter) do not depend on the number of processes.
        """
        n = self.cfg.rays_per_step
        g = self.generator
        if self.error_map is not None:
            idx, cols, rows = self.error_map.draw(n, g)
        else:
            idx = torch.randint(0, len(self.scene), (n,), generator=g)
            cols = torch.randint(0, self.scene.width, (n,), generator=g)
            rows = torch.randint(0, self.scene.height, (n,), generator=g)
        keys = self.step * n + torch.arange(n, dtype=torch.int64)
        share = slice(
            self.group.rank * n // self.group.world, (self.group.rank + 1) * n // self.group.world
        )
        return idx[share], torch.stack([cols, rows], -1)[share], rows[share], keys[share]

    def train_step(self) -> dict[str, float]:
        """One optimisation step; ``metrics["fault"]`` is 1 when it was skipped because the
        loss or a gradient was not finite (the parameters are then untouched)."""
        cfg = self.cfg
        if self.thread_share is not None:
            self.thread_share.tick()
        values = step_values(cfg.schedule, self.schedule_step(), self.resolutions, self.growth)
        lr = cfg.schedule.lr * values.lr_factor * self.lr_scale
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        state = field_state(self.model, cfg, values)
        occupancy = self.occupancy if self.step >= cfg.sampling.occupancy_warmup else None
        if occupancy is not None and (
            self.step == cfg.sampling.occupancy_warmup
            or self.step % cfg.sampling.occupancy_every == 0
        ):
            occupancy.update(lambda x: self.model.sdf.sdf(x, state.level_mask))
        idx, pixels, rows, keys = self.sample_batch()
        rays_o, rays_d = self.scene.rays(idx, pixels)
        rays_o, rays_d = rays_o.to(self.device), rays_d.to(self.device)
        idx_d, cols_d, rows_d = (
            idx.to(self.device),
            pixels[:, 0].to(self.device),
            rows.to(self.device),
        )
        target = self.images[idx_d, rows_d, cols_d]
        out = self.renderer(
            rays_o,
            rays_d,
            state=state,
            sampling=cfg.sampling,
            background_color=self.bg_color,
            image_index=idx_d if cfg.model.color.appearance_dim > 0 else None,
            perturb=True,
            laplacian=values.curvature_weight > 0,
            occupancy=occupancy,
            ray_keys=keys.to(self.device),
            explore=cfg.sampling.occupancy_explore,
        )
        # Per-sample means are over the samples of all processes: DDP averages the
        # processes' gradients, so each divides its sum by (all samples / processes).
        per_process = None  # one process: each loss counts its own samples
        counted = out.valid if out.sample_weight is None else out.sample_weight
        if self.group.active:
            n_valid = self.group.sum([float(counted.sum())], self.device)[0]
            per_process = torch.tensor(max(n_valid, 1.0) / self.group.world, device=self.device)
        mask = None
        if cfg.schedule.mask_weight > 0 and self.masks is not None:
            mask = self.masks[idx_d, rows_d, cols_d]
        loss, parts = losses.step_loss(
            out, target, mask, cfg.schedule, values.curvature_weight, counted, per_process
        )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        fault = self._non_finite(loss)
        if fault:
            self.optimizer.zero_grad(set_to_none=True)
        else:
            self.optimizer.step()
        if self.error_map is not None and not fault:  # the same map on every process
            drawn = self.group.concat(torch.stack([idx_d, cols_d, rows_d], -1)).cpu()
            error = self.group.concat((out.rgb.detach() - target).abs().mean(-1))
            self.error_map.update(*drawn.unbind(-1), error)
        # Tensors stay on the device: converting them (a host sync each) waits for the steps
        # that are logged (:func:`neuralsurf.train.run_folder.log_row`).
        return {
            "loss": loss.detach(),
            **parts,
            "mse": ((out.rgb.detach() - target) ** 2).mean(),
            "lr": lr,
            "inv_s": self.model.inv_s().detach(),
            "active_levels": values.active_levels,
            "eps": values.eps,
            "curvature_weight": values.curvature_weight,
            "cos_anneal": values.cos_anneal,
            "occupancy": 1.0 if occupancy is None else occupancy.occupied.float().mean(),
            "sampled_rays": float(out.ray_index.numel()),
            "fault": float(fault),
            "threads": float(torch.get_num_threads()),
        }

    def _non_finite(self, loss: torch.Tensor) -> bool:
        """Whether the loss or any gradient is NaN/inf, on any process."""
        grads = [p.grad for p in self.model.parameters() if p.grad is not None]
        norms = torch._foreach_norm(grads) if grads else []
        bad = not bool(torch.isfinite(torch.stack([loss.detach(), *norms])).all())
        return self.group.sum([float(bad)], self.device)[0] > 0

    # -- validation ------------------------------------------------------------------------
    def _sdf_now(self) -> Callable[[torch.Tensor], torch.Tensor]:
        mask = self.current_state().level_mask
        return lambda x: self.model.sdf.sdf(x, mask)

    def schedule_step(self) -> int:
        """The step of ``schedule.iterations`` the schedules are at: this step, or for a
        time-budget run the same fraction of the schedule as of the budget."""
        if self.cfg.budget_minutes is None:
            return self.step
        done = min(1.0, self.elapsed / (self.cfg.budget_minutes * 60.0))
        return int(done * self.cfg.schedule.iterations)

    def current_state(self) -> FieldState:
        values = step_values(self.cfg.schedule, self.schedule_step(), self.resolutions, self.growth)
        return field_state(self.model, self.cfg, values)

    def validate(self) -> dict[str, float]:
        """Render the validation view, write it into the run folder; its PSNR."""
        row, psnr = validation_view(
            self.model,
            self.val_scene or self.scene,
            self.current_state(),
            self.cfg.sampling,
            self.bg_color,
            self.occupancy,
            max(1, self.cfg.val_downscale),
            self.cfg.render_chunk,
        )
        self.folder.validation(self.step, row, psnr)
        return {"val_psnr": psnr}

    # -- the loop --------------------------------------------------------------------------
    def _on_signal(self, signum, _frame) -> None:
        self._stop_signal = signum

    @property
    def signalled(self) -> bool:
        """Whether a signal (Ctrl-C, SIGTERM) asked training to stop."""
        return self._stop_signal is not None

    def _stop_reason(self, budget: float | None, by_time: bool) -> str | None:
        """Why training stops before this step, if it does: every process stops at the
        same step, whichever saw the reason."""
        signalled = self._stop_signal is not None
        over = budget is not None and self.elapsed >= budget
        stop = self.group.sum([float(signalled), float(over)], self.device)
        if stop[0] > 0:
            name = signal.Signals(self._stop_signal).name if signalled else "a signal"
            self._stop_signal = self._stop_signal or signal.SIGTERM
            return f"stopped by {name}"
        if stop[1] > 0:
            reason = f"time budget of {budget / 60.0:g} min reached"
            if by_time:
                reason += f" with the whole schedule done ({self.step} steps)"
            return reason
        return None

    def _periodic_writes(self) -> None:
        """Checkpoint and validation (their time counts as training), and the snapshots due."""
        cfg, main = self.cfg, self.group.main
        t0 = time.perf_counter()
        if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
            self.save()
        if main and cfg.val_every and self.step % cfg.val_every == 0:
            self.folder.log({"step": self.step, **self.validate()})
        self.elapsed += time.perf_counter() - t0
        for m in cfg.snapshot_minutes:
            path = self.folder.snapshot(m)
            if main and self.elapsed >= m * 60 and not path.exists():
                save_checkpoint(path, self.state_dict())

    def fit(
        self,
        minutes: float | None = None,
        progress: bool = True,
        between_steps: Sequence[Callable[[Trainer, dict], None]] = (),
    ) -> dict:
        """Train until the configured iterations or the time budget; returns a summary.

        ``between_steps``: called on the main process after every step with the trainer and
        the step's metrics (``{}`` on steps that were not logged), while no step runs: a
        viewer may read the model, save a checkpoint or hold training there. Time spent in
        them does not count towards the budget.
        """
        cfg, main = self.cfg, self.group.main
        folder = self.folder
        folder.open(
            save_json(cfg), {**to_dict(self.data), "fingerprint": self.fingerprint}, self.step
        )
        if main and not (self.run_dir / CHECKPOINT).exists():
            self.save()  # something to roll back to, and to resume from after a crash
        if self.group.active and main:
            tqdm.write(
                f"training on {self.group.world} processes ({self.device.type}): "
                f"{cfg.rays_per_step} rays per step in all, "
                f"{cfg.rays_per_step // self.group.world} per process"
            )
        old_handlers = {
            s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)
        }
        budget = None if minutes is None else minutes * 60.0
        by_time = cfg.budget_minutes is not None
        if by_time:
            budget = cfg.budget_minutes * 60.0
        bar = tqdm(
            total=cfg.schedule.iterations,
            initial=self.schedule_step(),
            disable=not (progress and main),
            dynamic_ncols=True,
            desc=f"fit (schedule over {cfg.budget_minutes:g} min)" if by_time else "fit",
        )

        watch = SurfaceWatch(still_after=max(500, cfg.schedule.iterations // 5))
        reason = "completed"
        finished = False
        last = {}
        window_t, window_steps = time.perf_counter(), 0
        try:
            while by_time or self.step < cfg.schedule.iterations:
                stop = self._stop_reason(budget, by_time)
                if stop is not None:
                    reason = stop
                    break
                t0 = time.perf_counter()
                metrics = self.train_step()
                self.step += 1
                self.elapsed += time.perf_counter() - t0
                window_steps += 1
                stepped = self.step
                if self.faults.after_step(
                    self.step, bool(metrics.pop("fault")), self.roll_back, folder.log, main
                ):
                    if self.step < stepped:  # rolled back to the last checkpoint
                        bar.reset(total=cfg.schedule.iterations)
                    bar.update(self.schedule_step() - bar.n)
                    continue
                if main:
                    warning = watch.check(self.step, self._sdf_now(), self.device)
                    if warning:
                        folder.log({"step": self.step, "warning": warning})
                        tqdm.write(f"warning: {warning}", file=sys.stderr)
                if self.step % cfg.log_every == 0 or self.step == 1:
                    metrics = log_row(metrics)
                    now = time.perf_counter()
                    metrics["it_per_s"] = window_steps / max(now - window_t, 1e-9)
                    metrics["rays_per_s"] = metrics["it_per_s"] * cfg.rays_per_step
                    window_t, window_steps = now, 0
                    metrics["step"] = self.step
                    metrics["schedule_step"] = self.schedule_step()
                    metrics["lr_factor"] = metrics["lr"] / cfg.schedule.lr
                    metrics["elapsed_s"] = self.elapsed
                    folder.log(metrics)
                    folder.curves(metrics, self.step)
                    bar.set_postfix(
                        loss=f"{metrics['loss']:.4f}",
                        psnr=f"{metrics['psnr']:.2f}",
                        it_s=f"{metrics['it_per_s']:.2f}",
                    )
                    last = metrics
                if main:
                    for hook in between_steps:
                        hook(self, metrics if "step" in metrics else {})
                self._periodic_writes()
                bar.update(self.schedule_step() - bar.n)
            finished = True
        finally:
            bar.close()
            for s, h in old_handlers.items():
                signal.signal(s, h)
            if finished:  # never overwrite a good checkpoint with a failed step's state
                self.save()
            folder.close()
        return {
            "reason": reason,
            "step": self.step,
            "elapsed_s": self.elapsed,
            "last": last,
            "interrupted": self._stop_signal is not None,
        }
