"""Open a run directory, compute the grain velocity and density fields and the paper's statistics.

The simulation's grains are turned into fields as the paper's camera and CIV see them
(Niebling et al., PRE 82, 011301, 2010, Sec. II; ``grainfall.analysis.fields``): each grain's
area is deposited on 100 um pixels and box-averaged over the CIV windows, giving the velocity
field u = (u_x, u_y) [m/s] and the density field rho_d [-] (2D solid area fraction). From them:

- the average speed u_a = (1/XY) sum |u| (Eq. 8), per snapshot;
- the histograms of u_x/u_a and u_y/u_a (Figs. 13-14), their widths and skewness;
- the mean wave number <k> of the fields below the upper surface (Eqs. 33-34, Figs. 16-17);
- the whole pipeline, :func:`grainfall.analysis.ensemble.analyze_run`: also the falling front
  (Figs. 18-19), the Reynolds number of the fluid (Sec. IV), mixing of the coloured layers, and
  the scalar summary that the sweeps tabulate.

One figure (Figs. 11-12 style maps of u_x, u_y and rho_d) is written with ``grainfall.plotting``.

    python examples/analyse_run.py [RUN] [--out DIR]

RUN is a run directory (``grainfall run ... --out RUN``, or ``examples/run_with_callback.py``);
without it a tiny air run (2 mm x 3.2 mm, 20 ms) is made first, in DIR/run. Results go to DIR
(default: a new temporary directory, or the environment variable ``GRAINFALL_EXAMPLES_OUT``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

import grainfall
from grainfall import plotting
from grainfall.analysis import spectra, statistics
from grainfall.analysis.ensemble import analyze_run, save_results
from grainfall.analysis.fields import FieldOptions, run_fields


def arguments() -> tuple[Path | None, Path]:
    """The run to analyse (or None) and the output directory."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="?", type=Path, help="a run directory (default: make one)")
    ap.add_argument("--out", type=Path, default=os.environ.get("GRAINFALL_EXAMPLES_OUT"))
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="grainfall-example-"))
    out.mkdir(parents=True, exist_ok=True)
    return args.run, out


def tiny_run(path: Path) -> Path:
    """A 20 ms air run in a 2 mm x 3.2 mm cell (about 260 grains), a snapshot every 2 ms."""
    cfg = grainfall.preset(
        "air",
        **{
            "cell.scale": 0.04,
            "output.snapshot_interval": 2e-3,  # [s]
            "output.progress": False,
            "deposition.settle_velocity": 1e-3,  # [m/s]: a quicker, slightly looser packing
        },
    )
    grainfall.Simulation(cfg, out=path, progress=False).run(until=0.02)
    return path


def main() -> None:
    run_path, out = arguments()
    t0 = time.monotonic()
    if run_path is None:
        run_path = tiny_run(out / "run")
        print(f"made a tiny run in {time.monotonic() - t0:.1f} s: {run_path}")

    # --- the run directory: configuration, meta data, lazily opened snapshot stores ----------
    run = grainfall.open_run(run_path)
    cfg = run.config
    p = run.particles  # xarray Dataset, dims (time, grain): x, y, vx, vy [m, m/s], radius, ...
    print(f"{run_path}: {p.sizes['grain']} grains, {p.sizes['time']} snapshots to "
          f"t = {float(p['time'][-1]) * 1e3:.1f} ms, fluid model {cfg.fluid.model!r}")  # fmt: skip

    # --- fields at a few times: 100 um pixels, CIV windows i = 3 (7 x 7 pixels), Sec. II ------
    t_end = float(p["time"][-1])
    fields = run_fields(run, times=[0.25 * t_end, 0.5 * t_end, t_end], options=FieldOptions())
    ny, nx = fields.sizes["y"], fields.sizes["x"]
    print(f"fields on {nx} x {ny} pixels of {fields.attrs['spacing'] * 1e6:.0f} um")
    u_a = statistics.average_speed(fields)  # Eq. (8) [m/s]
    hist = statistics.velocity_histograms(fields)  # Figs. 13-14
    spec = spectra.spectra(fields)  # Eqs. (33)-(34)
    print("  t [ms]   u_a [mm/s]   <rho_d>   std(u_x/u_a)  skew(u_y/u_a)   <k>_uy [rad/mm]")
    for i, t in enumerate(fields["time"].values):
        rho = float(np.mean(fields["rho_d"].values[i]))
        k = float(spec["kmean_uy"].values[i]) * 1e-3
        print(f"  {t * 1e3:6.2f}   {float(u_a[i]) * 1e3:10.2f}   {rho:7.3f}   "
              f"{float(hist['std_ux'][i]):12.2f}  {float(hist['skew_uy'][i]):13.2f}   "
              f"{k:15.2f}")  # fmt: skip

    # --- the whole pipeline of one run (what `grainfall analyze RUN` does) ---------------------
    t1 = time.monotonic()
    res = analyze_run(run)  # dict of xarray Datasets: fields, histograms, spectra, front, ...
    save_results(res, out / "analysis")  # netCDF files, readable with load_results
    s = res["summary"]
    print(f"analyze_run in {time.monotonic() - t1:.1f} s: {', '.join(res)}")
    for name, unit, scale in (
        ("max_speed", "mm/s", 1e3),  # fastest grain over the run
        ("interface_speed", "mm/s", 1e3),  # the upper surface: still at rest this early
        ("first_impact_time", "ms", 1e3),  # the front reaches the bottom wall
        ("Re_h_p99", "-", 1.0),  # Reynolds number of the gas in the cell, Sec. IV
        ("lacey_final", "-", 1.0),  # mixing of the coloured layers (0 segregated, 1 mixed)
    ):
        val = round(float(s[name]) * scale, 6) + 0.0  # + 0.0: no "-0"
        print(f"  {name:18s} = {val:9.3g} {unit}")

    # --- one figure: maps of u_x, u_y and rho_d at the map times (Figs. 11-12 style) ----------
    paths = plotting.fig_maps(res, out / "figures", "fields", label=cfg.name)
    print(f"figure: {paths[0]}")


if __name__ == "__main__":
    main()
