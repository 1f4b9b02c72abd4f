"""The fluid follows the grains in air: the coupled result converges with the coupling interval.

The coupling interval is bounded by a fraction (``fluid.coupling_safety``, 0.25 for the gas) of
the grains' response time to the fluid and by grain travel (``fluid.travel_fraction``, 0.1 of a
fluid cell for the fastest grain), and adapted after every update (docs/model.md, docs/fluid.md).
A short air run from one flipped packing (scale 0.12, half-filled so the front falls freely for
~5 mm) with the default interval, and with 1/2 and 1/4 of it, gives the same front and pressure
field; the first build's interval (the whole response time, no travel bound) does not.

Tolerances, from the measured spread: the three converged runs agree on the front (1 %-quantile
of the grain heights) within 0.04 diameters and on the pressure field within 0.8 % rms, a copy
shifted by 1e-9 m differs by 0.004 diameters (the chaotic floor); the first build's interval is
0.9 diameters and 2.2 % off. The test allows 0.15 diameters and 1.2 %.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

import grainfall
from grainfall.simulation import Simulation

T = 0.03  # s, the front is still falling


@pytest.fixture(scope="module")
def runs():
    cfg = grainfall.preset(
        "air", **{"cell.scale": 0.12, "cell.fill_fraction": 0.5, "output.progress": False}
    )
    start = Simulation(cfg, progress=False).state
    out = {}
    variants = {
        "default": {},
        "half": {"fluid.travel_fraction": 0.05, "fluid.coupling_safety": 0.125},
        "quarter": {"fluid.travel_fraction": 0.025, "fluid.coupling_safety": 0.0625},
        "first build": {"fluid.travel_fraction": 0.0, "fluid.coupling_safety": 1.0},
    }
    for name, over in variants.items():
        c = cfg.with_overrides(over)
        sim = Simulation(c, state=copy.deepcopy(start), progress=False)
        sim.step(int(round(T / sim.dt)))
        y = sim.state.pos[:, 1]
        out[name] = {
            "front": float(np.quantile(y, 0.01)),
            "p": sim.fluid.P - c.fluid.pressure0,
            "info": sim.info(),
        }
    return cfg, out


def _diffs(cfg, a, b):
    d = cfg.grains.diameter
    dfront = abs(a["front"] - b["front"]) / d
    dp = np.sqrt(np.mean((a["p"] - b["p"]) ** 2)) / np.sqrt(np.mean(b["p"] ** 2))
    return dfront, dp


def test_default_half_and_quarter_interval_agree(runs):
    cfg, r = runs
    ref = r["quarter"]
    for name in ("default", "half"):
        dfront, dp = _diffs(cfg, r[name], ref)
        assert dfront < 0.15, name
        assert dp < 0.012, name
    # the intervals really were 1, 1/2 and 1/4 of the default
    n = {k: r[k]["info"]["coupling_interval_mean"] for k in ("default", "half", "quarter")}
    assert n["half"] == pytest.approx(n["default"] / 2, rel=0.1)
    assert n["quarter"] == pytest.approx(n["default"] / 4, rel=0.15)


def test_first_build_interval_visibly_does_not(runs):
    cfg, r = runs
    dfront, dp = _diffs(cfg, r["first build"], r["quarter"])
    assert dfront > 0.5
    assert dp > 0.015
    assert (
        r["first build"]["info"]["coupling_interval_mean"]
        > 3 * r["default"]["info"]["coupling_interval_mean"]
    )


def test_travel_bound_shortens_the_interval_when_grains_are_fast():
    """The fastest grain moves at most fluid.travel_fraction of a cell between fluid updates."""
    cfg = grainfall.preset(
        "air",
        **{"cell.scale": 0.12, "cell.fill_fraction": 0.5, "output.progress": False,
           "fluid.coupling_safety": 1.0},
    )  # fmt: skip
    sim = Simulation(cfg, progress=False)
    sim.state.vel[0] = [0.0, -0.5]  # one fast grain
    sim._fluid_update(sim.n_couple)
    g = sim.fluid.grid
    expected = int(0.1 * min(g.dx, g.dy) / (0.5 * sim.dt))
    assert sim.n_couple == min(expected, sim.n_tau)
    assert sim.n_couple < sim.n_tau
    sim.state.vel[:] = 0.0
    for _ in range(12):  # the interval grows back by at most 2x per update
        before = sim.n_couple
        sim._fluid_update(sim.n_couple)
        assert sim.n_couple <= 2 * before
    assert sim.n_couple == sim.n_tau
