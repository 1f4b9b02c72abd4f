"""The analysis pipeline of one run, ensembles over seeds, and the scorecard of the paper's claims.

- :func:`analyze_run` turns one run directory (``grainfall.open_run``) into a dict of xarray
  datasets (fields at the map times, histograms, autocorrelations, spectra, front dynamics, grain
  motion, Reynolds numbers, Fig. 7 relative motion, mixing, layer maps, summary scalars);
  :func:`save_results` / :func:`load_results` write and read them as netCDF (engine h5netcdf) in
  RUN/analysis/.
- :func:`combine` averages the same results over several runs (seeds): every numeric variable
  ``v`` becomes the mean over runs, with ``v_std`` (sample standard deviation, ddof = 1; the error
  bars drawn in the figures) and ``v_sem`` (standard error of the mean, std / sqrt(n)); ``n_runs``
  is an attribute. Runs are aligned on their coordinates (outer join; a time missing in a run is
  NaN there and the mean skips it).
- :func:`summarize` reduces one (or an ensemble) result to the scalar measures of SPEC §5, and
  :func:`scorecard` sets air against water beside the paper's numbers.

Times of the figures follow the paper as fractions of the run's last snapshot time: maps and
autocorrelations (Figs. 11, 12, 15) at 0.08, 0.31, 0.54, 0.77, 1.0 (air: 0.05 ... 0.6 s of 0.6 s),
histograms (Figs. 13-14) at 1/3, 1/2, 5/6 (air: 0.2, 0.3, 0.5 s).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

__all__ = [
    "AnalysisOptions",
    "RESULT_NAMES",
    "analyze_run",
    "save_results",
    "load_results",
    "combine",
    "summarize",
    "scorecard",
    "write_scorecard",
    "case_kind",
]

RESULT_NAMES = (
    "fields",
    "histograms",
    "autocorrelation",
    "spectra",
    "front",
    "motion",
    "reynolds",
    "relative",
    "mixing",
    "layers",
    "summary",
)
# results that are pictures of one run, not averaged over an ensemble (the first run's is kept)
PER_RUN = ("fields", "layers")


@dataclass
class AnalysisOptions:
    """Parameters of :func:`analyze_run` (SI units; defaults follow the paper).

    spacing, half_window, average_half_window, min_density : the simulation fields
        (:class:`grainfall.analysis.fields.FieldOptions`; 100 um pixels, CIV i = 3 twice).
    map_fractions, hist_fractions : snapshot times of the maps / histograms, as fractions of the
        last snapshot time.
    max_lag : extent of the autocorrelation maps [m].
    hist_bins, hist_limit : histogram bins on [-limit, limit] in units of u_a.
    n_lowest : grains of the falling front (Figs. 18-19).
    dense_fraction : threshold of the upper-surface detection [-].
    mixing_cell : coarse cell of the mixing index [m] (None: 7 diameters, <= 1/4 layer).
    v_min : speed above which a grain moves [m/s].
    late_fraction : "after the first quarter" of the run (Sec. IV).
    """

    spacing: float = 100e-6
    half_window: int = 3
    average_half_window: int = 3
    min_density: float = 0.05
    map_fractions: Sequence[float] = field(default_factory=lambda: (0.08, 0.31, 0.54, 0.77, 1.0))
    hist_fractions: Sequence[float] = field(default_factory=lambda: (1 / 3, 1 / 2, 5 / 6))
    max_lag: float = 10e-3
    hist_bins: int = 201
    hist_limit: float = 10.0
    n_lowest: int = 10
    dense_fraction: float = 0.7
    mixing_cell: float | None = None
    v_min: float = 1e-3
    late_fraction: float = 0.25

    def field_options(self) -> Any:
        from grainfall.analysis.fields import FieldOptions

        return FieldOptions(
            self.spacing, self.half_window, self.average_half_window, self.min_density
        )


def case_kind(cfg: Any) -> str:
    """ "liquid" for an incompressible-fluid run, "gas" otherwise (chooses Figs. 11/13 or 12/14)."""
    return "liquid" if cfg.fluid.model == "liquid" else "gas"


def _concat_time(parts: list[xr.Dataset]) -> xr.Dataset:
    if len(parts) == 1:
        return parts[0]
    return xr.concat(parts, dim="time", data_vars="minimal", coords="minimal", compat="override",
                     join="override")  # fmt: skip


def analyze_run(run: Any, options: AnalysisOptions | None = None) -> dict[str, xr.Dataset]:
    """Analyse one run (an object from ``grainfall.open_run``); returns the datasets by name.

    Streams over the scheduled snapshots (camera-pair companions dropped): per snapshot the
    fields are computed once and fed to the spectra, histograms and surface detection; fields and
    autocorrelations are kept only at the map times, so memory stays small at full size.
    """
    from grainfall._version import __version__
    from grainfall.analysis import dynamics, mixing, spectra, statistics
    from grainfall.analysis.fields import fields_from_particles, primary_times, select_times
    from grainfall.io.rundir import ANALYSIS_VERSION_ATTR

    opt = options or AnalysisOptions()
    cfg = run.config
    p = run.particles
    fluid = run.fluid
    t_all = np.asarray(p["time"].values, np.float64)
    if t_all.size == 0:
        raise ValueError(f"{run.path}: the run has no complete snapshot to analyse")
    prim = primary_times(t_all, cfg.output.snapshot_interval)
    t_end = float(t_all[prim[-1]])
    map_idx = set(select_times(t_all[prim], [f * t_end for f in opt.map_fractions]).tolist())
    hist_idx = set(select_times(t_all[prim], [f * t_end for f in opt.hist_fractions]).tolist())
    fopt = opt.field_options()

    maps, acs, specs, hists = [], [], [], []
    for n, i in enumerate(prim):
        f = fields_from_particles(p, cfg.width, cfg.height, [int(i)], fopt)
        specs.append(spectra.spectra(f, dense_fraction=opt.dense_fraction))
        hists.append(statistics.velocity_histograms(f, bins=opt.hist_bins, limit=opt.hist_limit))
        if n in map_idx:
            for v in ("ux", "uy", "rho_d"):
                f[v] = f[v].astype(np.float32)
            maps.append(f)
            acs.append(statistics.autocorrelations(f, max_lag=opt.max_lag))
    res: dict[str, xr.Dataset] = {}
    res["fields"] = _concat_time(maps)
    res["autocorrelation"] = _concat_time(acs)
    res["spectra"] = _concat_time(specs)
    h = _concat_time(hists)
    h["is_hist_time"] = ("time", np.isin(np.arange(prim.size), sorted(hist_idx)))
    res["histograms"] = h

    sp = res["spectra"]
    ts = sp["time"].values
    ys = sp["surface"].values
    speed = np.gradient(ys, ts) if ts.size > 1 else np.zeros(ts.size)
    motion = dynamics.grain_motion(p, prim, v_min=opt.v_min)
    motion["interface_y"] = ("time", ys, {"units": "m", "long_name": "upper surface height"})
    motion["interface_speed"] = ("time", speed, {"units": "m/s", "long_name": "d interface/dt"})
    motion["u_a"] = h["u_a"]
    res["motion"] = motion
    res["front"] = dynamics.front_dynamics(p, cfg, fluid, n_lowest=opt.n_lowest)
    if fluid is not None:
        res["reynolds"] = dynamics.reynolds_number(fluid, cfg)
        res["relative"] = dynamics.relative_motion(fluid)
    mx = mixing.mixing_over_time(
        p, cfg, prim, cell=opt.mixing_cell, v_settle=opt.v_min, sediment_top=float(ys[-1])
    )
    res["mixing"] = mx
    layer = np.asarray(p["layer"].values)
    lm = []
    for i in (int(prim[0]), int(prim[-1])):
        s = p.isel(time=i)
        m, xc, yc = mixing.layer_map(
            s["x"].values, s["y"].values, layer, 3 * cfg.mean_radius, cfg.width, cfg.height
        )
        lm.append(m)
    res["layers"] = xr.Dataset(
        {"layer_map": (("snap", "y", "x"), np.asarray(lm), {"units": "1", "long_name": "layer"})},
        coords={
            "snap": ("snap", t_all[[int(prim[0]), int(prim[-1])]], {"units": "s"}),
            "y": ("y", yc, {"units": "m"}),
            "x": ("x", xc, {"units": "m"}),
        },
    )
    attrs = {
        "name": cfg.name,
        "kind": case_kind(cfg),
        "run": str(run.path),
        "seed": int(cfg.run.seed),
        "t_end": t_end,
        "options": str(asdict(opt)),
        ANALYSIS_VERSION_ATTR: __version__,  # Run.analysis_is_current: the same version
    }
    for ds in res.values():
        ds.attrs.update({k: v for k, v in attrs.items() if k not in ds.attrs})
    res["summary"] = summarize(res, opt.late_fraction)
    res["summary"].attrs.update(attrs)
    return res


def _late_mean(ds: xr.Dataset, name: str, frac: float) -> float:
    if name not in ds:
        return float("nan")
    t = ds["time"].values
    if t.size == 0:
        return float("nan")
    sel = t >= t[0] + frac * (t[-1] - t[0])
    v = np.asarray(ds[name].values, np.float64)[sel]
    return float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan")


def _nanmax(v: Any) -> float:
    a = np.asarray(v, np.float64)
    return float(np.nanmax(a)) if np.any(np.isfinite(a)) else float("nan")


def summarize(res: dict[str, xr.Dataset], late_fraction: float = 0.25) -> xr.Dataset:
    """Scalar measures of one result (or of an ensemble mean) for the scorecard (SPEC §5).

    kmean_*/sigmak_* [rad/m]: mean over t >= late_fraction x the run; accel_ratio, speed_ratio,
    af_over_g, af_over_geff: see :func:`grainfall.analysis.dynamics.terminal_measures`;
    histogram measures averaged over the histogram times; max_speed [m/s] over the run; Re_h:
    maximum over time of the 99th percentile and of the maximum; mixing indices at the start,
    at the end and of the final sediment.
    """
    from grainfall.analysis.dynamics import terminal_measures

    out: dict[str, float] = {}
    sp = res["spectra"]
    for v in ("ux", "uy", "rho_d"):
        out[f"kmean_{v}"] = _late_mean(sp, f"kmean_{v}", late_fraction)
        out[f"sigmak_{v}"] = _late_mean(sp, f"sigmak_{v}", late_fraction)
    out.update(terminal_measures(res["front"]))
    out["first_impact_time"] = float(res["front"].attrs.get("first_impact_time", np.nan))
    h = res["histograms"]
    sel = np.asarray(h["is_hist_time"].values, bool) if "is_hist_time" in h else slice(None)
    for k in ("std_ux", "std_uy", "skew_ux", "skew_uy", "up_fraction"):
        v = np.asarray(h[k].values, np.float64)[sel]
        out[k] = float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan")
    for comp in ("ux", "uy"):
        pos = np.asarray(h[f"slope_{comp}_pos"].values)[sel]
        neg = np.asarray(h[f"slope_{comp}_neg"].values)[sel]
        with np.errstate(invalid="ignore", divide="ignore"):
            r = pos / neg
        out[f"slope_ratio_{comp}"] = float(np.nanmean(r)) if np.any(np.isfinite(r)) else np.nan
        out[f"decay_{comp}"] = (
            float(np.nanmean(-2.0 / (pos - neg))) if np.any(np.isfinite(pos - neg)) else np.nan
        )
    m = res["motion"]
    out["max_speed"] = _nanmax(m["max_speed"].values)
    out["p99_speed"] = _nanmax(m["p99_speed"].values)
    mov = np.asarray(m["moving_fraction"].values) > 0.01
    upg = np.asarray(m["up_fraction_grains"].values)[mov]
    out["up_fraction_grains"] = float(np.nanmean(upg)) if np.any(np.isfinite(upg)) else np.nan
    sp_i = np.asarray(m["interface_speed"].values)
    out["interface_speed"] = float(np.nanmedian(sp_i)) if sp_i.size else np.nan
    if "reynolds" in res:
        out["Re_h_p99"] = _nanmax(res["reynolds"]["Re_h_p99"].values)
        out["Re_h_max"] = _nanmax(res["reynolds"]["Re_h_max"].values)
        r = res["reynolds"]
        out["Re_h_typ"] = _nanmax(r["Re_h_typ"].values) if "Re_h_typ" in r else float("nan")
    else:
        out["Re_h_p99"] = out["Re_h_max"] = out["Re_h_typ"] = float("nan")
    if "relative" in res:
        for k in ("ratio_v", "ratio_a"):
            r = np.asarray(res["relative"][k].values, np.float64)
            out[k] = float(np.nanmean(r)) if np.any(np.isfinite(r)) else np.nan
    mx = res["mixing"]
    lac = np.asarray(mx["lacey"].values)
    ent = np.asarray(mx["entropy"].values)
    out["lacey_initial"] = float(lac[0]) if lac.size else np.nan
    out["lacey_final"] = float(lac[-1]) if lac.size else np.nan
    out["entropy_final"] = float(ent[-1]) if ent.size else np.nan
    out["sediment_lacey"] = float(mx["sediment_lacey"].values)
    out["sediment_entropy"] = float(mx["sediment_entropy"].values)
    ac = res["autocorrelation"]
    if ac.sizes.get("time", 0):
        from grainfall.analysis.statistics import correlation_length

        lx = [correlation_length(c, ac["lag_x"].values, 1) for c in ac["C_x"].values]
        ly = [correlation_length(c, ac["lag_y"].values, 0) for c in ac["C_y"].values]
        out["corr_length_x"] = float(np.nanmean(lx)) if np.any(np.isfinite(lx)) else np.nan
        out["corr_length_y"] = float(np.nanmean(ly)) if np.any(np.isfinite(ly)) else np.nan
    return xr.Dataset({k: ((), float(v)) for k, v in out.items()})


def _clean_attrs(attrs: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in attrs.items():
        if v is None:
            continue
        if isinstance(v, bool | np.bool_):
            v = int(v)
        out[k] = v
    return out


def save_results(res: dict[str, xr.Dataset], directory: str | Path) -> list[Path]:
    """Write every result as ``<directory>/<name>.nc`` (netCDF4 via h5netcdf); returns the paths."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, ds in res.items():
        ds = ds.copy()
        ds.attrs = _clean_attrs(ds.attrs)
        for v in ds.variables:
            ds[v].attrs = _clean_attrs(ds[v].attrs)
            if ds[v].dtype == bool:
                ds[v] = ds[v].astype(np.int8)
                ds[v].attrs["flag"] = "boolean"
        path = d / f"{name}.nc"
        tmp = d / f".{name}.nc.tmp"
        ds.to_netcdf(tmp, engine="h5netcdf")
        tmp.replace(path)
        paths.append(path)
    return paths


def load_results(directory: str | Path) -> dict[str, xr.Dataset]:
    """Read the results written by :func:`save_results` (those present)."""
    d = Path(directory)
    res = {}
    for name in RESULT_NAMES:
        f = d / f"{name}.nc"
        if f.exists():
            with xr.open_dataset(f, engine="h5netcdf") as ds:
                ds = ds.load()
            for v in list(ds.variables):
                if ds[v].attrs.get("flag") == "boolean":
                    ds[v] = ds[v].astype(bool)
            res[name] = ds
    return res


def combine(results: Sequence[dict[str, xr.Dataset]]) -> dict[str, xr.Dataset]:
    """Ensemble of several runs' results: mean, ``_std`` (ddof = 1) and ``_sem`` per variable.

    ``fields`` and ``layers`` (pictures of one run) are taken from the first run.
    """
    results = list(results)
    if not results:
        raise ValueError("combine needs at least one result")
    n = len(results)
    out: dict[str, xr.Dataset] = {}
    for name in RESULT_NAMES:
        parts = [r[name] for r in results if name in r]
        if not parts:
            continue
        if name in PER_RUN or len(parts) == 1:
            ds = parts[0].copy()
            ds.attrs["n_runs"] = len(parts)
            out[name] = ds
            continue
        numeric = []
        for ds in parts:
            keep = [v for v in ds.data_vars if np.issubdtype(ds[v].dtype, np.number)]
            numeric.append(ds[keep].astype(np.float64))
        stack = xr.concat(numeric, dim="run", join="outer", data_vars="all", coords="minimal",
                          compat="override", combine_attrs="drop_conflicts")  # fmt: skip
        mean = stack.mean("run", skipna=True, keep_attrs=True)
        cnt = stack.count("run")
        std = stack.std("run", ddof=1, skipna=True)
        ens = mean.copy()
        for v in mean.data_vars:
            ens[f"{v}_std"] = std[v]
            ens[f"{v}_sem"] = std[v] / np.sqrt(np.maximum(cnt[v], 1))
            ens[v].attrs = parts[0][v].attrs
        ens.attrs = dict(parts[0].attrs)
        for k, v in parts[0].attrs.items():  # numeric attributes that differ: their mean
            vals = [q.attrs.get(k) for q in parts]
            if k != "seed" and all(isinstance(x, int | float) for x in [v, *vals]):
                ens.attrs[k] = float(np.nanmean(np.asarray(vals, np.float64)))
        ens.attrs.update(n_runs=len(parts), error="std over runs (ddof=1); _sem = std/sqrt(n)")
        ens.attrs["runs"] = ";".join(str(p.attrs.get("run", "")) for p in parts)
        out[name] = ens
    for ds in out.values():
        ds.attrs.setdefault("n_runs", n)
    return out


# --------------------------------------------------------------------------------------------
# Scorecard of the paper's claims (SPEC §5)


def _val(s: xr.Dataset, k: str) -> float:
    return float(s[k].values) if k in s else float("nan")


def scorecard(air: xr.Dataset, water: xr.Dataset) -> list[dict[str, Any]]:
    """Rows comparing our air and water summaries with the paper's claims (Secs. IV-V, SPEC §5).

    Each row: ``claim``, ``paper`` (text), ``ours`` (number), ``air``, ``water`` (numbers or NaN),
    ``verdict`` ("yes" / "no" / "n/a"), ``rule`` (how the verdict is decided). The tolerances are
    ours; the paper gives round numbers from three experiments/simulations at full size.
    """
    rows: list[dict[str, Any]] = []

    def add(claim, paper, ours, a, w, ok, rule):
        verdict = "n/a" if ok is None else ("yes" if ok else "no")
        rows.append({"claim": claim, "paper": paper, "ours": ours, "air": a, "water": w,
                     "verdict": verdict, "rule": rule})  # fmt: skip

    def fin(*v):
        return all(np.isfinite(x) for x in v)

    for v, label in (("ux", "u_x"), ("uy", "u_y"), ("rho_d", "rho_d")):
        a, w = _val(air, f"kmean_{v}"), _val(water, f"kmean_{v}")
        r = w / a if fin(a, w) and a > 0 else np.nan
        add(f"<k> water/air ({label}), late", "~2", r, a, w,
            bool(1.4 <= r <= 2.8) if np.isfinite(r) else None, "1.4 <= ratio <= 2.8")  # fmt: skip
    for v, label in (("ux", "u_x"), ("uy", "u_y"), ("rho_d", "rho_d")):
        a, w = _val(air, f"sigmak_{v}"), _val(water, f"sigmak_{v}")
        r = w / a if fin(a, w) and a > 0 else np.nan
        add(f"sigma_k water/air ({label}), late", "~1.5", r, a, w,
            bool(1.1 <= r <= 2.0) if np.isfinite(r) else None, "1.1 <= ratio <= 2.0")  # fmt: skip
    a, w = _val(air, "accel_ratio"), _val(water, "accel_ratio")
    add("front acceleration before impact / g", "water ~0 (terminal), air accelerating",
        w, a, w, bool(w < 0.1 and a > 0.1) if fin(a, w) else None,
        "water < 0.1 and air > 0.1")  # fmt: skip
    a, w = _val(air, "speed_ratio"), _val(water, "speed_ratio")
    add(
        "front |u_y| end / half-time",
        "water ~1, air > 1",
        w,
        a,
        w,
        bool(w < 1.25 and a > 1.25) if fin(a, w) else None,
        "water < 1.25 < air",
    )
    a, w = _val(air, "af_over_geff"), _val(water, "af_over_geff")
    add("a_f / g' of the front (g' = g(1 - rho_f/rho_m))", "water ~1, air < 1", w, a, w,
        bool(0.7 <= w <= 1.3 and a < 0.8) if fin(a, w) else None,
        "0.7 <= water <= 1.3 and air < 0.8")  # fmt: skip
    a, w = _val(air, "af_over_g"), _val(water, "af_over_g")
    add("a_f / g of the front", "water ~1, air < 1", w, a, w, None, "information (see a_f/g')")
    a, w = _val(air, "skew_ux"), _val(water, "skew_ux")
    add(
        "u_x histogram symmetric (skewness)",
        "~0",
        w,
        a,
        w,
        bool(abs(a) < 0.5 and abs(w) < 0.5) if fin(a, w) else None,
        "|skew| < 0.5 both",
    )
    a, w = _val(air, "slope_ratio_ux"), _val(water, "slope_ratio_ux")
    add(
        "u_x exponential branches, slope ratio +/-",
        "~1 (exponential, symmetric)",
        w,
        a,
        w,
        bool(0.67 <= a <= 1.5 and 0.67 <= w <= 1.5) if fin(a, w) else None,
        "0.67..1.5 both",
    )
    a, w = _val(air, "skew_uy"), _val(water, "skew_uy")
    add(
        "u_y histogram asymmetric (skewness)",
        "< 0 (more down than up)",
        w,
        a,
        w,
        bool(a < 0 and w < 0) if fin(a, w) else None,
        "skew < 0 both",
    )
    a, w = _val(air, "std_ux"), _val(water, "std_ux")
    add("u_x/u_a width water vs air (std)", "water wider", w / a if fin(a, w) and a else np.nan,
        a, w, bool(w > a) if fin(a, w) else None, "water > air")  # fmt: skip
    a, w = _val(air, "std_uy"), _val(water, "std_uy")
    add("u_y/u_a width water vs air (std)", "water wider", w / a if fin(a, w) and a else np.nan,
        a, w, bool(w > a) if fin(a, w) else None, "water > air")  # fmt: skip
    a, w = _val(air, "up_fraction"), _val(water, "up_fraction")
    add(
        "upward-moving fraction (field)",
        "water >> air",
        w,
        a,
        w,
        bool(w > a) if fin(a, w) else None,
        "water > air",
    )
    a, w = _val(air, "up_fraction_grains"), _val(water, "up_fraction_grains")
    add(
        "upward-moving fraction (grains)",
        "water >> air",
        w,
        a,
        w,
        bool(w > a) if fin(a, w) else None,
        "water > air",
    )
    a, w = _val(air, "sediment_lacey"), _val(water, "sediment_lacey")
    if not fin(a, w):
        a, w = _val(air, "lacey_final"), _val(water, "lacey_final")
    add(
        "Lacey index of the final sediment",
        "air: layers survive; water: mixed",
        w,
        a,
        w,
        bool(w > a) if fin(a, w) else None,
        "water > air",
    )
    w = _val(water, "max_speed")
    add(
        "max grain speed, water [m/s]",
        "~0.05",
        w,
        _val(air, "max_speed"),
        w,
        bool(0.025 <= w <= 0.1) if np.isfinite(w) else None,
        "0.025..0.1 m/s",
    )
    a, w = _val(air, "Re_h_p99"), _val(water, "Re_h_p99")
    add(
        "Re_h (99th pct of cells, max over time)",
        "water <= 5, air <= 10",
        w,
        a,
        w,
        bool(w <= 5 and a <= 10) if fin(a, w) else None,
        "water <= 5 and air <= 10",
    )
    a, w = _val(air, "Re_h_typ"), _val(water, "Re_h_typ")
    add(
        "Re_h typical (median where grains move, max over time)",
        "typically: water <= 5, air <= 10",
        w,
        a,
        w,
        bool(w <= 5 and a <= 10) if fin(a, w) else None,
        "water <= 5 and air <= 10",
    )
    return rows


def write_scorecard(rows: list[dict[str, Any]], directory: str | Path) -> list[Path]:
    """Write the scorecard as ``scorecard.csv`` and ``scorecard.nc``; returns the paths."""
    import csv

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    keys = ["claim", "paper", "ours", "air", "water", "verdict", "rule"]
    with open(d / "scorecard.csv", "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=keys)
        wr.writeheader()
        for r in rows:
            wr.writerow({k: r[k] for k in keys})
    ds = xr.Dataset(
        {k: ("claim_index", np.asarray([r[k] for r in rows])) for k in keys},
        coords={"claim_index": np.arange(len(rows))},
    )
    for k in ("ours", "air", "water"):
        ds[k] = ds[k].astype(np.float64)
    for k in ("claim", "paper", "verdict", "rule"):
        ds[k] = ds[k].astype(str)
    ds.to_netcdf(d / "scorecard.nc", engine="h5netcdf")
    return [d / "scorecard.csv", d / "scorecard.nc"]


def format_scorecard(rows: list[dict[str, Any]]) -> str:
    """A plain-text table of the scorecard."""

    def f(x: Any) -> str:
        return f"{x:.3g}" if isinstance(x, float | int) and np.isfinite(x) else "-"

    lines = [f"{'claim':52s} {'paper':38s} {'air':>9s} {'water':>9s} {'ours':>9s}  ok"]
    for r in rows:
        lines.append(
            f"{r['claim'][:52]:52s} {r['paper'][:38]:38s} {f(r['air']):>9s} {f(r['water']):>9s} "
            f"{f(r['ours']):>9s}  {r['verdict']}"
        )
    return "\n".join(lines)
