"""The measures and the summary of a sweep (docs/sweep.md): the measures of one member
(:func:`default_measures`, units in :data:`MEASURE_UNITS`), the task that measures a member and
the one that combines a point's analysis ensemble on a worker, the per-point table (mean over the
seeds, sample std with ddof = 1, standard error) and the files summary.nc / summary.csv /
members.csv.

SI units: times [s], lengths [m], speeds [m/s], wavenumbers [rad/m].
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from grainfall.parallel import set_threads
from grainfall.sweep.cluster import in_task, task_threads
from grainfall.sweep.member import Member, read_meta
from grainfall.sweep.spec import fmt_value

__all__ = [
    "MEASURE_UNITS",
    "basic_measures",
    "default_measures",
    "measure_member",
    "ensemble_point",
    "summary_tables",
    "write_netcdf",
]

#: units of the summary measures (the analysis' scalars, docs/analysis.md, and the sweep's own)
MEASURE_UNITS: dict[str, str] = {
    "t_end": "s",
    "wall_seconds": "s",
    "grain_steps_per_second": "1/s",
    "n_grains": "1",
    "front_drop": "m",
    "front_speed": "m/s",
    "max_speed": "m/s",
    "p99_speed": "m/s",
    "interface_speed": "m/s",
    "interface_speed_err": "m/s",
    "first_impact_time": "s",
    "corr_length_x": "m",
    "corr_length_y": "m",
}
for _v in ("ux", "uy", "rho_d"):
    MEASURE_UNITS[f"kmean_{_v}"] = "rad/m"
    MEASURE_UNITS[f"sigmak_{_v}"] = "rad/m"


def basic_measures(run: Any) -> dict[str, float]:
    """Measures every run provides: t_end [s], wall_seconds [s], grain_steps_per_second,
    n_grains, and the descent of the front (mean bottom y - a of the 10 lowest grains) from the
    first to the last snapshot, front_drop [m], over the time, front_speed [m/s]."""
    m = run.meta
    out = {
        "t_end": float(m.get("t", np.nan)),
        "wall_seconds": float(m.get("wall_seconds", np.nan)),
        "grain_steps_per_second": float(m.get("grain_steps_per_second", np.nan)),
        "n_grains": float(m.get("n_grains", np.nan)),
    }
    p = run.particles
    nt = int(p.sizes.get("time", 0))
    out["front_drop"] = out["front_speed"] = float("nan")
    out["max_speed"] = float("nan")
    if nt >= 1:
        r = np.asarray(p["radius"].values, np.float64)
        k = min(10, r.size)

        def front(i: int) -> float:
            b = np.asarray(p["y"].isel(time=i).values, np.float64) - r
            return float(np.mean(np.partition(b, k - 1)[:k]))

        t = np.asarray(p["time"].values, np.float64)
        if nt >= 2:
            drop = front(0) - front(nt - 1)
            out["front_drop"] = drop
            out["front_speed"] = drop / (t[-1] - t[0]) if t[-1] > t[0] else float("nan")
        vx = np.asarray(p["vx"].values, np.float64)
        vy = np.asarray(p["vy"].values, np.float64)
        out["max_speed"] = float(np.sqrt(vx**2 + vy**2).max())
    return out


def default_measures(run: Any, analyze: bool = True) -> dict[str, float]:
    """The summary measures of one finished run (an object from ``grainfall.open_run``).

    The basic measures (:func:`basic_measures`) plus, with ``analyze``, every scalar of
    :func:`grainfall.analysis.ensemble.summarize` (e.g. ``interface_speed`` [m/s],
    ``max_speed`` [m/s], ``kmean_*`` [rad/m], mixing indices), from RUN/analysis when up to date
    (:func:`grainfall.analysis.ensemble.analysis_current`: the run's rule and the layout),
    else computed by :func:`~grainfall.analysis.ensemble.analyze_run` and saved there. A failed
    analysis leaves the basic measures and puts its message under the key ``"_analysis_error"``
    (keys starting with ``_`` are not measures; it goes to members.csv as ``analysis_error``).

    This is the hook for other measures: pass ``measures=f`` to :meth:`Sweep.run` or
    :meth:`Sweep.summary`, with ``f(run) -> {name: float}`` a module-level function.
    """
    out: dict[str, Any] = basic_measures(run)
    if not analyze:
        return out
    try:
        from grainfall.analysis.ensemble import (
            analysis_current,
            analyze_run,
            load_results,
            save_results,
        )

        if analysis_current(run):
            res = load_results(run.path / "analysis")
        else:
            res = analyze_run(run)
            save_results(res, run.analysis_dir)
        s = res["summary"]
        for v in s.data_vars:
            val = s[v].values
            if np.ndim(val) == 0 and np.issubdtype(np.asarray(val).dtype, np.number):
                out[str(v)] = float(val)
    except Exception as err:  # noqa: BLE001 - the basic measures remain
        out["_analysis_error"] = f"{type(err).__name__}: {err}"
    return out


@in_task
def measure_member(path: str, measures: Callable[[Any], dict[str, Any]] | None,
                    threads: Any) -> dict[str, Any]:  # fmt: skip
    """Status and measures of one member directory (never raises)."""
    from grainfall.io.rundir import open_run

    n_threads = task_threads(threads)
    if n_threads:
        set_threads(n_threads)
    p = Path(path)
    meta = read_meta(p)
    if meta is None:
        return {"_status": "missing"}
    status = str(meta.get("status", "?"))
    out: dict[str, Any] = {"_status": status}
    if status != "finished":
        return out
    try:
        out.update((measures or default_measures)(open_run(p)))
    except Exception as err:  # noqa: BLE001
        out["_analysis_error"] = f"{type(err).__name__}: {err}"
    return out


@in_task
def ensemble_point(paths: list[str], directory: str) -> str | None:
    """Full ensemble of the analysis results of one point's members into ``directory``."""
    from grainfall.analysis.ensemble import combine, load_results, save_results

    results = []
    for p in paths:
        d = Path(p) / "analysis"
        if (d / "summary.nc").exists():
            results.append(load_results(d))
    if not results:
        return None
    save_results(combine(results), directory)
    return directory


def summary_tables(
    members: Sequence[Member],
    rows: Sequence[Mapping[str, Any]],
    points: Sequence[str],
    keys: Sequence[str],
    attrs: Mapping[str, Any],
) -> tuple[Any, Any]:
    """``(summary dataset, members table)`` from one measure row per member.

    The dataset has one entry per parameter point (dim ``point``, in the order of ``points``):
    for every measure the mean over the finished members, ``<m>_std`` (sample std, ddof = 1)
    and ``<m>_sem`` (std / sqrt(n)), with units from :data:`MEASURE_UNITS`, ``n_members``, and
    the varied ``keys`` as coordinates; ``attrs`` are added to its attributes. The members table
    (a DataFrame, members.csv) has a row per member with its status and measures.
    """
    import pandas as pd
    import xarray as xr

    names = sorted({k for r in rows for k, v in r.items()
                    if not k.startswith("_") and isinstance(v, int | float)})  # fmt: skip
    recs = []
    for m, r in zip(members, rows, strict=True):
        rec: dict[str, Any] = {"member": m.name, "point": m.point, "seed": m.seed}
        rec.update({k: m.overrides.get(k) for k in keys})
        rec["status"] = r.get("_status", "?")
        rec["analysis_error"] = r.get("_analysis_error", "")
        rec.update({n: float(r.get(n, np.nan)) for n in names})
        recs.append(rec)
    table = pd.DataFrame.from_records(recs)
    data: dict[str, Any] = {}
    n_members = np.zeros(len(points), np.int64)
    for n in names:
        mean = np.full(len(points), np.nan)
        std = np.full(len(points), np.nan)
        sem = np.full(len(points), np.nan)
        for i, pt in enumerate(points):
            sel = table[(table["point"] == pt) & (table["status"] == "finished")]
            n_members[i] = len(sel)
            v = sel[n].to_numpy(np.float64)
            v = v[np.isfinite(v)]
            if v.size:
                mean[i] = v.mean()
                if v.size > 1:
                    std[i] = v.std(ddof=1)
                    sem[i] = std[i] / math.sqrt(v.size)
        u = MEASURE_UNITS.get(n, "")
        data[n] = ("point", mean, {"units": u, "long_name": f"{n}, mean over seeds"})
        data[f"{n}_std"] = ("point", std, {"units": u, "long_name": f"{n}, std over seeds"})
        data[f"{n}_sem"] = ("point", sem, {"units": u, "long_name": f"{n}, std / sqrt(n)"})
    data["n_members"] = (
        "point",
        n_members,
        {"units": "1", "long_name": "finished members (seeds)"},
    )
    coords: dict[str, Any] = {"point": ("point", np.array(points, dtype=object))}
    first = {m.point: m for m in members}
    for k in keys:
        vals = [first[pt].overrides.get(k) for pt in points]
        coords[k] = ("point", _column(vals), {"long_name": f"config key {k}"})
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update(attrs)
    ds.attrs.update(
        error="_std: sample std over seeds (ddof=1), the error bars; _sem = std/sqrt(n)",
        source="grainfall sweep (Niebling et al., PRE 82, 011301, 2010)",
    )
    return ds, table


def _column(vals: Sequence[Any]) -> np.ndarray:
    """A coordinate column: numeric if every value is a number (None -> NaN), else strings."""
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
        return np.asarray(vals, np.float64 if any(isinstance(v, float) for v in vals) else np.int64)
    return np.array(["" if v is None else fmt_value(v) for v in vals], dtype=object)


def write_netcdf(ds: Any, path: Path) -> None:
    """Write ``ds`` to ``path`` (netCDF4 via h5netcdf) through a temporary file, so that a
    reader never sees a half-written file."""
    tmp = path.with_name(f".{path.name}.tmp")
    ds.to_netcdf(tmp, engine="h5netcdf")
    os.replace(tmp, path)
