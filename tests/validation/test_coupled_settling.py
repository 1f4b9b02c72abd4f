"""The coupled driver (contacts + Darcy liquid): a uniform block in a closed cell of liquid
settles at the Darcy velocity, stably, at the default coupling interval (issue: the fluid).

In a closed cell the net volume flux through every horizontal line vanishes (Eq. 21), so inside a
block moving at U the pressure gradient carries the grains' weight, ``-dP/dy = rho_s2d (rho_m -
rho_f) g`` (the force balance of Eq. 25 with ``1/rho_n = V_a / rho_s2d``), and the block moves at
the Darcy velocity ``U = kappa (-dP/dy) / mu``. The hexagonal block leaves half-grain gaps at the
side walls on every other row, so its wall columns are looser; for columns side by side the
permeability that sets U is their arithmetic mean across the width, taken from the deposited
solid fraction (Eq. 9).
"""

from __future__ import annotations

import numpy as np
import pytest

import grainfall
from grainfall.fluid.permeability import carman_kozeny
from grainfall.simulation import Simulation
from tests.conftest import make_state
from tests.validation.test_janssen import hex_column

R = 70e-6


def settle(block_height=0.008, cell_height=0.014, steps=2400):
    width, pos = hex_column(20, block_height / 0.9, R, 0.9, y0=0.5 * (cell_height - block_height))
    cfg = grainfall.preset(
        "water",
        **{
            "cell.scale": 1.0,
            "cell.width": width,
            "cell.height": cell_height,
            "friction.enabled": False,
            "contacts.stiffness": 20.0,
            "output.progress": False,
        },
    )
    st = make_state(pos, np.full(len(pos), R), density=cfg.grains.density, gap=cfg.cell.gap)
    sim = Simulation(cfg, state=st)
    speeds = []
    for _ in range(6):
        sim.step(steps // 6)
        y = sim.state.pos[:, 1]
        inner = (y > y.min() + 0.25 * block_height) & (y < y.max() - 0.25 * block_height)
        speeds.append(-float(sim.state.vel[inner, 1].mean()))
    return np.array(speeds), sim


@pytest.fixture(scope="module")
def settled():
    return settle()


def test_coupled_step_is_stable_at_the_default_interval(settled):
    s, sim = settled
    assert sim.n_couple == sim.fluid.coupling_interval(sim.dt, sim.cfg.grains.density) >= 1
    assert np.isfinite(s).all() and (s > 0).all()
    assert np.ptp(s[-2:]) < 0.01 * s[-1]  # terminal: no drift, no oscillation


def test_pressure_gradient_carries_the_weight(settled):
    s, sim = settled
    cfg = sim.cfg
    f = sim.fluid.fields()
    rows = np.flatnonzero(f["rho_s2d"].mean(axis=1) > 0.8)[3:-3]  # the block's interior
    rho2d = f["rho_s2d"][rows].mean()
    drho = cfg.grains.density - cfg.fluid.density
    dpdy = f["dpdy"][rows].mean()
    assert -dpdy == pytest.approx(rho2d * drho * cfg.time.gravity, rel=0.03)
    weight = drho * np.pi * sim.state.radius**2 * cfg.cell.gap * cfg.time.gravity
    assert sim.state.f_fluid[:, 1].sum() == pytest.approx(weight.sum(), rel=0.01)


def test_block_settles_at_the_darcy_velocity(settled):
    s, sim = settled
    cfg = sim.cfg
    f = sim.fluid.fields()
    rows = np.flatnonzero(f["rho_s2d"].mean(axis=1) > 0.8)[3:-3]
    kappa = carman_kozeny(
        2.0 / 3.0 * f["rho_s2d"][rows], R, cfg.fluid.carman_kozeny_K, cfg.fluid.rho_s_cutoff
    )
    kappa_eff = 1.0 / np.mean(1.0 / kappa.mean(axis=1))  # columns in parallel, rows in series
    dpdy = f["dpdy"][rows].mean()
    u_darcy = kappa_eff * (-dpdy) / cfg.fluid.viscosity
    assert s[-1] == pytest.approx(u_darcy, rel=0.03)
