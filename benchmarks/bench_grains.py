"""Grain-steps per second of the dense flipped packing, no fluid (issue: grain simulator).

Usage: python benchmarks/bench_grains.py [--sizes 1e4 1e5 1.8e5] [--steps 400] [--threads N]

For each size, a cell of the air preset's aspect ratio is filled to 3/4 with polydisperse grains
(a jittered lattice, ``bench_fluid.packing``), relaxed to a dense packing against the top wall,
and timed for
``--steps`` grain steps with plate friction on (the physics of a real run minus the fluid). With
``--lammps`` and the ``lammps`` Python module installed, the same packing is run with LAMMPS
``pair_style gran/hooke`` in 2D in the same script and the ratio printed.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

import numpy as np

import grainfall
from grainfall.simulation import Simulation

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_fluid import grain_stepper, packing  # noqa: E402


def packed_sim(n_target: float, threads: int) -> Simulation:
    """A dense packing of about ``n_target`` grains against the top wall, flipped, ready to time.

    The packing is ``bench_fluid.packing`` (a jittered polydisperse triangular lattice over the
    upper 3/4 of the cell, wavy lower front, a few dilute grains), relaxed for 300 steps with a
    viscous damping of 0.5 per contact time to remove the lattice's overlaps, then at rest. The
    full deposition (docs/model.md) would take ~10 minutes at full size on 2 cores, and the step's
    cost depends on the number of contacts, not on how the packing was made.
    """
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
        },
    )
    pos, _, radius = packing(cfg)
    return grain_stepper(cfg, pos, np.zeros_like(pos), radius)


def time_steps(sim: Simulation, steps: int) -> float:
    """Grain-steps per second over ``steps`` steps (after a warm-up)."""
    sim.step(20)
    t0 = time.perf_counter()
    sim.step(steps)
    wall = time.perf_counter() - t0
    return steps * sim.state.n / wall


def _import_lammps(site: str | None):
    """Import the LAMMPS Python module, optionally from another environment's site-packages
    (its bundled MPI library is preloaded so no LD_LIBRARY_PATH is needed)."""
    if site:
        import ctypes
        import glob
        import sys

        sys.path.append(site)
        for lib in sorted(glob.glob(os.path.join(site, "..", "..", "..", "lib", "libmpi.so.*"))):
            ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)
            break
    from lammps import lammps

    return lammps


def lammps_rate(sim: Simulation, steps: int, site: str | None, ranks_note: str) -> float | None:
    """The same packing in LAMMPS (``pair_style gran/hooke``, 2D, frictionless, SI units, same k,
    dt, skin and gravity), grain-steps/s, or None if LAMMPS is not installed."""
    try:
        lammps = _import_lammps(site)
    except (ImportError, OSError) as err:
        print(f"  (LAMMPS not available: {err})")
        return None
    st = sim.state
    w, h = sim.cfg.width, sim.cfg.height
    m_star = 0.5 * float(st.mass.mean())
    gamma_n = 2.0 * sim.zeta * math.sqrt(sim.k / m_star)  # LAMMPS: F_d = m_eff gamma_n v_n
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "grains.data")
        with open(data, "w") as fh:
            fh.write(f"grainfall packing\n\n{st.n} atoms\n1 atom types\n\n")
            fh.write(f"0 {w} xlo xhi\n0 {h} ylo yhi\n-0.5e-3 0.5e-3 zlo zhi\n\nAtoms\n\n")
            # LAMMPS sets a sphere's mass from density x 4/3 pi r^3: give each grain our mass
            for i, ((x, y), r, m) in enumerate(zip(st.pos, st.radius, st.mass, strict=True)):
                rho = m / (4.0 / 3.0 * math.pi * r**3)
                fh.write(f"{i + 1} 1 {2 * r:.9g} {rho:.9g} {x:.9g} {y:.9g} 0\n")
        lmp = lammps(cmdargs=["-log", "none", "-screen", "none"])
        lmp.commands_list(
            [
                "units si",
                "dimension 2",
                "atom_style sphere",
                "boundary f f p",
                "comm_modify vel yes",
                f"read_data {data}",
                f"pair_style gran/hooke {sim.k} 0 {gamma_n} 0 0 0",
                "pair_coeff * *",
                f"neighbor {sim.params.skin} bin",
                "neigh_modify delay 0 every 1 check yes",
                "fix 1 all nve/sphere",
                f"fix 2 all gravity {sim.gravity} vector 0 -1 0",
                "fix 3 all enforce2d",
                f"fix 4 all wall/gran hooke {sim.k} 0 {gamma_n} 0 0 0 xplane 0 {w}",
                f"fix 5 all wall/gran hooke {sim.k} 0 {gamma_n} 0 0 0 yplane 0 {h}",
                f"timestep {sim.dt}",
                "run 20",
            ]
        )
        t0 = time.perf_counter()
        lmp.command(f"run {steps}")
        wall = time.perf_counter() - t0
        lmp.close()
    print(f"  LAMMPS {ranks_note}: {steps} steps of {st.n} grains in {wall:.3g} s")
    return steps * st.n / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1.8e5])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--lammps", action="store_true", help="also time LAMMPS when installed")
    ap.add_argument(
        "--lammps-site", default=None, help="site-packages of a venv with `lammps[mpi]`"
    )
    args = ap.parse_args()
    import numba

    threads = args.threads or numba.config.NUMBA_NUM_THREADS
    print(f"grainfall {grainfall.__version__}, {threads} Numba threads")
    print(f"{'grains':>9} {'grain-steps/s':>14} {'ns/grain-step':>14} {'LAMMPS':>12} {'ratio':>7}")
    for n in args.sizes:
        sim = packed_sim(n, threads)
        rate = time_steps(sim, args.steps)
        lrate = lammps_rate(sim, args.steps, args.lammps_site, "1 rank") if args.lammps else None
        lcol = f"{lrate:12.3g}" if lrate else f"{'-':>12}"
        ratio = f"{rate / lrate:7.2f}" if lrate else f"{'-':>7}"
        print(f"{sim.state.n:9d} {rate:14.3g} {1e9 * threads / rate:14.1f} {lcol} {ratio}")
        del sim


if __name__ == "__main__":
    main()
