"""Grain-steps per second of the dense flipped packing, no fluid (issue: grain simulator).

Usage: python benchmarks/bench_grains.py [--sizes 1e4 1e5 1.8e5] [--steps 400] [--threads N]

For each size, a cell of the air preset's aspect ratio is filled to 3/4 with polydisperse grains
(140 um +- 10 %), relaxed to a dense packing against the top wall, flipped, and timed for
``--steps`` grain steps with plate friction on (the physics of a real run minus the fluid). With
``--lammps`` and the ``lammps`` Python module installed, the same packing is run with LAMMPS
``pair_style gran/hooke`` in 2D in the same script and the ratio printed.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

import grainfall
from grainfall.simulation import Simulation


def packed_sim(n_target: float, threads: int) -> Simulation:
    """A dense packing of about ``n_target`` grains against the top wall, then flipped."""
    base = grainfall.preset("air")
    # grains per unit scale^2 at fill 0.75
    n1 = base.cell.fill_fraction * base.width * base.height * 0.83 / (math.pi * (70e-6) ** 2)
    scale = math.sqrt(n_target / n1)
    cfg = grainfall.preset(
        "air",
        **{
            "cell.scale": scale,
            "fluid.model": "none",
            "output.progress": False,
            "run.threads": threads,
            "deposition.max_time": 0.004,  # growth to full size and a short damped settle
        },
    )
    return Simulation(cfg)


def time_steps(sim: Simulation, steps: int) -> float:
    """Grain-steps per second over ``steps`` steps (after a warm-up)."""
    sim.step(20)
    t0 = time.perf_counter()
    sim.step(steps)
    wall = time.perf_counter() - t0
    return steps * sim.state.n / wall


def lammps_rate(sim: Simulation, steps: int) -> float | None:
    """The same packing in LAMMPS (gran/hooke, 2D), grain-steps/s, or None if unavailable."""
    try:
        from lammps import lammps
    except ImportError:
        return None
    st = sim.state
    lmp = lammps(cmdargs=["-log", "none", "-screen", "none"])
    w, h = sim.cfg.width, sim.cfg.height
    cmds = [
        "dimension 2",
        "atom_style sphere",
        "boundary f f p",
        "comm_modify vel yes",
        f"region box block 0 {w} 0 {h} -0.5 0.5",
        "create_box 1 box",
    ]
    lmp.commands_list(cmds)
    for (x, y), _r, _m in zip(st.pos, st.radius, st.mass, strict=True):
        lmp.command(f"create_atoms 1 single {x} {y} 0")
    rho = sim.cfg.grains.density
    lmp.commands_list(
        [
            f"set type 1 diameter {2 * float(st.radius.mean())}",
            f"set type 1 density {rho}",
            f"pair_style gran/hooke {sim.k} 0 0 0 0 0",
            "pair_coeff * *",
            f"neighbor {0.3 * sim.cfg.grains.diameter} bin",
            "neigh_modify delay 0",
            "fix 1 all nve/sphere",
            f"fix 2 all gravity {sim.gravity} vector 0 -1 0",
            "fix 3 all enforce2d",
            f"fix 4 all wall/gran hooke {sim.k} 0 0 0 0 0 xplane 0 {w}",
            f"fix 5 all wall/gran hooke {sim.k} 0 0 0 0 0 yplane 0 {h}",
            f"timestep {sim.dt}",
            "run 20",
        ]
    )
    t0 = time.perf_counter()
    lmp.command(f"run {steps}")
    wall = time.perf_counter() - t0
    lmp.close()
    return steps * st.n / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1.8e5])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--lammps", action="store_true", help="also time LAMMPS when installed")
    args = ap.parse_args()
    import numba

    threads = args.threads or numba.config.NUMBA_NUM_THREADS
    print(f"grainfall {grainfall.__version__}, {threads} Numba threads")
    print(f"{'grains':>9} {'grain-steps/s':>14} {'ns/grain-step':>14} {'LAMMPS':>12} {'ratio':>7}")
    for n in args.sizes:
        sim = packed_sim(n, threads)
        rate = time_steps(sim, args.steps)
        lrate = lammps_rate(sim, args.steps) if args.lammps else None
        lcol = f"{lrate:12.3g}" if lrate else f"{'-':>12}"
        ratio = f"{rate / lrate:7.2f}" if lrate else f"{'-':>7}"
        print(f"{sim.state.n:9d} {rate:14.3g} {1e9 * threads / rate:14.1f} {lcol} {ratio}")
        del sim
    _ = np


if __name__ == "__main__":
    main()
