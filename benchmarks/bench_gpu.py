"""Grain-steps per second on the GPU (CudaGrainEngine) and the CPU, side by side (issue 7).

Usage: python benchmarks/bench_gpu.py [--sizes 1e4 1e5 1.8e5 1e6] [--steps 2000]
       [--cpu-steps 200] [--threads N] [--tpb 128] [--check-interval 16] [--fast-fp]

For each size the dense flipped packing of benchmarks/bench_grains.py (air preset aspect ratio,
fill 3/4, 140 um +- 10 % grains, plate friction on, no fluid) is made on the CPU; the engine is
created from it, then the CPU runs 20 + ``--cpu-steps`` steps and the GPU 20 + ``--steps`` steps
from the same state (the first 20 are warm-up: JIT compilation). Columns: grain-steps/s of each,
the speed-up, GPU steps/s, grain steps between neighbour rebuilds, the wall time the GPU grain
loop needs per simulated second (grain part only: the fluid solve is still on the host), and,
where both ran the same number of steps, the largest position difference relative to the cell
width (0 means bitwise equal).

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
    args = ap.parse_args()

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


if __name__ == "__main__":
    raise SystemExit(main())
