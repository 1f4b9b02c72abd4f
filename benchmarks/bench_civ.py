"""Benchmark: dense CIV of one 512 x 1024 pair (i = 3, l = 6) against NumPy and OpenPIV.

    .venv/bin/python benchmarks/bench_civ.py [--repeat 7] [--threads 2] [--no-numpy]

Frames: a synthetic dense packing (140 um +-10 % disks, area fraction 0.8, 10 % dark tracers) at
100 um per pixel, rendered by ``grainfall.io.render``, moved by a smooth known flow (uniform fall
of 2 diameters per frame plus convection cells of 0.8 diameters per frame), with 2 gray levels of
noise. The true displacement at every pixel is known, so the accuracy of each method is measured
against it (RMS error in pixels over the valid vectors, and the fraction of gross errors > 1 px).

Timed (best of ``--repeat``, after a warm-up that includes the Numba compilation):
* grainfall ``civ_pair`` (the paper's method: integer search + Eqs. 6-7 averaging), the full
  dataset call, and with ``subpixel=True``;
* a plain NumPy/SciPy box-filter implementation of the same method (reference for the speed-up);
* OpenPIV ``extended_search_area_piv`` if installed (skipped cleanly otherwise) with comparable
  windows: 8 x 8 interrogation windows (~7 x 7) in a 20 x 20 search area (+-6 px), normalised
  linear correlation, Gaussian sub-pixel fit, on a 4-pixel grid.

Numbers are printed; nothing is asserted (benchmarks are never timed assertions).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

D = 140e-6  # grain diameter [m]
PIXEL = 1e-4  # [m]
DT = 1e-3  # [s]
ROWS, COLS = 512, 1024


def flow(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The known flow [m/s]: fall of 2 diameters per frame and 12 mm convection cells."""
    k = 2 * np.pi / 0.012
    amp = 0.8 * D / DT
    return amp * np.sin(k * x) * np.cos(k * y), -amp * np.cos(k * x) * np.sin(k * y) - 2 * D / DT


def make_frames(seed: int = 5):
    """Two rendered frames and the true displacement (drow, dcol) [px] at every pixel centre."""
    from grainfall.io.images import Camera
    from grainfall.io.render import advect_snapshot, render_frame, synthetic_snapshot

    w, h = COLS * PIXEL, ROWS * PIXEL
    snap = synthetic_snapshot(w, h, seed=seed, iterations=60, tolerance=0.05)
    a, b = advect_snapshot(snap, flow, DT)
    cam = Camera(PIXEL, 1 / DT, (ROWS, COLS))
    f1 = render_frame(a, cam, noise=2.0, noise_seed=1)
    f2 = render_frame(b, cam, noise=2.0, noise_seed=2)
    rows, cols = np.mgrid[0:ROWS, 0:COLS]
    ux, uy = flow(cam.x_of_col(cols), cam.y_of_row(rows))
    drow, dcol = cam.displacement(ux, uy, DT)
    return f1, f2, drow, dcol, snap.sizes["grain"]


CPU_TIMES: dict[int, float] = {}


def best_time(fn, repeat: int) -> tuple[float, object]:
    """Best wall time of ``repeat`` calls (and, in CPU_TIMES, the CPU seconds of that call)."""
    out = None
    best = (np.inf, np.inf)
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, (time.perf_counter() - t, time.process_time() - c))
    CPU_TIMES[id(out)] = best[1]
    return best[0], out


def numpy_civ(a: np.ndarray, b: np.ndarray, half: int = 3, search: int = 6):
    """The paper's method with plain NumPy/SciPy box filters (one uniform_filter per shift)."""
    from scipy.ndimage import uniform_filter

    a = a.astype(np.float64)
    b = b.astype(np.float64)
    n = 2 * half + 1
    e1 = uniform_filter(a * a, n, mode="constant")
    e2 = uniform_filter(b * b, n, mode="constant")
    best = np.full(a.shape, -np.inf)
    bdr = np.zeros(a.shape)
    bdc = np.zeros(a.shape)
    for dr in range(-search, search + 1):
        for dc in range(-search, search + 1):
            bs = np.roll(b, (-dr, -dc), axis=(0, 1))
            es = np.roll(e2, (-dr, -dc), axis=(0, 1))
            c = uniform_filter(a * bs, n, mode="constant") / np.sqrt(e1 * es + 1e-30)
            upd = c > best
            best[upd] = c[upd]
            bdr[upd] = dr
            bdc[upd] = dc
    w = 1.0 / (3.0 - 2.0 * best)
    m = half + search  # as grainfall: pixels whose search area leaves the image get no weight
    w[:m], w[-m:], w[:, :m], w[:, -m:] = 0.0, 0.0, 0.0, 0.0
    ws = uniform_filter(w, n, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        dr = uniform_filter(w * bdr, n, mode="constant") / ws
        dc = uniform_filter(w * bdc, n, mode="constant") / ws
    return dr, dc


def accuracy(er: np.ndarray, ec: np.ndarray) -> tuple[float, float, float]:
    """RMS error [px], fraction of vectors wrong by more than 1 px, RMS after removing those."""
    e = np.hypot(er, ec)
    e = e[np.isfinite(e)]
    good = e <= 1.0
    return (
        float(np.sqrt(np.mean(e**2))),
        float(1 - good.mean()),
        float(np.sqrt(np.mean(e[good] ** 2))),
    )


def report(
    name: str, seconds: float, nvec: int, acc: tuple[float, float, float], cpu: float = np.nan
) -> None:
    print(
        f"{name:22s} {seconds * 1e3:8.1f} ms (CPU {cpu * 1e3:8.1f} ms)  {nvec:7d} vectors  "
        f"{nvec / seconds / 1e6:7.3f} "
        f"M vectors/s  RMS error {acc[0]:.3f} px  >1 px: {100 * acc[1]:5.2f} %  "
        f"RMS of the rest {acc[2]:.3f} px"
    )


def bench_openpiv(f1, f2, tr, tc, repeat: int):
    """OpenPIV extended_search_area_piv with windows comparable to i = 3, l = 6; None if absent."""
    try:
        from openpiv import pyprocess
    except ImportError:
        print("OpenPIV not installed: skipped (pip install openpiv to compare)")
        return None
    win, sa, ov = 8, 20, 16

    def run():
        return pyprocess.extended_search_area_piv(
            f1.astype(np.int32),
            f2.astype(np.int32),
            window_size=win,
            overlap=ov,
            dt=1.0,
            search_area_size=sa,
            correlation_method="linear",
            normalized_correlation=True,
            subpixel_method="gaussian",
            sig2noise_method=None,
        )

    run()
    seconds, out = best_time(run, repeat)
    u, v = out[0], out[1]
    x, y = pyprocess.get_coordinates(f1.shape, sa, ov)
    cols = np.clip(np.floor(x).astype(int), 0, COLS - 1)
    rows = np.clip(np.floor(y).astype(int), 0, ROWS - 1)
    # pyprocess returns u along the columns and v along the rows (image coordinates)
    acc = accuracy(v - tr[rows, cols], u - tc[rows, cols])
    report(f"OpenPIV {win}/{sa}/{ov} (gauss)", seconds, u.size, acc, CPU_TIMES[id(out)])
    return seconds, u.size, acc


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--threads", type=int, default=0, help="Numba threads (0: all)")
    p.add_argument("--no-numpy", action="store_true", help="skip the slow NumPy reference")
    args = p.parse_args()

    import numba

    from grainfall import civ
    from grainfall.parallel import set_threads

    if args.threads:
        set_threads(args.threads)

    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} CPUs, Numba threads {numba.get_num_threads()}")
    print(f"load average before: {os.getloadavg()}")
    t = time.perf_counter()
    f1, f2, tr, tc, ngr = make_frames()
    speed = np.hypot(tr, tc)
    print(f"frames: {ROWS} x {COLS} px, {ngr} grains, made in {time.perf_counter() - t:.1f} s")
    print(f"true displacement {speed.min():.2f}-{speed.max():.2f} px per frame")

    t = time.perf_counter()
    civ.civ_pair(f1, f2, PIXEL, 1 / DT)
    civ.civ_pair(f1, f2, PIXEL, 1 / DT, subpixel=True)
    print(f"warm-up incl. Numba compile/cache load: {time.perf_counter() - t:.2f} s")

    results = {}
    m = 3 + 6
    inner = (slice(m, ROWS - m), slice(m, COLS - m))
    best = {"subpixel": True, "zero_mean": True, "outlier_threshold": 2.0}
    for name, kw in (("paper", {}), ("subpixel", {"subpixel": True}), ("sub+zncc+median", best)):
        ckw = {k: v for k, v in kw.items() if k in ("subpixel", "zero_mean")}
        tcorr, _ = best_time(lambda ckw=ckw: civ.correlate(f1, f2, **ckw), args.repeat)
        tfull, ds = best_time(lambda kw=kw: civ.civ_pair(f1, f2, PIXEL, 1 / DT, **kw), args.repeat)
        drow = -ds.uy.values[0][::-1] * DT / PIXEL
        dcol = ds.ux.values[0][::-1] * DT / PIXEL
        acc = accuracy(drow - tr[inner], dcol - tc[inner])
        results[name] = (tfull, drow.size, acc)
        report(f"grainfall {name}", tfull, drow.size, acc, CPU_TIMES[id(ds)])
        print(f"{'':22s} (of which correlation search {tcorr * 1e3:.1f} ms)")

    if not args.no_numpy:
        tnp, res_np = best_time(lambda: numpy_civ(f1, f2), 1)
        dr_np, dc_np = res_np
        acc = accuracy(dr_np[inner] - tr[inner], dc_np[inner] - tc[inner])
        report("NumPy box filters", tnp, dr_np[inner].size, acc, CPU_TIMES[id(res_np)])
        print(f"{'':22s} ({tnp / results['paper'][0]:.0f} x the time of grainfall paper)")

    op = bench_openpiv(f1, f2, tr, tc, max(1, args.repeat // 3))
    if op is not None:
        for name, (tf, nv, _) in results.items():
            ratio = (nv / tf) / (op[1] / op[0])
            print(f"vectors per second, grainfall {name} / OpenPIV: {ratio:.0f}")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
