"""Darcy: a fixed uniform packing with an imposed flux gives grad P = mu q / kappa (SPEC §5).

The flux is imposed through the grain velocity field: in a closed cell the liquid must flow
through a packing translating at velocity -q with Darcy flux q relative to it (Eq. 21 with no-flux
walls), which is a fixed packing with an imposed flux q seen from the packing's frame.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import grainfall
from grainfall.fluid import FluidModel
from grainfall.fluid.permeability import carman_kozeny

MU = 2.26e-3
Q = 1e-4  # imposed Darcy flux [m/s]


def model():
    cfg = grainfall.preset(
        "water",
        **{
            "cell.width": 3.5e-3,
            "cell.height": 7e-3,
            "output.progress": False,
            "fluid.tolerance": 1e-10,
        },
    )
    return cfg, FluidModel(cfg)


@pytest.mark.parametrize("rho_s2d", [0.3, 0.6, 0.85])
def test_lattice_packing_with_imposed_flux(rho_s2d):
    cfg, fluid = model()
    g = fluid.grid
    m = 3  # grains per cell and direction: an exactly uniform CIC deposit
    xs = (np.arange(g.nx * m) + 0.5) * g.dx / m
    ys = (np.arange(g.ny * m) + 0.5) * g.dy / m
    X, Y = np.meshgrid(xs, ys)
    pos = np.ascontiguousarray(np.c_[X.ravel(), Y.ravel()])
    r = math.sqrt(rho_s2d * g.cell_area / m**2 / math.pi)
    radius = np.full(pos.shape[0], r)
    vel = np.tile([0.0, -Q], (pos.shape[0], 1))  # packing moves down: liquid flows up through it
    fluid.update(pos, vel, radius, 1e-5)
    kappa = carman_kozeny(2 / 3 * rho_s2d, cfg.mean_radius)
    dpdy = fluid.dpdy[1:-1]  # away from the no-flux walls
    np.testing.assert_allclose(dpdy, -MU * Q / kappa, rtol=0.01)
    np.testing.assert_allclose(fluid.dpdx, 0.0, atol=1e-9 * MU * Q / kappa)
    # Darcy flux relative to the packing: -kappa/mu grad P = q (upward)
    rel = -fluid.kappa[1:-1] / MU * fluid.dpdy[1:-1]
    np.testing.assert_allclose(rel, Q, rtol=0.01)


def test_jittered_packing_with_imposed_flux():
    """A jittered hexagonal packing not aligned with the grid: grad P = mu q / kappa to 1 %."""
    cfg, fluid = model()
    g = fluid.grid
    rng = np.random.default_rng(7)
    d = cfg.grains.diameter
    sp = 1.05 * d
    xs = np.arange(0.5 * sp, g.width, sp)
    ys = np.arange(0.5 * sp, g.height, sp * math.sqrt(3) / 2)
    X, Y = np.meshgrid(xs, ys)
    X[1::2] += 0.5 * sp
    pos = np.c_[X.ravel(), Y.ravel()] + rng.normal(0.0, 0.05 * d, (X.size, 2))
    pos = np.ascontiguousarray(np.clip(pos, 0.0, [g.width, g.height]))
    n = pos.shape[0]
    radius = 0.5 * d * (1 + 0.1 * rng.uniform(-1, 1, n))
    vel = np.tile([0.0, -Q], (n, 1))
    fluid.update(pos, vel, radius, 1e-5)
    inner = fluid.rho_s2d[2:-2, 2:-2]
    assert inner.std() / inner.mean() < 0.1
    # mean gradient over the interior rows (series resistance of the rows)
    drop = (fluid.P[-3] - fluid.P[2]).mean() / ((g.ny - 5) * g.dy)
    kappa = carman_kozeny(2 / 3 * inner.mean(), cfg.mean_radius)
    assert drop == pytest.approx(-MU * Q / kappa, rel=0.01)
