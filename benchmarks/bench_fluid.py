"""Benchmark of the fluid step at full size (water preset, ~143 x 229 cells, ~170k grains).

Times deposition, the pressure solve (compiled multigrid-preconditioned CG, warm and cold start),
the gradient / Darcy velocity, and the interpolation of the Eq. (25) forces to the grains; and, on
the same matrix, scipy ``splu`` (factor + solve) and pyamg smoothed aggregation (setup + solve).
Also one gas step (air preset). Prints a side-by-side table. Not a timed assertion.

Run: ``.venv/bin/python benchmarks/bench_fluid.py [--reps N]``; ``NUMBA_NUM_THREADS`` sets threads.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numba
import numpy as np

import grainfall
from grainfall.fluid import FluidModel
from grainfall.fluid.grid import deposit
from grainfall.fluid.multigrid import assemble_csr

GRAIN_STEP_TARGET = 6e-3  # s, the grain core's target full-size step (issue 3)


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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=10)
    args = ap.parse_args()
    reps = args.reps

    cfg = grainfall.preset("water")
    fluid = FluidModel(cfg)
    g = fluid.grid
    pos, vel, radius = packing(cfg)
    n = pos.shape[0]
    dt = 1.4e-6  # s, typical full-size grain step for the water preset
    ncoup = fluid.coupling_interval(dt, cfg.grains.density)
    F = np.zeros((n, 2))
    am = np.zeros(n)
    gp = np.zeros((n, 2))
    fluid.update(pos, vel, radius, ncoup * dt)
    kap = fluid.kappa
    print(
        f"grid {g.nx} x {g.ny} = {g.nx * g.ny} cells, {n} grains, numba threads "
        f"{numba.get_num_threads()}, threading layer {numba.threading_layer()}"
    )
    print(
        f"kappa contrast max/min = {kap.max() / kap.min():.0f}, coupling interval n = {ncoup} "
        f"at dt = {dt:g} s"
    )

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

    rows.append(("deposition (CIC, 170k grains)", *timeit(dep, reps)))

    # warm start: the converged P of the state one coupling interval earlier
    pos_prev = np.ascontiguousarray(pos - vel * ncoup * dt)
    fluid.update(pos_prev, vel, radius, ncoup * dt)
    x_prev = fluid.P.copy()
    fluid.update(pos, vel, radius, ncoup * dt)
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

    def full_update():
        fluid.P[:] = x_prev
        fluid.update(pos, vel, radius, ncoup * dt)
        info["update"] = fluid.last_solve

    rows.append(("fluid.update (deposit+solve+grad)", *timeit(full_update, reps)))

    def forces():
        fluid.grain_forces(pos, radius, F, am, gp)

    rows.append(("fluid.grain_forces (interpolation)", *timeit(forces, reps)))

    # reference solvers on the same matrix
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
        res: list[float] = []

        def amg():
            ml = pyamg.smoothed_aggregation_solver(As, symmetry="symmetric")
            res.clear()
            return ml.solve(b.ravel(), tol=tol, accel="cg", residuals=res)

        rows.append(("pyamg SA setup+solve (CG accel.)", *timeit(amg, max(3, reps // 3))))
        ml = pyamg.smoothed_aggregation_solver(As, symmetry="symmetric")
        rows.append(
            (
                "pyamg SA solve only",
                *timeit(lambda: ml.solve(b.ravel(), tol=tol, accel="cg"), max(3, reps // 3)),
            )
        )
    except ImportError:
        pass

    # gas step (air preset)
    cfga = grainfall.preset("air")
    gas = FluidModel(cfga)
    dta = 1.4e-6
    na = gas.coupling_interval(dta, cfga.grains.density)
    gas.update(pos, vel, radius, na * dta)

    def gas_step():
        gas.update(pos, vel, radius, na * dta)

    rows.append((f"gas update (air, n = {na}, dt_f = {na * dta:.2g} s)", *timeit(gas_step, reps)))

    ref = dict((r[0], r) for r in rows)
    mg_w = ref["multigrid-PCG solve, warm start"][1]
    print()
    print(
        f"{'step':44s} {'wall min':>9s} {'wall med':>9s} {'CPU min':>9s} {'/ MG warm':>10s}   [ms]"
    )
    for name, tmin, tmed, cmin in rows:
        print(f"{name:44s} {tmin:9.2f} {tmed:9.2f} {cmin:9.2f} {tmin / mg_w:10.1f}")
    print()
    print(f"in fluid.update: {info['update'].iterations} PCG iterations")
    print(
        f"MG warm start: {info['warm'].iterations} PCG iterations, initial rel. residual "
        f"{info['warm'].initial_residual:.2e} -> {info['warm'].residual:.2e}; cold start: "
        f"{info['cold'].iterations} iterations; max |P_mg - P_splu| / max |P| = "
        f"{err_vs_splu:.1e}"
    )
    step = (
        ref["fluid.update (deposit+solve+grad)"][1] + ref["fluid.grain_forces (interpolation)"][1]
    )
    share = step * 1e-3 / (step * 1e-3 + ncoup * GRAIN_STEP_TARGET)
    print(
        f"fluid step (update + forces) = {step:.2f} ms every {ncoup} grain steps; at the grain "
        f"core's target 6 ms/step the fluid is {100 * share:.0f} % of the coupled step"
    )


if __name__ == "__main__":
    main()
