"""Binary collisions: restitution and contact time of the linear spring-dashpot (Eqs. 26, 31)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from grainfall.physics.contacts import contact_time, damping_ratio
from grainfall.simulation import Simulation
from tests.conftest import dry_config, make_state


def collide(r1, r2, v, **over):
    """Head-on collision of two grains; returns (restitution, contact time, sim)."""
    cfg = dry_config(**over)
    y = 0.5 * cfg.height
    x0 = 0.5 * cfg.width
    gap = 0.2 * (r1 + r2)
    pos = [[x0 - r1 - gap / 2, y], [x0 + r2 + gap / 2, y]]
    st = make_state(pos, [r1, r2], vel=[[v, 0.0], [-v, 0.0]])
    sim = Simulation(cfg, state=st)
    m = sim.state.mass
    t_c = contact_time(sim.k, m[0] * m[1] / (m[0] + m[1]), sim.zeta)
    t_in = t_out = None
    for _ in range(int(4 * (gap / (2 * v) + t_c) / sim.dt)):
        sim.step(1)
        p = sim.state.pos
        d = (r1 + r2) - abs(p[1, 0] - p[0, 0])
        if d > 0 and t_in is None:
            t_in = sim.state.t
        if d <= 0 and t_in is not None and t_out is None:
            t_out = sim.state.t
            break
    vel = sim.state.vel
    e = (vel[1, 0] - vel[0, 0]) / (2 * v)
    return e, (t_out - t_in), t_c, sim


@pytest.mark.parametrize("r2", [70e-6, 40e-6])
def test_restitution_equal_and_unequal(r2):
    e, _, _, sim = collide(70e-6, r2, 0.05)
    assert e == pytest.approx(0.55, abs=0.01)


def test_contact_time_matches_spring_dashpot():
    e, tc_meas, tc, sim = collide(70e-6, 70e-6, 0.05)
    assert tc_meas == pytest.approx(tc, rel=0.03 + sim.dt / tc)


def test_damping_ratio_formula():
    assert damping_ratio(0.55) == pytest.approx(0.187, abs=5e-4)
    assert damping_ratio(1.0) == 0.0


def test_wall_collision_restitution():
    cfg = dry_config()
    r = 70e-6
    st = make_state([[0.5 * cfg.width, 3 * r]], [r], vel=[[0.0, -0.05]])
    sim = Simulation(cfg, state=st)
    for _ in range(4000):
        sim.step(1)
        if sim.state.vel[0, 1] > 0 and sim.state.pos[0, 1] > r:
            break
    assert sim.state.vel[0, 1] / 0.05 == pytest.approx(0.55, abs=0.01)


def test_momentum_conserved_in_collision():
    _, _, _, sim = collide(70e-6, 40e-6, 0.05)
    st = sim.state
    p0 = st.mass[0] * 0.05 - st.mass[1] * 0.05
    p1 = float((st.mass * st.vel[:, 0]).sum())
    assert math.isclose(p0, p1, rel_tol=1e-9, abs_tol=1e-18)
    assert np.allclose(st.vel[:, 1], 0.0)
