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
    """The configuration itself is refused (before any deposition), naming the keys."""
    for key in ("contacts.grain_friction", "contacts.wall_friction"):
        with pytest.raises(ConfigError, match="contacts.grain_friction and contacts.wall_fr"):
            dry_config(**{key: 0.5, "run.backend": "cuda"})


def _spinning_pair(spin_b: float, mu: float = 0.5):
    """Two equal disks colliding head-on along x (e = 1, no damping), both spinning at 4000 rad/s,
    the right one with the sign ``spin_b``; returns the simulation after they have separated and
    the pair's state before (velocities, spins)."""
    cfg = dry_config(**{"contacts.grain_friction": mu, "contacts.restitution": 1.0})
    y, x0, v0 = 0.5 * cfg.height, 0.5 * cfg.width, 0.05
    st = make_state([[x0 - 1.05 * R, y], [x0 + 1.05 * R, y]], [R, R], vel=[[v0, 0], [-v0, 0]])
    sim = Simulation(cfg, state=st)
    sim.state.omega[:] = [4000.0, 4000.0 * spin_b]
    before = sim.state.vel.copy(), sim.state.omega.copy()
    sim.step(400)  # approach (5 t_c), contact (about 20 steps) and separation
    st = sim.state
    assert np.hypot(*(st.pos[1] - st.pos[0])) > 2.0 * R  # apart again
    assert st.vel[0, 0] < 0.0 < st.vel[1, 0]  # they bounced
    return sim, before


def test_counter_rotating_grains_roll_on_each_other_and_co_rotating_ones_slide():
    """Grain-grain sliding velocity v_t = (v_a - v_b) . t + omega_a l_a + omega_b l_b. Two disks
    touching on a line with opposite spins mesh like gears: their surfaces move together, v_t = 0,
    so no tangential force acts and the spins are kept exactly. With the same spin the surfaces
    slide (v_t = 2 omega l) through the whole contact: each grain feels the Coulomb force
    mu f_n against the sliding, the same torque l f_t turns both down alike, and
    I Delta omega = -a mu J_n with J_n = m |Delta v_x| the normal impulse (I = m a^2 / 2). After
    the contact opens (here with f_n > 0 to its last step: e = 1) its spring is forgotten.

    Catches: a wrong sign of grain b's spin in v_t (gears would slide, co-rotating disks
    would roll), the wall coefficient used between grains, a wrong lever or moment of
    inertia, and a spring kept after its contact opened."""
    sim, (v_before, w_before) = _spinning_pair(-1.0)
    st = sim.state
    assert np.array_equal(st.omega, w_before)  # no torque at all
    assert np.array_equal(st.vel[:, 1], [0.0, 0.0])  # no tangential force
    assert not st.xi.any()

    sim, (v_before, w_before) = _spinning_pair(+1.0)
    st = sim.state
    dw = st.omega - w_before
    assert dw[0] < 0.0 and dw[0] == dw[1]  # both turned down alike (one shared spring)
    assert st.vel[0, 1] < 0.0 and st.vel[0, 1] == -st.vel[1, 1]  # f_t opposes v_t, on a and -b
    jn = st.mass[0] * abs(st.vel[0, 0] - v_before[0, 0])
    inertia = 0.5 * st.mass[0] * R**2
    # a, not l = a - d/2: the mean overlap over the contact is below 1 % of a radius
    assert inertia * dw[0] / (R * 0.5 * jn) == pytest.approx(-1.0, rel=1e-2)
    # the tangential impulse mu J_n changes v_y by mu J_n / m
    # (to 2 %: the line of centres turns a little while the grains slide past each other)
    assert st.mass[0] * st.vel[0, 1] / (0.5 * jn) == pytest.approx(-1.0, rel=2e-2)
    assert st.omega[0] * R > 0.1  # still sliding at the end (the estimate holds)
    assert not st.xi.any() and not st.xi_wall.any()  # the contact opened: spring forgotten


@pytest.mark.parametrize("mu_w", [0.6, 0.1])
def test_disk_wedged_between_the_side_walls_is_held_or_slides_without_rolling(mu_w):
    """A disk slightly wider than the cell, squeezed by the two side walls (f_n = k d at each)
    under gravity. It cannot roll: at the left wall rolling down needs omega l = v_y, at the
    right one omega l = -v_y. The two wall forces carry the weight alike and their torques
    cancel, so omega stays exactly 0. With 2 mu_w k d > m g the walls' tangential springs hold
    it at rest, each stretched by m g / (2 k_t); with 2 mu_w k d < m g it slides down at
    a = g - 2 mu_w k d / m.

    Catches: springs that do not grow (only the dashpot: the disk creeps down at
    m g / (2 gamma_t)), a wrong tangent or sign at the side walls, k_t not
    contacts.tangential_stiffness x k, a Coulomb limit not mu_w f_n."""
    g = 9.81
    cfg = dry_config(**{"time.gravity": g, "contacts.wall_friction": mu_w})
    a = 0.5 * cfg.width * 1.004
    sim = Simulation(cfg, state=make_state([[0.5 * cfg.width, 0.5 * cfg.height]], [a]))
    st = sim.state
    k, d, m = sim.params.k, a - 0.5 * cfg.width, st.mass[0]
    assert 0.1 < m * g / (2 * k * d) < 0.6  # the holding threshold lies between the cases
    y0 = st.pos[0, 1]
    if mu_w > m * g / (2 * k * d):
        sim.step(800)  # about 12 periods of the tangential oscillation (damped)
        assert abs(st.vel[0, 1]) < 1e-6
        stretch = m * g / (2 * cfg.contacts.tangential_stiffness * k)
        assert st.xi_wall[0] / stretch == pytest.approx([1.0, -1.0, 0.0, 0.0], rel=1e-6)
        # the springs grow by the drift's displacement
        assert (y0 - st.pos[0, 1]) / stretch == pytest.approx(1.0, rel=1e-6)
    else:
        sim.step(50)
        v1, t1 = st.vel[0, 1], st.t
        sim.step(150)
        acc = (st.vel[0, 1] - v1) / (st.t - t1)
        assert -acc / (g - 2 * mu_w * k * d / m) == pytest.approx(1.0, rel=1e-6)
    assert st.omega[0] == 0.0 and st.vel[0, 0] == 0.0
    assert st.pos[0, 1] - a > 0.0  # it has not reached the floor


def test_overflowing_neighbour_rows_keep_the_springs(monkeypatch):
    """A frictional pile compacting under gravity from rows of 2 neighbours each: with neighbour
    rows of 4 slots a build inside the compiled loop overflows (STATUS_OVERFLOW), and the engine
    rebuilds wider and moves the springs from the list before that build. The rows fill in the
    same order whatever their width, so the run ends bitwise where one with wide rows ends.

    Catches: springs not transferred on overflow, or transferred from the truncated list
    (handling the overflow with the frictionless engine's plain rebuild), a build counted twice."""
    from grainfall.physics import tangential

    statuses = []
    advance = tangential.advance_frictional

    def spy(*args):
        out = advance(*args)
        statuses.append(out[1])
        return out

    monkeypatch.setattr(tangential, "advance_frictional", spy)
    # strong gravity, so the pile forms within a few thousand steps
    cfg = dry_config(**{"time.gravity": 200.0, "contacts.grain_friction": 0.5,
                        "contacts.wall_friction": 0.5, "run.reorder_interval": 0})  # fmt: skip
    rng = np.random.default_rng(5)
    # rows of touching grains, which shear past each other from the start (springs at once)
    pos = [[(1.98 * q + 1.2 + 1.0 * (r % 2)) * R, (1.1 + 3.0 * r) * R] for r in range(5)
           for q in range(30)]  # fmt: skip
    radius = R * rng.uniform(0.95, 1.0, len(pos))
    vel = np.zeros((len(pos), 2))
    vel[:, 1] = rng.uniform(-0.02, 0.02, len(pos))
    runs = []
    for slots in (None, 4):
        sim = Simulation(cfg, state=make_state(pos, radius.copy(), vel=vel.copy()))
        if slots is not None:
            # the same list in narrower rows (the engine's springs keep their first slots)
            sim.engine.nl.nbr = np.zeros((sim.state.n, slots), np.int32)
            sim.engine.nl.build(sim.state.pos, sim.state.radius, count=False)
            assert sim.engine.nl.nbr.shape[1] == slots
        sim.step(3000)
        assert np.count_nonzero(sim.state.xi) > sim.state.n
        runs.append(sim)
    wide, narrow = runs
    assert narrow.engine.nl.nbr.shape[1] > 4 and tangential.STATUS_OVERFLOW in statuses
    assert narrow.engine.nl.builds == wide.engine.nl.builds
    assert np.abs(wide.state.omega).max() > 0.0
    for name in ("pos", "vel", "omega", "xi_wall"):
        assert np.array_equal(getattr(narrow.state, name), getattr(wide.state, name)), name


def test_undamped_tangential_spring_oscillates_without_loss():
    """The wedged disk of the test above with e = 1 (no dashpot) and a Coulomb limit it never
    reaches: it oscillates on the two wall springs (omega = sqrt(2 k_t / m)) and, with no
    dissipation anywhere, keeps its amplitude. The spring must grow with the velocity the drift
    uses (the step's middle): growing it with the predicted end-of-step velocity is a numerical
    dashpot k_t dt / 2 that damps this oscillation by 12 % per period at the default dt."""
    g = 9.81
    cfg = dry_config(**{"time.gravity": g, "contacts.wall_friction": 5.0,
                        "contacts.restitution": 1.0})  # fmt: skip
    a = 0.5 * cfg.width * 1.004
    sim = Simulation(cfg, state=make_state([[0.5 * cfg.width, 0.5 * cfg.height]], [a]))
    st = sim.state
    w = math.sqrt(2 * cfg.contacts.tangential_stiffness * sim.params.k / st.mass[0])
    period = int(round(2 * math.pi / (w * sim.params.dt)))
    amp = []
    for _ in range(5):
        v = []
        for _ in range(period):
            sim.step(1)
            v.append(st.vel[0, 1])
        amp.append(np.abs(v).max() / (g / w))  # starts at rest: amplitude g / omega
    assert amp == pytest.approx([1.0] * 5, abs=1e-2)
    assert np.all(np.abs(st.xi_wall[0, :2]) * 2 * sim.params.k < 5.0 * st.mass[0] * g)
