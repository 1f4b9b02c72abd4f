"""Grain-steps per second on the GPU (CudaGrainEngine) and the CPU, side by side (issue 7).

Usage: python benchmarks/bench_gpu.py [--sizes 1e4 1e5 1.8e5 1e6] [--steps 2000]
       [--cpu-steps 200] [--threads N] [--tpb 128] [--check-interval 16] [--fast-fp]
       python benchmarks/bench_gpu.py --full [--steps 2000] [--warm 200] [--cpu-steps 200]

For each size the dense flipped packing of benchmarks/bench_grains.py (air preset aspect ratio,
fill 3/4, 140 um +- 10 % grains, plate friction on, no fluid) is made on the CPU; the engine is
created from it, then the CPU runs 20 + ``--cpu-steps`` steps and the GPU 20 + ``--steps`` steps
from the same state (the first 20 are warm-up: JIT compilation). Columns: grain-steps/s of each,
the speed-up, GPU steps/s, grain steps between neighbour rebuilds, the wall time the GPU grain
loop needs per simulated second (grain part only: the fluid solve is still on the host), and,
where both ran the same number of steps, the largest position difference relative to the cell
width (0 means bitwise equal).

``--full``: the coupled step at full size instead (issue 16). For the water and the air preset
(``cell.scale = 1``, ~171,000 grains, 143 x 229 fluid cells) the packing of
``bench_fluid.packing`` is relaxed on the CPU (``bench_fluid.grain_stepper``, which also builds
the preset's fluid), then run with ``run.backend = "cuda"`` and the fluid on the device
(``run.device_fluid``): a warm-up of ``--warm`` steps (JIT compilation, at least two fluid
updates), then ``--steps`` timed steps through ``Simulation.step`` (grain steps and fluid updates
at the run's coupling interval). Printed per preset, as it goes: grain-steps/s of the coupled
step, the fluid's share of the wall time (``CudaGrainEngine.fluid_seconds``: each update ends
with a scalar read, so the device has finished it), fluid updates and PCG iterations, the
projected wall time of the paper's run (water 16.8 s, air 0.6 s of simulated time) at this rate,
and the CPU's coupled rate on the same relaxed packing measured in the same script
(``--cpu-steps``, all cores). ``--scale`` shrinks the cell (with ``--allow-simulator``: a smoke
test of the script under the CUDA simulator).

Prints "no GPU" and exits 0 when no CUDA GPU is usable (the CUDA simulator does not count).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1.8e5, 1e6])
    ap.add_argument("--steps", type=int, default=2000, help="timed GPU steps")
    ap.add_argument("--cpu-steps", type=int, default=200, help="timed CPU steps (0: skip CPU)")
    ap.add_argument("--threads", type=int, default=0, help="Numba CPU threads (0: all)")
    ap.add_argument("--tpb", type=int, default=128, help="CUDA threads per block")
    ap.add_argument("--check-interval", type=int, default=16, help="launches per status read")
    ap.add_argument("--fast-fp", action="store_true", help="allow FMA contraction (not bitwise)")
    ap.add_argument(
        "--allow-simulator", action="store_true", help="run under NUMBA_ENABLE_CUDASIM (smoke test)"
    )
    ap.add_argument("--full", action="store_true", help="coupled full-size water and air")
    ap.add_argument("--warm", type=int, default=200, help="--full: warm-up steps")
    ap.add_argument("--scale", type=float, default=1.0, help="--full: cell.scale")
    ap.add_argument("--presets", nargs="+", default=["water", "air"], help="--full: presets")
    args = ap.parse_args()
    if args.full:
        return full(args)

    from grainfall.backends.cuda import CudaGrainEngine, cuda_status

    ok, simulated, msg = cuda_status()
    if not ok or (simulated and not args.allow_simulator):
        print(f"no GPU ({msg if not ok else 'only the CUDA simulator'}): nothing to measure")
        return 0

    import numba
    from bench_grains import packed_sim

    import grainfall

    threads = args.threads or numba.config.NUMBA_NUM_THREADS
    print(f"grainfall {grainfall.__version__}, {threads} Numba CPU threads")
    hdr = (
        f"{'grains':>9} {'CPU g-s/s':>11} {'GPU g-s/s':>11} {'speed-up':>9} {'GPU st/s':>9} "
        f"{'st/build':>9} {'GPU s/sim s':>12} {'max|dx|/W':>10}"
    )
    for k, n in enumerate(args.sizes):
        sim = packed_sim(n, threads)
        eng = CudaGrainEngine(
            sim.state, sim.params, sim.engine.nl, threads_per_block=None if simulated else args.tpb,
            check_interval=args.check_interval, exact_fp=not args.fast_fp,
        )  # fmt: skip
        if k == 0:
            print(f"device: {eng.describe()['device']}, exact_fp={eng.exact_fp}")
            print(hdr)
        cpu_rate = float("nan")
        cpu_pos = None
        if args.cpu_steps > 0:
            sim.step(20)
            t0 = time.perf_counter()
            sim.step(args.cpu_steps)
            cpu_rate = args.cpu_steps * sim.state.n / (time.perf_counter() - t0)
            cpu_pos = sim.state.permanent(sim.state.pos).copy()
        eng.advance(20)  # compiles the kernels on the first size
        b0 = eng.rebuilds
        t0 = time.perf_counter()
        eng.advance(args.steps)  # ends with a status read, i.e. after the device finished
        wall = time.perf_counter() - t0
        gpu_rate = args.steps * sim.state.n / wall
        per_build = args.steps / max(1, eng.rebuilds - b0)
        sec_per_sim_s = wall / (args.steps * sim.dt)
        diff = "-"
        if cpu_pos is not None and args.steps == args.cpu_steps:
            eng.sync_to_host()
            d = np.abs(sim.state.permanent(sim.state.pos) - cpu_pos).max() / sim.cfg.width
            diff = f"{d:.2e}"
        print(
            f"{sim.state.n:9d} {cpu_rate:11.3g} {gpu_rate:11.3g} {gpu_rate / cpu_rate:9.1f} "
            f"{args.steps / wall:9.0f} {per_build:9.1f} {sec_per_sim_s:12.4g} {diff:>10}",
            flush=True,
        )
        del eng, sim
    return 0


#: simulated time of the paper's runs [s] (water: Fig. 16's 16.8 s; air: 0.6 s)
PAPER_TIME = {"water": 16.8, "air": 0.6}


def full(args) -> int:
    """The ``--full`` mode (module docstring)."""
    from grainfall.backends.cuda import cuda_status

    ok, simulated, msg = cuda_status()
    if not ok or (simulated and not args.allow_simulator):
        print(f"no GPU ({msg if not ok else 'only the CUDA simulator'}): nothing to measure")
        return 0
    import numba
    from bench_fluid import grain_stepper, packing

    import grainfall
    from grainfall.simulation import Simulation

    threads = args.threads or numba.config.NUMBA_NUM_THREADS
    print(f"grainfall {grainfall.__version__}, {threads} Numba CPU threads", flush=True)
    for name in args.presets:
        t_start = time.perf_counter()
        over = {"cell.scale": args.scale, "output.progress": False, "run.threads": threads}
        cfg = grainfall.preset(name, **over)
        pos, vel, radius = packing(cfg)
        cpu = grain_stepper(cfg, pos, vel, radius)  # relaxed, the packing's velocities back
        n = cpu.state.n
        dev_cfg = grainfall.preset(name, **over, **{"run.backend": "cuda"})
        st = cpu.state
        sim = Simulation(dev_cfg, state=_copy(st))
        eng = sim.engine
        print(f"{name}: {n} grains, fluid {sim.fluid.grid.nx} x {sim.fluid.grid.ny}, "
              f"dt {sim.dt:.3g} s, coupling interval {sim.n_couple} (bound {sim.n_tau}); "
              f"set-up {time.perf_counter() - t_start:.1f} s", flush=True)  # fmt: skip
        print(f"  {eng.describe()}", flush=True)
        t0 = time.perf_counter()
        sim.step(args.warm)
        print(f"  warm-up {args.warm} steps (compilation): {time.perf_counter() - t0:.1f} s",
              flush=True)  # fmt: skip
        f0, c0 = eng.fluid_seconds, eng.fluid_calls
        t0 = time.perf_counter()
        done = 0
        while done < args.steps:  # report as it goes (a cut-off run still prints)
            m = min(args.steps - done, max(1, args.steps // 4))
            sim.step(m)
            done += m
            wall = time.perf_counter() - t0
            rate = done * n / wall
            share = (eng.fluid_seconds - f0) / wall
            proj = PAPER_TIME[name] / sim.dt * wall / done
            solve = sim.fluid.last_solve
            print(f"  {done:6d} steps: {rate:10.3g} grain-steps/s coupled, fluid share "
                  f"{share:5.1%} ({eng.fluid_calls - c0} updates, last PCG "
                  f"{solve.iterations if solve else '-'} its), paper's {PAPER_TIME[name]} s "
                  f"in {proj / 3600:.2f} h", flush=True)  # fmt: skip
        if args.cpu_steps > 0:
            cpu.step(20)
            t0 = time.perf_counter()
            cpu.step(args.cpu_steps)
            cpu_rate = args.cpu_steps * n / (time.perf_counter() - t0)
            print(f"  CPU ({threads} threads), same packing, coupled: {cpu_rate:.3g} "
                  f"grain-steps/s; GPU / CPU = {rate / cpu_rate:.1f}", flush=True)  # fmt: skip
        del sim, cpu
    return 0


def _copy(st):
    """A copy of a :class:`~grainfall.state.State`'s grains (positions, velocities, sizes)."""
    from grainfall.state import State

    return State(pos=st.pos.copy(), vel=st.vel.copy(), radius=st.radius.copy(),
                 mass=st.mass.copy(), ids=st.ids.copy(), layer=st.layer.copy(),
                 tracer=st.tracer.copy())  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())
