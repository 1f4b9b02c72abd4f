"""What carries the top section of a flipped packing in air (docs/model.md, "The top section").

Runs a small air cell for 0.1 s after the flip and prints, every 10 ms, the weight budget of the
upper third of the packing: the in-plane stress against the stress needed to hold a grain, the
share of the weight carried by plate friction, the gas and the walls, and the pressure difference
across the packing. Takes about a minute on 2 cores.

    python examples/top_section_support.py [scale]
"""

from __future__ import annotations

import sys

import numpy as np

import grainfall
from grainfall.analysis.support import support_budget, top_section
from grainfall.simulation import Simulation

SCALE = float(sys.argv[1]) if len(sys.argv) > 1 else 0.2
UNTIL = 0.1  # s after the flip
EVERY = 0.01  # s

cfg = grainfall.preset("air", **{"cell.scale": SCALE, "output.progress": False})
sim = Simulation(cfg, progress=False)
st = sim.state
top = st.permanent(top_section(sim))  # permanent order: the same grains all along
y0 = st.permanent(st.pos[:, 1]).copy()
d = cfg.grains.diameter
print(f"{st.n} grains; packing rho_s2D = {sim.packing.rho_s2d_bulk:.3f}")
print("   t [s]  disp [d]  P_g [Pa]  P_hold [Pa]  friction/W  gas/W  walls/W  dP [Pa]  W/A [Pa]")
while True:
    b = support_budget(sim, top[st.ids])
    w_area = support_budget(sim, np.ones(st.n, bool)).weight_per_area  # the whole packing
    disp = np.median(y0[top] - st.permanent(st.pos[:, 1])[top]) / d
    print(
        f"{b.t:8.3f} {disp:9.2f} {b.p_inplane_median:9.1f} {b.p_hold_median:12.1f} "
        f"{b.friction_capacity / b.weight:11.2f} {b.fluid_share:6.2f} {b.wall_share:8.2f} "
        f"{b.pressure_difference:8.1f} {w_area:9.1f}"
    )
    if st.t >= UNTIL - 1e-9:
        break
    sim.step(int(round(EVERY / sim.dt)))
