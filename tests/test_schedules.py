"""Schedules as pure step -> value functions, checked at key steps against their formulas."""

from __future__ import annotations

import dataclasses
import math

import pytest

from neuralsurf.encoding.hashgrid import HashGridConfig, growth_factor, level_resolutions
from neuralsurf.settings.schedules import (
    ScheduleConfig,
    active_levels,
    cos_anneal,
    curvature_weight,
    finite_difference_eps,
    growth_of,
    lr_factor,
    step_values,
)

CFG = ScheduleConfig(
    iterations=1000,
    warmup=100,
    decay_at=(0.6, 0.8),
    decay_gamma=0.1,
    progressive=True,
    init_active_levels=4,
    level_steps=50,
    curvature_weight=5e-4,
    curvature_warmup=200,
    anneal_end=0.1,
)
GRID = HashGridConfig(levels=12, features=2, log2_table=19, min_res=16, max_res=512)
RES = level_resolutions(GRID)


@pytest.mark.parametrize(
    "step, expected",
    [
        (0, 0.01),  # (step + 1) / warmup
        (49, 0.5),
        (99, 1.0),
        (100, 1.0),
        (599, 1.0),
        (600, 0.1),  # x0.1 at 60 %
        (799, 0.1),
        (800, 0.01),  # x0.01 at 80 %
        (999, 0.01),
    ],
)
def test_lr_factor(step, expected):
    assert lr_factor(CFG, step) == pytest.approx(expected, rel=1e-12)


def test_lr_factor_without_warmup_or_decay():
    assert lr_factor(dataclasses.replace(CFG, warmup=0), 0) == 1.0
    assert lr_factor(dataclasses.replace(CFG, decay_at=()), 999) == 1.0
    # Decay milestones scale with the number of iterations.
    assert lr_factor(dataclasses.replace(CFG, iterations=2000), 1199) == 1.0
    assert lr_factor(dataclasses.replace(CFG, iterations=2000), 1200) == pytest.approx(0.1)


@pytest.mark.parametrize(
    "step, expected",
    [(0, 4), (49, 4), (50, 5), (99, 5), (100, 6), (399, 11), (400, 12), (10**6, 12)],
)
def test_active_levels_progressive(step, expected):
    assert active_levels(CFG, step, 12) == expected == min(12, 4 + step // 50)


def test_active_levels_not_progressive():
    cfg = dataclasses.replace(CFG, progressive=False)
    assert [active_levels(cfg, s, 12) for s in (0, 50, 999)] == [12, 12, 12]
    # Never more than the grid has.
    assert active_levels(dataclasses.replace(CFG, init_active_levels=16), 0, 12) == 12


def test_eps_follows_the_finest_active_level():
    for active in (1, 4, 7, 12):
        assert finite_difference_eps(CFG, active, RES) == 1.0 / RES[active - 1]
    assert finite_difference_eps(CFG, 4, RES) == 1.0 / 41
    fixed = dataclasses.replace(CFG, eps_mode="fixed", eps_fixed=2e-3)
    assert finite_difference_eps(fixed, 4, RES) == 2e-3
    # No hash grid (the NeuS baseline): the fixed step.
    assert finite_difference_eps(CFG, 0, []) == CFG.eps_fixed


def test_eps_shrinks_as_levels_are_enabled():
    eps = [step_values(CFG, s, RES, growth_of(RES)).eps for s in range(0, 1000, 50)]
    assert all(a >= b for a, b in zip(eps[:-1], eps[1:], strict=True))
    assert eps[0] == 1.0 / RES[3] and eps[-1] == 1.0 / RES[-1]


@pytest.mark.parametrize(
    "step, active, expected",
    [
        (0, 4, 0.0),
        (50, 4, 5e-4 * 0.25),  # linear warm-up over 200 steps
        (100, 4, 5e-4 * 0.5),
        (200, 4, 5e-4),
        (200, 5, 5e-4 / 1.5),  # divided by the growth once per enabled level
        (500, 7, 5e-4 / 1.5**3),
        (900, 12, 5e-4 / 1.5**8),
    ],
)
def test_curvature_weight(step, active, expected):
    assert curvature_weight(CFG, step, active, 1.5) == pytest.approx(expected, rel=1e-12)


def test_curvature_weight_edge_cases():
    assert curvature_weight(dataclasses.replace(CFG, curvature_warmup=0), 0, 4, 1.5) == 5e-4
    # Not progressive: no level decay.
    flat = dataclasses.replace(CFG, progressive=False)
    assert curvature_weight(flat, 500, 12, 1.5) == 5e-4


@pytest.mark.parametrize(
    "step, expected", [(0, 0.0), (25, 0.25), (50, 0.5), (100, 1.0), (900, 1.0)]
)
def test_cos_anneal(step, expected):
    assert cos_anneal(CFG, step) == pytest.approx(expected, rel=1e-12)


def test_cos_anneal_off():
    assert cos_anneal(dataclasses.replace(CFG, anneal_end=0.0), 0) == 1.0


def test_growth_of_matches_the_grid():
    assert growth_of(RES) == pytest.approx(growth_factor(GRID), rel=1e-3)
    assert growth_of([16]) == 1.0 and growth_of([]) == 1.0
    assert growth_of([4, 8, 16, 32]) == pytest.approx(2.0)


@pytest.mark.parametrize("step", [0, 1, 49, 50, 199, 200, 333, 600, 999])
def test_step_values_combines_the_schedules(step):
    g = growth_of(RES)
    v = step_values(CFG, step, RES, g)
    active = active_levels(CFG, step, 12)
    assert v.lr_factor == lr_factor(CFG, step)
    assert v.active_levels == active
    assert v.eps == finite_difference_eps(CFG, active, RES)
    assert v.curvature_weight == curvature_weight(CFG, step, active, g)
    assert v.cos_anneal == cos_anneal(CFG, step)


def test_step_values_without_a_hash_grid():
    v = step_values(CFG, 100, [], 1.0)
    assert v.active_levels == 0
    assert v.eps == CFG.eps_fixed
    assert v.curvature_weight == pytest.approx(5e-4 * 0.5)
    assert math.isclose(v.cos_anneal, 1.0)
