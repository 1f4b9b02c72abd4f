"""Gas, Eq. (14): linear pressure diffusion D = P0 kappa/(phi mu) and gas mass conservation."""

from __future__ import annotations

import math

import numpy as np
import pytest

import grainfall
from grainfall.fluid import FluidModel
from grainfall.fluid.permeability import carman_kozeny

P0 = 1.013e5
MU = 1.8e-5


def column(width, height, **over):
    cfg = grainfall.preset(
        "air",
        **{
            "cell.width": width,
            "cell.height": height,
            "fluid.cell_diameters": 1.0,
            "output.progress": False,
            "fluid.tolerance": 1e-10,
            **over,
        },
    )
    return cfg, FluidModel(cfg)


def lattice(g, rho_s2d, m=2):
    xs = (np.arange(g.nx * m) + 0.5) * g.dx / m
    ys = (np.arange(g.ny * m) + 0.5) * g.dy / m
    X, Y = np.meshgrid(xs, ys)
    pos = np.ascontiguousarray(np.c_[X.ravel(), Y.ravel()])
    r = math.sqrt(rho_s2d * g.cell_area / m**2 / math.pi)
    return pos, np.full(pos.shape[0], r)


def test_small_perturbation_diffuses_with_the_linear_diffusivity():
    cfg, fluid = column(7e-4, 0.028)  # 5 x 200 cells of 140 um
    g = fluid.grid
    rho_s2d = 0.9
    pos, radius = lattice(g, rho_s2d)
    vel = np.zeros_like(pos)
    rs = 2 / 3 * rho_s2d
    D = P0 * carman_kozeny(rs, cfg.mean_radius) / ((1 - rs) * MU)
    yc, s0, eps = 0.5 * g.height, 10 * g.dy, 10.0
    fluid.update(pos, vel, radius, 1e-12)  # deposit (P stays at P0)
    fluid.P[:] = P0 + eps * np.exp(-((g.y[:, None] - yc) ** 2) / (2 * s0**2))
    t_end = 1.5 * s0**2 / (2 * D)  # sigma^2 grows from s0^2 to 2.5 s0^2
    nstep = 300
    for _ in range(nstep):
        fluid.update(pos, vel, radius, t_end / nstep)
    s2 = s0**2 + 2 * D * t_end
    exact = eps * s0 / math.sqrt(s2) * np.exp(-((g.y - yc) ** 2) / (2 * s2))
    got = fluid.P.mean(axis=1) - P0
    assert np.abs(got - exact).max() < 0.01 * exact.max()
    assert np.ptp(fluid.P, axis=1).max() < 1e-9 * eps  # stays 1D
    # measured diffusivity from the second moment
    w = got / got.sum()
    var = (w * (g.y - yc) ** 2).sum()
    d_meas = (var - s0**2) / (2 * t_end)
    assert d_meas == pytest.approx(D, rel=0.02)


def test_gas_mass_is_conserved_in_a_closed_cell():
    cfg, fluid = column(2.1e-3, 4.2e-3, **{"fluid.cell_diameters": 2.5})
    g = fluid.grid
    rng = np.random.default_rng(3)
    n = 300
    pos = np.ascontiguousarray(
        np.c_[rng.uniform(0, g.width, n), g.height * rng.uniform(0.4, 1.0, n)]
    )
    radius = np.full(n, 70e-6)
    vel = np.zeros((n, 2))
    fluid.update(pos, vel, radius, 1e-6)
    fluid.P[:] = P0 * (1 + 1e-3 * rng.normal(size=g.shape))
    assert np.ptp(fluid.kappa) > 10 * fluid.kappa.min()  # a variable-permeability packing
    mass0 = (fluid.phi * fluid.P).sum()
    spread0 = np.ptp(fluid.P)
    for dt in (1e-7, 1e-6, 1e-5, 1e-4, 1e-3):
        fluid.update(pos, vel, radius, dt)
        assert (fluid.phi * fluid.P).sum() == pytest.approx(mass0, rel=1e-11)
    assert np.ptp(fluid.P) < 1e-3 * spread0  # and it homogenises


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_pressure_stays_positive_under_violent_compression_and_expansion(sign):
    cfg, fluid = column(2.1e-3, 4.2e-3, **{"fluid.cell_diameters": 2.5})
    g = fluid.grid
    pos, radius = lattice(g, 0.85)
    c = np.array([g.width / 2, g.height / 2])
    vel = sign * 5.0 * (pos - c) / np.linalg.norm(pos - c, axis=1)[:, None]  # 5 m/s radial
    for _ in range(5):
        fluid.update(pos, vel, radius, 1e-2)
        assert np.all(np.isfinite(fluid.P)) and fluid.P.min() > 0.0
    assert np.ptp(fluid.P) > 0.0
