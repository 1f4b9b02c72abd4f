"""The flip as a rotation of the cell (``flip.duration``, an option; docs/model.md, "The top
section"): gravity turns from +y through +x or -x to -y, time restarts at the end of the turn."""

from __future__ import annotations

import numpy as np
import pytest

import grainfall
from grainfall.simulation import Simulation


def turned(**over):
    cfg = grainfall.preset(
        "air",
        **{"cell.scale": 0.08, "output.progress": False, "flip.duration": 0.03, **over},
    )
    return cfg, Simulation(cfg, progress=False)


@pytest.fixture(scope="module")
def instant():
    cfg = grainfall.preset("air", **{"cell.scale": 0.08, "output.progress": False})
    return Simulation(cfg, progress=False)


@pytest.mark.parametrize("side", ["+x", "-x"])
def test_turning_cell_moves_the_packing_to_the_side_gravity_passes(instant, side):
    cfg, sim = turned(**{"flip.through": side})
    st = sim.state
    assert st.t == 0.0 and st.step == 0  # time counts from the end of the turn
    assert sim.g_x == 0.0 and sim.g_sign == -1.0  # gravity points down again
    assert sim.deposition["flip_duration"] == 0.03
    assert sim.deposition["flip_steps"] >= cfg.flip.gravity_updates
    # the same packing, before the turn: the instant flip's
    x0 = instant.state.permanent(instant.state.pos[:, 0])
    x1 = st.permanent(st.pos[:, 0])
    shift = float(np.mean(x1 - x0)) / cfg.grains.diameter
    assert shift > 0.05 if side == "+x" else shift < -0.05
    assert np.abs(st.vel).max() > 0  # the grains keep the velocities of the turn
    # the external force is gravity along -y again (plus the fluid's)
    w = (cfg.grains.density - cfg.fluid.density) * st.mass / cfg.grains.density * 9.81
    np.testing.assert_allclose(st.f_ext[:, 1] - st.f_fluid[:, 1], -w, rtol=1e-12)
    np.testing.assert_array_equal(st.f_ext[:, 0], st.f_fluid[:, 0])


def test_instant_flip_is_the_default(instant):
    assert instant.cfg.flip.duration == 0.0
    assert "flip_duration" not in instant.deposition
    assert np.all(instant.state.vel == 0.0)
