"""Which pixels a step draws (the error map of ``pixel_sampling=error``: in bounds, where the
error is) and where in each pixel its ray goes (``pixel_jitter``)."""

from __future__ import annotations

import torch

from neuralsurf.data.cameras import camera_rays, project
from neuralsurf.settings.config import TrainConfig
from neuralsurf.train.pixels import ErrorMap, PixelSampler, ray_points


def test_draws_stay_inside_images_whose_size_is_not_a_multiple_of_the_tile():
    m = ErrorMap(3, width=21, height=10, tile=8, uniform_share=0.25)
    g = torch.Generator().manual_seed(0)
    idx, cols, rows = m.draw(64, g)
    m.update(idx, cols, rows, torch.rand(64, generator=g))
    # The edge tiles (5 and 2 pixels wide) carry all the error now.
    m.errors.zero_()
    m.errors[m.tiles_x - 1] = 1.0  # image 0, top-right tile: columns 16..20
    m.errors[(2 * m.tiles_y + 1) * m.tiles_x] = 1.0  # image 2, bottom-left: rows 8..9
    idx, cols, rows = m.draw(4000, g)
    assert idx.min() >= 0 and idx.max() < 3
    assert cols.min() >= 0 and cols.max() < 21 and rows.min() >= 0 and rows.max() < 10
    driven = slice(1000, None)  # the last 3/4 of the draws follow the error
    in_a = (idx[driven] == 0) & (cols[driven] >= 16) & (rows[driven] < 8)
    in_b = (idx[driven] == 2) & (cols[driven] < 8) & (rows[driven] >= 8)
    assert bool((in_a | in_b).all())
    assert set(cols[driven][in_a].tolist()) == set(range(16, 21))  # every column of the tile
    assert set(rows[driven][in_b].tolist()) == {8, 9}


def test_the_first_batch_sets_every_tile_and_later_ones_replace_their_tiles():
    m = ErrorMap(2, width=16, height=16, tile=8, uniform_share=0.5)
    g = torch.Generator().manual_seed(0)
    idx, cols, rows = m.draw(10, g)
    assert len(idx) == 10  # before any error is known every draw is uniform
    two_rays = torch.tensor([0, 0]), torch.tensor([1, 2]), torch.tensor([1, 1])
    m.update(*two_rays, torch.tensor([0.2, 0.4]))
    torch.testing.assert_close(m.errors[1:], torch.full((7,), 0.3))
    assert abs(float(m.errors[0]) - 0.3) < 1e-6  # the mean of the two rays in tile 0
    m.update(torch.tensor([1]), torch.tensor([15]), torch.tensor([15]), torch.tensor([0.9]))
    assert abs(float(m.errors[7]) - 0.9) < 1e-6
    i, c, r = m.draw(20000, g)
    counts = torch.bincount((i * 2 + r // 8) * 2 + c // 8, minlength=8).float()
    # Half uniform (1/8 of it to each tile), half in proportion to 0.9 : 0.3 x 7.
    expected = 0.5 / 8 + 0.5 * m.errors / m.errors.sum()
    torch.testing.assert_close(counts / counts.sum(), expected, atol=0.01, rtol=0)
    state = m.state()
    other = ErrorMap(2, width=16, height=16, tile=8, uniform_share=0.5)
    other.restore(state)
    assert torch.equal(other.errors, m.errors) and other.started


def test_rays_whose_error_is_not_finite_leave_the_map_as_it_was():
    m = ErrorMap(1, width=16, height=16, tile=8, uniform_share=0.5)
    ray = torch.tensor([0]), torch.tensor([0]), torch.tensor([0])
    m.update(*ray, torch.tensor([float("nan")]))
    assert not m.started and bool((m.errors == 0).all())
    m.update(*ray, torch.tensor([0.5]))
    m.update(
        torch.tensor([0, 0]),
        torch.tensor([0, 9]),
        torch.tensor([0, 0]),
        torch.tensor([float("inf"), 0.1]),
    )
    assert float(m.errors[0]) == 0.5 and abs(float(m.errors[1]) - 0.1) < 1e-6
    m.draw(16, torch.Generator().manual_seed(0))  # still a distribution


def test_the_error_driven_share_fades_over_the_epochs_drawn():
    # 1 image of 16 x 16 = 256 pixels; fading from 1 to 3 epochs (256 to 768 rays drawn)
    m = ErrorMap(1, width=16, height=16, tile=8, uniform_share=0.5, fade=(1.0, 3.0))
    g = torch.Generator().manual_seed(0)
    m.update(torch.tensor([0]), torch.tensor([0]), torch.tensor([0]), torch.tensor([1.0]))
    m.errors.zero_()
    m.errors[3] = 1.0  # all the error in the bottom-right tile
    for drawn, weight in ((0, 1.0), (255, 1.0), (512, 0.5), (768, 0.0), (10_000, 0.0)):
        m.drawn = drawn
        assert m.weight() == weight
        idx, cols, rows = m.draw(20000, g)
        assert m.drawn == drawn + 20000
        driven = 0.5 * weight
        in_tile = float(((cols >= 8) & (rows >= 8)).float().mean())
        assert abs(in_tile - (driven + (1 - driven) * 0.25)) < 0.01, (drawn, in_tile)
    m.drawn = 300
    other = ErrorMap(1, width=16, height=16, tile=8, uniform_share=0.5, fade=(1.0, 3.0))
    other.restore(m.state())
    assert other.drawn == 300  # a resumed run fades where it left off
    # The setting's default and the map's own mean the same: never, however long it runs.
    for fade in ({}, {"fade": TrainConfig().error_fade}):
        never = ErrorMap(1, width=16, height=16, tile=8, uniform_share=0.5, **fade)
        never.drawn = 10**12
        assert never.weight() == 1.0


def test_the_slices_of_three_processes_make_the_draw_of_one():
    error_map = ErrorMap(3, width=16, height=8, tile=4, uniform_share=0.5)
    error_map.update(torch.tensor([1]), torch.tensor([2]), torch.tensor([3]), torch.tensor([0.5]))
    for em in (None, error_map):

        def draw(rank: int, world: int, em=em):
            sampler = PixelSampler(10, 3, 16, 8, em, rank, world)
            return sampler.draw(7, torch.Generator().manual_seed(3))

        idx, pixels, keys, drawn = draw(0, 1)
        assert keys.tolist() == list(range(70, 80))  # the jitter keys of step 7
        assert torch.equal(pixels, torch.stack(drawn[1:], -1)) and torch.equal(idx, drawn[0])
        parts = [draw(r, 3) for r in range(3)]
        assert [len(p[0]) for p in parts] == [3, 3, 4]
        for i, whole in enumerate((idx, pixels, keys)):
            assert torch.equal(torch.cat([p[i] for p in parts]), whole)
        assert all(torch.equal(a, b) for p in parts for a, b in zip(p[3], drawn, strict=True))


def test_jittered_rays_land_anywhere_inside_their_own_pixel_and_nowhere_else():
    n = 4000
    pixels = torch.stack([torch.randint(0, 40, (n,)), torch.randint(0, 30, (n,))], -1)
    keys = torch.arange(n, dtype=torch.int64) + 123 * n
    assert ray_points(pixels, keys, jitter=False) is pixels  # centres: integer pixels, +0.5

    points = ray_points(pixels, keys, jitter=True)
    assert torch.equal(points, ray_points(pixels, keys, jitter=True))  # a function of the key
    offset = points - pixels
    assert offset.min() >= 0 and offset.max() < 1
    # The whole pixel is covered, not only its centre: each quarter gets about a quarter.
    quarter = (offset[:, 0] >= 0.5).long() * 2 + (offset[:, 1] >= 0.5).long()
    assert torch.bincount(quarter, minlength=4).min() > 0.2 * n

    # The rays go where the points say: projected back, each lands at its point of its pixel.
    K = torch.tensor([[50.0, 0.0, 20.0], [0.0, 50.0, 15.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64)
    o, d = camera_rays(K, c2w, points)
    uv, _ = project(o + 3.0 * d, K, c2w)
    assert torch.allclose(uv, points, atol=1e-9)
    assert torch.equal(uv.floor().long(), pixels)
