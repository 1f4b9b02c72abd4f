"""Coupled check of the fluid forces and of the coupling-interval criterion (no grain contacts).

A uniform block of grains spanning the width of a closed cell of liquid, under buoyant gravity,
relaxes to the Darcy velocity. Per unit volume the forces on the grains balance,
``rho_s2d (rho_m - rho_f) g = |grad P| - (plate stress)`` with ``grad P = mu u / kappa`` (closed
cell: zero net volume flux, Eq. 21), so ``u = kappa rho_s2d (rho_m - rho_f) g / mu`` up to the
plate-stress term ``12 mu phi^-3.5 rho_s2d u / h^2`` (0.4 % here). Note: ``rho_s2d``, the 2D solid
fraction of ``1/rho_n = V_a / rho_s2d``, not the 3D-equivalent ``rho_s``.

The grains are integrated with the fluid forces held for n steps, as the driver does. The edge
rows of the block (two to three cells) move faster: there the grains' share of the pressure force,
``V_a / rho_s2d``, grows as the deposited fraction falls -- a property of Eq. (25). With the
default interval the relaxation is smooth and stable; at the largest accepted interval it is still
stable; beyond the linear stability limit ``n dt > 2 tau`` it blows up, which is what the refusal in
``FluidModel.coupling_interval`` protects against. The full coupled test with contacts lives with
the ``Simulation`` driver.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import grainfall
from grainfall.fluid import FluidModel, response_time
from grainfall.fluid.permeability import carman_kozeny

DT = 1.4e-6  # grain step [s]
RHO_M, RHO_F, MU, G, H = 2500.0, 1065.0, 2.26e-3, 9.81, 1e-3
RHO_S2D = 0.8


def setup():
    cfg = grainfall.preset(
        "water", **{"cell.width": 3.5e-3, "cell.height": 1.4e-2, "output.progress": False}
    )
    fluid = FluidModel(cfg)
    g = fluid.grid
    m = 2
    xs = (np.arange(g.nx * m) + 0.5) * g.dx / m
    ys = (np.arange(12 * m, 28 * m) + 0.5) * g.dy / m  # rows 12..27 of 40
    X, Y = np.meshgrid(xs, ys)
    pos = np.ascontiguousarray(np.c_[X.ravel(), Y.ravel()])
    r = math.sqrt(RHO_S2D * g.cell_area / m**2 / math.pi)
    radius = np.full(pos.shape[0], r)
    return cfg, fluid, pos, radius


def run(fluid, pos, radius, n, steps):
    """Velocity Verlet without contacts (constant force over a step), fluid every n steps."""
    pos = pos.copy()
    npart = pos.shape[0]
    vel = np.zeros((npart, 2))
    mass = RHO_M * np.pi * radius**2 * H
    fg = np.zeros((npart, 2))
    fg[:, 1] = -(RHO_M - RHO_F) * np.pi * radius**2 * H * G
    F, am, gp = np.zeros((npart, 2)), np.zeros(npart), np.zeros((npart, 2))
    hist = []
    for k in range(steps):
        if k % n == 0:
            fluid.update(pos, vel, radius, n * DT)
            fluid.grain_forces(pos, radius, F, am, gp)
        vel += (fg + F) / (mass + am)[:, None] * DT
        pos += vel * DT
        hist.append(vel[:, 1].copy())
    return pos, np.array(hist)


def darcy_velocity(cfg):
    rs = 2 / 3 * RHO_S2D
    phi = 1 - rs
    kappa = carman_kozeny(rs, cfg.mean_radius)
    drive = RHO_S2D * (RHO_M - RHO_F) * G
    plain = -kappa * drive / MU
    # plate term sigma_t S_a / rho_s per grain (Eq. 25 as printed), per unit volume
    # 12 mu phi^-3.5 rho_s2d u / h^2 (v_f = -u rho_s / phi in the closed cell)
    with_plate = -drive / (MU / kappa - 12 * MU * phi**-3.5 * RHO_S2D / H**2)
    return plain, with_plate


def test_block_settles_at_the_darcy_velocity_at_the_default_interval():
    cfg, fluid, pos, radius = setup()
    n = fluid.coupling_interval(DT, RHO_M)
    assert n >= 2
    steps = 700  # ~ 20 relaxation times
    pos1, hist = run(fluid, pos, radius, n, steps)
    core = (pos[:, 1] > 16 * fluid.grid.dy) & (pos[:, 1] < 24 * fluid.grid.dy)
    plain, with_plate = darcy_velocity(cfg)
    u = hist[-1][core]
    np.testing.assert_allclose(u, with_plate, rtol=0.01)
    assert np.mean(u) == pytest.approx(plain, rel=0.02)  # the SPEC formula
    # smooth, monotone approach (no overshoot) and steady at the end
    mean = hist[:, core].mean(axis=1)
    assert np.all(mean >= 1.001 * with_plate)
    assert abs(mean[-1] - mean[-50]) < 1e-3 * abs(with_plate)


def test_largest_accepted_interval_is_stable_and_twice_tau_is_not():
    cfg, fluid, pos, radius = setup()
    tau = response_time(cfg, RHO_M, fluid.grid)
    n_max = math.floor(tau / DT)
    _, with_plate = darcy_velocity(cfg)
    core = (pos[:, 1] > 16 * fluid.grid.dy) & (pos[:, 1] < 24 * fluid.grid.dy)
    _, hist = run(fluid, pos, radius, n_max, 60 * n_max)
    assert np.all(np.isfinite(hist))
    assert np.abs(hist[-1][core] - with_plate).max() < 0.01 * abs(with_plate)
    # the block's own (slower) response time: 3x it is beyond the forward-Euler limit 2 tau
    rs = 2 / 3 * RHO_S2D
    tau_block = (RHO_M * RHO_S2D + RHO_F * (1 - rs)) * carman_kozeny(rs, cfg.mean_radius) / MU
    n_bad = math.ceil(3 * tau_block / DT)
    fluid2 = FluidModel(cfg)
    _, hist = run(fluid2, pos, radius, n_bad, 25 * n_bad)
    assert np.abs(hist[-1][core] - with_plate).max() > 10 * abs(with_plate)
