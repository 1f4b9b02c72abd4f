"""FluidModel: coupling interval and its refusal, Eq. (25) force terms, switches, resume."""

from __future__ import annotations

import math

import numpy as np
import pytest

import grainfall
from grainfall.config import ConfigError
from grainfall.fluid import FluidModel, make_fluid, response_time
from grainfall.fluid.permeability import carman_kozeny

DT = 1.4e-6  # s


def small(preset="water", **over):
    base = {
        "cell.width": 3.5e-3,
        "cell.height": 5.25e-3,
        "output.progress": False,
        "fluid.tolerance": 1e-10,  # tight solves: these tests compare against analytic values
    }
    base.update(over)
    return grainfall.preset(preset, **base)


def lattice(grid, m, rho_s2d, rows=None):
    """m x m grains per cell on an aligned lattice: exactly uniform deposit of rho_s2d."""
    xs = (np.arange(grid.nx * m) + 0.5) * grid.dx / m
    j0, j1 = rows if rows is not None else (0, grid.ny)
    ys = (np.arange(j0 * m, j1 * m) + 0.5) * grid.dy / m
    X, Y = np.meshgrid(xs, ys)
    pos = np.ascontiguousarray(np.c_[X.ravel(), Y.ravel()])
    r = math.sqrt(rho_s2d * grid.cell_area / (m * m) / math.pi)
    return pos, np.full(pos.shape[0], r)


def test_default_coupling_interval_from_response_time():
    cfg = small()
    fluid = FluidModel(cfg)
    tau = response_time(cfg, 2500.0, fluid.grid)
    # densest packing: rho_s2d = 0.9069, rho_s = 0.6046
    rs2 = math.pi / (2 * math.sqrt(3))
    rs = 2 / 3 * rs2
    kap = carman_kozeny(rs, cfg.mean_radius)
    mu, h, phi = 2.26e-3, 1e-3, 1 - rs
    # plate term as printed, sigma_t S_a / rho_s: 3/2 of the rho_s2d share
    plate = 12 * mu * phi**-2.5 * (1 + rs / phi) / h**2 * 1.5
    rate = (mu / kap + plate) / (2500 * rs2 + 1065 * phi)
    assert tau == pytest.approx(1 / rate, rel=1e-12)
    assert 1e-5 < tau < 4e-5  # SPEC: ~3e-5 s in water
    n = fluid.coupling_interval(DT, 2500.0)
    assert cfg.fluid.safety() == 1.0  # liquid default
    assert n == math.floor(tau / DT) >= 1
    assert small("air").fluid.safety() == 0.25  # gas default
    # air: much slower response
    assert response_time(small("air"), 1050.0) > 20 * tau


def test_unstable_coupling_interval_is_refused_with_the_largest_stable_value():
    cfg = small(**{"fluid.coupling_interval": 1000})
    fluid = FluidModel(cfg)
    tau = response_time(cfg, 2500.0, fluid.grid)
    nmax = math.floor(tau / DT)
    with pytest.raises(ConfigError, match="fluid.coupling_interval") as err:
        fluid.coupling_interval(DT, 2500.0)
    assert f"largest stable value is {nmax}" in str(err.value)
    ok = FluidModel(small(**{"fluid.coupling_interval": nmax}))
    assert ok.coupling_interval(DT, 2500.0) == nmax
    with pytest.raises(ConfigError, match="time.dt"):
        fluid.coupling_interval(10 * tau, 2500.0)


def test_switched_off_terms_relax_the_criterion_and_none_has_no_fluid():
    base = response_time(small(), 2500.0)
    no_added = response_time(small(**{"fluid.forces.added_mass": False}), 2500.0)
    assert no_added < base
    off = small(**{"fluid.forces.pressure": False, "fluid.forces.plate_stress": False})
    assert math.isinf(response_time(off, 2500.0))
    assert make_fluid(small(**{"fluid.model": "none"})) is None
    assert isinstance(make_fluid(small()), FluidModel)


def forces(fluid, pos, radius):
    n = pos.shape[0]
    F, am, gp = np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2))
    fluid.grain_forces(pos, radius, F, am, gp)
    return F, am, gp


def test_pressure_force_is_the_volume_share_of_grad_p_in_a_uniform_packing():
    """Block moving at q in a closed cell: grad P = mu q / kappa, F = -grad P V_a / rho_s2d."""
    cfg = small(**{"fluid.forces.plate_stress": False})
    fluid = FluidModel(cfg)
    g = fluid.grid
    pos, radius = lattice(g, 2, 0.8)
    vel = np.tile([0.0, -1e-4], (pos.shape[0], 1))
    fluid.update(pos, vel, radius, 1e-5)
    F, am, gp = forces(fluid, pos, radius)
    kappa = carman_kozeny(0.8 * 2 / 3, cfg.mean_radius)
    dpdy = 2.26e-3 * (-1e-4) / kappa
    V_a = np.pi * radius[0] ** 2 * 1e-3
    inner = (pos[:, 1] > 1.5 * g.dy) & (pos[:, 1] < g.height - 1.5 * g.dy)
    np.testing.assert_allclose(gp[inner, 1], dpdy, rtol=1e-9)
    np.testing.assert_allclose(F[inner, 1], -dpdy * V_a / 0.8, rtol=1e-9)
    np.testing.assert_allclose(am, 1065.0 * (1 - 0.8 * 2 / 3) * V_a / 0.8, rtol=1e-12)
    # total force on the grains = -sum grad P dV over the cell (momentum balance)
    total = -(fluid.dpdy.sum() * g.cell_area * 1e-3)
    assert F[:, 1].sum() == pytest.approx(total, rel=1e-9)


def test_plate_stress_term_and_switches():
    cfg = small()
    pos, radius = lattice(FluidModel(cfg).grid, 2, 0.8)
    vel = np.tile([2e-4, -1e-4], (pos.shape[0], 1))
    out = {}
    for name, over in {
        "all": {},
        "no_pressure": {"fluid.forces.pressure": False},
        "no_plate": {"fluid.forces.plate_stress": False},
        "no_added": {"fluid.forces.added_mass": False},
        "none": {"fluid.model": "none"},
    }.items():
        f = FluidModel(small(**over))
        f.update(pos, vel, radius, 1e-5)
        out[name] = forces(f, pos, radius)
        out[name + "_f"] = f
    F_all = out["all"][0]
    np.testing.assert_allclose(F_all, out["no_pressure"][0] + out["no_plate"][0], rtol=1e-12)
    assert np.all(out["no_added"][1] == 0)
    assert np.all(out["none"][0] == 0) and np.all(out["none"][1] == 0)
    # plate stress: sigma_t S_a / rho_s with sigma_t = -12 mu phi^-2.5 v_f / h (Eq. 17, 25)
    f = out["all_f"]
    phi = 1 - 0.8 * 2 / 3
    k = f.grid
    inner = (pos[:, 1] > 1.5 * k.dy) & (pos[:, 1] < k.height - 1.5 * k.dy)
    inner &= (pos[:, 0] > 1.5 * k.dx) & (pos[:, 0] < k.width - 1.5 * k.dx)
    vfx = 2e-4 * (1 - 1 / phi)  # closed cell: kappa/mu dP/dx = u_x, so v_f = u - u / phi
    s_a = np.pi * radius[0] ** 2
    expected = -12 * 2.26e-3 * phi**-2.5 * vfx / 1e-3 * s_a / (0.8 * 2 / 3)
    np.testing.assert_allclose(out["no_pressure"][0][inner, 0], expected, rtol=1e-6)
    # the "momentum" share divides by rho_s2d instead: 2/3 of the printed term
    f = FluidModel(
        small(**{"fluid.forces.pressure": False, "fluid.plate_stress_share": "momentum"})
    )
    f.update(pos, vel, radius, 1e-5)
    F_mom = forces(f, pos, radius)[0]
    np.testing.assert_allclose(F_mom[inner, 0], expected * 2 / 3, rtol=1e-6)


def test_state_dict_gives_a_bitwise_identical_resume():
    cfg = small("air")
    rng = np.random.default_rng(0)
    a = FluidModel(cfg)
    g = a.grid
    n = 600
    pos = np.ascontiguousarray(rng.uniform(0, 1, (n, 2)) * [g.width, g.height])
    vel = rng.normal(0, 0.05, (n, 2))
    radius = np.full(n, 70e-6)
    for _ in range(2):
        pos += vel * 1e-4
        a.update(pos, vel, radius, 1e-4)
    state = {k: v.copy() for k, v in a.state_dict().items()}
    b = FluidModel(cfg)
    b.load_state_dict(state)
    assert np.array_equal(
        np.concatenate(forces(a, pos, radius)[0]), np.concatenate(forces(b, pos, radius)[0])
    )
    pos += vel * 1e-4
    a.update(pos, vel, radius, 1e-4)
    b.update(pos, vel, radius, 1e-4)
    for k, v in a.fields().items():
        assert np.array_equal(v, b.fields()[k]), k
    for x, y in zip(forces(a, pos, radius), forces(b, pos, radius), strict=True):
        assert np.array_equal(x, y)
    assert set(a.fields()) == {"P", "rho_s", "rho_s2d", "ux", "uy", "vfx", "vfy", "dpdx", "dpdy"}
