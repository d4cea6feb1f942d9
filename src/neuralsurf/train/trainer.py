"""The training loop: rays from all images, schedules applied in one spot, logs, checkpoints.

The checkpoint (``checkpoint.pt``, :mod:`neuralsurf.checkpoint`) is written atomically
at the start, every ``checkpoint_every`` steps, on Ctrl-C/SIGTERM and at the end; the rest of
the run folder by :mod:`neuralsurf.train.run_folder`. A step whose loss or gradient is not
finite is skipped, and repeated ones roll back (:mod:`neuralsurf.train.faults`). Under
torchrun every process renders its share of the step's rays and rank 0 alone writes files
(:mod:`neuralsurf.distributed`).
"""

from __future__ import annotations

import dataclasses
import random
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from neuralsurf import distributed
from neuralsurf.checkpoint import (
    CHECKPOINT,
    Checkpoint,
    load_weights,
    read_checkpoint,
    refuse_a_trained_run,
    restore_rng,
    rng_state,
    save_checkpoint,
)
from neuralsurf.data.spec import DataSpec, fingerprint
from neuralsurf.device import pick_device
from neuralsurf.encoding.hashgrid import pack_optimizer_state
from neuralsurf.field.color import cap_grid
from neuralsurf.render.occupancy import OccupancyGrid
from neuralsurf.render.renderer import FieldState, RayRenderer
from neuralsurf.settings.config import TrainConfig
from neuralsurf.settings.field_state import (
    build_model,
    field_state,
    resolutions_of,
    use_background,
)
from neuralsurf.settings.schedules import growth_of, step_values
from neuralsurf.train import losses
from neuralsurf.train.faults import FaultPolicy, non_finite
from neuralsurf.train.optimizer import adamw_implementation, make_adamw, use_implementation
from neuralsurf.train.pixels import PixelSampler, ray_points
from neuralsurf.train.preflight import check_fits, check_memory, check_processes
from neuralsurf.train.run_folder import RunFolder, StepLog
from neuralsurf.train.stopping import Stopping
from neuralsurf.train.threads import training_threads
from neuralsurf.train.validation import held_out_scene, validation_view
from neuralsurf.train.watch import SurfaceWatch


class Trainer:
    """Owns the scene, the model, the optimiser and the run folder.

    ``Trainer(cfg, data, run_dir)`` starts a run; :meth:`Trainer.resume` continues one.
    """

    @classmethod
    def resume(cls, run_dir: Path) -> Trainer:
        """The run in ``run_dir`` where its checkpoint left it: its own settings and
        capture, the optimiser, the schedules, the random state."""
        ck = read_checkpoint(run_dir / CHECKPOINT)
        return cls(ck.cfg, ck.data, run_dir, _resume=ck)

    def __init__(
        self, cfg: TrainConfig, data: DataSpec, run_dir: Path, *, _resume: Checkpoint | None = None
    ):
        self.run_dir = run_dir
        if _resume is None:
            refuse_a_trained_run(run_dir)
        self.cfg, self.data = cfg, data
        self.group = distributed.from_env(cfg.device)
        check_processes(cfg, self.group.world)
        self.device = pick_device(cfg.device, self.group.local_rank)
        self.thread_share = training_threads(cfg.threads, self.device, self.group.local_world)
        random.seed(cfg.seed)
        np.random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.scene = data.load("train", cfg.downscale)
        self.notes: list[str] = []  # choices made from the capture, logged as the run starts
        if _resume is None:  # a resumed run's config holds them already
            color, note = cap_grid(cfg.model.color, self.scene.pixel_footprint())
            if note is not None:
                cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, color=color))
                self.cfg = cfg
                self.notes.append(note)
        self.val_scene = held_out_scene(data, cfg.downscale, self.group.main)
        check_fits(cfg, self.scene, self.val_scene or self.scene)
        self.fingerprint = fingerprint(self.scene)
        if _resume is not None:
            _resume.check_capture(self.fingerprint, run_dir)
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
        self.pixels = PixelSampler.of(cfg, self.scene, self.group.rank, self.group.world)
        self.step = 0
        self.elapsed = 0.0
        self.faults = FaultPolicy(cfg.fault_patience, cfg.fault_lr_factor, cfg.fault_max_rollbacks)
        self.folder = RunFolder(run_dir, self.group.main)
        self.stopping = Stopping(self.group, self.device)
        if _resume is not None:  # everything of the checkpoint, for an exact resume
            self._load_weights(_resume)
            self.elapsed = _resume.elapsed
            self.faults.restore(_resume.faults)
            restore_rng(_resume.rng, self.generator)
            if self.pixels.error_map is not None and _resume.error_map is not None:
                self.pixels.error_map.restore(_resume.error_map)
        self.renderer = self.group.parallel(RayRenderer(self.model), self.device)

    @property
    def signalled(self) -> bool:
        """Whether a signal (Ctrl-C, SIGTERM) asked training to stop."""
        return self.stopping.signalled

    # -- state -----------------------------------------------------------------------------
    def checkpoint(self) -> Checkpoint:
        """The run as it is now, all an exact resume needs."""
        return Checkpoint(
            cfg=self.cfg,
            data=self.data,
            model=self.model.state_dict(),
            step=self.step,
            n_images=len(self.scene),
            background=self.background,
            background_color=self.scene.background,
            to_world=self.scene.to_world.numpy(),
            schedule_step=self.schedule_step(),
            fingerprint=self.fingerprint,
            optimizer=self.optimizer.state_dict(),
            elapsed=self.elapsed,
            faults=self.faults.state(),
            world=self.group.world,
            occupancy=None if self.occupancy is None else self.occupancy.occupied.cpu(),
            rng=rng_state(self.generator),
            error_map=None if self.pixels.error_map is None else self.pixels.error_map.state(),
        )

    def _load_weights(self, ck: Checkpoint) -> None:
        """Parameters, optimiser state, step and occupancy grid of a checkpoint."""
        load_weights(self.run_dir / CHECKPOINT, self.model, ck.model)
        optimizer = pack_optimizer_state(self.model, ck.optimizer)
        load_weights(self.run_dir / CHECKPOINT, self.optimizer, optimizer)
        use_implementation(self.optimizer, self._adam_impl)
        self.step = ck.step
        if self.occupancy is not None and ck.occupancy is not None:
            self.occupancy.occupied = ck.occupancy.to(self.device)

    def save(self, path: Path | None = None) -> None:
        """The checkpoint (or a snapshot at ``path``), by the main process."""
        if self.group.main:
            save_checkpoint(path or self.run_dir / CHECKPOINT, self.checkpoint().pack())

    def roll_back(self) -> int:
        """Return to the last checkpoint (for :class:`FaultPolicy`), and to its step; the
        batch generator goes on, so the steps are redone on fresh rays."""
        self.group.barrier()  # rank 0 has finished any checkpoint it was writing
        self._load_weights(read_checkpoint(self.run_dir / CHECKPOINT))
        return self.step

    # -- one step --------------------------------------------------------------------------
    def train_step(self) -> dict[str, float]:
        """One optimisation step; ``metrics["fault"]`` is 1 when it was skipped because the
        loss or a gradient was not finite (the parameters are then untouched)."""
        cfg = self.cfg
        if self.thread_share is not None:
            self.thread_share.tick()
        values = step_values(cfg.schedule, self.schedule_step(), self.resolutions, self.growth)
        lr = cfg.schedule.lr * values.lr_factor * self.faults.lr_scale
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        state = field_state(self.model, cfg, values)
        occupancy = self.occupancy if self.step >= cfg.sampling.occupancy_warmup else None
        if occupancy is not None and (
            self.step == cfg.sampling.occupancy_warmup
            or self.step % cfg.sampling.occupancy_every == 0
        ):
            occupancy.update(lambda x: self.model.sdf.sdf(x, state.level_mask))
        idx, pixels, keys, drawn = self.pixels.draw(self.step, self.generator)
        rays_o, rays_d = self.scene.rays(idx, ray_points(pixels, keys, cfg.pixel_jitter))
        rays_o, rays_d = rays_o.to(self.device), rays_d.to(self.device)
        idx_d, cols_d, rows_d = idx.to(self.device), *pixels.to(self.device).unbind(-1)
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
        counted = out.valid if out.sample_weight is None else out.sample_weight
        per_process = losses.per_process_count(counted, self.group, self.device)
        mask = None
        if cfg.schedule.mask_weight > 0 and self.masks is not None:
            mask = self.masks[idx_d, rows_d, cols_d]
        loss, parts = losses.step_loss(
            out, target, mask, cfg.schedule, values.curvature_weight, counted, per_process
        )
        error = None
        if self.pixels.error_map is not None:  # all processes' rays, copied during the backward
            error = (out.rgb.detach() - target).abs().mean(-1)
            if mask is not None:  # the colour loss asks nothing of the scenery: no rays there
                error = error * mask
            error = self.group.concat(error)
            error = error.to("cpu", non_blocking=True)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        fault = non_finite(loss, self.model.parameters(), self.group, self.device)
        if fault:
            self.optimizer.zero_grad(set_to_none=True)
        else:
            self.optimizer.step()
        if error is not None and not fault:  # the fault check has waited for the copy
            self.pixels.update(drawn, error)
        # Tensors stay on the device: converting them (a host sync each) waits for the steps
        # that are logged (:func:`neuralsurf.train.run_folder.log_row`).
        return {
            "loss": loss.detach(),
            **parts,
            "mse": losses.squared_error(out.rgb.detach(), target, mask),
            "lr": lr,
            "inv_s": self.model.inv_s().detach(),
            "active_levels": values.active_levels,
            "eps": values.eps,
            "curvature_weight": values.curvature_weight,
            "cos_anneal": values.cos_anneal,
            "error_weight": self.pixels.error_weight(),
            "occupancy": 1.0 if occupancy is None else occupancy.occupied.float().mean(),
            "sampled_rays": float(out.ray_index.numel()),
            "fault": float(fault),
            "threads": float(torch.get_num_threads()),
        }

    # -- validation ------------------------------------------------------------------------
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
            if self.elapsed >= m * 60 and not path.exists():
                self.save(path)

    def _watch(self, watch: SurfaceWatch) -> None:
        """A warning when the surface has vanished or stopped moving (main process)."""
        mask = self.current_state().level_mask
        if text := watch.check(self.step, lambda x: self.model.sdf.sdf(x, mask), self.device):
            self.folder.warn({"step": self.step, "warning": text}, text)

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
        self.folder.open(cfg, self.data, self.fingerprint, self.step)
        for note in self.notes:  # said once, in the run's first fit
            self.folder.note({"step": self.step, "note": note}, note)
        self.notes.clear()
        if main and not (self.run_dir / CHECKPOINT).exists():
            self.save()  # something to roll back to, and to resume from after a crash
        if self.group.active and main:
            tqdm.write(
                f"training on {self.group.world} processes ({self.device.type}): "
                f"{cfg.rays_per_step} rays per step in all, "
                f"{cfg.rays_per_step // self.group.world} per process"
            )
        by_time = cfg.budget_minutes is not None
        minutes = cfg.budget_minutes if by_time else minutes  # a budget run ends at its budget
        budget = None if minutes is None else minutes * 60.0
        steps = StepLog(self.folder, cfg, self.schedule_step(), progress and main)
        watch = SurfaceWatch(still_after=max(500, cfg.schedule.iterations // 5))
        reason = "completed"
        finished = False
        try:
            with self.stopping.catching_signals():
                while by_time or self.step < cfg.schedule.iterations:
                    stop = self.stopping.reason(self.elapsed, budget, by_time, self.step)
                    if stop is not None:
                        reason = stop
                        break
                    t0 = time.perf_counter()
                    metrics = self.train_step()
                    self.step += 1
                    self.elapsed += time.perf_counter() - t0
                    steps.tick()
                    stepped = self.step
                    fault = bool(metrics.pop("fault"))
                    if self.faults.after_step(self.step, fault, self.roll_back, self.folder.warn):
                        steps.moved(self.schedule_step(), restarted=self.step < stepped)
                        continue
                    if main:
                        self._watch(watch)
                    row = steps.row(metrics, self.step, self.schedule_step(), self.elapsed)
                    if main:
                        for hook in between_steps:
                            hook(self, row)
                    self._periodic_writes()
                    steps.moved(self.schedule_step())
            finished = True
        finally:
            steps.close()
            if finished:  # never overwrite a good checkpoint with a failed step's state
                self.save()
            self.folder.close()
        return {
            "reason": reason,
            "step": self.step,
            "elapsed_s": self.elapsed,
            "last": steps.last,
            "interrupted": self.stopping.signalled,
        }
