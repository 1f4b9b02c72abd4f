"""Benchmark of the fluid step against the grain step at full size (both presets, ~171k grains).

For the water and the air preset at full size (``cell.scale = 1``, 143 x 229 fluid cells) on one
packing-like state (:func:`packing`), the script prints

* the preset's grain time step dt, obtained as ``Simulation`` does (``default_stiffness``, contact
  time of the smallest grain, ``time.safety``), the response time tau_min
  (:func:`grainfall.fluid.response_time`) and the coupling interval n: from the response time
  alone (``FluidModel.coupling_interval``) and with the travel bound of
  ``Simulation._next_interval``, ``floor(fluid.travel_fraction * min(dx, dy) / (v_max dt))``, at
  stated fastest grain speeds v_max (water: 5 cm/s, the paper's largest measured speed; air: 1 m/s,
  an upper bound for the falling front at full size; both also at 0.5 m/s);
* the time of one fluid update (``FluidModel.update`` + ``grain_forces``; the gas with the
  dt_fluid = n dt of each case);
* the time of one grain step on the same packing, measured in the same run: a ``Simulation`` built
  on the packing (``state=``, the preset's fluid on, so k, dt and the held fluid forces are those
  of a coupled run), relaxed with viscous damping to remove the lattice overlaps, its velocities
  reset to the packing's, then timed in the compiled grain loop without fluid updates
  (``CpuEngine.advance``), in rounds interleaved with the fluid calls so that both see the same
  load of the shared machine; or ``--grain-step-ms`` instead;
* the fluid share ``t_fluid / (t_fluid + n t_grain)`` of each case (the issue asks for <= 25 %),
  and, for reference, against the issue's 6 ms target grain step (meaningful on a quiet machine
  only: the fluid times are absolute).

Then, unless ``--quick``: the parts of the water update (deposition, multigrid-PCG solve warm and
cold) and, on the same matrix, scipy ``splu`` (factor + solve) and pyamg smoothed aggregation
(setup + solve). Not a timed assertion.

Run: ``.venv/bin/python benchmarks/bench_fluid.py [--quick] [--reps N] [--grain-step-ms T]``;
``NUMBA_NUM_THREADS`` sets threads.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numba
import numpy as np

import grainfall
from grainfall.fluid import FluidModel, response_time
from grainfall.fluid.grid import deposit
from grainfall.fluid.multigrid import assemble_csr
from grainfall.physics.contacts import contact_time, damping_ratio
from grainfall.simulation import Simulation, default_stiffness
from grainfall.state import State

GRAIN_STEP_TARGET = 6e-3  # s, the grain core's target full-size step (issue 3)
SHARE_LIMIT = 0.25  # the issue's bound on the fluid's share of the coupled step
# representative fastest grain speeds [m/s] for the travel bound, per preset
SPEEDS = {
    "water": ((0.05, "paper's largest measured speed"), (0.5, "")),
    "air": ((1.0, "upper bound of the falling front at full size"), (0.5, "")),
}


def packing(cfg, seed: int = 0):
    """A packing-like state: jittered hexagonal lattice in the upper 3/4 of the cell with a wavy
    lower front (fingers), falling with a finger-like velocity field; dilute grains below."""
    rng = np.random.default_rng(seed)
    d = cfg.grains.diameter
    W, H = cfg.width, cfg.height
    sp = 1.02 * d
    xs = np.arange(0.5 * sp, W - 0.5 * sp, sp)
    ys = np.arange(H - 0.5 * sp, 0.0, -sp * np.sqrt(3) / 2)
    X, Y = np.meshgrid(xs, ys)
    X[1::2] += 0.5 * sp
    X, Y = X.ravel(), Y.ravel()
    front = 0.25 * H + 0.08 * H * np.sin(2 * np.pi * 4 * X / W)
    keep = ((Y > front) | (rng.random(X.size) < 0.03)) & (X < W - 0.5 * d)
    pos = np.c_[X[keep], Y[keep]] + rng.normal(0.0, 0.03 * d, (keep.sum(), 2))
    pos = np.ascontiguousarray(np.clip(pos, 0.5 * d, [W - 0.5 * d, H - 0.5 * d]))
    n = pos.shape[0]
    radius = 0.5 * d * (1.0 + cfg.grains.polydispersity * rng.uniform(-1, 1, n))
    vel = np.zeros((n, 2))
    vel[:, 1] = -0.02 * (1.0 + np.sin(2 * np.pi * 4 * pos[:, 0] / W))
    vel[:, 0] = 0.005 * np.cos(2 * np.pi * 4 * pos[:, 0] / W)
    return pos, vel, np.ascontiguousarray(radius)


def timeit(fn, reps: int) -> tuple[float, float, float]:
    """(min wall, median wall, min process CPU) time of ``fn()`` in ms after a warm-up call.

    The CPU time (all threads of this process) is less sensitive to other processes sharing the
    cores than the wall time.
    """
    fn()
    ts, cs = [], []
    for _ in range(reps):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return 1e3 * min(ts), 1e3 * statistics.median(ts), 1e3 * min(cs)


def preset_dt(cfg) -> tuple[float, float, int]:
    """(dt, contact time, grain count) of a full run of ``cfg``, the way ``Simulation._setup``
    gets them: k from :func:`default_stiffness` for the preset's grain count, the contact time of
    two of the smallest grains (reduced mass m_min / 2), dt = ``time.safety`` x contact time."""
    from grainfall.packing import grain_count

    n = grain_count(cfg)
    k = default_stiffness(cfg, n)
    gr = cfg.grains
    d_min = (
        gr.diameter_range()[0]
        if hasattr(gr, "diameter_range")
        else gr.diameter * (1 - gr.polydispersity)
    )
    m_min = gr.density * math.pi * (0.5 * d_min) ** 2 * cfg.cell.gap
    t_c = contact_time(k, 0.5 * m_min, damping_ratio(cfg.contacts.restitution))
    dt = float(cfg.time.dt) if cfg.time.dt is not None else cfg.time.safety * t_c
    return dt, t_c, n


def travel_interval(cfg, grid, dt: float, v_max: float) -> int:
    """The travel bound of ``Simulation._next_interval`` at fastest grain speed ``v_max``."""
    frac = cfg.fluid.travel_fraction
    if frac <= 0.0 or v_max <= 0.0:
        return 10**9
    return max(1, int(frac * min(grid.dx, grid.dy) / (v_max * dt)))


def interleaved(fns: dict, reps: int) -> dict:
    """Time the callables of ``fns`` in turn, ``reps`` rounds after a warm-up round, so that they
    all see the same load; per name (min wall, median wall, min process CPU) in ms."""
    for fn in fns.values():
        fn()
    wall: dict = {k: [] for k in fns}
    cpu: dict = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            c0 = time.process_time()
            t0 = time.perf_counter()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {
        k: (1e3 * min(wall[k]), 1e3 * statistics.median(wall[k]), 1e3 * min(cpu[k])) for k in fns
    }


def grain_stepper(cfg, pos, vel, radius, relax: int = 300):
    """A ``Simulation`` on the packing, ready to time grain steps; returns it.

    Built with the preset's fluid (one fluid update at set-up, its forces then held: k, dt and the
    external forces are those of a coupled run), relaxed for ``relax`` steps with a viscous
    damping of 0.5 per contact time (the jittered polydisperse lattice has overlaps of up to ~0.4
    radii that would otherwise blast grains apart at ~1 m/s and rebuild the neighbour list every
    ~15 steps), then given back the packing's velocities. Time ``sim.engine.advance(m)``: the
    compiled grain loop (contacts, plate friction, neighbour-list rebuilds) without fluid updates.
    """
    n = pos.shape[0]
    st = State(
        pos=pos.copy(),
        vel=vel.copy(),
        radius=radius.copy(),
        mass=cfg.grains.density * np.pi * radius**2 * cfg.cell.gap,
        ids=np.arange(n, dtype=np.int64),
        layer=np.zeros(n, np.int16),
        tracer=np.zeros(n, np.bool_),
    )
    sim = Simulation(cfg, state=st, progress=False)
    sim.set_params(damp=0.5 / sim.t_contact)
    sim.engine.advance(relax)
    sim.set_params(damp=0.0)
    sim.state.vel[:] = vel[sim.state.ids]
    sim.engine.compute_forces(initial=True)
    return sim


def updater(cfg, pos, vel, radius, dt_f: float):
    """A callable doing one ``FluidModel.update`` as in a run, and the list of its PCG iterations.

    Own ``FluidModel`` per call of this function. Warm start as in a run: the liquid solve starts
    from the converged P of the state one coupling interval earlier (``pos - vel dt_f``), reset
    before every call; the gas steps on from there (each call is one more backward-Euler step of
    ``dt_f``, warm-started from the last increment).
    """
    fluid = FluidModel(cfg)
    pos_prev = np.ascontiguousarray(pos - vel * dt_f)
    fluid.update(pos_prev, vel, radius, dt_f)
    x_prev = fluid.P.copy()
    gas = cfg.fluid.model == "gas"
    its: list[int] = []

    def upd():
        if not gas:
            fluid.P[:] = x_prev
        fluid.update(pos, vel, radius, dt_f)
        its.append(fluid.last_solve.iterations)

    return upd, its, fluid


def solver_comparison(cfg, fluid, pos, vel, radius, dt_f: float, reps: int) -> None:
    """The parts of the liquid update and scipy splu / pyamg on the same matrix (water)."""
    g = fluid.grid
    rows: list[tuple[str, float, float, float]] = []

    def dep():
        deposit(
            g,
            pos,
            vel,
            radius,
            fluid.rho_s2d,
            fluid.ux,
            fluid.uy,
            fluid.ux_face,
            fluid.uy_face,
            workspace=fluid._ws,
        )

    rows.append(("deposition (CIC, cells + faces)", *timeit(dep, reps)))
    # warm start: the converged P of the state one coupling interval earlier
    pos_prev = np.ascontiguousarray(pos - vel * dt_f)
    fluid.update(pos_prev, vel, radius, dt_f)
    x_prev = fluid.P.copy()
    fluid.update(pos, vel, radius, dt_f)
    x_conv = fluid.P.copy()
    tx, ty, b = fluid._tx.copy(), fluid._ty.copy(), fluid._b.copy()
    solver = fluid.solver
    tol = cfg.fluid.tolerance
    info = {}

    def mg_warm():
        x = x_prev.copy()
        solver.set_operator(tx, ty, None)
        info["warm"] = solver.solve(b, x, tol)

    def mg_cold():
        x = np.zeros(g.shape)
        solver.set_operator(tx, ty, None)
        info["cold"] = solver.solve(b, x, tol)

    rows.append(("multigrid-PCG solve, warm start", *timeit(mg_warm, reps)))
    rows.append(("multigrid-PCG solve, cold start", *timeit(mg_cold, reps)))

    import scipy.sparse.linalg as spla

    A = assemble_csr(tx, ty, None).tolil()
    A[0, :] = 0.0
    A[0, 0] = 1.0  # pin the gauge in one cell
    A = A.tocsc()
    bb = b.ravel().copy()
    bb[0] = 0.0

    def splu():
        lu = spla.splu(A)
        x = lu.solve(bb)
        return x - x.mean()

    rows.append(("scipy splu factor+solve", *timeit(splu, max(3, reps // 3))))
    xs = splu()
    err_vs_splu = np.abs(x_conv.ravel() - xs).max() / np.abs(xs).max()
    try:
        import pyamg

        As = assemble_csr(tx, ty, None).tocsr()

        def amg():
            ml = pyamg.smoothed_aggregation_solver(As, symmetry="symmetric")
            return ml.solve(b.ravel(), tol=tol, accel="cg")

        rows.append(("pyamg SA setup+solve (CG accel.)", *timeit(amg, max(3, reps // 3))))
        ml = pyamg.smoothed_aggregation_solver(As, symmetry="symmetric")
        rows.append(
            (
                "pyamg SA solve only",
                *timeit(lambda: ml.solve(b.ravel(), tol=tol, accel="cg"), max(3, reps // 3)),
            )
        )
    except ImportError:
        print("(pyamg not installed: skipped)")

    mg_w = rows[1][1]
    print()
    print("Solver comparison (water, full size, same matrix):")
    print(
        f"{'step':44s} {'wall min':>9s} {'wall med':>9s} {'CPU min':>9s} {'/ MG warm':>10s}   [ms]"
    )
    for name, tmin, tmed, cmin in rows:
        print(f"{name:44s} {tmin:9.2f} {tmed:9.2f} {cmin:9.2f} {tmin / mg_w:10.1f}")
    print(
        f"MG warm start: {info['warm'].iterations} PCG iterations, initial rel. residual "
        f"{info['warm'].initial_residual:.2e} -> {info['warm'].residual:.2e}; cold start: "
        f"{info['cold'].iterations} iterations; max |P_mg - P_splu| / max |P| = "
        f"{err_vs_splu:.1e}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="skip the splu / pyamg comparison")
    ap.add_argument(
        "--grain-step-ms",
        type=float,
        default=None,
        help="use this grain step time [ms] for both presets instead of measuring it",
    )
    args = ap.parse_args()
    reps = args.reps
    t_start = time.perf_counter()
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3

    base = grainfall.preset("water", **{"cell.scale": 1.0, "output.progress": False})
    pos, vel, radius = packing(base)
    n_grains = pos.shape[0]
    print(
        f"grainfall {grainfall.__version__}; {n_grains} grains (packing()), numba threads "
        f"{numba.get_num_threads()}, threading layer {numba.threading_layer()}; load average "
        f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )

    cases = []  # (preset, v_max, note, n, dt_f, update, forces, fluid, grain [ms], PCG its)
    block = 50  # grain steps per timed grain call
    for name in ("water", "air"):
        cfg = grainfall.preset(name, **{"cell.scale": 1.0, "output.progress": False})
        g = FluidModel(cfg).grid
        dt, t_c, n_full = preset_dt(cfg)
        tau = response_time(cfg, cfg.grains.density, g)
        n_tau = FluidModel(cfg).coupling_interval(dt, cfg.grains.density)
        todo = [(None, "response time alone")] + list(SPEEDS[name])
        ns = [n_tau if v is None else min(n_tau, travel_interval(cfg, g, dt, v)) for v, _ in todo]
        fns: dict = {}
        its: dict = {}
        for n in dict.fromkeys(ns):
            fns[("update", n)], its[n], fluid = updater(cfg, pos, vel, radius, n * dt)
        F = np.zeros((n_grains, 2))
        am = np.zeros(n_grains)
        gp = np.zeros((n_grains, 2))

        def forces(f=fluid, F=F, am=am, gp=gp):
            f.grain_forces(pos, radius, F, am, gp)

        fns["forces"] = forces
        if args.grain_step_ms is None:
            sim = grain_stepper(cfg, pos, vel, radius)
            b0 = sim.engine.nl.builds
            fns["grain"] = lambda sim=sim: sim.engine.advance(block)
        res = interleaved(fns, reps)
        if args.grain_step_ms is None:
            t_grain = tuple(x / block for x in res["grain"])
            builds = 100.0 * (sim.engine.nl.builds - b0) / ((reps + 1) * block)
            gnote = (
                f"measured on the packing, interleaved with the fluid calls ({sim.state.n} "
                f"grains, dt {1e6 * sim.dt:.3g} us, {builds:.1f} neighbour builds / 100 steps)"
            )
            del sim
        else:
            t_grain = (args.grain_step_ms,) * 3
            gnote = "given (--grain-step-ms)"
        print()
        print(
            f"{name}: {g.nx} x {g.ny} cells of {1e6 * g.dx:.1f} x {1e6 * g.dy:.1f} um, "
            f"{cfg.grains.size_distribution} sizes; full run: {n_full} grains, contact time "
            f"{1e6 * t_c:.3g} us, dt = {1e6 * dt:.4g} us; tau_min = {tau:.3g} s -> n_tau = "
            f"{n_tau}; travel_fraction = {cfg.fluid.travel_fraction}"
        )
        print(
            f"  grain step: {t_grain[0]:.2f} ms wall min, {t_grain[1]:.2f} median, "
            f"{t_grain[2]:.2f} CPU; {gnote}"
        )
        t_forces = res["forces"]
        for (v, note), n in zip(todo, ns, strict=True):
            t_upd = res[("update", n)]
            t_fl = tuple(a + b for a, b in zip(t_upd, t_forces, strict=True))
            it = int(statistics.median(its[n]))
            cases.append((name, v, note, n, n * dt, t_upd, t_forces, t_fl, t_grain, it))

    print()
    print(
        "Fluid share of the coupled step, t_fluid / (t_fluid + n t_grain), from wall-min times "
        "(wall-median in brackets); fluid = update + grain_forces:"
    )
    print(
        f"{'preset':6s} {'v_max':>8s} {'n':>5s} {'dt_f':>9s} {'update':>8s} {'forces':>7s} "
        f"{'fluid':>7s} {'PCG it':>6s} {'grain':>6s} {'share':>6s} {'(med)':>7s} {'@6ms':>6s}"
    )
    worst = 0.0
    for name, v, note, n, dt_f, t_upd, t_frc, t_fl, t_gr, its in cases:
        share = t_fl[0] / (t_fl[0] + n * t_gr[0])
        share_med = t_fl[1] / (t_fl[1] + n * t_gr[1])
        share6 = t_fl[0] / (t_fl[0] + n * 1e3 * GRAIN_STEP_TARGET)
        if v is not None and note:
            worst = max(worst, share)
        vs = "tau only" if v is None else f"{v:g} m/s"
        print(
            f"{name:6s} {vs:>8s} {n:5d} {1e3 * dt_f:7.3f}ms {t_upd[0]:8.2f} {t_frc[0]:7.2f} "
            f"{t_fl[0]:7.2f} {its:6d} {t_gr[0]:6.2f} {100 * share:5.1f}% ({100 * share_med:4.1f}%)"
            f" {100 * share6:5.1f}%" + (f"   <- {note}" if v is not None and note else "")
        )
    verdict = "within" if worst <= SHARE_LIMIT else "ABOVE"
    print(
        f"largest share at the stated representative speeds (water 5 cm/s, air 1 m/s): "
        f"{100 * worst:.1f} % ({verdict} the issue's {100 * SHARE_LIMIT:.0f} %); times in ms, "
        "wall min unless stated; @6ms: against the issue's 6 ms target grain step"
    )

    if not args.quick:
        cfg = grainfall.preset("water", **{"cell.scale": 1.0, "output.progress": False})
        fluid = FluidModel(cfg)
        dt, _, _ = preset_dt(cfg)
        solver_comparison(
            cfg, fluid, pos, vel, radius, fluid.coupling_interval(dt, cfg.grains.density) * dt, reps
        )
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(
        f"\ntotal {time.perf_counter() - t_start:.0f} s; load average at the end {load[0]:.2f} "
        f"{load[1]:.2f} {load[2]:.2f}"
    )


if __name__ == "__main__":
    main()
