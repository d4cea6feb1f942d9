"""The background model beyond the unit sphere: its contraction and what each encoding can
hold."""

from __future__ import annotations

import math

import torch

from neuralsurf.field.background import BackgroundConfig, BackgroundNeRF, contract


def test_contraction_maps_outer_space_into_the_shell():
    d = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    r = torch.logspace(0, 6, 64)[:, None]
    c = contract(d * r)
    torch.testing.assert_close(c.norm(dim=-1), (2.0 - 1.0 / r)[:, 0])
    torch.testing.assert_close(torch.nn.functional.normalize(c, dim=-1), d)
    assert c.norm(dim=-1).max() < 2.0


def fit_stripes(cfg: BackgroundConfig, steps: int = 300) -> float:
    """Train a background on far scenery that is dark with thin bright stripes (a table edge
    seen from afar: 0.03 rad wide) and return its mean squared error on fresh directions."""
    torch.manual_seed(0)
    model = BackgroundNeRF(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)

    def scenery(n: int):
        d = torch.nn.functional.normalize(torch.randn(n, 3), dim=-1)
        azimuth = torch.atan2(d[:, 1], d[:, 0])
        bright = (torch.remainder(azimuth, 0.4) < 0.03).float()
        return d * 20.0, d, bright[:, None].expand(n, 3)

    for _ in range(steps):
        x, d, target = scenery(4096)
        _, rgb = model(x, d)
        loss = ((rgb - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        x, d, target = scenery(20000)
        return ((model(x, d)[1] - target) ** 2).mean().item()


def test_the_hash_grid_holds_detail_the_fast_fourier_background_blurs():
    """The fast preset's positional encoding (6 frequencies) cannot place a 0.03 rad stripe;
    the hash grid over the contracted space can, with a smaller network."""
    fourier = fit_stripes(BackgroundConfig(encoding="fourier", freqs=6, hidden=64, layers=3))
    grid = fit_stripes(BackgroundConfig(encoding="hashgrid", hidden=64, layers=1))
    stripes = 0.03 / 0.4  # the error of predicting dark everywhere
    assert fourier > 0.6 * stripes, fourier
    assert grid < 0.3 * fourier, (grid, fourier)
    assert math.isfinite(grid)


def test_without_view_dependence_each_point_has_one_colour():
    """``view_degree=0``: the colour head sees no view direction, so one point looks the same
    from every side; with the default degree 3 it does not."""
    x = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1) * 3.0
    a = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    b = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    for degree, same in ((0, True), (3, False)):
        torch.manual_seed(0)
        model = BackgroundNeRF(BackgroundConfig(hidden=16, layers=2, freqs=4, view_degree=degree))
        (density_a, rgb_a), (density_b, rgb_b) = model(x, a), model(x, b)
        torch.testing.assert_close(density_a, density_b, rtol=0, atol=0)
        assert torch.equal(rgb_a, rgb_b) == same
