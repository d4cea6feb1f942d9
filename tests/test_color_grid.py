"""The colour network's own hash grid (``model.color.encoding=hashgrid``): what it reads, what
it learns, and a run that uses it end to end (training, resume, mesh colours)."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
from tiny import tiny_config

from neuralsurf.data.spec import DataSpec
from neuralsurf.encoding.hashgrid import HashGridConfig, level_resolutions, level_rows
from neuralsurf.errors import NeuralsurfError
from neuralsurf.field.color import ColorConfig, ColorNetwork, cap_grid
from neuralsurf.report import LOG, log_rows, write_report
from neuralsurf.run import open_run
from neuralsurf.settings.config import TrainConfig, apply_overrides
from neuralsurf.settings.presets import preset
from neuralsurf.train import preflight
from neuralsurf.train.trainer import Trainer

SCENE = "synthetic:sphere?views=8&size=24"
GRID = HashGridConfig(levels=3, features=2, log2_table=10, min_res=4, max_res=16, backend="torch")


def _inputs(n: int = 256, feature_dim: int = 8):
    g = torch.Generator().manual_seed(0)
    x = torch.rand(n, 3, generator=g) * 1.6 - 0.8
    normal = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    view = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    return x, normal, view, torch.randn(n, feature_dim, generator=g)


def _network(encoding: str) -> ColorNetwork:
    torch.manual_seed(0)
    cfg = ColorConfig(hidden=16, layers=1, encoding=encoding, grid=GRID)
    return ColorNetwork(cfg, feature_dim=8, n_images=1)


def test_the_colour_reads_its_grid_at_the_point():
    net = _network("hashgrid")
    assert net.mlp[0].in_features == _network("none").mlp[0].in_features + 3 * 2
    x, normal, view, feature = _inputs()
    before = net(x, normal, view, feature)
    with torch.no_grad():
        net.grid.table.add_(torch.randn_like(net.grid.table))
    after = net(x, normal, view, feature)
    assert (after - before).abs().max() > 1e-3  # the table's values reach the colour


def test_the_grid_learns_and_gives_the_points_no_gradient():
    net = _network("hashgrid")
    x, normal, view, feature = _inputs()
    x.requires_grad_(True)
    # Only the grid's part of the input path: the MLP's xyz columns zeroed.
    with torch.no_grad():
        net.mlp[0].weight[:, :3] = 0.0
    net(x, normal, view, feature).sum().backward()
    assert net.grid.table.grad is not None and net.grid.table.grad.abs().sum() > 0
    assert x.grad is None or x.grad.abs().max() == 0  # the colour moves no point


def test_encoding_and_grid_are_settings():
    cfg = apply_overrides(
        TrainConfig(), ["model.color.encoding=hashgrid", "model.color.grid.max_res=2048"]
    )
    assert cfg.model.color.encoding == "hashgrid" and cfg.model.color.grid.max_res == 2048
    with pytest.raises(NeuralsurfError, match="model.color.encoding"):
        apply_overrides(TrainConfig(), ["model.color.encoding=fourier"])


def test_a_run_with_a_colour_grid_trains_resumes_and_colours_its_mesh(tmp_path):
    extra = [
        "model.color.encoding=hashgrid",
        "model.color.grid.levels=3",
        "model.color.grid.log2_table=10",
        "model.color.grid.min_res=4",
        "model.color.grid.max_res=16",
    ]
    cfg = tiny_config(4, "schedule.decay_at=[]", "schedule.anneal_end=0", *extra)
    a = Trainer(cfg, DataSpec(SCENE), tmp_path / "a")
    a.fit(progress=False)
    short = dataclasses.replace(cfg, schedule=dataclasses.replace(cfg.schedule, iterations=3))
    Trainer(short, DataSpec(SCENE), tmp_path / "b").fit(progress=False)
    b = Trainer.resume(tmp_path / "b")
    assert b.cfg.model.color.encoding == "hashgrid"
    b.cfg.schedule.iterations = 4
    b.fit(progress=False)
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert "color.grid.table" in sa
    for k in sa:
        torch.testing.assert_close(sb[k], sa[k], rtol=0, atol=1e-6, msg=k)
    table = a.model.color.grid.table
    assert (table - table.mean()).abs().max() > 1e-3  # trained away from its 1e-4 start

    run = open_run(tmp_path / "a")
    mesh = run.mesh(resolution=24, colors=True)
    assert len(mesh.faces) > 0
    assert mesh.colors is not None and mesh.colors.shape == mesh.vertices.shape


def test_memory_check_names_every_grid_largest_first(monkeypatch):
    """Several grids that together do not fit: the message gives the total and each grid's
    share, the largest (the one to lower first) first."""
    cfg = apply_overrides(  # the SDF's 12 x 2 x 2^19, the colour's 12 x 2 x 2^20
        preset("neuralangelo-fast"),
        ["model.color.encoding=hashgrid", "model.color.grid.log2_table=20"],
    )
    sdf, color = cfg.model.sdf.grid, cfg.model.color.grid
    # Rows as the packed tables hold them: a dense level's vertices, a hashed level's 2^T.
    rows = [sum(level_rows(level_resolutions(g), 2**g.log2_table)) for g in (sdf, color)]
    need = sum(16 * g.features * n for g, n in zip((sdf, color), rows, strict=True))
    assert need < sum(16 * g.levels * g.features * 2**g.log2_table for g in (sdf, color))
    pages = {"SC_PAGE_SIZE": 4096, "SC_PHYS_PAGES": need // 4096}  # less than 1.25x the need
    monkeypatch.setattr(preflight.os, "sysconf", pages.__getitem__)
    with pytest.raises(NeuralsurfError) as err:
        preflight.check_memory(cfg, torch.device("cpu"))
    msg = str(err.value)
    assert f"need {need / 2**30:.1f} GiB" in msg
    assert msg.index("'model.color.grid'") < msg.index("'model.sdf.grid'")  # 2^20 before 2^19
    assert "lower log2_table" in msg
    pages["SC_PHYS_PAGES"] = 2 * need // 4096  # fits
    preflight.check_memory(cfg, torch.device("cpu"))


def test_the_pixel_footprint_is_twice_the_focal_length_over_the_gap_to_the_sphere():
    """A cell of a ``2 f / (d - 1)`` grid over the cube is one pixel wide at the sphere's front,
    from the median camera; cameras inside the sphere can come as close as they like."""
    for size, fov, distance in [(64, 45.0, 2.7), (24, 60.0, 4.0)]:
        scene = DataSpec(f"synthetic:sphere?views=8&size={size}&fov={fov}&distance={distance}")
        scene = scene.load("train", 1)
        focal = 0.5 * size / math.tan(math.radians(fov) / 2)
        assert scene.pixel_footprint() == pytest.approx(2 * focal / (distance - 1), rel=1e-6)
    inside = scene.c2w.clone()
    inside[:, :3, 3] *= 0.2  # every camera at 0.8 of the radius
    assert math.isinf(dataclasses.replace(scene, c2w=inside).pixel_footprint())


PRESET_GRID = preset("neuralangelo-fast").model.color


@pytest.mark.parametrize(
    "footprint, levels",
    [  # DTU at 400 px, the fox at 270 px, Spot at 200 px, the demo at 64 px
        (755.0, [128, 194, 294, 445, 675, 1024]),
        (1571.0, [128, 194, 294, 445, 675, 1024]),
        (286.0, [128, 194, 294, 446]),
        (91.0, [128]),
    ],
)
def test_the_cap_keeps_the_levels_no_finer_than_twice_the_footprint(footprint, levels):
    capped, note = cap_grid(PRESET_GRID, footprint)
    assert capped.encoding == "hashgrid" and level_resolutions(capped.grid) == levels
    assert (note is None) == (capped == PRESET_GRID)
    if note is not None:
        assert f"{len(levels)} of its 6 levels kept" in note and "model.color.grid_cap" in note
    assert cap_grid(capped, footprint) == (capped, None)  # a capped grid stays as it is


def test_pixels_coarser_than_every_level_leave_no_grid_and_a_zero_cap_keeps_them_all():
    capped, note = cap_grid(PRESET_GRID, 60.0)  # 2 x 60 < 128, the coarsest level
    assert capped.encoding == "none" and "reads no grid" in note
    uncapped = dataclasses.replace(PRESET_GRID, grid_cap=0.0)
    assert cap_grid(uncapped, 60.0) == (uncapped, None)
    official = preset("neuralangelo").model.color
    assert cap_grid(official, 60.0) == (official, None)  # no grid, nothing to cap


def test_a_run_caps_its_colour_grid_from_its_cameras_and_keeps_it(tmp_path):
    """The cap is chosen once, from the training cameras, and is part of the run: its config,
    its log and report, a resume and ``open_run`` all build the same model."""
    extra = ["model.color.grid.levels=4", "model.color.grid.min_res=8"]
    cfg = tiny_config(3, *extra, "model.color.grid.max_res=512")  # levels 8, 32, 128, 512
    scene = DataSpec(SCENE)  # 24 px at 2.7 radii: a footprint of 34, a cap of 68
    trainer = Trainer(cfg, scene, tmp_path / "run")
    assert cfg.model.color.grid.levels == 4  # the caller's settings are left alone
    grid = trainer.cfg.model.color.grid
    assert level_resolutions(grid) == [8, 32] and trainer.model.color.grid.cfg == grid
    trainer.fit(progress=False)
    assert (
        json.loads((tmp_path / "run/config.json").read_text())["model"]["color"]["grid"]["levels"]
        == 2
    )
    notes = [r["note"] for r in log_rows(tmp_path / "run" / LOG) if "note" in r]
    assert len(notes) == 1 and "2 of its 4 levels kept, 8-32 of 8-512" in notes[0]
    assert notes[0] in write_report(tmp_path / "run").read_text()

    resumed = Trainer.resume(tmp_path / "run")
    assert resumed.cfg.model.color == trainer.cfg.model.color and not resumed.notes
    resumed.cfg.schedule.iterations = 5
    resumed.fit(progress=False)
    notes = [r for r in log_rows(tmp_path / "run" / LOG) if "note" in r]
    assert len(notes) == 1  # said once, when the run started
    run = open_run(tmp_path / "run")
    assert level_resolutions(run.model.color.grid.cfg) == [8, 32]
    torch.testing.assert_close(run.model.color.grid.table, resumed.model.color.grid.table.cpu())
