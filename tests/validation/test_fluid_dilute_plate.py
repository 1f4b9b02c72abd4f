"""The plate-stress term of Eq. (25) as printed, and the dilute limit of the fluid forces.

Niebling et al. 2010, Eq. (25): the fluid-plate term is ``sigma_t S_a / rho_s`` with the
3D-equivalent ``rho_s`` and ``sigma_t = -12 mu phi^-2.5 v_f / h`` (Eq. 17). Sec. III C: at
``v_f = 1 cm/s`` and ``rho_s = 0.6`` in water it is 18 % of the gravitational acceleration.

Dilute limit (docs/model.md, "A lone grain"): ``rho_s2d`` at a grain is bounded below by one
cell's worth, ``pi a^2 / (dx dy)``, so a lone grain's added mass and forces do not depend on where
it sits in its cell. Its terminal velocity in the liquid is then

    v_t = (rho_m - rho_f) V_a g / [ dV mu c / kappa_c + 12 mu phi^-2.5 (1 - c/phi) S_a / (h rho_s) ]

with ``dV = dx dy h``, ``rho_s = (2/3) pi a^2/(dx dy)``, ``phi = 1 - rho_s``, ``kappa_c`` the
Carman-Kozeny value at the cutoff, and ``c = 1/2``: the grain's velocity deposit covers a square of
2 x 2 cells, whose curl-free part is half the velocity (the 2D depolarisation factor of a square),
so the backflow needs ``grad P = c mu v / kappa_c``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import grainfall
from grainfall.fluid import FluidModel
from grainfall.fluid.permeability import carman_kozeny
from grainfall.simulation import Simulation
from tests.conftest import make_state

RHO_M, RHO_F, MU, G, H = 2500.0, 1065.0, 2.26e-3, 9.81, 1e-3


def water(**over):
    base = {
        "cell.width": 3.5e-3,
        "cell.height": 7e-3,
        "output.progress": False,
        "fluid.tolerance": 1e-10,
        "friction.enabled": False,
    }
    base.update(over)
    return grainfall.preset("water", **base)


def _forces(fluid, pos, radius):
    n = pos.shape[0]
    F, am, gp = np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2))
    fluid.grain_forces(pos, radius, F, am, gp)
    return F, am, gp


@pytest.mark.parametrize(("share", "expected"), [("paper", 0.182), ("momentum", 0.121)])
def test_plate_term_is_18_percent_of_g_at_1cm_per_s(share, expected):
    """The code's force routine: uniform packing at rho_s = 0.6, |v_f| = 1 cm/s, water."""
    cfg = water(**{"fluid.forces.pressure": False, "fluid.plate_stress_share": share})
    fluid = FluidModel(cfg)
    g = fluid.grid
    rho_s2d = 0.9  # rho_s = 0.6
    m = 2  # 2 x 2 grains per cell on an aligned lattice: an exactly uniform deposit
    xs = (np.arange(g.nx * m) + 0.5) * g.dx / m
    ys = (np.arange(g.ny * m) + 0.5) * g.dy / m
    X, Y = np.meshgrid(xs, ys)
    pos = np.ascontiguousarray(np.c_[X.ravel(), Y.ravel()])
    a = math.sqrt(rho_s2d * g.cell_area / (m * m) / math.pi)
    radius = np.full(pos.shape[0], a)
    # closed cell: the liquid flows back through the packing, v_f = u (1 - 1/phi) (Eq. 12, 21)
    phi = 1.0 - 0.6
    u = 0.01 / (1.0 / phi - 1.0)
    vel = np.tile([u, 0.0], (pos.shape[0], 1))
    fluid.update(pos, vel, radius, 1e-5)
    F, _, _ = _forces(fluid, pos, radius)
    inner = (np.abs(pos[:, 0] - g.width / 2) < g.dx) & (np.abs(pos[:, 1] - g.height / 2) < g.dy)
    vf = fluid.vfx[g.ny // 2, g.nx // 2]
    assert vf == pytest.approx(-0.01, rel=1e-6)  # the packing moves +x, the liquid -x at 1 cm/s
    mg = RHO_M * math.pi * a * a * H * G
    ratio = np.abs(F[inner, 0]) / mg
    np.testing.assert_allclose(ratio, expected, atol=0.005)
    if share == "paper":
        assert ratio.mean() == pytest.approx(0.18, abs=0.01)  # the paper's 18 %


def _lone_terminal(fluid, x, y, a, v=1e-3):
    """Terminal velocity of a lone grain at (x, y): the liquid's forces are linear in v."""
    pos = np.array([[x, y]])
    r = np.array([a])
    fluid.update(pos, np.array([[0.0, -v]]), r, 1e-5)
    F, am, _ = _forces(fluid, pos, r)
    weight = (RHO_M - RHO_F) * math.pi * a * a * H * G
    return weight / (F[0, 1] / v), am[0]


def _model_terminal(cfg, grid, a):
    cell = grid.cell_area
    rs = 2.0 / 3.0 * math.pi * a * a / cell
    phi = 1.0 - rs
    kc = carman_kozeny(rs, a, cfg.fluid.carman_kozeny_K, cfg.fluid.rho_s_cutoff)
    c = 0.5
    pressure = cell * H * MU * c / kc
    plate = 12 * MU * phi**-2.5 * (1 - c / phi) * math.pi * a * a / (H * rs)
    return (RHO_M - RHO_F) * math.pi * a * a * H * G / (pressure + plate)


def test_lone_grain_terminal_velocity_does_not_depend_on_its_place_in_the_cell():
    cfg = water()
    fluid = FluidModel(cfg)
    g = fluid.grid
    a = cfg.mean_radius
    i0, j0 = g.nx // 2, g.ny // 2
    # ten places along a diagonal of a cell, from near its lower-left corner to its upper right
    s = (np.arange(10) + 0.5) / 10.0
    vt, am = np.array(
        [
            _lone_terminal(fluid, (i0 + sx) * g.dx, (j0 + sy) * g.dy, a)
            for sx, sy in zip(s, s[::-1], strict=True)
        ]
    ).T
    assert vt.max() / vt.min() < 1.05
    # the added mass rho_f phi dV is the same everywhere: one cell of fluid
    phi = 1 - 2 / 3 * math.pi * a * a / g.cell_area
    np.testing.assert_allclose(am, RHO_F * phi * g.cell_area * H, rtol=1e-12)
    # the model's expression (c = 1/2 for the 2 x 2-cell deposit; the closed 10 x 20-cell box
    # adds a few % of backflow): within 8 %
    assert vt.mean() == pytest.approx(_model_terminal(cfg, g, a), rel=0.08)


def test_released_lone_grain_reaches_that_terminal_velocity():
    """Integrated with the driver (forces held between fluid updates), from rest."""
    cfg = water(**{"time.dt": 2e-6})
    fluid = FluidModel(cfg)
    g = fluid.grid
    a = cfg.mean_radius
    for sx, sy in [(0.23, 0.71), (0.77, 0.18)]:
        x, y = (g.nx // 2 + sx) * g.dx, (g.ny - 4 + sy) * g.dy
        st = make_state([[x, y]], [a], density=RHO_M)
        sim = Simulation(cfg, state=st, progress=False)
        sim.step(15000)  # 30 ms, ~9 response times of the lone grain
        v_end = -float(sim.state.vel[0, 1])
        vt, _ = _lone_terminal(FluidModel(cfg), *sim.state.pos[0], a)
        assert v_end == pytest.approx(vt, rel=0.02)
