"""An experiment and simulations side by side: the table of Sec. IV's statistics (issue 12).

Niebling et al., PRE 82, 011301 (2010) compare their recordings with their simulations figure by
figure (Figs. 11-17). :func:`comparison_table` puts the summary scalars of both sides
(:func:`grainfall.analysis.ensemble.summarize` of runs, :func:`grainfall.analysis.experiment.
analyze_experiment` of experiment directories) in one table: per statistic the experiment's mean
and standard error over its recordings, the simulation's over its runs, the difference
simulation - experiment with its standard error, the relative difference and the units.
:func:`matched_options` gives the analysis of a run the experiment's grid, windows and rest speed,
so that both sides' statistics are taken on the same points (``grainfall compare --via grains``).

Writers: :func:`write_comparison` (CSV, netCDF, markdown), :func:`format_comparison` (the
terminal, or markdown). SI units; histogram widths in units of u_a.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

__all__ = [
    "STATISTICS",
    "COLUMNS",
    "comparison_table",
    "common_front_speed",
    "matched_options",
    "write_comparison",
    "format_comparison",
]

#: The statistics compared: name -> (units, what). Windows as in
#: :func:`grainfall.analysis.ensemble.summarize` ("dynamic": flip to end of the fall; "late":
#: after its first quarter).
STATISTICS: dict[str, tuple[str, str]] = {
    "u_a": ("m/s", "mean speed of the moving points below the surface (dynamic region)"),
    "std_ux": ("u_a", "std of u_x/u_a (Figs. 13-14), mean over the dynamic region"),
    "std_uy": ("u_a", "std of u_y/u_a (Figs. 13-14), mean over the dynamic region"),
    "decay_ux": ("u_a", "e-folding width of the pooled u_x/u_a histogram"),
    "decay_uy": ("u_a", "e-folding width of the pooled u_y/u_a histogram"),
    "slope_ratio_ux": ("1", "exponential slopes + / - of the pooled u_x/u_a histogram"),
    "slope_ratio_uy": ("1", "exponential slopes + / - of the pooled u_y/u_a histogram"),
    "kmean_ux": ("rad/m", "<k> of u_x (Eq. 33, Fig. 16), late window"),
    "kmean_uy": ("rad/m", "<k> of u_y (Eq. 33, Fig. 16), late window"),
    "sigmak_ux": ("rad/m", "sigma_k of u_x (Eq. 34, Fig. 17), late window"),
    "sigmak_uy": ("rad/m", "sigma_k of u_y (Eq. 34, Fig. 17), late window"),
    "kmean_rho_d": ("rad/m", "<k> of rho_d (Eq. 33, Fig. 16), late window"),
    "corr_length_x": ("m", "1/e length of C_x (Eq. 32, Fig. 15), mean over the map samples"),
    "corr_length_y": ("m", "1/e length of C_y (Eq. 32, Fig. 15), mean over the map samples"),
    "front_descent_speed": ("m/s", "descent speed of the density front, flip to impact"),
    "front_speed_common": ("m/s", "descent speed of the density front, flip to a common height"),
    "first_impact_time": ("s", "first impact of the front on the bottom, from the flip"),
    "interface_speed": ("m/s", "least-squares rise speed of the upper surface, dynamic region"),
    "max_speed": ("m/s", "largest speed of a field point (grain) in the dynamic region"),
    "p99_speed": ("m/s", "largest 99th percentile of the speeds in the dynamic region"),
    "up_fraction": ("1", "fraction of moving points going up (u_y/u_a above the threshold)"),
}

#: The table's columns (CSV order; ``statistic`` is the dataset's dimension).
COLUMNS = ("statistic", "units", "exp_mean", "exp_sem", "exp_n", "sim_mean", "sim_sem", "sim_n",
           "difference", "difference_sem", "relative_difference", "reason",
           "description")  # fmt: skip


def _side(summaries: Sequence[xr.Dataset], name: str, who: str) -> tuple[float, float, int, str]:
    """Mean, standard error (std ddof=1 / sqrt(n), NaN for n < 2), n finite and the reason of
    the NaNs of one statistic over one side's summaries."""
    vals, why = [], []
    for s in summaries:
        if name not in s:
            why.append("not in the summary (an analysis of an older layout)")
            continue
        v = float(s[name].values)
        if math.isfinite(v):
            vals.append(v)
        else:
            why.append(str(s[name].attrs.get("reason", "")) or "NaN")
    a = np.asarray(vals, np.float64)
    n = int(a.size)
    mean = float(a.mean()) if n else math.nan
    sem = float(a.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    reason = ""
    if why:
        uniq = "; ".join(dict.fromkeys(why))
        part = "" if not n else f"{len(why)} of {len(summaries)} NaN: "
        reason = f"{who}: {part}{uniq}"
    return mean, sem, n, reason


def comparison_table(
    experiments: Sequence[xr.Dataset],
    simulations: Sequence[xr.Dataset],
    statistics: Sequence[str] | None = None,
) -> xr.Dataset:
    """The statistics of the experiment's recordings and of the simulation's runs side by side.

    ``experiments``, ``simulations``: summary datasets (``results["summary"]``), one per
    recording / run (at least one each). Returns a dataset over ``statistic`` (default: every
    key of :data:`STATISTICS`) with ``exp_mean``, ``exp_sem``, ``exp_n`` (over the recordings
    with a finite value; the sem is NaN for one), ``sim_mean``, ``sim_sem``, ``sim_n`` (over the
    runs), ``difference`` = sim_mean - exp_mean, ``difference_sem`` = sqrt(exp_sem^2 +
    sim_sem^2) (NaN unless both sems are finite), ``relative_difference`` = difference /
    |exp_mean| [-], ``units`` (those of the statistic, in SI; ``u_a``: in units of u_a),
    ``reason`` (why a mean or a difference is NaN, from the summaries' ``reason`` attributes)
    and ``description``.
    """
    if not experiments or not simulations:
        raise ValueError("comparison_table needs at least one experiment and one simulation")
    names = list(STATISTICS) if statistics is None else list(statistics)
    cols: dict[str, list[Any]] = {c: [] for c in COLUMNS[1:]}
    for name in names:
        em, es, en, ew = _side(experiments, name, "experiment")
        sm, ss, sn, sw = _side(simulations, name, "simulation")
        d = sm - em
        rel = d / abs(em) if math.isfinite(d) and em != 0 else math.nan
        why = [w for w in (ew, sw) if w]
        if math.isfinite(d) and em == 0:
            why.append("relative difference: the experiment's value is 0")
        units, what = STATISTICS.get(name, ("", ""))
        for k, v in (("units", units), ("exp_mean", em), ("exp_sem", es), ("exp_n", en),
                     ("sim_mean", sm), ("sim_sem", ss), ("sim_n", sn), ("difference", d),
                     ("difference_sem", math.hypot(es, ss)), ("relative_difference", rel),
                     ("reason", "; ".join(why)), ("description", what)):  # fmt: skip
            cols[k].append(v)
    long = {
        "exp_mean": "experiment: mean over the recordings",
        "exp_sem": "experiment: standard error over the recordings (NaN for one)",
        "exp_n": "recordings with a finite value",
        "sim_mean": "simulation: mean over the runs",
        "sim_sem": "simulation: standard error over the runs (NaN for one)",
        "sim_n": "runs with a finite value",
        "difference": "sim_mean - exp_mean (in the statistic's units)",
        "difference_sem": "sqrt(exp_sem^2 + sim_sem^2)",
        "relative_difference": "difference / |exp_mean|",
        "units": "units of the statistic (u_a: in units of the mean speed u_a)",
        "reason": "why a value is NaN",
    }
    data = {}
    for k, v in cols.items():
        arr = np.asarray(v, dtype=str if k in ("units", "reason", "description") else None)
        if k in ("exp_n", "sim_n"):
            arr = arr.astype(np.int64)
        data[k] = ("statistic", arr, {"long_name": long.get(k, k)})
    ds = xr.Dataset(data, coords={"statistic": ("statistic", np.asarray(names, dtype=str))})
    ds.attrs.update(
        n_experiments=len(experiments),
        n_simulations=len(simulations),
        experiments=";".join(
            str(s.attrs.get("experiment", s.attrs.get("run", ""))) for s in experiments
        ),  # fmt: skip
        simulations=";".join(str(s.attrs.get("run", "")) for s in simulations),
        sem="std (ddof=1) / sqrt(n) over the recordings / runs; NaN for one",
    )
    return ds


def _descent(m: xr.Dataset, t_flip: float, y_stop: float) -> tuple[float, str]:
    t = np.asarray(m["time"].values, np.float64)
    y = np.asarray(m["front_y"].values, np.float64)
    below = np.nonzero((t >= t_flip) & np.isfinite(y) & (y <= y_stop))[0]
    end = t[below[0]] if below.size else np.inf
    ok = (t >= t_flip) & (t <= end) & np.isfinite(y)
    if np.count_nonzero(ok) < 3:
        return math.nan, f"fewer than 3 snapshots before the front reached {y_stop * 1e3:.3g} mm"
    return float(-np.polyfit(t[ok], y[ok], 1)[0]), ""


def common_front_speed(
    results: Sequence[dict[str, xr.Dataset]], margin: float | None = None
) -> float:
    """Put ``front_speed_common`` [m/s] into each result's summary: the least-squares descent
    speed of the density front (``motion.front_y``) from the flip until it first comes down to
    one height [m] for all, ``y_stop`` = the highest of the results' lowest field rows (a CIV
    grid does not reach the bottom: its margin is i + l pixels) + ``margin`` (default two grain
    diameters, the experiment's impact rule). ``front_descent_speed`` ends each fit at the
    side's own first impact (from the images for a recording, from the grains for a run), so
    the two windows differ; this one is the same on both sides. Returns ``y_stop`` [m]."""
    if margin is None:
        d = [_num(r["summary"].attrs.get("diameter")) for r in results]
        margin = 2.0 * max((x for x in d if math.isfinite(x)), default=0.0)
    lows = [float(np.min(r["fields"]["y"].values)) for r in results if r["fields"].sizes.get("y")]
    y_stop = max(lows, default=0.0) + float(margin)
    for r in results:
        s = r["summary"]
        if "front_y" not in r["motion"]:
            v, why = math.nan, "an analysis without the density front"
        else:
            v, why = _descent(r["motion"], _num(s.attrs.get("t_flip", 0.0)), y_stop)
        s["front_speed_common"] = ((), v, {"units": "m/s", "y_stop": y_stop})
        if why:
            s["front_speed_common"].attrs["reason"] = why
    return y_stop


def _num(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def matched_options(exp: Any, base: Any = None) -> Any:
    """:class:`grainfall.analysis.ensemble.AnalysisOptions` of a run analysed to be compared with
    the experiment directory ``exp``: :func:`grainfall.analysis.experiment.matching_run_options`
    (the CIV's grid, its averaging, the recording's rest speed; the rest of ``base``)."""
    from grainfall.analysis.experiment import matching_run_options

    return matching_run_options(exp, base)


def _cell(x: Any, e: Any = math.nan) -> str:
    from grainfall.analysis.scorecard import fmt

    return fmt(x, e)


def _rows(table: xr.Dataset) -> tuple[list[str], list[list[str]]]:
    ne = int(table.attrs.get("n_experiments", 1))
    ns = int(table.attrs.get("n_simulations", 1))
    head = ["statistic", "units", f"experiment (n={ne})", f"simulation (n={ns})", "sim - exp",
            "relative", "note"]  # fmt: skip
    rows = []
    for s in table["statistic"].values:
        r = table.sel(statistic=s)
        rel = float(r["relative_difference"])
        rows.append([
            str(s), str(r["units"].item()),
            _cell(r["exp_mean"].item(), r["exp_sem"].item()),
            _cell(r["sim_mean"].item(), r["sim_sem"].item()),
            _cell(r["difference"].item(), r["difference_sem"].item()),
            f"{rel:+.0%}" if math.isfinite(rel) else "-",
            str(r["reason"].item()),
        ])  # fmt: skip
    return head, rows


def format_comparison(table: xr.Dataset, markdown: bool = False, width: int = 60) -> str:
    """The table as aligned text for the terminal (the ``note`` cut to ``width`` characters) or,
    with ``markdown``, as a markdown table (the whole note); mean ± sem, "-" for NaN."""
    head, rows = _rows(table)
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(x.replace("|", "\\|") for x in row) + " |" for row in rows]
        return "\n".join(lines)
    rows = [[*r[:-1], r[-1] if len(r[-1]) <= width else r[-1][: width - 3] + "..."] for r in rows]
    w = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
    return "\n".join("  ".join(x.ljust(k) for x, k in zip(row, w, strict=True)).rstrip()
                     for row in [head, *rows])  # fmt: skip


def write_comparison(table: xr.Dataset, out: str | Path, stem: str = "comparison") -> list[Path]:
    """``OUT/<stem>.csv`` (a row per statistic, the columns of :data:`COLUMNS`, full
    precision), ``.nc`` (the dataset, h5netcdf) and ``.md`` (:func:`format_comparison`);
    returns the paths."""
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    paths = [d / f"{stem}.csv", d / f"{stem}.nc", d / f"{stem}.md"]
    with open(paths[0], "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(COLUMNS)
        for s in table["statistic"].values:
            r = table.sel(statistic=s)
            wr.writerow([str(s)] + [r[c].item() for c in COLUMNS[1:]])
    tmp = d / f".{stem}.nc.tmp"
    table.to_netcdf(tmp, engine="h5netcdf")
    tmp.replace(paths[1])
    paths[2].write_text(format_comparison(table, markdown=True) + "\n")
    return paths
