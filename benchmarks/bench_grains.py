"""Grain-steps per second of the dense flipped packing, no fluid (issue: grain simulator).

Usage: python benchmarks/bench_grains.py [--sizes 1e4 1e5 1.8e5] [--steps 400] [--threads N]
       [--lammps VENV] [--friction MU] [--real-sizes 6e3 2.5e4 1e5] [--repeat R] [--profile STEPS]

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


def time_engine(sim: Simulation, steps: int) -> tuple[float, float]:
    """(grain-steps/s, neighbour rebuilds per 1000 steps) of the compiled grain loop alone
    (``engine.advance``: contacts, plate friction, integration, rebuilds and re-sorts; the
    fluid's forces held), over ``steps`` steps after a warm-up of 20."""
    sim.engine.advance(20)
    b0 = sim.engine.nl.builds
    t0 = time.perf_counter()
    sim.engine.advance(steps)
    wall = time.perf_counter() - t0
    return steps * sim.state.n / wall, 1000.0 * (sim.engine.nl.builds - b0) / steps


def profile_step(sim: Simulation, steps: int) -> dict[str, float]:
    """Shares of the grain step [fraction of the wall time] and its thread-ns per grain-step.

    From its kernels called one by one from Python in the order of the compiled loop
    (``physics.stepper.advance``): ``drift`` (first half-kick with plate friction, drift,
    largest displacement), ``forces`` (contacts of Eqs. 26, 27, 31 and the second half-kick),
    ``rebuild`` (binning and neighbour rows); ``contacts`` is the contact kernel alone on the
    same list (part of ``forces``), ``friction`` the plate friction bounded by Eq. 27's stress
    (both half-kicks with gamma_lambda against 0, same steps). Without the spatial re-sorts and
    the Python of ``CpuEngine.advance``; frictionless contacts only.
    """
    from grainfall.physics.contacts import contact_forces
    from grainfall.physics.neighbours import bin_cells, build_neighbours
    from grainfall.physics.stepper import forces_kick, kick_drift_displacement

    st, nl, p, walls = sim.state, sim.engine.nl, sim.params, sim.engine.walls
    g = nl.grid
    acc = dict.fromkeys(("drift", "forces", "rebuild", "contacts", "drift0", "forces0"), 0.0)
    clock = time.perf_counter
    scratch = (np.empty_like(st.force), np.empty_like(st.p_inplane), np.empty_like(st.p_inplane))
    for _ in range(steps):
        saved = st.vel.copy(), st.pos.copy(), st.vel_pred.copy(), st.f_prev.copy()
        t0 = clock()  # the drift without plate friction, then undone
        kick_drift_displacement(
            st.pos, st.vel, st.vel_pred, st.f_prev, st.force, st.f_ext, st.inv_m, st.radius,
            st.p_inplane, nl.ref, 0.0, p.dt, p.damp,
        )  # fmt: skip
        acc["drift0"] += clock() - t0
        st.vel[:], st.pos[:], st.vel_pred[:], st.f_prev[:] = saved
        t0 = clock()
        disp = kick_drift_displacement(
            st.pos, st.vel, st.vel_pred, st.f_prev, st.force, st.f_ext, st.inv_m, st.radius,
            st.p_inplane, nl.ref, p.gamma_lambda, p.dt, p.damp,
        )  # fmt: skip
        acc["drift"] += clock() - t0
        if disp > 0.5 * nl.skin:
            t0 = clock()
            cell_of, cell_start, cell_items = bin_cells(st.pos, g.sx, g.sy, g.ncx, g.ncy)
            need = build_neighbours(
                st.pos, st.radius, nl.skin, cell_of, cell_start, cell_items, g.ncx, g.ncy,
                nl.nbr, nl.nnb,
            )  # fmt: skip
            nl.ref[:] = st.pos
            acc["rebuild"] += clock() - t0
            if need > nl.nbr.shape[1]:
                nl.build(st.pos, st.radius)
        t0 = clock()
        contact_forces(
            st.pos, st.vel_pred, st.radius, st.m_inertial, nl.nbr, nl.nnb, p.k, p.zeta,
            p.width, p.height, p.gap, p.dt, walls, *scratch,
        )  # fmt: skip
        acc["contacts"] += clock() - t0
        args = (
            st.pos, st.vel.copy(), st.vel_pred, st.force.copy(), st.f_ext, st.inv_m,
            st.m_inertial, st.radius, st.p_inplane.copy(), st.max_overlap.copy(), nl.nbr, nl.nnb,
            p.k, p.zeta, p.width, p.height, p.gap, walls,
        )  # fmt: skip
        t0 = clock()
        forces_kick(*args, 0.0, p.dt, p.damp)
        acc["forces0"] += clock() - t0
        t0 = clock()
        forces_kick(
            st.pos, st.vel, st.vel_pred, st.force, st.f_ext, st.inv_m, st.m_inertial, st.radius,
            st.p_inplane, st.max_overlap, nl.nbr, nl.nnb, p.k, p.zeta, p.width, p.height, p.gap,
            walls, p.gamma_lambda, p.dt, p.damp,
        )  # fmt: skip
        acc["forces"] += clock() - t0
    total = acc["drift"] + acc["forces"] + acc["rebuild"]
    friction = max(acc["drift"] - acc["drift0"], 0.0) + max(acc["forces"] - acc["forces0"], 0.0)
    return {
        "contacts": acc["contacts"] / total,
        "friction": friction / total,
        "integration": (acc["drift"] + acc["forces"] - acc["contacts"] - friction) / total,
        "rebuild": acc["rebuild"] / total,
        "ns_per_grain_step": 1e9 * sim.threads * total / (steps * st.n),
    }


def real_states(args: argparse.Namespace, threads: int) -> None:
    """The table of the real states (issue 23): for each size, the ``flipped`` and ``falling``
    states of an air run (:mod:`grain_states`), grainfall's compiled loop and, with
    ``--lammps``, LAMMPS on the same positions and velocities, equal cores; then the profile."""
    from pathlib import Path

    import grain_states

    where = Path(args.states) if args.states else grain_states.default_dir()
    print(f"\nreal states of the air preset (cached in {where}), {args.steps} steps each")
    print(f"{'state':>8} {'grains':>8} {'grain-steps/s':>14} {'thread-ns':>10} "
          f"{'rebuilds/1000':>14} {'LAMMPS':>10} {'ratio':>6}")  # fmt: skip
    lmp = find_lmp(args.lammps or None) if args.lammps is not None else None
    for n in args.real_sizes:
        files = grain_states.make_states(n, threads, where)
        for label, f in files.items():
            # best of --repeat rounds, grainfall (from the state loaded again) and LAMMPS in turn
            rate = lrate = 0.0
            for _ in range(max(1, args.repeat)):
                sim = grain_states.load_state(n, threads, f)
                if args.lammps is not None:
                    lrate = max(lrate, lammps_rate(sim, args.steps, lmp, threads) or 0.0)
                r, rebuilds = time_engine(sim, args.steps)
                rate = max(rate, r)
            lcol = f"{lrate:10.3g}" if lrate else f"{'-':>10}"
            ratio = f"{rate / lrate:6.2f}" if lrate else f"{'-':>6}"
            print(f"{label:>8} {sim.state.n:8d} {rate:14.3g} {1e9 * threads / rate:10.1f} "
                  f"{rebuilds:14.1f} {lcol} {ratio}")  # fmt: skip
            if args.profile:
                sh = profile_step(grain_states.load_state(n, threads, f), args.profile)
                parts = ", ".join(
                    f"{k} {100 * v:.0f} %" for k, v in sh.items() if k != "ns_per_grain_step"
                )
                ns = sh["ns_per_grain_step"]
                print(f"         profile: {parts} ({ns:.1f} thread-ns/grain-step, by kernel)")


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
            fh.write("\nVelocities\n\n")  # the state's own (a falling state falls in LAMMPS)
            for i, (vx, vy) in enumerate(st.vel):
                fh.write(f"{i + 1} {vx:.9g} {vy:.9g} 0 0 0 0\n")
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
    ap.add_argument("--sizes", type=float, nargs="*", default=[1e4, 1e5, 1.8e5])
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
    ap.add_argument(
        "--real-sizes", type=float, nargs="*", default=[6e3, 2.5e4, 1e5],
        help="grains of the real states of an air run (none: skip them)",
    )  # fmt: skip
    ap.add_argument("--states", default=None, help="folder caching the real states")
    ap.add_argument(
        "--repeat", type=int, default=1, metavar="R",
        help="real states: the best of R rounds of each peer, taken in turn (a noisy machine)",
    )  # fmt: skip
    ap.add_argument(
        "--profile", type=int, default=0, metavar="STEPS",
        help="also the shares of the step on each real state, kernel by kernel, over STEPS steps",
    )  # fmt: skip
    args = ap.parse_args()
    import numba

    threads = args.threads or numba.config.NUMBA_NUM_THREADS
    print(f"grainfall {grainfall.__version__}, {threads} Numba threads")
    if args.real_sizes:
        real_states(args, threads)
    if not args.sizes:
        return
    print("\nat-rest packing (bench_fluid.packing, relaxed)")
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
