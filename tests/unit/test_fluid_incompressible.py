"""Eq. (21): discrete operator convergence, solvability and the volume balance."""

from __future__ import annotations

import numpy as np
import pytest

import grainfall
from grainfall.fluid import FluidModel
from grainfall.fluid.incompressible import (
    face_transmissibility,
    grain_face_flux,
    poisson_rhs,
    volume_flux_y,
)
from grainfall.fluid.multigrid import MultigridSolver

W, H = 1.0, 1.5


def manufactured(x, y):
    """P = cos(pi x/W) cos(pi y/H) (no-flux walls), k = exp(1.5 s), f = div(k grad P)."""
    a = 1.5
    cx, sx = np.cos(np.pi * x / W), np.sin(np.pi * x / W)
    cy, sy = np.cos(np.pi * y / H), np.sin(np.pi * y / H)
    s = np.sin(2 * np.pi * x / W + 0.3) * cy
    k = np.exp(a * s)
    kx = k * a * (2 * np.pi / W) * np.cos(2 * np.pi * x / W + 0.3) * cy
    ky = -k * a * (np.pi / H) * np.sin(2 * np.pi * x / W + 0.3) * sy
    P = cx * cy
    px = -(np.pi / W) * sx * cy
    py = -(np.pi / H) * cx * sy
    lap = -((np.pi / W) ** 2 + (np.pi / H) ** 2) * P
    return P, k, kx * px + ky * py + k * lap


def solve_manufactured(n):
    nx, ny = n, int(1.5 * n)
    dx, dy = W / nx, H / ny
    x = (np.arange(nx) + 0.5) * dx
    y = (np.arange(ny) + 0.5) * dy
    X, Y = np.meshgrid(x, y)
    P, k, f = manufactured(X, Y)
    tx = np.empty((ny, nx + 1))
    ty = np.empty((ny + 1, nx))
    face_transmissibility(k, dx, dy, tx, ty)
    b = -f * dx * dy
    b -= b.mean()
    s = MultigridSolver(nx, ny)
    s.set_operator(tx, ty, None)
    Ph = np.zeros((ny, nx))
    s.solve(b, Ph, 1e-12)
    return np.abs(Ph - (P - P.mean())).max()


def test_second_order_convergence_with_variable_permeability():
    errs = [solve_manufactured(n) for n in (16, 32, 64)]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(rates > 1.8), (errs, rates)
    assert errs[-1] < 2e-3


def test_rhs_is_exactly_solvable():
    rng = np.random.default_rng(0)
    ux = rng.normal(size=(30, 21))
    uy = rng.normal(size=(31, 20))
    fx = np.empty((30, 21))
    fy = np.empty((31, 20))
    grain_face_flux(ux, uy, 1e-3, 1e-3, fx, fy)
    b = np.empty((30, 20))
    removed = poisson_rhs(fx, fy, b)
    assert abs(removed) < 1e-15 * np.abs(b).max() * 10
    assert np.all(fx[:, [0, -1]] == 0) and np.all(fy[[0, -1], :] == 0)


def liquid_model(**over):
    cfg = grainfall.preset(
        "water", **{"cell.width": 4e-3, "cell.height": 6e-3, "output.progress": False, **over}
    )
    return cfg, FluidModel(cfg)


def test_net_volume_flux_through_every_horizontal_line_is_zero():
    cfg, fluid = liquid_model()
    g = fluid.grid
    rng = np.random.default_rng(1)
    n = 2500
    pos = np.ascontiguousarray(
        np.c_[rng.uniform(0, g.width, n), g.height * (0.3 + 0.7 * rng.random(n) ** 0.5)]
    )
    vel = rng.normal(0.0, 0.01, (n, 2))
    radius = np.full(n, 70e-6)
    fluid.update(pos, vel, radius, 1e-5)
    q = volume_flux_y(fluid.P, fluid._ty, fluid._fy)
    scale = np.abs(fluid._fy).sum(axis=1).max()
    assert np.abs(q).max() < 1e-7 * scale
    assert fluid.last_solve.residual <= cfg.fluid.tolerance
    # and the gauge is pinned
    assert abs(fluid.P.mean()) < 1e-12 * np.abs(fluid.P).max()


@pytest.mark.parametrize("tol", [1e-6, 1e-10])
def test_tolerance_is_honoured(tol):
    cfg, fluid = liquid_model(**{"fluid.tolerance": tol})
    g = fluid.grid
    rng = np.random.default_rng(2)
    pos = np.ascontiguousarray(rng.uniform(0, 1, (800, 2)) * [g.width, g.height])
    fluid.update(pos, rng.normal(0, 0.01, (800, 2)), np.full(800, 70e-6), 1e-5)
    assert fluid.last_solve.residual <= tol
    assert fluid.solver.residual(fluid._b, fluid.P) <= 5 * tol
