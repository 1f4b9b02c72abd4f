"""A run from Python with callbacks of your own (read this one first).

A granular Rayleigh-Taylor run (Niebling et al., PRE 82, 011301, 2010): a packing of polystyrene
beads 140 um across sits in the top of a vertical Hele-Shaw cell full of air; at t = 0 the cell has
just been flipped and the beads fall through the air below them. The script

1. makes the configuration from the ``air`` preset, shrunk to a tiny cell (``cell.scale`` 0.04:
   2 mm x 3.2 mm, about 260 grains) so that it runs in seconds;
2. builds the :class:`grainfall.Simulation` (deposition of the packing, the flip, the fluid);
3. attaches two callbacks (``grainfall.callbacks``): a :class:`~grainfall.callbacks.Recorder`
   of the mean grain speed every 1 ms of simulated time, and a plain function that prints the
   height of the falling front every 500 grain steps;
4. runs 15 ms of simulated time, writing the run directory (snapshots, checkpoints), and prints
   the recorded table.

Callbacks only read the state: attaching them never changes the trajectory.

    python examples/run_with_callback.py [--out DIR]

The run directory is ``DIR/run`` (default: a new temporary directory; or the environment variable
``GRAINFALL_EXAMPLES_OUT``). Open it afterwards with ``grainfall.open_run`` (see
``examples/analyse_run.py``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

import grainfall
from grainfall.callbacks import Recorder

SCALE = 0.04  # cell.scale: the paper's cell (50 mm x 80 mm) shrunk 25 times [-]
UNTIL = 0.015  # simulated time after the flip [s]
N_LOWEST = 10  # grains that make the falling front (as in Figs. 18-19 of the paper)


def out_dir(description: str) -> Path:
    """The output directory: --out, else $GRAINFALL_EXAMPLES_OUT, else a new temporary one."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", type=Path, default=os.environ.get("GRAINFALL_EXAMPLES_OUT"))
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="grainfall-example-"))
    out.mkdir(parents=True, exist_ok=True)
    return out


def mean_speed(sim: grainfall.Simulation) -> float:
    """Mean grain speed |v| [m/s] (the state's arrays are in the engine's order; a mean does not
    care)."""
    v = sim.state.vel
    return float(np.mean(np.hypot(v[:, 0], v[:, 1])))


def front_height(sim: grainfall.Simulation) -> float:
    """Height [m] of the falling front: mean centre height of the N_LOWEST lowest grains."""
    y = sim.state.pos[:, 1]
    return float(np.mean(np.partition(y, N_LOWEST)[:N_LOWEST]))


def print_front(sim: grainfall.Simulation) -> None:
    """A plain function callback: one line per call."""
    st = sim.state
    y = front_height(sim)
    print(f"  step {st.step:6d}  t = {st.t * 1e3:6.2f} ms  front at y = {y * 1e3:.3f} mm")


def main() -> None:
    out = out_dir(__doc__.splitlines()[0])
    run_dir = out / "run"
    # The preset with dotted overrides (lengths in m, times in s): the tiny cell, no progress bar,
    # a snapshot every 1 ms, a packing accepted as settled below 1 mm/s (quicker deposition).
    cfg = grainfall.preset(
        "air",
        **{
            "cell.scale": SCALE,
            "output.snapshot_interval": 1e-3,
            "output.progress": False,
            "deposition.settle_velocity": 1e-3,
        },
    )
    t0 = time.monotonic()
    # The deposition (rain and settling of the packing) and the flip happen here.
    sim = grainfall.Simulation(cfg, out=run_dir, progress=False)
    print(f"{sim.state.n} grains in a {cfg.width * 1e3:.1f} mm x {cfg.height * 1e3:.1f} mm cell")
    print(f"time step dt = {sim.dt * 1e6:.2f} us (a fraction of the contact time, Sec. III B)")
    print(f"set up in {time.monotonic() - t0:.1f} s; front:")

    # 1. A Recorder: .times [s] and .values, one entry each millisecond of simulated time.
    rec = sim.attach(Recorder(mean_speed), time=1e-3)
    # 2. A plain function on a step schedule (every 500 grain steps).
    sim.attach(print_front, steps=500, name="front")

    t1 = time.monotonic()
    sim.run(until=UNTIL)
    print(f"ran {UNTIL * 1e3:.0f} ms of simulated time in {time.monotonic() - t1:.1f} s")

    # Free fall from rest would reach |v| = g t. The grains stay far slower: the air must flow
    # through the packing to fill the space it leaves (Darcy's law, Eq. 12, in the gas pressure
    # equation, Eq. 14), and its pressure gradient pushes the grains up (Eq. 25); most of the
    # packing is still held by friction on the plates (Eq. 30) this early.
    g = cfg.time.gravity
    print("  t [ms]   mean |v| [mm/s]   g t [mm/s]")
    for t, v in zip(rec.times, rec.values, strict=True):
        print(f"  {t * 1e3:6.2f}   {v * 1e3:15.2f}   {g * t * 1e3:10.2f}")
    print(f"run directory: {run_dir}")


if __name__ == "__main__":
    main()
