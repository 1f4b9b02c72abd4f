"""<k> and sigma_k (Eqs. 33-34) of a study's runs under every reading of the spectra, side by side.

Niebling et al. (PRE 82, 011301, 2010, Sec. IV) compare water with air by the mean wave number
<k> and the spread sigma_k of the row power spectra "below the upper surface", after the first
quarter of the run. How the cells without grains enter the rows, where the surface lies and which
window is averaged change both ratios (issue 26; docs/analysis.md, "Spectra: cells without
grains"). This script takes every finished member of a study (``grainfall reproduce``), computes
its fields once per scheduled snapshot, and then the spectra under each reading:

- ``before``: u and rho_d masked at the row mean, the surface from the row-mean profile (the
  analysis before 2026-12-23);
- ``rho unmasked``: as before, but rho_d as it is (empty cells are rho_d = 0);
- ``+ columns``: and the surface found per column (``detect_surface(method="columns")``);
- ``zero`` (the default now), ``row_mean``, ``interpolate``: the velocity of cells without
  grains, with rho_d unmasked and the surface per column;
- ``dynamic zone``: as ``zero``, but only the rows between the upper surface and the top of the
  sediment (``spectra(region="dynamic")``; issue 22);

each averaged over three windows (:attr:`grainfall.analysis.events.Windows.late`): ``landed``
(the analysis' default since 2026-12-23), after the first quarter of the time until the centre
of mass of the density field has covered 95 % of its fall
(:func:`grainfall.analysis.events.fall_progress`), an event that means the same thing in both
fluids whether or not the last grains came to rest; ``time``, after the first quarter of the
time from the flip to the end of the fall or of the data (the window before); ``fall``, between
a quarter and three quarters of the fall.

    python examples/spectra_readings.py STUDY [--out DIR] [--figures] [--rescore]

Writes DIR/spectra_readings_members.csv (one row per member, reading and window) and
DIR/spectra_readings.md (the ratios water/air, mean +- standard error over the seeds, per scale);
DIR defaults to STUDY. With ``--figures`` also Figs. 16-17 of every scale, seeds combined, under
the former reading and window and under the default ones (fig16_before_scale=S.png, ...).
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from grainfall.analysis.ensemble import AnalysisOptions
from grainfall.analysis.events import Windows, detect_events, fall_progress
from grainfall.analysis.fields import dynamic_mask, fields_from_particles, primary_times
from grainfall.analysis.pipeline import density_centre
from grainfall.analysis.spectra import spectra
from grainfall.analysis.study import read_study
from grainfall.io.rundir import open_run

#: name -> (velocity_fill, density_fill, surface_method, region)
READINGS = {
    "before": ("row_mean", "row_mean", "rows", "below_surface"),
    "rho unmasked": ("row_mean", "none", "rows", "below_surface"),
    "+ columns": ("row_mean", "none", "columns", "below_surface"),
    "zero": ("zero", "none", "columns", "below_surface"),
    "row_mean": ("row_mean", "none", "columns", "below_surface"),
    "interpolate": ("interpolate", "none", "columns", "below_surface"),
    "dynamic zone": ("zero", "none", "columns", "dynamic"),
}
WINDOWS = ("landed", "time", "fall")  # grainfall.analysis.events.LATE_WINDOWS
FALL_WINDOW = (0.25, 0.75)
LANDED = 0.95
QUANTITIES = [f"{q}_{v}" for q in ("kmean", "sigmak") for v in ("ux", "uy", "rho_d")]


def member_series(path: str) -> dict[str, Any]:
    """Per scheduled snapshot of one run: time, fall progress, and for every reading its
    <k>, sigma_k of u_x, u_y, rho_d [rad/m] (NaN for u where fewer than ``min_points`` points
    move below the surface, as the analysis does) and the surface [m]; with the windows."""
    run = open_run(path)
    cfg = run.config
    opt = AnalysisOptions()
    p = run.particles
    t_all = np.asarray(p["time"].values, np.float64)
    prim = primary_times(t_all, cfg.output.snapshot_interval)
    t = t_all[prim]
    win = Windows.from_events(detect_events(run), float(t[-1]), opt.late_fraction)
    rest = float(cfg.stop.rest_speed)
    series = {r: {q: np.full(t.size, np.nan) for q in [*QUANTITIES, "surface"]} for r in READINGS}
    centre = np.full(t.size, np.nan)
    for n, i in enumerate(prim):
        f = fields_from_particles(p, cfg.width, cfg.height, [int(i)], opt.field_options())
        centre[n], height = density_centre(f)
        for r, (vf, df, sm, region) in READINGS.items():
            sp = spectra(f, velocity_fill=vf, density_fill=df, surface_method=sm, region=region)
            ys = sp["surface"].values
            moving = int(dynamic_mask(f, rest, ys).sum())
            for q in QUANTITIES:
                v = float(sp[q][0])
                series[r][q][n] = v if (q.endswith("rho_d") or moving >= opt.min_points) else np.nan
            series[r]["surface"][n] = float(ys[0])
    prog = fall_progress(centre, height)
    return {
        "time": t,
        "progress": prog,
        "series": series,
        "win": {w: win.with_fall(t, prog, w, FALL_WINDOW, LANDED) for w in WINDOWS},
    }


#: the readings drawn as Figs. 16-17 with ``--figures``: (reading, window, title)
FIGURES = (("before", "time", "before 2026-12-23"), ("zero", "landed", "default"))


def figure_results(m: dict[str, Any], reading: str, window: str) -> dict[str, xr.Dataset]:
    """One member's ``spectra`` and ``summary`` under one reading and window, in the layout of
    :func:`grainfall.analysis.ensemble.analyze_run`'s (for ``combine`` and the figures)."""
    w = m["win"][window]
    ser = m["series"][reading]
    sp = xr.Dataset({q: ("time", ser[q]) for q in QUANTITIES}, coords={"time": m["time"]},
                    attrs=w.as_attrs())  # fmt: skip
    sel = window_mask(m, window)
    mean = {q: float(np.nanmean(ser[q][sel])) if np.any(np.isfinite(ser[q][sel])) else np.nan
            for q in QUANTITIES}  # fmt: skip
    return {"spectra": sp, "summary": xr.Dataset({q: ((), v) for q, v in mean.items()})}


def draw(figs: dict[tuple[float, str], dict[str, list]], out: Path) -> list[Path]:
    """Figs. 16-17 of every scale and figure reading, seeds combined; returns the files."""
    from grainfall.analysis.ensemble import combine
    from grainfall.plotting import fig_wavenumber

    paths: list[Path] = []
    for (scale, title), cases in sorted(figs.items()):
        res = {f"{c} ({title}, scale {scale:g})": combine(r) for c, r in sorted(cases.items())}
        tag = title.split()[0]
        paths += fig_wavenumber(res, out, "kmean", f"fig16_{tag}_scale={scale:g}")
        paths += fig_wavenumber(res, out, "sigmak", f"fig17_{tag}_scale={scale:g}")
    return paths


def window_mask(m: dict[str, Any], which: str) -> np.ndarray:
    """The snapshots of one member inside the window ``which`` ("time" or "fall")."""
    return m["win"][which].inside(m["time"], "late")


def _mean_sem(vals: list[float]) -> tuple[float, float, int]:
    a = np.asarray([v for v in vals if np.isfinite(v)], np.float64)
    n = int(a.size)
    if not n:
        return math.nan, math.nan, 0
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan, n


#: the scorecard's claim of each ratio (their windows give the verdicts of the table)
CLAIM_OF = {
    "kmean_ux": "k_ratio_ux",
    "kmean_uy": "k_ratio_uy",
    "kmean_rho_d": "k_ratio_rho",
    "sigmak_ux": "sk_ratio_ux",
    "sigmak_uy": "sk_ratio_uy",
    "sigmak_rho_d": "sk_ratio_rho",
}


def ratio_table(rows: list[dict[str, Any]]) -> list[str]:
    """The Markdown table of the ratios water/air per scale, window and reading, mean +-
    standard error over the seeds, each with the verdict of its scorecard claim
    (:data:`CLAIM_OF`; :func:`grainfall.analysis.scorecard.verdict`)."""
    from grainfall.analysis.scorecard import BY_ID, verdict

    lines = ["| scale | window | reading | " + " | ".join(
        f"{q.replace('kmean', '⟨k⟩').replace('sigmak', 'σ_k')} w/a" for q in QUANTITIES) + " |",
        "|---" * (3 + len(QUANTITIES)) + "|"]  # fmt: skip
    for scale in sorted({float(r["scale"]) for r in rows}):
        for which in WINDOWS:
            for rd in READINGS:
                cells = []
                sel = [r for r in rows if (float(r["scale"]), r["window"], r["reading"]) ==
                       (scale, which, rd)]  # fmt: skip
                for q in QUANTITIES:
                    a = _mean_sem([float(r[q]) for r in sel if r["case"] == "air"])
                    b = _mean_sem([float(r[q]) for r in sel if r["case"] == "water"])
                    ratio = b[0] / a[0] if a[0] else math.nan
                    rel = math.hypot(*(s / v if n > 1 and v else 0.0 for v, s, n in (a, b)))
                    err = abs(ratio) * rel
                    cells.append(
                        f"{ratio:.2f} ± {err:.2f} ({verdict(ratio, err, BY_ID[CLAIM_OF[q]])})"
                    )
                lines.append(f"| {scale:g} | {which} | {rd} | " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    """Compute the readings of every finished member of STUDY and write the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--figures", action="store_true", help="also Figs. 16-17, before and now")
    ap.add_argument(
        "--rescore",
        action="store_true",
        help="only the table, from STUDY/spectra_readings_members.csv (no fields)",
    )
    args = ap.parse_args()
    out = args.out or args.study
    out.mkdir(parents=True, exist_ok=True)
    if args.rescore:
        with open(args.study / "spectra_readings_members.csv", newline="") as fh:
            lines = ratio_table(list(csv.DictReader(fh)))
        (out / "spectra_readings.md").write_text("\n".join(lines) + "\n")
        print("\n".join(lines))
        return
    rows: list[dict[str, Any]] = []
    figs: dict[tuple[float, str], dict[str, list]] = {}
    for rec in read_study(args.study)["members"]:
        if rec.get("status") != "finished":
            continue
        m = member_series(rec["abspath"])
        for reading, window, title in FIGURES:
            key = (float(rec["scale"]), title)
            figs.setdefault(key, {}).setdefault(rec["case"], []).append(
                figure_results(m, reading, window)
            )
        w = m["win"]["time"]
        for which in WINDOWS:
            sel = window_mask(m, which)
            t_sel = m["time"][sel]
            for r in READINGS:
                row = {
                    "case": rec["case"],
                    "scale": float(rec["scale"]),
                    "seed": int(rec["seed"]),
                    "reading": r,
                    "window": which,
                    "t_lo": float(t_sel.min()) if t_sel.size else math.nan,
                    "t_hi": float(t_sel.max()) if t_sel.size else math.nan,
                    "n_snapshots": int(sel.sum()),
                    "t_end": w.t_end,
                    "fall_ended": int(w.fall_ended),
                    "progress_end": float(m["progress"][-1]),
                }
                for q in QUANTITIES:
                    v = m["series"][r][q][sel]
                    row[q] = float(np.nanmean(v)) if np.any(np.isfinite(v)) else math.nan
                rows.append(row)
        print(f"{rec['case']} {rec['scale']} seed {rec['seed']}: {m['time'].size} snapshots, "
              f"progress at the end {m['progress'][-1]:.2f}", flush=True)  # fmt: skip
    with open(out / "spectra_readings_members.csv", "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    lines = ratio_table(rows)
    (out / "spectra_readings.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    if args.figures:
        for path in draw(figs, out):
            print(f"figure: {path}")


if __name__ == "__main__":
    main()
