"""Grid construction, CIC deposition and interpolation (Sec. III A), the serial/parallel twins,
and the CIC kernel shared with the analysis fields (grainfall.fluid.cic)."""

from __future__ import annotations

import numba
import numpy as np
import pytest

import grainfall
import grainfall.fluid.twins as twins_module
from grainfall.analysis.fields import deposit_cic, interpolate_bilinear
from grainfall.fluid import cic
from grainfall.fluid.grid import (
    PARALLEL_MIN_GRAINS,
    Grid,
    cic_weight_sums,
    deposit,
    interpolate,
)


def random_grains(grid: Grid, n: int, seed: int = 0, margin: float = 0.0):
    rng = np.random.default_rng(seed)
    lo = margin
    pos = np.c_[rng.uniform(lo, grid.width - lo, n), rng.uniform(lo, grid.height - lo, n)]
    vel = rng.normal(size=(n, 2))
    radius = rng.uniform(0.8, 1.2, n) * 0.2 * min(grid.dx, grid.dy)
    return np.ascontiguousarray(pos), vel, radius


def test_grid_from_water_preset_tiles_the_cell():
    cfg = grainfall.preset("water")
    g = Grid.from_config(cfg)
    assert (g.nx, g.ny) == (143, 229)
    assert g.nx * g.dx == pytest.approx(cfg.width, rel=1e-14)
    assert g.ny * g.dy == pytest.approx(cfg.height, rel=1e-14)
    assert abs(g.dx / g.dy - 1) < 0.01
    assert g.dx == pytest.approx(2.5 * 140e-6, rel=0.01)
    np.testing.assert_allclose(g.x[[0, -1]], [g.dx / 2, cfg.width - g.dx / 2])


def deposit_all(g, pos, vel, radius):
    rs = np.empty(g.shape)
    ux = np.empty(g.shape)
    uy = np.empty(g.shape)
    deposit(g, pos, vel, radius, rs, ux, uy)
    return rs, ux, uy


def test_deposition_conserves_area_and_momentum_including_walls_and_corners():
    g = Grid.from_size(1.3e-3, 2.1e-3, 3.5e-4)
    pos, vel, radius = random_grains(g, 500)
    # grains touching the walls and sitting in the corners
    pos[:4] = [[0.0, 0.0], [g.width, g.height], [0.0, g.height], [1e-9, g.height / 2]]
    rs, ux, uy = deposit_all(g, pos, vel, radius)
    area = np.pi * radius**2
    assert rs.sum() * g.cell_area == pytest.approx(area.sum(), rel=1e-13)
    mom = np.array([(rs * ux).sum(), (rs * uy).sum()]) * g.cell_area
    np.testing.assert_allclose(mom, (area[:, None] * vel).sum(0), rtol=1e-12)


def test_rigid_translation_gives_exactly_that_velocity_and_zero_where_empty():
    g = Grid.from_size(2e-3, 2e-3, 2.5e-4)
    pos, _, radius = random_grains(g, 40, seed=3)
    pos[:, 1] *= 0.5  # upper half empty
    vel = np.tile([0.0123, -0.0456], (40, 1))
    rs, ux, uy = deposit_all(g, pos, vel, radius)
    full = rs > 0
    np.testing.assert_allclose(ux[full], 0.0123, rtol=1e-14)
    np.testing.assert_allclose(uy[full], -0.0456, rtol=1e-14)
    assert np.all(ux[~full] == 0) and np.all(uy[~full] == 0)
    assert (~full).sum() > 0


def test_interpolation_of_linear_field_is_exact_away_from_walls():
    g = Grid.from_size(2e-3, 3e-3, 2.5e-4)
    X, Y = np.meshgrid(g.x, g.y)
    stack = np.stack([3.0 + 2e3 * X - 5e2 * Y, np.full_like(X, 7.0)], axis=-1)
    pos, _, _ = random_grains(g, 300, seed=1, margin=0.5 * max(g.dx, g.dy))
    out = np.empty((300, 2))
    interpolate(g, np.ascontiguousarray(stack), pos, out)
    np.testing.assert_allclose(out[:, 0], 3.0 + 2e3 * pos[:, 0] - 5e2 * pos[:, 1], rtol=1e-12)
    np.testing.assert_allclose(out[:, 1], 7.0, rtol=1e-14)


def test_interpolation_is_the_transpose_of_deposition():
    """sum_p V_p g(x_p) = sum_ij g_ij sum_p w_pij V_p: exchanged force totals are conserved."""
    g = Grid.from_size(1.5e-3, 2e-3, 2.5e-4)
    pos, _, radius = random_grains(g, 400, seed=2)
    pos[:2] = [[0.0, 0.0], [g.width, g.height]]
    rng = np.random.default_rng(5)
    field = rng.normal(size=g.shape)
    vol = np.pi * radius**2
    out = np.empty((400, 1))
    interpolate(g, np.ascontiguousarray(field[:, :, None]), pos, out)
    lhs = (vol * out[:, 0]).sum()
    rhs = (field * cic_weight_sums(g, pos, vol)).sum()
    assert lhs == pytest.approx(rhs, rel=1e-12)


def test_deposition_and_interpolation_are_bitwise_independent_of_thread_count(monkeypatch):
    """The parallel twins (used from PARALLEL_MIN_GRAINS grains on) sum in the serial order."""
    monkeypatch.setattr(twins_module, "PARALLEL_MIN_THREADS", 2)
    g = Grid.from_size(6e-3, 8e-3, 2.5e-4)
    n = PARALLEL_MIN_GRAINS + 1000
    pos, vel, radius = random_grains(g, n, seed=4)
    stack = np.ascontiguousarray(np.random.default_rng(1).normal(size=(g.ny, g.nx, 3)))
    nthreads = numba.get_num_threads()
    results = []
    try:
        for threads in (1, numba.config.NUMBA_NUM_THREADS):
            numba.set_num_threads(threads)
            out = np.empty((n, 3))
            interpolate(g, stack, pos, out)
            results.append((*deposit_all(g, pos, vel, radius), out))
    finally:
        numba.set_num_threads(nthreads)
    for x, y in zip(*results, strict=True):
        assert np.array_equal(x, y)


def test_twins_are_two_compilations_of_one_body_with_their_own_cache_names():
    for k in (cic._scatter_deposit, cic._interpolate_kernel):
        assert k.parallel.targetoptions.get("parallel") is True
        assert not k.serial.targetoptions.get("parallel", False)
        assert k.parallel.py_func.__code__ is k.serial.py_func.__code__ is k.body.__code__
        assert k.parallel.py_func.__qualname__ != k.serial.py_func.__qualname__


def test_analysis_fields_use_the_fluid_kernel():
    """On a grid of square cells, the analysis deposit and interpolation are the fluid's CIC (to
    rounding: each keeps its own summation order)."""
    h = 1e-4
    nx, ny = 13, 20
    g = Grid(nx=nx, ny=ny, dx=h, dy=h, x=(np.arange(nx) + 0.5) * h, y=(np.arange(ny) + 0.5) * h)
    pos, _, radius = random_grains(g, 700, seed=6)
    pos[:3] = [[0.0, 0.0], [g.width, g.height], [0.0, 0.3 * g.height]]
    w = np.pi * radius**2
    np.testing.assert_allclose(
        deposit_cic(pos[:, 0], pos[:, 1], w, nx, ny, h), cic_weight_sums(g, pos, w), rtol=1e-13
    )
    field = np.random.default_rng(2).normal(size=g.shape)
    out = np.empty((pos.shape[0], 1))
    interpolate(g, np.ascontiguousarray(field[:, :, None]), pos, out)
    np.testing.assert_allclose(
        interpolate_bilinear(field, g.x, g.y, pos[:, 0], pos[:, 1]),
        out[:, 0],
        rtol=1e-12,
        atol=1e-14,
    )
