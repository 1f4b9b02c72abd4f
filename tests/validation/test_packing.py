"""The initial packing: random and loose, levelled, reproducible (SPEC §2, docs/model.md).

The targets are measured with :func:`grainfall.analysis.packing.packing_metrics`, which users can
call on their own packings. The jittered-lattice packing of the first build had mean |psi6| = 0.86
(56 % of the grains above 0.9) and a bulk area fraction of 0.86; the random protocol must stay
well clear of that crystal.
"""

from __future__ import annotations

import numpy as np
import pytest

import grainfall
from grainfall.analysis.packing import packing_metrics
from grainfall.config import ConfigError
from grainfall.simulation import Simulation


@pytest.fixture(scope="module")
def air_packing():
    cfg = grainfall.preset("air", **{"cell.scale": 0.12, "output.progress": False})
    return cfg, Simulation(cfg, progress=False)


def test_random_loose_levelled_packing(air_packing):
    cfg, sim = air_packing
    st = sim.state
    m = packing_metrics(
        st.pos[:, 0], st.pos[:, 1], st.radius, cfg.width, cfg.height,
        fill_target=cfg.cell.fill_fraction,
    )  # fmt: skip
    assert 0.80 <= m.rho_s2d_bulk <= 0.85  # loose: below frictionless random close packing
    assert m.psi6_mean < 0.66  # the lattice-grown packing: 0.86 (docs/model.md: what we reach)
    assert m.psi6_frac_above_0p9 < 0.22  # the lattice-grown packing: 0.56
    assert m.surface_roughness_d <= 1.0
    assert abs(m.fill_fraction - cfg.cell.fill_fraction) <= 0.02
    # the driver's own record (meta.json) says the same
    d = sim.deposition
    assert d["packing_n_grains"] == st.n == m.n_grains
    assert d["packing_psi6_mean"] == pytest.approx(m.psi6_mean)
    assert d["packing_rho_s2d_bulk"] == pytest.approx(m.rho_s2d_bulk)
    assert d["deposition_removed_grains"] > 0  # the levelling trimmed the overfill
    # at rest at the flip, hanging from the top wall, no overlap beyond a few % of a radius
    assert np.all(st.vel == 0.0)
    assert np.quantile(sim.state.max_overlap, 0.99) < 0.05


def test_packing_is_reproducible_from_the_seed(air_packing):
    cfg, sim = air_packing
    small = cfg.with_overrides({"cell.scale": 0.06})
    a, b = Simulation(small, progress=False).state, Simulation(small, progress=False).state
    assert np.array_equal(a.pos, b.pos) and np.array_equal(a.layer, b.layer)
    c = Simulation(small.with_overrides({"run.seed": 7}), progress=False).state
    assert not np.array_equal(a.pos[: min(a.n, c.n)], c.pos[: min(a.n, c.n)])


def test_deposition_that_does_not_settle_stops_naming_max_time():
    cfg = grainfall.preset(
        "air", **{"cell.scale": 0.06, "output.progress": False, "deposition.max_time": 0.002}
    )
    with pytest.raises(ConfigError, match="deposition.max_time"):
        Simulation(cfg, progress=False)
