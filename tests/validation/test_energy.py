"""Energy conservation of the undamped, frictionless contact dynamics (velocity Verlet)."""

from __future__ import annotations

import numpy as np

from grainfall.simulation import Simulation
from tests.conftest import dry_config, make_state


def total_energy(sim: Simulation) -> float:
    """Kinetic + elastic (grain-grain and wall) + gravitational energy [J]."""
    st = sim.state
    ke = 0.5 * float((st.mass * (st.vel**2).sum(axis=1)).sum())
    pe = 0.0
    p, r = st.pos, st.radius
    for i in range(st.n):
        d = r[i] + r - np.hypot(*(p - p[i]).T)
        d[i] = 0.0
        pe += 0.25 * sim.k * float((np.clip(d, 0, None) ** 2).sum())  # each pair twice
    w, h = sim.cfg.width, sim.cfg.height
    for ov in (r - p[:, 0], r - (w - p[:, 0]), r - p[:, 1], r - (h - p[:, 1])):
        pe += 0.5 * sim.k * float((np.clip(ov, 0, None) ** 2).sum())
    pe += float((st.mass * sim.gravity * p[:, 1]).sum())
    return ke + pe


def test_energy_drift_without_damping_and_friction():
    cfg = dry_config(**{"contacts.restitution": 1.0, "time.gravity": 9.81, "time.safety": 0.05})
    rng = np.random.default_rng(3)
    # a loose gas of grains bouncing in a small box: many collisions with grains and walls
    nx, ny = 28, 22
    xs = (np.arange(nx) + 0.5) * cfg.width / nx
    ys = (np.arange(ny) + 0.5) * 0.6 * cfg.height / ny
    pos = np.array([[x, y] for y in ys for x in xs])
    radius = rng.uniform(63e-6, 77e-6, pos.shape[0])
    vel = rng.normal(0.0, 0.1, pos.shape)
    sim = Simulation(cfg, state=make_state(pos, radius, vel=vel))
    e0 = total_energy(sim)
    n_contacts = 0
    energies = []
    for _ in range(60):
        sim.step(100)
        n_contacts += int((sim.state.max_overlap > 0).sum())
        energies.append(total_energy(sim))
    drift = max(abs(e - e0) for e in energies) / e0
    assert n_contacts > 2000  # many collisions happened (contacts seen at the samples)
    assert drift < 1e-3
