"""The tangential-friction option (grainfall.physics.tangential): a Cundall-Strack spring with a
Coulomb limit between grains and at the walls, with grain rotation (docs/model.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from grainfall.config import ConfigError
from grainfall.physics.tangential import transfer_history
from grainfall.simulation import Simulation
from tests.conftest import dry_config, make_state

R = 70e-6


def test_sliding_disk_decelerates_at_mu_g_and_ends_rolling_at_two_thirds():
    """A disk set sliding without spin on the floor: friction mu m g decelerates it and spins it
    up (torque a mu m g, I = m a^2/2) until it rolls without slipping at v0 / (1 + I/(m a^2))
    = 2 v0 / 3. Checks the Coulomb limit, the lever arm, the moment of inertia and the signs."""
    mu, g, v0 = 0.3, 9.81, 0.05
    cfg = dry_config(**{"time.gravity": g, "contacts.wall_friction": mu})
    sim = Simulation(cfg, state=make_state([[0.2 * cfg.width, R]], [R], vel=[[v0, 0.0]]))
    assert sim.state.frictional
    t, v = [], []
    t_slide = v0 / (3 * mu * g)  # sliding ends when v = v0 - mu g t meets omega a = 2 mu g t
    while sim.state.t < 2 * t_slide:
        sim.step(20)
        t.append(sim.state.t)
        v.append(sim.state.vel[0, 0])
    t, v = np.array(t), np.array(v)
    sliding = (v < 0.95 * v0) & (v > 0.75 * v0)
    slope = np.polyfit(t[sliding], v[sliding], 1)[0]
    assert -slope / (mu * g) == pytest.approx(1.0, abs=1e-3)
    assert v[-1] / v0 == pytest.approx(2.0 / 3.0, abs=1e-3)
    # rolling to +x on a floor turns clockwise: omega a = -v
    assert sim.state.omega[0] * R / v[-1] == pytest.approx(-1.0, abs=1e-3)


def test_disk_on_a_slope_that_friction_cannot_hold_slides_without_it():
    """The same disk on the floor with gravity tilted by 20 degrees: with mu = 0 it slides at
    g sin(theta) and never spins; with friction it rolls, accelerating at (2/3) g sin(theta)."""
    theta = math.radians(20.0)
    acc = {}
    for mu in (0.0, 0.5):
        cfg = dry_config(**{"time.gravity": 9.81, "contacts.wall_friction": mu})
        sim = Simulation(cfg, state=make_state([[0.2 * cfg.width, R]], [R]))
        sim.set_gravity(math.sin(theta), -math.cos(theta))
        sim.step(500)  # the contact settles
        v1, t1 = sim.state.vel[0, 0], sim.state.t
        sim.step(2000)
        acc[mu] = (sim.state.vel[0, 0] - v1) / (sim.state.t - t1)
        if mu == 0.0:
            assert not sim.state.frictional
        else:
            assert sim.state.omega[0] < 0
    assert acc[0.0] / (9.81 * math.sin(theta)) == pytest.approx(1.0, rel=2e-3)
    assert acc[0.5] / (9.81 * math.sin(theta)) == pytest.approx(2.0 / 3.0, rel=2e-3)


def test_oblique_collision_conserves_momentum_and_angular_momentum():
    """Two spinning grains graze each other: Newton's third law holds exactly (both grains
    compute the same spring), so linear momentum is conserved to round-off and angular momentum
    (orbital + spin, about the origin) to the integrator's accuracy; the spin changes."""
    cfg = dry_config(**{"contacts.grain_friction": 0.5})
    y, x0 = 0.5 * cfg.height, 0.5 * cfg.width
    pos = [[x0 - 1.2 * R, y - 0.6 * R], [x0 + 1.2 * R, y + 0.6 * R]]
    st = make_state(pos, [R, 0.8 * R], vel=[[0.05, 0.0], [-0.05, 0.0]])
    sim = Simulation(cfg, state=st)
    st = sim.state
    st.omega[:] = [300.0, -100.0]
    inertia = 0.5 * st.mass * st.radius**2

    def momenta():
        p = (st.mass[:, None] * st.vel).sum(axis=0)
        l_orb = (st.mass * (st.pos[:, 0] * st.vel[:, 1] - st.pos[:, 1] * st.vel[:, 0])).sum()
        return p, l_orb + (inertia * st.omega).sum()

    p0, l0 = momenta()
    w0 = st.omega.copy()
    sim.step(3000)
    p1, l1 = momenta()
    assert np.allclose(p1, p0, rtol=0, atol=1e-12 * np.abs(p0).max())
    assert l1 == pytest.approx(l0, rel=1e-6)
    assert not np.allclose(st.omega, w0)  # friction acted


def test_springs_follow_their_contacts_through_rebuilds_and_resorts():
    """A frictional pile settling under gravity with a re-sort at every neighbour build: after
    every rebuild each contact still has the spring it had before (keyed by the grains'
    permanent ids), and the two grains of a contact hold the same spring."""
    cfg = dry_config(**{"time.gravity": 9.81, "contacts.grain_friction": 0.5,
                        "contacts.wall_friction": 0.5, "run.reorder_interval": 1})  # fmt: skip
    rng = np.random.default_rng(3)
    xs = np.linspace(2 * R, cfg.width - 2 * R, 14)
    pos = [[x + rng.uniform(-2e-6, 2e-6), R * (1.05 + 2.1 * k)] for k in range(6) for x in xs]
    sim = Simulation(cfg, state=make_state(pos, R * rng.uniform(0.9, 1.0, len(pos))))
    sim.step(3000)
    st, eng = sim.state, sim.engine

    def springs():
        out = {}
        for i in range(st.n):
            for c in range(eng.nl.nnb[i]):
                if st.xi[i, c] != 0.0:
                    out[(int(st.ids[i]), int(st.ids[eng.nl.nbr[i, c]]))] = st.xi[i, c]
        return out

    before = springs()
    assert len(before) > st.n  # the pile is in contact
    for (a, b), x in before.items():
        assert before[(b, a)] == x  # the same spring on both sides, bitwise
    eng.rebuild()  # a build and, with reorder_interval = 1, a re-sort
    assert springs() == before


def test_transfer_history_moves_springs_to_new_slots():
    old_nbr = np.array([[1, 2, 3, 0], [0, 2, 0, 0]], np.int32)
    old_nnb = np.array([3, 2], np.int32)
    old_xi = np.array([[1.0, 2.0, 3.0, 0.0], [4.0, 5.0, 0.0, 0.0]])
    nbr = np.array([[3, 4, 1, 0], [2, 0, 0, 0]], np.int32)
    nnb = np.array([3, 2], np.int32)
    xi = np.full((2, 4), np.nan)
    transfer_history(old_nbr, old_nnb, old_xi, nbr, nnb, xi)
    assert xi[0, :3].tolist() == [3.0, 0.0, 1.0] and xi[1, :2].tolist() == [5.0, 4.0]


def test_frictional_run_resumes_bitwise(tmp_path):
    """A checkpoint holds the rotation and the springs: a run continued from it ends bitwise
    where an uninterrupted one does."""
    over = {"cell.scale": 0.04, "fluid.model": "none", "output.progress": False,
            "contacts.grain_friction": 0.4, "contacts.wall_friction": 0.4,
            "run.reorder_interval": 3}  # fmt: skip
    import grainfall

    cfg = grainfall.preset("air", **over)
    whole = Simulation(cfg, out=tmp_path / "a")
    whole.run(until=0.004)
    Simulation(cfg, out=tmp_path / "b").run(until=0.002)
    cont = Simulation.resume(tmp_path / "b")
    cont.run(until=0.004)
    a, c = whole.state, cont.state
    assert c.step == a.step and np.abs(c.omega).max() > 0  # the grains turn
    assert np.array_equal(c.permanent(c.pos), a.permanent(a.pos))
    assert np.array_equal(c.permanent(c.omega), a.permanent(a.omega))


def test_friction_refused_on_the_cuda_backend():
    cfg = dry_config(**{"contacts.grain_friction": 0.5, "run.backend": "cuda"})
    with pytest.raises(ConfigError, match="contacts.grain_friction"):
        Simulation(cfg, state=make_state([[1e-3, 1e-3]], [R]))
