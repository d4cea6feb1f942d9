"""Configuration (presets, JSON round trip, --set overrides) and the training loop end to end:
loss goes down, checkpoint/resume is exact, the time budget, run-folder safety, the CLI."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import pytest
import torch
from builders import make_rig, write_transforms_capture
from tiny import tiny_args, tiny_config

from neuralsurf.checkpoint import load_checkpoint
from neuralsurf.cli import main
from neuralsurf.data.spec import DataSpec
from neuralsurf.errors import NeuralsurfError
from neuralsurf.run import open_run
from neuralsurf.settings.config import (
    TrainConfig,
    apply_overrides,
    from_dict,
    to_dict,
)
from neuralsurf.settings.presets import PRESETS, preset
from neuralsurf.train.losses import rgb_l1
from neuralsurf.train.trainer import Trainer

SCENE = "synthetic:sphere?views=8&size=24"

# -- configuration -------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_builds_and_round_trips(name):
    cfg = preset(name)
    assert isinstance(cfg, TrainConfig) and cfg.preset == name
    assert from_dict(TrainConfig, to_dict(cfg)) == cfg
    # tuples survive JSON
    assert from_dict(TrainConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg


def test_presets_are_fresh_objects():
    a = preset("neuralangelo-fast")
    a.schedule.iterations = 7
    assert preset("neuralangelo-fast").schedule.iterations != 7


def test_unknown_preset():
    with pytest.raises(NeuralsurfError, match="unknown preset 'nope'"):
        preset("nope")


def test_ablation_presets_differ_where_the_paper_says():
    s = {name: preset(name).schedule for name in ("ag", "ag-p", "ng", "ng-p", "neus")}
    assert (s["ag"].gradient, s["ag"].progressive) == ("analytical", False)
    assert (s["ag-p"].gradient, s["ag-p"].progressive) == ("analytical", True)
    assert (s["ng"].gradient, s["ng"].progressive, s["ng"].eps_mode) == ("tetra4", False, "fixed")
    assert (s["ng-p"].gradient, s["ng-p"].progressive, s["ng-p"].eps_mode) == (
        "tetra4",
        True,
        "level",
    )
    neus = preset("neus").model.sdf
    assert (neus.encoding, neus.layers, neus.skips) == ("fourier", 8, (4,))


def test_apply_overrides_nested_names_and_json_values():
    base = preset("neuralangelo-fast")
    cfg = apply_overrides(
        base,
        [
            "model.sdf.grid.levels=6",
            "model.sdf.grid.backend=torch",  # not JSON: taken as a string
            "model.sdf.skips=[2, 3]",
            "model.sdf.layers=4",
            "model.background.enabled=false",
            "schedule.lr=1",  # an int where a float is expected
            "schedule.decay_at=[0.5]",
            'schedule.gradient="central6"',
            "device=cpu",
            "model.background.enabled=null",
        ],
    )
    assert cfg.model.sdf.grid.levels == 6 and cfg.model.sdf.grid.backend == "torch"
    assert cfg.model.sdf.skips == (2, 3)
    assert cfg.model.background.enabled is None  # the last override wins
    assert cfg.schedule.lr == 1.0 and isinstance(cfg.schedule.lr, float)
    assert cfg.schedule.decay_at == (0.5,)
    assert cfg.schedule.gradient == "central6" and cfg.device == "cpu"
    # Everything else is the preset's, and the preset object itself is untouched.
    assert cfg.model.sdf.grid.max_res == base.model.sdf.grid.max_res
    assert base.model.sdf.grid.levels == 12 and base.schedule.lr == 1e-2
    # A sub-config as a JSON object changes the fields it names and keeps the preset's others
    # (it used to reset them to the class defaults: the occupancy grid silently went off).
    cfg = apply_overrides(base, ['sampling={"coarse": 8, "importance_rounds": 0, "importance": 4}'])
    assert cfg.sampling == dataclasses.replace(
        base.sampling, coarse=8, importance_rounds=0, importance=4
    )
    assert cfg.sampling.occupancy_res == 64


@pytest.mark.parametrize(
    "override, message",
    [
        ("nope=1", "unknown setting 'nope'"),
        ("model.sdf.nope=1", "unknown setting 'model.sdf.nope'"),
        ("model.nope.levels=1", "unknown setting 'model.nope.levels'"),
        ("model.sdf.grid.levels.x=1", "unknown setting"),
        ('sampling={"coarse": 8, "typo": 1}', "unknown setting 'sampling.typo'"),
        ("schedule.iterations", "name=value"),
    ],
)
def test_apply_overrides_rejects_unknown_names(override, message):
    with pytest.raises(NeuralsurfError, match=message):
        apply_overrides(preset("neuralangelo-fast"), [override])


@pytest.mark.parametrize(
    "override, message",
    [
        ("model.sdf.grid.levels=1.5", "must be an integer"),
        ("model.sdf.grid.levels=true", "must be an integer"),
        ("model.sdf.grid.levels=many", "must be an integer"),
        ("schedule.lr=fast", "must be a number"),
        ("schedule.lr=true", "must be a number"),
        ("schedule.progressive=1", "must be true or false"),
        ("schedule.gradient=sobel", "must be one of"),
        ("device=tpu", "must be one of"),
        ("schedule.decay_at=0.5", "must be a list"),
        ('schedule.decay_at=["a"]', "must be a number"),
        ("model.sdf.grid=3", "must be an object"),
        ("preset=3", "must be a string"),
        ("model.background.enabled=maybe", "true or false"),
    ],
)
def test_apply_overrides_rejects_wrong_types(override, message):
    with pytest.raises(NeuralsurfError, match=message):
        apply_overrides(preset("neuralangelo-fast"), [override])


# -- training ------------------------------------------------------------------------------


def read_log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def test_a_short_fit_lowers_the_loss(tmp_path):
    run = tmp_path / "run"
    summary = Trainer(tiny_config(30), DataSpec(SCENE), run).fit(progress=False)
    assert summary["reason"] == "completed" and summary["step"] == 30
    assert not summary["interrupted"]
    rows = read_log(run)
    assert [r["step"] for r in rows] == list(range(1, 31))
    loss = [r["loss"] for r in rows]
    first, last = sum(loss[:5]) / 5, sum(loss[-5:]) / 5
    assert last < 0.8 * first, f"loss {first:.4f} -> {last:.4f}"
    assert all(r["active_levels"] == min(4, 2 + (r["step"] - 1) // 10) for r in rows)
    for name in ("config.json", "checkpoint.pt", "log.jsonl", "data.json"):
        assert (run / name).is_file()
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 30


@pytest.mark.parametrize("pixels", ["uniform", "error"])
def test_resume_reproduces_the_next_step_exactly(tmp_path, pixels):
    """A: N+1 steps in one go. B: N steps, checkpoint, a new Trainer resumes for one more
    (with the error map of ``pixel_sampling=error`` restored too)."""
    n = 3
    # Schedules that do not depend on the number of iterations (no lr decay, no annealing),
    # so changing iterations from N to N+1 on resume changes nothing else.
    cfg = tiny_config(n + 1, "schedule.decay_at=[]", "schedule.anneal_end=0")
    cfg = dataclasses.replace(cfg, pixel_sampling=pixels, error_tile=4)
    a = Trainer(cfg, DataSpec(SCENE), tmp_path / "a")
    a.fit(progress=False)
    b_cfg = dataclasses.replace(cfg, schedule=dataclasses.replace(cfg.schedule, iterations=n))
    Trainer(b_cfg, DataSpec(SCENE), tmp_path / "b").fit(progress=False)
    b = Trainer.resume(tmp_path / "b")
    assert b.step == n and b.cfg.model.sdf.grid.levels == 4  # config and data from the checkpoint
    assert b.data.path == SCENE
    b.cfg.schedule.iterations = n + 1
    b.fit(progress=False)
    log_a, log_b = read_log(tmp_path / "a"), read_log(tmp_path / "b")
    assert [r["step"] for r in log_b] == [1, 2, 3, 4]
    for ra, rb in zip(log_a, log_b, strict=True):
        assert rb["loss"] == pytest.approx(ra["loss"], abs=1e-6, rel=0)
    sa, sb = a.model.state_dict(), b.model.state_dict()
    for k in sa:
        torch.testing.assert_close(sb[k], sa[k], rtol=0, atol=1e-6, msg=k)


def test_the_optimizer_is_fused_adamw(tmp_path):
    """The fused AdamW makes one pass over the hash table instead of one per operation (a
    step on a 12 x 2^19 x 2 table: 8 ms instead of 50 ms on 2 cores); the trainer must use it,
    and with the trainer's settings it must take the same steps as the reference AdamW."""
    trainer = Trainer(tiny_config(1), DataSpec(SCENE), tmp_path / "run")
    assert trainer.optimizer.defaults["fused"] is True
    settings = {k: trainer.optimizer.defaults[k] for k in ("lr", "betas", "eps", "weight_decay")}
    torch.manual_seed(0)
    start = torch.randn(3, 1000, 2) * 1e-4
    grads = [torch.randn_like(start) * 10.0**-k for k in range(5)]
    tables = []
    for fused in (True, False):
        table = torch.nn.Parameter(start.clone())
        opt = torch.optim.AdamW([table], fused=fused, **settings)
        for g in grads:
            table.grad = g.clone()
            opt.step()
        tables.append(table.detach())
    torch.testing.assert_close(tables[0], tables[1], rtol=1e-5, atol=1e-7)


def test_a_resumed_run_uses_the_fused_adamw_whatever_its_checkpoint_says(tmp_path):
    run = tmp_path / "run"
    Trainer(tiny_config(2), DataSpec(SCENE), run).fit(progress=False)
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    for group in state["optimizer"]["param_groups"]:  # as saved before the fused AdamW
        group["fused"], group["foreach"] = None, None
    torch.save(state, run / "checkpoint.pt")
    resumed = Trainer.resume(run)
    assert all(g["fused"] is True for g in resumed.optimizer.param_groups)
    resumed.cfg.schedule.iterations = 3  # the config is the checkpoint's
    resumed.fit(progress=False)
    assert read_log(run)[-1]["step"] == 3


def test_a_checkpoint_of_padded_hash_tables_loads_and_resumes(tmp_path):
    """A checkpoint saved before the hash levels were packed end to end (every level one
    (T, F) slab, padded past a dense level's rows) opens and resumes: its table and AdamW
    moments are packed to the same values, and the next step is the one it would have been."""
    run = tmp_path / "run"
    Trainer(tiny_config(2), DataSpec(SCENE), run).fit(progress=False)
    packed = torch.load(run / "checkpoint.pt", weights_only=False)
    from_packed = Trainer.resume(run)
    next_loss = float(from_packed.train_step()["loss"])  # the step a resume takes
    model = from_packed.model
    grid = model.sdf.grid
    assert grid.dense.any() and sum(grid.rows) < grid.cfg.levels * 2**grid.cfg.log2_table
    index = [n for n, _ in model.named_parameters()].index("sdf.grid.table")

    def padded(t: torch.Tensor) -> torch.Tensor:
        out = torch.full((grid.cfg.levels, 2**grid.cfg.log2_table, t.shape[1]), float("nan"))
        for lvl, n in enumerate(grid.rows):  # padding that nothing may read
            out[lvl, :n] = t[sum(grid.rows[:lvl]) : sum(grid.rows[: lvl + 1])]
        return out

    old = copy.deepcopy(packed)
    old["model"]["sdf.grid.table"] = padded(packed["model"]["sdf.grid.table"])
    moments = old["optimizer"]["state"][index]
    for key in ("exp_avg", "exp_avg_sq"):
        moments[key] = padded(moments[key])
    torch.save(old, run / "checkpoint.pt")
    resumed = Trainer.resume(run)
    torch.testing.assert_close(
        resumed.model.sdf.grid.table.detach(), packed["model"]["sdf.grid.table"], rtol=0, atol=0
    )
    state = resumed.optimizer.state[resumed.model.sdf.grid.table]
    for key in ("exp_avg", "exp_avg_sq"):
        want = packed["optimizer"]["state"][index][key]
        torch.testing.assert_close(state[key], want, rtol=0, atol=0)
    assert float(resumed.train_step()["loss"]) == next_loss


def test_a_training_step_waits_for_the_device_once(tmp_path, monkeypatch):
    """A step's metrics stay tensors until a logged step converts them: the one conversion
    is whether the step was finite (train_step called .item() about 15 times, a GPU sync
    each)."""
    trainer = Trainer(tiny_config(2), DataSpec(SCENE), tmp_path / "run")
    trainer.train_step()
    conversions = []
    for name in ("item", "tolist", "__float__", "__int__", "__bool__"):
        real = getattr(torch.Tensor, name)

        def counted(self, *args, _real=real, _name=name, **kwargs):
            conversions.append(_name)
            return _real(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, counted)
    trainer.step += 1
    trainer.train_step()
    monkeypatch.undo()
    assert conversions == ["__bool__"]


def test_an_unreadable_held_out_image_is_said(tmp_path, capsys):
    """Validation falls back to a training view with a warning that says why (a corrupt test
    image used to switch it over silently)."""
    root = write_transforms_capture(
        tmp_path / "cap", make_rig(n=4), splits={"train": [0, 1, 2], "test": [3]}
    )
    image = root / "images" / "003.png"
    image.write_bytes(image.read_bytes()[:60])  # the header is read for the whole capture
    trainer = Trainer(tiny_config(1), DataSpec(str(root)), tmp_path / "run")
    err = capsys.readouterr().err
    assert trainer.val_scene is None
    assert "no held-out validation" in err and "003.png" in err, err


def test_training_and_opening_a_run_leave_the_process_settings_alone(tmp_path):
    """Flushing denormals is the ``neuralsurf`` command's choice (``cpu_settings``): a
    Trainer or open_run in a caller's process used to flush them for good."""
    subnormal = torch.full((4,), 1e-39)
    Trainer(tiny_config(1), DataSpec(SCENE), tmp_path / "run").fit(progress=False)
    open_run(tmp_path / "run", "cpu")
    assert bool((subnormal * 1.0).ne(0).all())


def test_time_budget_stops_cleanly(tmp_path):
    run = tmp_path / "run"
    summary = Trainer(tiny_config(30), DataSpec(SCENE), run).fit(minutes=1e-5, progress=False)
    assert summary["reason"] == "time budget of 1e-05 min reached"
    assert 1 <= summary["step"] < 30 and not summary["interrupted"]
    assert load_checkpoint(run / "checkpoint.pt")["step"] == summary["step"]


def test_existing_run_needs_resume(tmp_path):
    run = tmp_path / "run"
    Trainer(tiny_config(1), DataSpec(SCENE), run).fit(progress=False)
    with pytest.raises(NeuralsurfError, match="already holds a run"):
        Trainer(tiny_config(1), DataSpec(SCENE), run)
    with pytest.raises(NeuralsurfError, match="no checkpoint"):
        Trainer.resume(tmp_path / "empty")


def test_cli_fit_end_to_end(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["fit", SCENE, "-o", str(run), "--iterations", "5", "--quiet"]
    args += tiny_args()
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "completed at step 5" in out and "mesh.ply" in out
    for name in ("config.json", "checkpoint.pt", "log.jsonl", "mesh.ply", "val/0000005.png"):
        assert (run / name).is_file(), name
    cfg = from_dict(TrainConfig, json.loads((run / "config.json").read_text()))
    assert cfg.schedule.iterations == 5 and cfg.model.sdf.grid.levels == 4
    rows = read_log(run)
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4, 5]
    assert any("val_psnr" in r for r in rows)
    assert (run / "mesh.ply").read_bytes().startswith(b"ply")

    # The run report: curves plot, validation thumbnail and mesh statistics.
    report = (run / "report.md").read_text()
    assert "report_curves.png" in report and "val/0000005.png" in report
    assert (run / "report_curves.png").stat().st_size > 1000
    summary = json.loads((run / "report.json").read_text())
    assert summary["steps"] == 5 and summary["mesh"]["faces"] > 0

    # Held-out image metrics of the run: finite PSNR/SSIM, per view, JSON in the run folder.
    assert main(["eval", str(run), "--images", "--max-views", "2"]) == 0
    images = json.loads((run / "metrics_images_test.json").read_text())
    assert len(images["per_view"]) == 1 and 0 < images["psnr"] < 100  # 8 views: 1 test view
    assert "Metrics: images_test" in (run / "report.md").read_text()

    # The mesh command, to another format and resolution, and eval of a run against a GT.
    obj = tmp_path / "mesh.obj"
    assert main(["mesh", str(run), "--resolution", "40", "--block", "16", "-o", str(obj)]) == 0
    assert obj.is_file() and "wrote" in capsys.readouterr().out
    assert main(["eval", str(run), "--gt", str(run / "mesh.ply"), "--samples", "2000"]) == 0
    assert json.loads((run / "metrics_geometry.json").read_text())["chamfer"] < 1e-6

    # Renders of held-out views and an orbit.
    assert main(["render", str(run), "--max-views", "1", "--what", "rgb,normal"]) == 0
    assert any((run / "render").glob("*_rgb.png")) and any((run / "render").glob("*_normal.png"))
    assert main(["render", str(run), "--orbit", "3", "-o", str(tmp_path / "orbit")]) == 0
    assert any((tmp_path / "orbit").glob("orbit_rgb.*"))

    # The same command again would overwrite the run: refused, one line, exit code 2.
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("neuralsurf: ") and "--resume" in err and err.count("\n") == 1

    # --resume continues from the checkpoint with more iterations.
    assert (
        main(["fit", "-o", str(run), "--resume", "--iterations", "7", "--quiet", "--no-mesh"]) == 0
    )
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 7
    assert [r["step"] for r in read_log(run) if "loss" in r][-2:] == [6, 7]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--minutes", "0"], "--minutes must be positive"),
        (["--iterations", "0"], "--iterations must be between 1 and 10^8"),
        (["--set", "schedule.nope=1"], "unknown setting 'schedule.nope'"),
    ],
)
def test_cli_fit_bad_arguments(tmp_path, capsys, extra, message):
    assert main(["fit", SCENE, "-o", str(tmp_path / "run"), "--quiet", *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_time_budget_completes_the_whole_schedule(tmp_path):
    """fit --minutes without --iterations lays the schedule over the budget: training ends at
    the budget with the learning rate decayed, every level active and cos-annealing done,
    whatever the machine's speed."""
    # No occupancy grid: its refresh takes longer than the last 5 % of a 3-second schedule, and
    # a step that jumps over both lr milestones never trains at the final rate.
    cfg = tiny_config(3000, "sampling.occupancy_res=0")
    cfg.budget_minutes = 0.05
    run = tmp_path / "run"
    summary = Trainer(cfg, DataSpec(SCENE), run).fit(progress=False)
    assert "whole schedule done" in summary["reason"]
    rows = [r for r in read_log(run) if "loss" in r]
    longest = max(b["elapsed_s"] - a["elapsed_s"] for a, b in zip(rows, rows[1:], strict=False))
    assert 3.0 <= summary["elapsed_s"] <= 3.0 + longest  # the step that crossed it, no more
    last = rows[-1]
    assert last["schedule_step"] == 3000 and last["step"] < 3000
    assert last["lr_factor"] == pytest.approx(cfg.schedule.decay_gamma**2)
    assert last["active_levels"] == cfg.model.sdf.grid.levels and last["cos_anneal"] == 1.0
    steps = [r["schedule_step"] for r in rows]
    assert steps == sorted(steps), "the schedule never goes back"
    assert torch.load(run / "checkpoint.pt", weights_only=False)["schedule_step"] == 3000


@pytest.mark.parametrize("explore", [0.0, 0.0625])
def test_an_empty_occupancy_grid_cannot_freeze_the_surface(tmp_path, explore):
    """The fox's collapse on a small case: an SDF with no surface inside the sphere (its
    output pushed up by 0.75) empties the occupancy grid at its first refresh. Without
    exploring rays nothing is sampled again and the SDF never moves; with them the SDF keeps
    learning and the grid finds a surface again."""
    cfg = tiny_config(iterations=150)
    cfg.sampling = dataclasses.replace(
        cfg.sampling,
        occupancy_res=32,
        occupancy_every=8,
        occupancy_warmup=0,
        occupancy_explore=explore,
    )
    trainer = Trainer(cfg, DataSpec(SCENE), tmp_path / "run")
    with torch.no_grad():
        trainer.model.sdf.linears[-1].bias[0] += 0.75
    trainer.fit(progress=False)
    rows = [r for r in read_log(tmp_path / "run") if "loss" in r]
    if explore == 0:
        # The collapse: no ray sampled and no surface, for good.
        assert all(r["sampled_rays"] == 0 and r["occupancy"] == 0.0 for r in rows)
    else:
        assert rows[0]["occupancy"] == 0.0 and all(r["sampled_rays"] > 0 for r in rows)
        assert rows[-1]["occupancy"] > 0.0, [r["occupancy"] for r in rows[::10]]


def test_list_settings_names_every_setting_with_its_doc(capsys):
    assert main(["fit", "--list-settings", "--preset", "neuralangelo"]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = [line.split(" = ", 1)[0] for line in lines]
    assert len(names) == len(set(names)) >= 60
    assert "model.sdf.grid.log2_table = 22 (in [4, 24]): " in "\n".join(lines)
    undocumented = [line for line in lines if line.endswith(": ")]
    assert not undocumented, undocumented


def test_with_masks_the_colour_loss_asks_only_for_the_object():
    """With the mask loss the background network is off, so the scenery's pixels cannot be
    rendered: as in NeuS, the colour term counts the rays inside the mask alone (before, the
    whole image was asked for, the scenery's pixels fighting the mask term)."""
    pred = torch.zeros(6, 3)
    mask = torch.tensor([True, True, False, True, False, False])
    target = torch.where(mask[:, None], torch.full((6, 3), 0.25), torch.ones(6, 3))
    assert torch.isclose(rgb_l1(pred, target, mask), torch.tensor(0.25))
    assert torch.isclose(rgb_l1(pred, target), torch.tensor(0.625))  # 3 rays at 1, 3 at 0.25
    scenery = target.clone()
    scenery[~mask] = 0.5  # whatever the scenery looks like
    assert rgb_l1(pred, scenery, mask) == rgb_l1(pred, target, mask)
    assert rgb_l1(pred, target, torch.zeros(6, dtype=torch.bool)) == 0  # no object ray: no NaN
