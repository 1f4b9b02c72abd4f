"""Benchmark: dense CIV of frame pairs (the paper's method, sub-pixel, multi-pass) against OpenPIV.

    .venv/bin/python benchmarks/bench_civ.py [--repeat 7] [--threads 2] [--no-numpy]
        [--openpiv-python /tmp/openpiv_env/bin/python] [--size 512x1024] [--passes 3]
        [--texture gravel|grains|IMAGE] [--noise 1]

Two cases, every method on the same pair, side by side (error and time):

A. Rendered grains (``grainfall.io.render``): a synthetic dense packing (140 um +-10 % disks,
   area fraction 0.8, 10 % dark tracers) at 100 um per pixel moved by a smooth known flow
   (uniform fall of 2 diameters per frame plus convection cells of 0.8 diameters per frame), with
   2 gray levels of noise; truth: the displacement of the grain at each pixel centre over dt
   (RK4, as the grains were moved; at the half-way positions for OpenPIV's symmetric deformation).
B. A real texture -- scikit-image's ``gravel`` photograph (512 x 512, mirrored to 512 x 1024;
   from ``skimage.data`` in this environment, else from the ``--openpiv-python`` environment,
   else a rendered grain frame, as the output says), or ``--texture IMAGE`` -- moved by a
   Lamb-Oseen vortex (core radius 30 px, peak 3 px) plus a uniform drift of 1 px, up to 4 px in
   all: the second frame is the texture at the inverse map (quintic splines), both frames 8-bit,
   ``--noise`` gray levels of noise. Truth: the prescribed displacement at the first-frame
   positions; OpenPIV's symmetric deformation gives the field at the half-way positions, and it is
   compared with the truth there (and its window centres taken as given or half a pixel earlier,
   whichever is better for it).

Methods: grainfall ``civ_pair`` with the paper's method (integer search + Eqs. 6-7), with
``subpixel=True``, ``subpixel + zero_mean + median test`` (case A), and multi-pass window
deformation (``passes``, default settings otherwise); a plain NumPy/SciPy box-filter version of
the paper's method (case A, the reference for the speed-up); OpenPIV ``extended_search_area_piv``
(8 px windows, +-6 px search, 4 px grid, case A) and OpenPIV ``windef`` multi-pass window
deformation (32/16/8 px windows, 4 px grid, symmetric deformation, cubic interpolation, Gaussian
peak fit, its default validation), run in the environment of ``--openpiv-python`` (a separate
virtual environment: ``python -m venv /tmp/openpiv_env && /tmp/openpiv_env/bin/pip install
openpiv``) or here if ``openpiv`` imports, skipped otherwise.

Timed: best of ``--repeat`` calls after a warm-up that includes the Numba compilation (OpenPIV:
best of ``max(1, repeat // 3)``). Numbers are printed; nothing is asserted (benchmarks are never
timed assertions).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

D = 140e-6  # grain diameter [m]
PIXEL = 1e-4  # [m]
DT = 1e-3  # [s]
ROWS, COLS = 512, 1024
VORTEX_CORE = 30.0  # Lamb-Oseen core radius [px]
VORTEX_PEAK = 3.0  # its largest displacement [px]
DRIFT = (0.6, -0.8)  # uniform drift (rows, columns) [px]


def flow(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The known flow of case A [m/s]: fall of 2 diameters per frame and 12 mm convection cells."""
    k = 2 * np.pi / 0.012
    amp = 0.8 * D / DT
    return amp * np.sin(k * x) * np.cos(k * y), -amp * np.cos(k * x) * np.sin(k * y) - 2 * D / DT


def flow_displacement(cam, rows: np.ndarray, cols: np.ndarray, substeps: int = 8):
    """Case A: displacement (drow, dcol) [px] over DT of the grain at pixel position (rows, cols)
    in the first frame (RK4 in ``substeps``, as ``advect_snapshot`` moves the grains)."""
    x, y = cam.x_of_col(cols), cam.y_of_row(rows)
    xb, yb = x.copy(), y.copy()
    h = DT / substeps
    for _ in range(substeps):
        k1 = flow(xb, yb)
        k2 = flow(xb + 0.5 * h * k1[0], yb + 0.5 * h * k1[1])
        k3 = flow(xb + 0.5 * h * k2[0], yb + 0.5 * h * k2[1])
        k4 = flow(xb + h * k3[0], yb + h * k3[1])
        xb = xb + h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        yb = yb + h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return cam.displacement((xb - x) / DT, (yb - y) / DT, DT)


def halfway(displacement):
    """``truth(y, x)``: the displacement of the grain that is at (y, x) [px] half-way between the
    frames, from the first-frame displacement function ``displacement(rows, cols)``."""

    def truth(y, x):
        dr, dc = displacement(y, x)
        for _ in range(30):
            dr, dc = displacement(y - dr / 2, x - dc / 2)
        return dr, dc

    return truth


def make_frames(shape: tuple[int, int], seed: int = 5):
    """Case A: two rendered frames, the true displacement (drow, dcol) [px] at every pixel and
    the truth functions ``(y, x) -> (drow, dcol)`` at the first-frame and half-way positions."""
    from grainfall.io.images import Camera
    from grainfall.io.render import advect_snapshot, render_frame, synthetic_snapshot

    rows, cols = shape
    snap = synthetic_snapshot(cols * PIXEL, rows * PIXEL, seed=seed, iterations=60, tolerance=0.05)
    a, b = advect_snapshot(snap, flow, DT)
    cam = Camera(PIXEL, 1 / DT, shape)
    f1 = render_frame(a, cam, noise=2.0, noise_seed=1)
    f2 = render_frame(b, cam, noise=2.0, noise_seed=2)
    r, c = np.mgrid[0:rows, 0:cols].astype(float)
    drow, dcol = flow_displacement(cam, r, c)

    def first(y, x):
        return flow_displacement(cam, y, x)

    return f1, f2, drow, dcol, first, halfway(first), snap.sizes["grain"]


def vortex(r: np.ndarray, c: np.ndarray, centre: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """Case B: Lamb-Oseen vortex (core ``VORTEX_CORE``, peak ``VORTEX_PEAK``) + ``DRIFT`` [px]."""
    y, x = r - centre[0], c - centre[1]
    rho2 = x * x + y * y + 1e-12
    g = VORTEX_PEAK * VORTEX_CORE / 0.6382  # v_max = 0.6382 Gamma / (2 pi r_c)
    w = g * (1.0 - np.exp(-rho2 / VORTEX_CORE**2)) / rho2  # v_theta / rho
    return DRIFT[0] + w * x, DRIFT[1] - w * y


def load_texture(spec: str, shape: tuple[int, int], openpiv_python: str | None):
    """The gray texture of case B (float, ``shape``) and a line saying where it came from."""
    tex, where = None, ""
    if spec == "gravel":
        try:
            from skimage import data

            tex, where = data.gravel(), "scikit-image data.gravel() (this environment)"
        except ImportError:
            if openpiv_python:
                with tempfile.TemporaryDirectory() as d:
                    code = "import sys, numpy; from skimage import data; "
                    code += "numpy.save(sys.argv[1], data.gravel())"
                    p = Path(d) / "g.npy"
                    ok = subprocess.run([openpiv_python, "-c", code, str(p)], capture_output=True)
                    if ok.returncode == 0:
                        tex = np.load(p)
                        where = f"scikit-image data.gravel() (via {openpiv_python})"
        if tex is None:
            spec = "grains"
    if spec == "grains":
        f1 = make_frames((min(shape[0], 512), min(shape[1], 512)), seed=11)[0]
        tex, where = f1, "a rendered grain frame (gravel not available)"
    elif tex is None:
        from grainfall.io.images import read_image

        tex, where = read_image(spec), spec
    tex = np.asarray(tex, dtype=np.float64)
    while tex.shape[1] < shape[1]:
        tex = np.hstack([tex, tex[:, ::-1]])
    while tex.shape[0] < shape[0]:
        tex = np.vstack([tex, tex[::-1]])
    r0 = (tex.shape[0] - shape[0]) // 2
    c0 = (tex.shape[1] - shape[1]) // 2
    return tex[r0 : r0 + shape[0], c0 : c0 + shape[1]], where


def texture_pair(tex: np.ndarray, noise: float):
    """Case B frames (8-bit) and the truth at the first-frame and at the half-way positions."""
    from scipy import ndimage

    rows, cols = tex.shape
    centre = (rows / 2.0, cols / 2.0)
    r, c = np.mgrid[0:rows, 0:cols].astype(float)
    r0, c0 = r.copy(), c.copy()
    for _ in range(40):  # frame 2 at p shows the texture at X^-1(p), X(q) = q + d(q)
        dr, dc = vortex(r0, c0, centre)
        r0, c0 = r - dr, c - dc
    img2 = ndimage.map_coordinates(tex, [r0, c0], order=5, mode="mirror")
    rng = np.random.default_rng(3)
    f1, f2 = (
        np.clip(np.round(f + rng.normal(0.0, noise, f.shape)), 0, 255).astype(np.uint8)
        if noise
        else np.clip(np.round(f), 0, 255).astype(np.uint8)
        for f in (tex, img2)
    )
    tr, tc = vortex(r, c, centre)
    return f1, f2, tr, tc, halfway(lambda y, x: vortex(y, x, centre))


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


def accuracy(er: np.ndarray, ec: np.ndarray) -> tuple[float, float, float, float]:
    """RMS error [px], fraction wrong by more than 1 px, RMS of the rest, median error [px]."""
    e = np.hypot(er, ec)
    e = e[np.isfinite(e)]
    good = e <= 1.0
    return (
        float(np.sqrt(np.mean(e**2))),
        float(1 - good.mean()),
        float(np.sqrt(np.mean(e[good] ** 2))),
        float(np.median(e)),
    )


def report(name: str, seconds: float, nvec: int, acc, cpu: float = np.nan) -> None:
    print(
        f"{name:28s} {seconds * 1e3:8.1f} ms (CPU {cpu * 1e3:8.1f} ms)  {nvec:7d} vectors  "
        f"{nvec / seconds / 1e6:7.3f} M vectors/s  RMS error {acc[0]:.3f} px  "
        f">1 px: {100 * acc[1]:5.2f} %  RMS of the rest {acc[2]:.3f} px  median {acc[3]:.3f} px"
    )


# OpenPIV runs in its own environment: this script reads the frames and the settings from an npz
# file and writes the fields and the best time into another.
_OPENPIV_SCRIPT = r"""
import json, sys, time
import numpy as np
from openpiv import pyprocess, windef
inp = np.load(sys.argv[1])
cfg = json.loads(str(inp["cfg"]))
f1, f2 = inp["f1"].astype(np.int32), inp["f2"].astype(np.int32)
def run():
    if cfg["kind"] == "esa":
        u, v, _ = pyprocess.extended_search_area_piv(
            f1, f2, window_size=cfg["win"], overlap=cfg["ov"], dt=1.0,
            search_area_size=cfg["sa"], correlation_method="linear",
            normalized_correlation=True, subpixel_method="gaussian", sig2noise_method=None)
        x, y = pyprocess.get_coordinates(f1.shape, cfg["sa"], cfg["ov"])
        return x, y, v, u  # pyprocess: u along the columns, v along the rows (image)
    s = windef.PIVSettings(windowsizes=tuple(cfg["windows"]), overlap=tuple(cfg["overlaps"]),
                           num_iterations=len(cfg["windows"]), deformation_method="symmetric",
                           interpolation_order=3, subpixel_method="gaussian")
    x, y, u, v, _ = windef.simple_multipass(f1.astype(float), f2.astype(float), s)
    return x, y[::-1], -v, u  # back to image coordinates (rows down)
run()
best = (np.inf, np.inf)
for _ in range(cfg["repeat"]):
    t, c = time.perf_counter(), time.process_time()
    out = run()
    best = min(best, (time.perf_counter() - t, time.process_time() - c))
x, y, drow, dcol = (np.asarray(a, dtype=float) for a in out)
import openpiv
np.savez(sys.argv[2], x=x, y=y, drow=drow, dcol=dcol, wall=best[0], cpu=best[1],
         version=getattr(openpiv, "__version__", "?"))
"""


def openpiv_python(option: str | None) -> str | None:
    """The Python that runs OpenPIV: ``--openpiv-python``, or this one if openpiv imports."""
    if option:
        return option if Path(option).exists() else None
    try:
        import openpiv  # noqa: F401
    except ImportError:
        return None
    return sys.executable


def run_openpiv(python: str | None, f1, f2, cfg: dict) -> dict | None:
    """OpenPIV on a pair in the environment of ``python``: x, y, drow, dcol [px], times [s]."""
    if python is None:
        return None
    with tempfile.TemporaryDirectory() as d:
        inp, out = Path(d) / "in.npz", Path(d) / "out.npz"
        np.savez(inp, f1=f1, f2=f2, cfg=json.dumps(cfg))
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        p = subprocess.run([python, "-c", _OPENPIV_SCRIPT, str(inp), str(out)], env=env,
                           capture_output=True, text=True)  # fmt: skip
        if p.returncode != 0:
            print(f"OpenPIV failed: {p.stderr.strip().splitlines()[-1:]}")
            return None
        with np.load(out) as r:
            return {k: r[k] for k in r.files}


def openpiv_accuracy(res: dict, truth) -> tuple[tuple[float, ...], str]:
    """Accuracy of an OpenPIV field against ``truth(y, x) -> (drow, dcol)`` at its window centres
    taken as given or half a pixel earlier (the centre of the window's pixels): the better."""
    best = None
    for shift, label in ((0.0, "centres as given"), (0.5, "centres - 0.5 px")):
        tr, tc = truth(res["y"] - shift, res["x"] - shift)
        acc = accuracy(res["drow"] - tr, res["dcol"] - tc)
        if best is None or acc[0] < best[0][0]:
            best = (acc, label)
    return best


def grainfall_runs(civ, f1, f2, tr, tc, methods, repeat: int) -> dict:
    """Time and score ``civ_pair`` with each of ``methods`` {name: kwargs}."""
    results = {}
    for name, kw in methods.items():
        _, ds = best_time(lambda kw=kw: civ.civ_pair(f1, f2, PIXEL, 1 / DT, **kw), 1)  # warm-up
        tfull, ds = best_time(lambda kw=kw: civ.civ_pair(f1, f2, PIXEL, 1 / DT, **kw), repeat)
        m = ds.attrs["half_window"] + ds.attrs["search"]
        inner = (slice(m, f1.shape[0] - m), slice(m, f1.shape[1] - m))
        drow = -ds.uy.values[0][::-1] * DT / PIXEL
        dcol = ds.ux.values[0][::-1] * DT / PIXEL
        acc = accuracy(drow - tr[inner], dcol - tc[inner])
        results[name] = (tfull, drow.size, acc)
        report(f"grainfall {name}", tfull, drow.size, acc, CPU_TIMES[id(ds)])
        if "rms_corrections" in ds.attrs:
            rc = ", ".join(f"{v:.3f}" for v in np.atleast_1d(ds.attrs["rms_corrections"]))
            print(f"{'':28s} (passes {ds.attrs['passes_run']}, rms corrections {rc} px)")
    return results


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--threads", type=int, default=0, help="Numba threads (0: all)")
    p.add_argument("--no-numpy", action="store_true", help="skip the slow NumPy reference")
    p.add_argument("--openpiv-python", default=None, help="Python of an environment with openpiv")
    p.add_argument("--size", default=f"{ROWS}x{COLS}", help="frames ROWSxCOLS (small for checks)")
    p.add_argument("--passes", type=int, default=3, help="passes of the multi-pass method")
    p.add_argument("--texture", default="gravel", help="case B: gravel, grains or an image file")
    p.add_argument("--noise", type=float, default=1.0, help="case B: gray levels of noise")
    args = p.parse_args()
    shape = tuple(int(v) for v in args.size.lower().split("x"))

    import numba

    from grainfall import civ
    from grainfall.parallel import set_threads

    if args.threads:
        set_threads(args.threads)
    py = openpiv_python(args.openpiv_python)
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} CPUs, Numba threads {numba.get_num_threads()}")
    print(f"load average before: {os.getloadavg()}")
    print(f"OpenPIV: {py or 'not available: skipped (give --openpiv-python)'}")
    mp = {"passes": args.passes}
    op_repeat = max(1, args.repeat // 3)
    windef_cfg = {"kind": "windef", "windows": [32, 16, 8], "overlaps": [16, 8, 4]}

    # ---- case A: rendered grains ---------------------------------------------------------
    t = time.perf_counter()
    f1, f2, tr, tc, first, half, ngr = make_frames(shape)
    speed = np.hypot(tr, tc)
    print(f"\nA. rendered grains: {shape[0]} x {shape[1]} px, {ngr} grains, made in "
          f"{time.perf_counter() - t:.1f} s; true displacement {speed.min():.2f}-{speed.max():.2f}"
          " px per frame")  # fmt: skip
    best = {"subpixel": True, "zero_mean": True, "outlier_threshold": 2.0}
    methods = {"paper": {}, "subpixel": {"subpixel": True}, "sub+zncc+median": best}
    methods[f"multi-pass ({args.passes})"] = mp
    results = grainfall_runs(civ, f1, f2, tr, tc, methods, args.repeat)
    tcorr, _ = best_time(lambda: civ.correlate(f1, f2), args.repeat)
    print(f"{'':28s} (the paper's correlation search alone: {tcorr * 1e3:.1f} ms)")
    if not args.no_numpy:
        m = 3 + 6
        inner = (slice(m, shape[0] - m), slice(m, shape[1] - m))
        tnp, res_np = best_time(lambda: numpy_civ(f1, f2), 1)
        dr_np, dc_np = res_np
        acc = accuracy(dr_np[inner] - tr[inner], dc_np[inner] - tc[inner])
        report("NumPy box filters", tnp, dr_np[inner].size, acc, CPU_TIMES[id(res_np)])
        print(f"{'':28s} ({tnp / results['paper'][0]:.0f} x the time of grainfall paper)")
    for name, cfg in (
        ("OpenPIV esa 8/20/4 (gauss)", {"kind": "esa", "win": 8, "sa": 20, "ov": 16}),
        ("OpenPIV windef 32/16/8", windef_cfg),
    ):
        res = run_openpiv(py, f1, f2, {**cfg, "repeat": op_repeat})
        if res is not None:
            # windef deforms symmetrically: its field is at the half-way positions
            acc, _ = openpiv_accuracy(res, half if cfg["kind"] == "windef" else first)
            report(name, float(res["wall"]), res["drow"].size, acc, float(res["cpu"]))

    # ---- case B: a real texture, Lamb-Oseen vortex + drift -------------------------------------
    tex, where = load_texture(args.texture, shape, py)
    f1, f2, tr, tc, half = texture_pair(tex, args.noise)
    grad = np.abs(np.gradient(tc, axis=0)).max()
    print(f"\nB. texture: {where}, {shape[0]} x {shape[1]} px, Lamb-Oseen vortex (core "
          f"{VORTEX_CORE:g} px, peak {VORTEX_PEAK:g} px) + drift {DRIFT} px: up to "
          f"{np.hypot(tr, tc).max():.2f} px, largest gradient {grad:.3f}; noise "
          f"{args.noise:g} gray levels")  # fmt: skip
    methods = {"paper": {}, "subpixel": {"subpixel": True}, f"multi-pass ({args.passes})": mp}
    results_b = grainfall_runs(civ, f1, f2, tr, tc, methods, args.repeat)
    res = run_openpiv(py, f1, f2, {**windef_cfg, "repeat": op_repeat})
    if res is not None:
        acc, label = openpiv_accuracy(res, half)
        report("OpenPIV windef 32/16/8", float(res["wall"]), res["drow"].size, acc,
               float(res["cpu"]))  # fmt: skip
        print(f"{'':28s} (OpenPIV {res['version']}; against the half-way truth, {label})")
        name = f"multi-pass ({args.passes})"
        tm, nm, am = results_b[name]
        print(
            f"grainfall {name} / OpenPIV windef: median error {am[3] / acc[3]:.2f} x, "
            f"vectors per second {(nm / tm) / (res['drow'].size / float(res['wall'])):.0f} x"
        )
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
