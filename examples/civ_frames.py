"""Correlation image velocimetry (CIV) of rendered frames whose motion is known.

The paper measures the grains' velocity field in the experiments by CIV of camera frames
(Niebling et al., PRE 82, 011301, 2010, Sec. II): the frame is cut into zones of (2i+1)^2 pixels
(i = 3), each zone is looked for in the next frame among the shifts |dx|, |dy| <= l = 6 pixels by
the normalised cross-correlation of Eqs. (1)-(5), and the displacements are smoothed by the
correlation-weighted running average of Eqs. (6)-(7). This script

1. makes a random dense packing of beads 140 um across (``grainfall.io.render.synthetic_snapshot``,
   8 mm x 8 mm, 10 % dark tracers as in the experiments) and moves it rigidly at a known velocity
   (u_x, u_y) = (0.24, -0.17) m/s for 1, 2, 3 frame intervals at 1000 frames/s;
2. renders camera-like 8-bit frames of the middle 6.4 mm x 6.4 mm at the paper's 100 um per pixel
   (``render_frame``, a Gaussian blur of 0.8 pixel for the optics and noise of 2 gray levels),
   so one frame interval is a shift of (2.4, -1.7) pixels;
3. runs the CIV with the ``grainfall.civ`` API: :func:`~grainfall.civ.civ_pair` on the first pair
   with the paper's settings (integer displacements), then :func:`~grainfall.civ.run_pairs` over
   all consecutive pairs with a :class:`~grainfall.civ.CivOptions` asking for the sub-pixel fit,
   two pairs at a time on a thread pool;
4. prints the mean displacement error against the known shift [pixels].

    python examples/civ_frames.py [--out DIR]

Writes the first two frames (PNG) and the CIV field (netCDF) to DIR (default: a new temporary
directory, or the environment variable ``GRAINFALL_EXAMPLES_OUT``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from grainfall.civ import CivOptions, civ_pair, run_pairs
from grainfall.io.images import write_image
from grainfall.io.render import advect_snapshot, camera_for, render_frame, synthetic_snapshot

PIXEL = 100e-6  # pixel side in the cell plane [m] (the paper's camera)
FPS = 1000.0  # frame rate [1/s]
VELOCITY = (0.24, -0.17)  # the known rigid motion (u_x, u_y) [m/s]; y points up
BOX = 8e-3  # side of the packing [m]
FRAME = (64, 64)  # frame shape (rows, cols) [pixels]: the middle 6.4 mm x 6.4 mm
N_FRAMES = 4


def out_dir(description: str) -> Path:
    """The output directory: --out, else $GRAINFALL_EXAMPLES_OUT, else a new temporary one."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", type=Path, default=os.environ.get("GRAINFALL_EXAMPLES_OUT"))
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="grainfall-example-"))
    out.mkdir(parents=True, exist_ok=True)
    return out


def uniform(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The flow that moves the grains: the same velocity everywhere [m/s]."""
    return np.full_like(x, VELOCITY[0]), np.full_like(y, VELOCITY[1])


def displacement_error(ds, frame_gap: int = 1) -> tuple[float, float, float, int]:
    """Mean CIV displacement (d_x, d_y) [pixels] over the valid vectors, the mean length of the
    error vector against the known shift [pixels], and the number of valid vectors."""
    dt = frame_gap / FPS  # time between the two frames [s]
    ok = ds["mask"].values
    dx = ds["ux"].values[ok] * dt / PIXEL  # velocity [m/s] -> displacement [pixels]
    dy = ds["uy"].values[ok] * dt / PIXEL
    ex, ey = VELOCITY[0] * dt / PIXEL, VELOCITY[1] * dt / PIXEL
    err = float(np.mean(np.hypot(dx - ex, dy - ey)))
    return float(np.mean(dx)), float(np.mean(dy)), err, int(ok.sum())


def main() -> None:
    out = out_dir(__doc__.splitlines()[0])
    t0 = time.monotonic()

    # 1. the packing (grains at rest; vx, vy are overwritten by advect_snapshot) and its motion
    snap = synthetic_snapshot(BOX, BOX, diameter=140e-6, area_fraction=0.8, seed=3)
    snaps = [snap] + [advect_snapshot(snap, uniform, k / FPS)[1] for k in range(1, N_FRAMES)]
    # 2. the camera over the middle of the packing, and the frames (row 0 at the top)
    cam = camera_for(BOX, BOX, PIXEL, FPS, frame_shape=FRAME)
    frames = [
        render_frame(s, cam, blur=0.8, noise=2.0, noise_seed=k)  # blur [px], noise [gray levels]
        for k, s in enumerate(snaps)
    ]
    for k in (0, 1):
        write_image(out / f"frame_{k}.png", frames[k])
    shift = (VELOCITY[0] / FPS / PIXEL, VELOCITY[1] / FPS / PIXEL)
    print(f"{snap.sizes['grain']} grains; {N_FRAMES} frames of {FRAME[1]} x {FRAME[0]} pixels; "
          f"known shift per frame ({shift[0]:.2f}, {shift[1]:.2f}) px "
          f"[{time.monotonic() - t0:.1f} s]")  # fmt: skip

    # 3a. one pair with the paper's settings: i = 3, l = 6, integer displacements (Eqs. 1-7)
    ds = civ_pair(frames[0], frames[1], PIXEL, FPS, origin=cam.origin)
    ds.to_netcdf(out / "civ_pair.nc", engine="h5netcdf")
    mx, my, err, n = displacement_error(ds)
    print(f"civ_pair, paper settings (integer):  mean shift ({mx:.2f}, {my:.2f}) px, "
          f"mean error {err:.3f} px over {n} vectors")  # fmt: skip

    # 3b. every consecutive pair, sub-pixel Gaussian peak fit (beyond the paper), on 2 threads
    options = CivOptions(subpixel="gauss9")
    with ThreadPoolExecutor(max_workers=2) as pool:
        seq = run_pairs(frames, None, options, pool, pixel_size=PIXEL, fps=FPS, origin=cam.origin)
    print(f"run_pairs, {options.subpixel} sub-pixel fit: {seq.sizes['time']} pairs")
    for j, t in enumerate(seq["time"].values):
        mx, my, err, n = displacement_error(seq.isel(time=[j]))
        print(f"  pair at t = {t * 1e3:.1f} ms: mean shift ({mx:.2f}, {my:.2f}) px, "
              f"mean error {err:.3f} px over {n} vectors")  # fmt: skip
    mx, my, err, n = displacement_error(seq)
    print(f"mean displacement error: {err:.3f} px (sub-pixel), over {n} vectors")
    print(f"frames and fields in {out} [{time.monotonic() - t0:.1f} s]")


if __name__ == "__main__":
    main()
