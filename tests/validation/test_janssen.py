"""Plate friction (Eqs. 27-30): the Janssen effect and the static Coulomb bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import curve_fit

from grainfall.simulation import Simulation
from tests.conftest import dry_config, make_state

RHO_M = 1050.0
R = 70e-6


def hex_column(ncol: int, height: float, r: float, fill: float, y0: float = 0.0):
    """A triangular packing of equal disks whose even rows span the cell width exactly.

    Returns (width, positions). The lattice is laterally confined by the side walls.
    """
    s = 2.0 * r * 1.0001
    width = ncol * s
    rows = int(fill * height / (s * math.sqrt(3) / 2))
    pos = []
    for j in range(rows):
        off = 0.5 * s if j % 2 else 0.0
        for i in range(ncol - (1 if j % 2 else 0)):
            pos.append([0.5 * s + i * s + off, y0 + r + j * s * math.sqrt(3) / 2])
    return width, np.array(pos)


def loaded_column(gamma_lambda: float, ncol=20, height=0.02):
    """Ramp gravity from 0 to g on a column resting on the bottom wall, with a little global
    damping to stay quasi-static, then hold without damping."""
    width, pos = hex_column(ncol, height, R, 0.9)
    cfg = dry_config(
        **{
            "friction.enabled": gamma_lambda > 0,
            "friction.gamma_lambda": gamma_lambda,
            "time.gravity": 9.81,
            "cell.scale": 1.0,
            "cell.width": width,
            "cell.height": height,
            "contacts.stiffness": 100.0,
        }
    )
    sim = Simulation(cfg, state=make_state(pos, np.full(len(pos), R), density=RHO_M))
    g = sim.gravity
    sim.set_params(damp=0.03 / sim.t_contact)
    for k in range(60):
        sim.gravity = g * (k + 1) / 60
        sim.set_gravity(0.0, -1.0)  # the external forces with the new g
        sim.step(100)
    sim.step(3000)
    sim.set_params(damp=0.0)
    sim.step(1000)
    return sim


def depth_profile(sim, nbins=10):
    """Mean in-plane pressure P_g (Eq. 27) [Pa] in depth bins below the column top [m]."""
    y = sim.state.pos[:, 1]
    depth = y.max() - y
    bins = np.linspace(0, depth.max(), nbins + 1)
    idx = np.clip(np.digitize(depth, bins) - 1, 0, nbins - 1)
    p = np.array([sim.state.p_inplane[idx == b].mean() for b in range(nbins)])
    return 0.5 * (bins[1:] + bins[:-1]), p


def bottom_load_fraction(sim) -> float:
    """Force on the bottom wall over the column's weight [-]."""
    st = sim.state
    wall = sim.k * np.clip(st.radius - st.pos[:, 1], 0, None).sum()
    return float(wall / (st.mass * sim.gravity).sum())


@pytest.fixture(scope="module")
def frictionless():
    return loaded_column(0.0)


@pytest.fixture(scope="module")
def janssen():
    return loaded_column(0.1)


def test_frictionless_column_is_hydrostatic(frictionless):
    z, p = depth_profile(frictionless)
    assert bottom_load_fraction(frictionless) == pytest.approx(1.0, abs=0.03)
    slope = np.polyfit(z, p, 1)[0]
    resid = p - np.polyval(np.polyfit(z, p, 1), z)
    assert np.abs(resid).max() < 0.05 * p.max()  # linear in depth
    assert slope > 0


def test_janssen_saturation_with_plate_friction(janssen):
    gl = 0.1
    z, p = depth_profile(janssen)
    # the plates carry most of the weight, and the column is at rest
    assert bottom_load_fraction(janssen) < 0.6
    assert np.abs(janssen.state.vel).max() < 1e-4

    def form(z, p_sat, ell):
        return p_sat * (1.0 - np.exp(-z / ell))

    (p_sat, ell), _ = curve_fit(form, z, p, p0=(p.max(), z.max() / 3))
    # saturation where plate friction holds each grain's weight: 2 gamma lambda P = rho_m g h
    expected = RHO_M * 9.81 * janssen.cfg.cell.gap / (2 * gl)
    assert p_sat == pytest.approx(expected, rel=0.15)
    assert ell < 0.5 * z.max()
    assert np.abs(p - form(z, p_sat, ell)).max() < 0.1 * p_sat


def test_plates_hold_the_column_without_friction_it_falls_on_the_wall(frictionless, janssen):
    """With plate friction the column stops with the plates carrying most of its weight; without
    it the whole weight falls onto the bottom wall (and the column compresses further)."""
    assert bottom_load_fraction(janssen) < 0.6 < 0.97 < bottom_load_fraction(frictionless)
    top_f = frictionless.state.pos[:, 1].max()
    top_j = janssen.state.pos[:, 1].max()
    assert top_f < top_j


def test_friction_projection_never_reverses():
    from grainfall.physics.friction import apply_plate_friction

    assert apply_plate_friction(1e-4, 0.0, 2e-4) == (0.0, 0.0)
    vx, vy = apply_plate_friction(3e-4, 4e-4, 1e-4)
    assert vx > 0 and vy > 0
    assert math.hypot(vx, vy) == pytest.approx(5e-4 - 1e-4)


def test_moving_grain_decelerates_at_the_bound():
    """A lone grain sliding with an imposed in-plane pressure decelerates at F_max / m."""
    from grainfall.physics.integrate import kick

    r, h, gl, p = R, 1e-3, 0.1, 50.0
    m = RHO_M * math.pi * r * r * h
    vel = np.array([[0.01, 0.0]])
    zero = np.zeros((1, 2))
    dt = 1e-5
    a_f = 2 * gl * math.pi * r * r * p / m
    for _ in range(10):
        kick(vel, zero, zero, np.array([1 / m]), np.array([r]), np.array([p]), gl, dt, 0.0)
    assert vel[0, 0] == pytest.approx(0.01 - a_f * 10 * dt / 2, rel=1e-9)
    for _ in range(100000):
        kick(vel, zero, zero, np.array([1 / m]), np.array([r]), np.array([p]), gl, dt, 0.0)
    assert vel[0, 0] == 0.0 and vel[0, 1] == 0.0


def test_support_budget_splits_the_weight_between_wall_and_plates(frictionless, janssen):
    """grainfall.analysis.support: who carries the column (all grains)."""
    from grainfall.analysis.support import support_budget

    everything = np.ones(frictionless.state.n, bool)
    b0 = support_budget(frictionless, everything)
    assert b0.wall_share == pytest.approx(bottom_load_fraction(frictionless), rel=1e-9)
    assert b0.wall_share == pytest.approx(1.0, abs=0.03)
    assert b0.friction_capacity == 0.0 and b0.fluid_share == 0.0
    assert np.isnan(b0.pressure_difference)  # no fluid
    b1 = support_budget(janssen, np.ones(janssen.state.n, bool))
    assert b1.wall_share < 0.6
    # at rest: what the wall does not carry, the plates do, within their Coulomb bound
    assert b1.friction_capacity / b1.weight > 1.0 - b1.wall_share - 0.02
    assert b1.held_fraction > 0.95 and b1.mean_speed < 1e-4
    assert b1.p_inplane_median > 0
    top = janssen.state.pos[:, 1] > np.quantile(janssen.state.pos[:, 1], 2 / 3)
    assert support_budget(janssen, top).n_grains == int(top.sum())
    with pytest.raises(ValueError, match="mask"):
        support_budget(janssen, top[:-1])
