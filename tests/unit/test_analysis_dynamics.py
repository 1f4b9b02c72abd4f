"""Front dynamics, Reynolds number, grain motion (grainfall.analysis.dynamics)."""

from __future__ import annotations

import numpy as np
import xarray as xr

import grainfall
from grainfall.analysis.dynamics import (
    first_impact,
    front_dynamics,
    grain_motion,
    reynolds_number,
    terminal_measures,
)


def _falling(kind: str):
    """Grains dropped from rest: free fall (air-like) or terminal velocity (water-like)."""
    cfg = grainfall.preset(kind, **{"cell.scale": 0.1})
    n = 200
    rng = np.random.default_rng(10)
    x0 = rng.uniform(0.5e-3, 4.5e-3, n)
    y0 = 2e-3 + rng.uniform(0, 5e-3, n)
    r = np.full(n, 70e-6)
    t = np.linspace(0, 0.06, 31)
    g = cfg.time.gravity
    if kind == "air":
        drop = 0.5 * g * t**2
        v = -g * t
    else:
        vt, tau = 0.03, 0.002
        drop = vt * (t - tau * (1 - np.exp(-t / tau)))
        v = -vt * (1 - np.exp(-t / tau))
    y = np.maximum(y0[None, :] - drop[:, None], r)
    vy = np.where(y > r, v[:, None], 0.0)
    ds = xr.Dataset(
        {"x": (("time", "grain"), np.tile(x0, (t.size, 1))), "y": (("time", "grain"), y),
         "vx": (("time", "grain"), 0 * y), "vy": (("time", "grain"), vy),
         "dpdx": (("time", "grain"), 0 * y), "dpdy": (("time", "grain"), 0 * y),
         "radius": ("grain", r), "layer": ("grain", np.zeros(n, int))},
        coords={"time": t},
    )  # fmt: skip
    return cfg, ds


def test_first_impact_and_free_fall():
    cfg, ds = _falling("air")
    i, t_imp, _ = first_impact(ds)
    # the lowest grain starts about 2 mm above its contact height: t = sqrt(2 h / g)
    h = float((ds["y"].isel(time=0) - ds["radius"]).min())
    assert abs(t_imp - np.sqrt(2 * h / cfg.time.gravity)) <= 0.002 + 1e-9
    fr = front_dynamics(ds, cfg)
    assert fr.attrs["impacted"] == 1
    assert fr.sizes["time"] == i  # the snapshots before the impact (not the collision itself)
    assert float(fr["time"].max()) < t_imp
    np.testing.assert_allclose(fr["uy_mu"], fr["vy_low"] * cfg.fluid.viscosity)
    m = terminal_measures(fr)
    assert abs(m["accel_ratio"] - 1) < 0.05  # free fall: no terminal velocity
    assert m["speed_ratio"] > 1.5


def test_terminal_velocity_detected():
    cfg, ds = _falling("water")
    m = terminal_measures(front_dynamics(ds, cfg))
    assert abs(m["accel_ratio"]) < 0.02
    assert abs(m["speed_ratio"] - 1) < 0.1


def test_fluid_acceleration_of_the_front():
    cfg, ds = _falling("water")
    rho2 = 0.5
    ds["dpdy"] = -rho2 * cfg.grains.density * 9.81 + 0 * ds["y"]
    fl = xr.Dataset(
        {"rho_s2d": (("time", "y", "x"), np.full((ds.sizes["time"], 4, 3), rho2))},
        coords={"time": ds["time"].values, "y": np.linspace(0, 8e-3, 4), "x": [0, 2.5e-3, 5e-3]},
    )
    fr = front_dynamics(ds, cfg, fl)
    np.testing.assert_allclose(fr["af_y"], 9.81, rtol=1e-12)
    np.testing.assert_allclose(fr["af_over_g"], 9.81 / cfg.time.gravity)


def test_reynolds_and_grain_motion():
    cfg = grainfall.preset("water")
    v = 0.01
    fl = xr.Dataset(
        {k: (("time", "y", "x"), np.full((2, 3, 4), val)) for k, val in
         (("vfx", 0.0), ("vfy", v), ("ux", 0.0), ("uy", -v), ("rho_s2d", 0.5), ("P", 0.0))},
        coords={"time": [0.0, 1.0]},
    )  # fmt: skip
    re = reynolds_number(fl, cfg)
    expect = cfg.fluid.density * v * cfg.cell.gap / cfg.fluid.viscosity
    np.testing.assert_allclose(re["Re_h_max"], expect)
    p = xr.Dataset(
        {"vx": (("time", "grain"), [[0.0, 0.0, 0.0, 0.0]]),
         "vy": (("time", "grain"), [[0.01, -0.02, -0.03, 0.0]])},
        coords={"time": [0.0]},
    )  # fmt: skip
    gm = grain_motion(p)
    assert np.isclose(float(gm["max_speed"][0]), 0.03)
    assert np.isclose(float(gm["up_fraction_grains"][0]), 1 / 3)
