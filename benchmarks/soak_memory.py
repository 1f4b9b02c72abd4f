"""Soak benchmark of the resident memory (RSS) of a run over many snapshots and of a sweep
over many members (issue 24, "Flat memory"). Not a test: it asserts nothing and times nothing.

**One run** (``--part run``): the water preset at ``--scale`` (default 0.12, about 2,300 grains,
17 x 27 fluid cells, the issue's case) with a snapshot (particles, fluid, a checkpoint and
meta.json, as every snapshot of a run) every ``--every`` grain steps (default 20: a dense
schedule, so that ``--snapshots`` snapshots cost minutes, not hours), for ``--snapshots``
snapshots (default 2,000) in one ``Simulation.run``. A callback samples the RSS every
``--sample`` snapshots; the script prints the RSS at each sample and the growth per snapshot over
the whole soak after ``--warmup`` snapshots and over its second half (the steady rate).
``--trim`` also prints the RSS after glibc's ``malloc_trim(0)`` at each sample (memory freed but
kept by the allocator is given back there, so what stays is in use or fragmented).

**A sweep** (``--part sweep``): ``--members`` members (default 20) of a tiny air cell (scale
0.04, about 260 grains, 10 ms with a snapshot every 0.2 ms: 51 snapshots each) run with
:class:`grainfall.sweep.Sweep` on a local Dask cluster of one worker process (one member at a
time, one Numba thread; :func:`grainfall.sweep.cluster.local_cluster`, the cluster a sweep
makes), all in one ``Sweep.run``; the summary is not made. A thread reads the worker's RSS
whenever another member has finished (its meta.json) and the script prints it and the growth
per member after the first ``--warmup-members``.

``--before`` measures the code before issue 24 in this tree: the snapshot stores' writes
(append, trim, consolidation: :func:`grainfall.io.zarrstore.run_here`) go through zarr's own
synchronous wrapper (``zarr.core.sync.sync``), on zarr's I/O thread and its pool of worker
threads, as before (the bytes written are the same); the sweep's cluster is made as before,
with Dask's worker profiler on.

Run: ``.venv/bin/python benchmarks/soak_memory.py [--part run|sweep|both] [--before]
[--scale 0.12] [--snapshots 2000] [--every 20] [--members 20] [--trim]``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import itertools
import json
import os
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import psutil

MB = 1e6


def use_zarr_threads() -> None:
    """The ``--before`` variant: the stores' writes on zarr's I/O thread and thread pool."""
    from zarr.core.sync import sync

    import grainfall.io.zarrstore as zs

    zs.run_here = sync


def trimmed_rss() -> float:
    """RSS [bytes] after ``malloc_trim(0)`` (glibc; the plain RSS elsewhere)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    return float(psutil.Process().memory_info().rss)


def rate(points: list[tuple[int, float]]) -> float:
    """Least-squares slope of (count, bytes) points [bytes per count]."""
    n = len(points)
    if n < 2:
        return float("nan")
    mx = sum(p[0] for p in points) / n
    my = sum(p[1] for p in points) / n
    sxx = sum((p[0] - mx) ** 2 for p in points)
    return sum((p[0] - mx) * (p[1] - my) for p in points) / sxx if sxx else float("nan")


def soak_run(args: argparse.Namespace, out: Path) -> None:
    """One run of ``args.snapshots`` snapshots; RSS every ``args.sample`` snapshots."""
    import grainfall

    proc = psutil.Process()
    cfg = grainfall.preset("water", **{"cell.scale": args.scale, "output.progress": False})
    t0 = time.monotonic()
    sim = grainfall.Simulation(cfg, out=out / "run")
    dt = sim.dt
    # a snapshot every args.every grain steps (no pair partners)
    sim.cfg.output.snapshot_interval = args.every * dt
    sim.cfg.output.pair_interval = None
    setup = time.monotonic() - t0
    print(f"run: water, scale {args.scale}: {sim.state.n} grains, dt {dt:.3g} s, a snapshot "
          f"every {args.every} steps ({args.every * dt:.3g} s); set-up {setup:.0f} s")  # fmt: skip
    rows: list[tuple[int, float, float]] = []

    def sample(s: Any) -> None:
        k = s.snapshots.index
        if k < args.warmup or (rows and rows[-1][0] == k):
            return
        gc.collect()
        rss = float(proc.memory_info().rss)
        trim = trimmed_rss() if args.trim else float("nan")
        rows.append((k, rss, trim))
        extra = f", after malloc_trim {trim / MB:.2f} MB" if args.trim else ""
        print(f"  snapshot {k:5d}: RSS {rss / MB:.2f} MB{extra}", flush=True)

    sim.attach(sample, steps=args.every * args.sample)
    t1 = time.monotonic()
    sim.run(until=(args.snapshots - 0.5) * args.every * dt)
    wall = time.monotonic() - t1
    n = sim.snapshots.index
    sample(sim)  # the end
    print(f"  {n} snapshots in {wall:.0f} s ({wall / max(n, 1) * 1e3:.0f} ms a snapshot with "
          f"its {args.every} steps)")  # fmt: skip
    if len(rows) < 2:
        return
    (k0, r0, t0_), (k1, r1, t1_) = rows[0], rows[-1]
    half = [(k, r) for k, r, _ in rows if k >= (k0 + k1) / 2]
    print(f"  growth from snapshot {k0} to {k1}: {(r1 - r0) / MB:+.2f} MB = "
          f"{(r1 - r0) / (k1 - k0) / 1e3:+.2f} KB a snapshot; fitted over the second half: "
          f"{rate(half) / 1e3:+.2f} KB a snapshot")  # fmt: skip
    if args.trim:
        half_t = [(k, t) for k, _, t in rows if k >= (k0 + k1) / 2]
        print(f"  after malloc_trim: {(t1_ - t0_) / MB:+.2f} MB = "
              f"{(t1_ - t0_) / (k1 - k0) / 1e3:+.2f} KB a snapshot; second half "
              f"{rate(half_t) / 1e3:+.2f} KB a snapshot")  # fmt: skip


def finished_members(sweep: Path) -> int:
    """Members of the sweep directory whose meta.json says ``finished``."""
    n = 0
    for meta in sweep.glob("*/seed=*/meta.json"):
        with contextlib.suppress(OSError, ValueError):
            n += json.loads(meta.read_text()).get("status") == "finished"
    return n


def _worker_rss() -> float:
    gc.collect()
    return float(psutil.Process().memory_info().rss)


def soak_sweep(args: argparse.Namespace, out: Path) -> None:
    """``args.members`` sweep members on one worker process; its RSS after each member."""
    from distributed import Client, LocalCluster

    from grainfall.sweep import Sweep
    from grainfall.sweep.cluster import local_cluster

    spec: dict[str, Any] = {
        "name": "soak",
        "until": 0.01,  # [s]
        "base": {
            "preset": "air",
            "set": {
                "cell.scale": 0.04,
                "output.snapshot_interval": 2e-4,  # [s]
                "deposition.settle_velocity": 1e-3,  # [m/s], a quicker packing
            },
        },
    }
    with contextlib.ExitStack() as stack:
        if args.before:  # the cluster as grainfall made it before issue 24 (profiler on)
            env = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
            kw = {"n_workers": 1, "threads_per_worker": 1, "processes": True}
            cluster = stack.enter_context(LocalCluster(**kw, dashboard_address=":0", env=env))
            client = stack.enter_context(Client(cluster))
            client.run(use_zarr_threads)
        else:
            client = stack.enter_context(local_cluster(None, None, 1, 1))
        sweep = Sweep.from_dict({**spec, "seeds": list(range(1, args.members + 1))},
                                out=out / "sweep")  # fmt: skip
        rows: list[tuple[int, float]] = []
        done = threading.Event()

        def watch() -> None:  # the worker's RSS whenever another member has finished
            t0 = time.monotonic()
            while not done.wait(0.5):
                n = finished_members(out / "sweep")
                if n > (rows[-1][0] if rows else 0):
                    rss = next(iter(client.run(_worker_rss).values()))
                    rows.append((n, rss))
                    print(f"  members finished {n:3d}: worker RSS {rss / MB:.2f} MB "
                          f"({time.monotonic() - t0:.0f} s)", flush=True)  # fmt: skip

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        try:
            res = sweep.run(client=client, threads_per_worker=1, summarize=False,
                            progress=False)  # fmt: skip
        finally:
            done.set()
            watcher.join()
        n = finished_members(out / "sweep")
        if n > (rows[-1][0] if rows else 0):  # the last member(s), after the sweep
            rows.append((n, next(iter(client.run(_worker_rss).values()))))
            print(f"  members finished {n:3d}: worker RSS {rows[-1][1] / MB:.2f} MB (the end)")
        if not res.ok:
            raise SystemExit(f"members failed: {res.failed}")
        steady = [r for r in rows if r[0] > args.warmup_members]
        if len(steady) >= 2:
            (m0, r0), (m1, r1) = steady[0], steady[-1]
            steps = [(b[1] - a[1]) / (b[0] - a[0]) for a, b in itertools.pairwise(steady)]
            print(f"  growth from member {m0} to {m1}: {(r1 - r0) / MB:+.2f} MB = "
                  f"{(r1 - r0) / (m1 - m0) / 1e3:+.1f} KB a member (fitted "
                  f"{rate(steady) / 1e3:+.1f}, median step {statistics.median(steps) / 1e3:+.1f} "
                  "KB a member)")  # fmt: skip


def main() -> None:
    """Parse the options, run the parts asked for, print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("run", "sweep", "both"), default="both")
    ap.add_argument("--before", action="store_true",
                    help="the stores' writes on zarr's threads (as before issue 24)")  # fmt: skip
    ap.add_argument("--scale", type=float, default=0.12, help="cell.scale of the run")
    ap.add_argument("--snapshots", type=int, default=2000, help="snapshots of the run")
    ap.add_argument("--every", type=int, default=20, help="grain steps between snapshots")
    ap.add_argument("--sample", type=int, default=100, help="snapshots between RSS samples")
    ap.add_argument("--warmup", type=int, default=100, help="snapshots before the first sample")
    ap.add_argument("--members", type=int, default=20, help="members of the sweep")
    ap.add_argument("--warmup-members", type=int, default=4,
                    help="members before the growth per member is measured")  # fmt: skip
    ap.add_argument("--trim", action="store_true", help="also the RSS after malloc_trim(0)")
    ap.add_argument("--out", type=Path, help="directory for the runs (default: a temporary one)")
    args = ap.parse_args()
    if args.before:
        use_zarr_threads()
    out = args.out or Path(tempfile.mkdtemp(prefix="grainfall-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    variant = "zarr's threads (before)" if args.before else "the writer's thread"
    print(f"stores written on {variant}; pid {os.getpid()}, {os.cpu_count()} CPUs")
    try:
        if args.part in ("run", "both"):
            soak_run(args, out)
        if args.part in ("sweep", "both"):
            soak_sweep(args, out)
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
