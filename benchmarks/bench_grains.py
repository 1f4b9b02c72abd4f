"""Grain-steps per second of the dense flipped packing, no fluid (issue: grain simulator).

Usage: python benchmarks/bench_grains.py [--sizes 1e4 1e5 1.8e5] [--steps 400] [--threads N]
       [--lammps VENV] [--friction MU]

For each size, a cell of the air preset's aspect ratio is filled to 3/4 with polydisperse grains
(a jittered lattice, ``bench_fluid.packing``), relaxed to a dense packing against the top wall,
and timed for
``--steps`` grain steps with plate friction on (the physics of a real run minus the fluid). With
``--lammps VENV`` (a virtual environment with ``pip install "lammps[mpi]"``), the same packing is
run with LAMMPS ``pair_style gran/hooke`` in 2D in the same script on equal cores (as many MPI
ranks, through the wheel's ``mpiexec``, as grainfall has Numba threads) and the ratio printed.
With ``--friction MU`` the same packing is also timed with the tangential-friction option
(``contacts.grain_friction = contacts.wall_friction = MU``: contact springs and rotation,
docs/model.md) and the cost of the option printed as the ratio of the two rates.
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


def packed_sim(n_target: float, threads: int, friction: float = 0.0) -> Simulation:
    """A dense packing of about ``n_target`` grains against the top wall, flipped, ready to time.

    The packing is ``bench_fluid.packing`` (a jittered polydisperse triangular lattice over the
    upper 3/4 of the cell, wavy lower front, a few dilute grains), relaxed for 300 steps with a
    viscous damping of 0.5 per contact time to remove the lattice's overlaps, then at rest. The
    full deposition (docs/model.md) would take ~10 minutes at full size on 2 cores, and the step's
    cost depends on the number of contacts, not on how the packing was made. ``friction`` > 0
    turns on the tangential friction between grains and at the walls with that coefficient.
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
            "contacts.grain_friction": friction,
            "contacts.wall_friction": friction,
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


def find_lmp(path: str | None) -> str | None:
    """The ``lmp`` executable: ``path`` (the binary, or a virtual environment holding
    ``lammps[mpi]``), else ``lmp`` on PATH; None if there is none."""
    import shutil

    if path:
        for cand in (path, os.path.join(path, "bin", "lmp")):
            if os.path.isfile(cand) and os.access(cand, os.X_OK):
                return cand
        return None
    return shutil.which("lmp")


def lammps_rate(sim: Simulation, steps: int, lmp: str | None, ranks: int) -> float | None:
    """The same packing in LAMMPS on ``ranks`` MPI ranks (``mpiexec`` next to ``lmp``, as the
    ``lammps[mpi]`` wheel installs them): ``pair_style gran/hooke``, 2D, frictionless, SI units,
    same k, damping, dt, skin and gravity. Returns grain-steps/s from LAMMPS's own loop time (no
    start-up, no input reading), or None if LAMMPS is not installed."""
    import re
    import subprocess

    if lmp is None:
        print("  (LAMMPS not available: give --lammps VENV_OR_LMP, from pip install 'lammps[mpi]')")
        return None
    mpiexec = os.path.join(os.path.dirname(lmp), "mpiexec")
    if not os.path.exists(mpiexec):
        import shutil

        mpiexec = shutil.which("mpiexec") or shutil.which("mpirun")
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
        script = os.path.join(tmp, "in.grains")
        with open(script, "w") as fh:
            fh.write("\n".join([
                "units si", "dimension 2", "atom_style sphere", "boundary f f p",
                "comm_modify vel yes", f"read_data {data}",
                f"pair_style gran/hooke {sim.k} 0 {gamma_n} 0 0 0", "pair_coeff * *",
                f"neighbor {sim.params.skin} bin", "neigh_modify delay 0 every 1 check yes",
                "fix 1 all nve/sphere", f"fix 2 all gravity {sim.gravity} vector 0 -1 0",
                "fix 3 all enforce2d",
                f"fix 4 all wall/gran hooke {sim.k} 0 {gamma_n} 0 0 0 xplane 0 {w}",
                f"fix 5 all wall/gran hooke {sim.k} 0 {gamma_n} 0 0 0 yplane 0 {h}",
                f"timestep {sim.dt}", "run 20", f"run {steps}", "",
            ]))  # fmt: skip
        cmd = [lmp, "-in", script, "-log", "none"]
        if ranks > 1 or mpiexec:
            cmd = [mpiexec, "-n", str(ranks), *cmd]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp, check=False)
    loops = re.findall(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps", out.stdout)
    if out.returncode != 0 or len(loops) < 2:
        print(f"  (LAMMPS failed: {out.stderr[-500:] or out.stdout[-500:]})")
        return None
    wall, procs, n_steps = float(loops[-1][0]), int(loops[-1][1]), int(loops[-1][2])
    print(f"  LAMMPS, {procs} MPI rank(s): {n_steps} steps of {st.n} grains in {wall:.3g} s")
    return n_steps * st.n / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1.8e5])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument(
        "--lammps", nargs="?", const="", default=None, metavar="VENV_OR_LMP",
        help="also time LAMMPS on as many MPI ranks as grainfall has threads (a virtual "
        "environment with `lammps[mpi]`, or its `lmp`; default: `lmp` on PATH)",
    )  # fmt: skip
    ap.add_argument(
        "--friction", type=float, default=0.0, metavar="MU",
        help="also time the tangential-friction option with mu = MU (grains and walls)",
    )  # fmt: skip
    args = ap.parse_args()
    import numba

    threads = args.threads or numba.config.NUMBA_NUM_THREADS
    print(f"grainfall {grainfall.__version__}, {threads} Numba threads")
    fric = f" {'with mu':>12} {'cost':>6}" if args.friction > 0 else ""
    print(f"{'grains':>9} {'grain-steps/s':>14} {'ns/grain-step':>14} {'LAMMPS':>12} {'ratio':>7}"
          f"{fric}")  # fmt: skip
    for n in args.sizes:
        sim = packed_sim(n, threads)
        rate = time_steps(sim, args.steps)
        lrate = None
        if args.lammps is not None:
            lrate = lammps_rate(sim, args.steps, find_lmp(args.lammps or None), threads)
        lcol = f"{lrate:12.3g}" if lrate else f"{'-':>12}"
        ratio = f"{rate / lrate:7.2f}" if lrate else f"{'-':>7}"
        fcol = ""
        if args.friction > 0:
            fsim = packed_sim(n, threads, args.friction)
            frate = time_steps(fsim, args.steps)
            fcol = f" {frate:12.3g} {rate / frate:6.2f}"
            del fsim
        print(f"{sim.state.n:9d} {rate:14.3g} {1e9 * threads / rate:14.1f} {lcol} {ratio}{fcol}")
        del sim


if __name__ == "__main__":
    main()
