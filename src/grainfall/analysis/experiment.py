"""The Sec. IV statistics of a camera recording (an experiment directory, issue 12).

:func:`analyze_experiment` gives an experiment directory (``grainfall civ ... --t0 T0 --out EXP``,
:class:`grainfall.io.experiment.Experiment`) the results that
:func:`grainfall.analysis.ensemble.analyze_run` gives a run, through the same field statistics
(:func:`grainfall.analysis.pipeline.field_statistics`): the maps of Figs. 11-12, the histograms
of u_x/u_a and u_y/u_a of Figs. 13-14, C_x and C_y of Fig. 15, <k> and sigma_k below the surface
of Figs. 16-17, and the front from the images (Sec. III D: the propagation speed of the interface,
the statistic γλ was fitted to). The CIV's masks are respected: a point counts only where the
CIV gave a valid vector (low texture, outliers and the outside of the cell are masked) and grains
are present (the gray-level density rho_d >= ``min_density``). Results a recording cannot give
(grain trajectories, the fluid: Figs. 7, 10 and 19, the Reynolds number, the mixing of the
coloured layers) are absent, and their summary values are NaN with a reason.

Events, times [s] from the flip:

- **flip**: t = 0 (``--t0``);
- **first impact**: the front's impact on the bottom, from the images
  (:func:`grainfall.io.experiment.front_statistics`: ``impact_time``);
- **end of the fall**: the first CIV pair after the impact at which fewer than
  ``stop.rest_fraction`` of the valid points with grains move faster than the rest speed.

The density front (``motion.front_y``, ``front_descent_speed``) is the run's
:func:`grainfall.analysis.pipeline.density_front` of the whole cell: the images' row profile
(front.nc) smoothed as civ.nc's rho_d is, over the CIV zone and then the Eqs. (6)-(7) window, and
its lower edge at 0.3 x its packing's level (``pipeline.dense_level``). The CIV grid cannot give
it: it stops i + l pixels short of every edge of the frame (9 pixels for the paper's i = 3,
l = 6: 1.6 grain diameters at 25 um pixels), so that a front taken on it never comes lower than
that above the bottom.

Grains are present where the gray-level density reaches :func:`presence_density`: the larger of
``min_density`` (0.05) and twice the 99th percentile of rho_d in the empty cell below the packing
at the flip. A camera's uneven illumination and slowly varying background leave the calibrated
empty cell above zero, and unevenly: with ``render --camera realistic`` its 99th percentile is
0.063 below the packing at the flip, its 95th 0.094 above the sediment at the end (scale 0.25, 50
um pixels), so a fixed 0.05 lets the empty cell's CIV noise into the statistics and its density
into the surface detection (the upper surface then sits at the top of the cell).

The rest speed [m/s] of a recording (``rest_speed`` of the options, else) is the larger of the
system's ``stop.rest_speed`` and the CIV's noise, ``noise_px`` pixels per pair (0.05 px:
:mod:`grainfall.civ`'s accuracy on rendered grains, benchmarks/README.md) times pixel size / pair
interval: a resting packing filmed at 100 um and 1000 frames/s does not look still below 5 mm/s.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np
import xarray as xr

__all__ = [
    "analyze_experiment",
    "experiment_rest_speed",
    "image_front_y",
    "civ_averaging",
    "matching_run_options",
    "presence_density",
    "NOISE_PX",
]

#: CIV displacement noise of a resting packing [pixels per pair]: the rest speed's floor
NOISE_PX = 0.05
#: grains are present from this multiple of the empty cell's 99th percentile of rho_d [-]
EMPTY_FACTOR = 2.0
#: a row of the smoothed density profile is dense from this fraction of its packing's level [-]
#: (the threshold of :func:`grainfall.analysis.pipeline.density_front`)
FRONT_THRESHOLD = 0.3


def presence_density(exp: Any, min_density: float = 0.05, factor: float = EMPTY_FACTOR) -> float:
    """The gray-level density [-] from which grains are present in this recording.

    ``factor`` x the 99th percentile of density.nc's rho_d in the empty cell at the flip (the
    first frame at t >= 0): the rows below the front (front.nc) by more than the CIV's smoothing
    footprint, (2i + 1) + (2a + 1) pixels; at least ``min_density``. Just ``min_density`` when
    the flip's frame shows fewer than 20 empty density blocks (a packing that fills the cell).
    """
    fr = exp.front
    t = np.asarray(fr["time"].values, np.float64)
    after = np.nonzero(t >= -1e-12)[0]
    if not after.size:
        return float(min_density)
    k = int(after[0])
    front = float(fr["front_y"].values[k])
    zone, window = _civ_windows(exp.meta)
    below = front - (zone + window) * float(exp.camera.pixel_size)
    d = exp.density["rho_d"]
    y = np.asarray(d["y"].values, np.float64)
    rows = y < below
    if not np.isfinite(below) or not rows.any():
        return float(min_density)
    empty = np.asarray(d.isel(time=k).values, np.float64)[rows]
    empty = empty[np.isfinite(empty)]
    if empty.size < 20:
        return float(min_density)
    return max(float(min_density), float(factor) * float(np.percentile(empty, 99)))


def experiment_rest_speed(exp: Any, noise_px: float = NOISE_PX) -> float:
    """The speed [m/s] above which a CIV point of this recording moves (module docstring)."""
    cam = exp.camera
    gap = int((exp.meta.get("pairs") or {}).get("gap", 1))
    noise = float(noise_px) * float(cam.pixel_size) * float(cam.fps) / max(gap, 1)
    return max(float(exp.config.stop.rest_speed), noise)


def civ_averaging(exp: Any) -> tuple[int, int]:
    """Half-sizes [pixels] of the two averages in the velocity field of this recording's CIV:
    ``(i, a)``, the correlation zone (2i + 1)^2 and the window (2a + 1)^2 after it.

    The paper's method (one pass): i = ``half_window``, a = the Eqs. (6)-(7) window; multi-pass
    (``passes`` > 1): the zone of the last pass and the passes' ``smooth_half_window`` (at its fixed
    point the field is the true one averaged over those two, docs/civ.md), as
    :func:`grainfall.civ.check.civ_test` averages a simulation for that case. From civ.nc's
    attributes; the paper's (3, 3) where they are missing.
    """
    a = exp.fields.attrs
    if int(a.get("passes", 1)) > 1 and "half_windows" in a:
        return int(np.atleast_1d(a["half_windows"])[-1]), int(a.get("smooth_half_window", 1))
    i = int(a.get("half_window", 3))
    return i, int(a.get("average_half_window", i))


def matching_run_options(exp: Any, options: Any = None) -> Any:
    """The :class:`grainfall.analysis.ensemble.AnalysisOptions` under which ``analyze_run``
    averages a run's grains as this recording's CIV averaged the grains it filmed (Sec. II: the
    simulation fields "averaged with an equivalent procedure as in the experiments") and counts
    the points the recording counts: fields on the CIV's grid (``spacing`` = pixel size x
    ``grid_stride`` [m]) over the zone and window of :func:`civ_averaging` (in grid points), and
    the recording's rest speed (:func:`experiment_rest_speed`) [m/s]; the other options from
    ``options`` (default: the defaults). ``grainfall compare --via grains`` analyses runs so."""
    from dataclasses import replace

    from grainfall.analysis.ensemble import AnalysisOptions

    i, a = civ_averaging(exp)
    stride = max(int((exp.meta.get("civ") or {}).get("grid_stride", 1) or 1), 1)
    base = options or AnalysisOptions()
    return replace(base, spacing=float(exp.camera.pixel_size) * stride,
                   half_window=max(int(round(i / stride)), 0),
                   average_half_window=max(int(round(a / stride)), 0),
                   rest_speed=experiment_rest_speed(exp))  # fmt: skip


def _civ_windows(meta: dict[str, Any]) -> tuple[int, int]:
    """Sides [pixels] of the two box averages of civ.nc's rho_d: the CIV zone 2i + 1 of the first
    pass and the Eqs. (6)-(7) window 2a + 1 (``grainfall.civ.experiment``; the CIV options of
    experiment.json, the paper's i = a = 3 where they are not given)."""
    civ = meta.get("civ") or {}
    hw = civ.get("half_window", 3)
    i = int(hw[0] if isinstance(hw, list | tuple) else hw)
    a = civ.get("average_half_window")
    return 2 * i + 1, 2 * (i if a is None else int(a)) + 1


def image_front_y(exp: Any, frames: np.ndarray, threshold: float = FRONT_THRESHOLD) -> np.ndarray:
    """The density front [m] of the frames ``frames`` (indices into front.nc) over the whole cell.

    The images' row profile of the gray-level density (front.nc ``profile``: row means over the
    cell's width, a running mean over 3 rows) is smoothed by the two box averages of civ.nc's
    rho_d (:func:`_civ_windows`) and its lower edge found as
    :func:`grainfall.analysis.pipeline.density_front` finds it on a run's field: the lowest row
    whose value reaches ``threshold`` x the profile's packing level (``dense_level``). NaN where a
    frame has no profile (a bad frame) or no dense row.
    """
    from scipy.ndimage import uniform_filter1d

    from grainfall.analysis.pipeline import dense_level
    from grainfall.io.experiment import detect_front

    fr = exp.front
    frames = np.asarray(frames, np.int64)
    out = np.full(frames.size, np.nan)
    if "profile" not in fr:
        return out
    y = np.asarray(fr["y"].values, np.float64)
    prof = np.asarray(fr["profile"].values, np.float64)
    for w in _civ_windows(exp.meta):
        if w > 1 and prof.shape[-1] >= 2:
            prof = uniform_filter1d(prof, w, axis=-1, mode="nearest")
    for n, k in enumerate(frames):
        if not 0 <= k < prof.shape[0] or not np.all(np.isfinite(prof[k])):
            continue
        top = dense_level(prof[k])
        if top > 0:
            out[n] = detect_front(prof[k] / top, y, threshold)[0]
    return out


def _front(exp: Any, t_end: float) -> xr.Dataset:
    """Figs. 18-19's ``front`` result of a recording: the image front until the impact.

    ``y_low`` is the front height [m] (the lower edge of the lowest dense row, front.nc),
    ``vy_low`` [m/s] its time derivative (a local least-squares slope over 5 frames or 10 ms,
    the larger), ``uy_mu`` = vy_low x viscosity [Pa m]; there is no pressure in a recording, so
    the fluid accelerations are NaN.
    """
    from scipy.signal import savgol_filter

    fr = exp.front
    cfg = exp.config
    t = np.asarray(fr["time"].values, np.float64)
    y = np.asarray(fr["front_y"].values, np.float64)
    keep = (t >= 0) & (t < (t_end if np.isfinite(t_end) else np.inf)) & np.isfinite(y)
    t, y = t[keep], y[keep]
    vy = np.full(t.size, np.nan)
    if t.size >= 5:
        n = max(5, int(round(0.01 * float(exp.camera.fps))))
        n = min(n if n % 2 else n + 1, t.size if t.size % 2 else t.size - 1)
        dt = float(np.median(np.diff(t)))
        vy = savgol_filter(y, n, 2 if n > 3 else 1, deriv=1, delta=dt, mode="interp")
    mu = float(cfg.fluid.viscosity)
    g = float(cfg.time.gravity)
    nan = np.full(t.size, np.nan)
    return xr.Dataset(
        {
            "uy_mu": ("time", vy * mu, {"units": "Pa m", "long_name": "u_y mu of the front"}),
            "vy_low": ("time", vy, {"units": "m/s", "long_name": "u_y of the front (images)"}),
            "vx_low": ("time", nan, {"units": "m/s"}),
            "y_low": ("time", y, {"units": "m", "long_name": "front height (images)"}),
            "af_y": ("time", nan, {"units": "m/s^2", "long_name": "no pressure in a recording"}),
            "af_x": ("time", nan, {"units": "m/s^2"}),
            "af_over_g": ("time", nan, {"units": "1"}),
            "af_over_geff": ("time", nan, {"units": "1"}),
        },
        coords={"time": ("time", t, {"units": "s"})},
        attrs={
            "n_lowest": 0,
            "front_source": "images (front.nc)",
            "first_impact_time": float(t_end) if np.isfinite(t_end) else float("nan"),
            "impacted": int(np.isfinite(t_end)),
            "viscosity": mu,
            "gravity": g,
            "reduced_gravity": g * (1.0 - float(cfg.fluid.density) / float(cfg.grains.density)),
            "density_variable": "gray-level rho_d",
        },
    )


def _motion_row(f: xr.Dataset, rest: float) -> dict[str, float]:
    """Speeds of the valid points of one CIV snapshot (Sec. IV's "points", not grains)."""
    m = np.asarray(f["mask"].values, bool).reshape(-1)
    ux = np.asarray(f["ux"].values, np.float64).reshape(-1)[m]
    uy = np.asarray(f["uy"].values, np.float64).reshape(-1)[m]
    sp = np.hypot(ux, uy)
    mov = sp >= rest
    nan = float("nan")
    return {
        "max_speed": float(sp.max()) if sp.size else nan,
        "p99_speed": float(np.percentile(sp, 99)) if sp.size else nan,
        "mean_speed": float(sp[mov].mean()) if mov.any() else 0.0,
        "up_fraction_grains": float(np.mean(uy[mov] > 0)) if mov.any() else nan,
        "moving_fraction": float(np.mean(mov)) if sp.size else nan,
    }


def analyze_experiment(exp: Any, options: Any = None) -> dict[str, xr.Dataset]:
    """Analyse an experiment directory (``grainfall.open_experiment``); returns the datasets by
    name, as :func:`grainfall.analysis.ensemble.analyze_run` does for a run: ``fields``,
    ``autocorrelation``, ``spectra``, ``histograms``, ``motion``, ``front`` and ``summary``.

    The CIV pairs from the flip on (t >= 0) are the snapshots; every statistic is taken over the
    points the CIV measured (``mask``) where grains are (rho_d >= ``options.min_density``).
    ``options``: :class:`grainfall.analysis.ensemble.AnalysisOptions` (its ``rest_speed``, if
    given, replaces :func:`experiment_rest_speed`).
    """
    from grainfall._version import __version__
    from grainfall.analysis.ensemble import (
        ANALYSIS_FORMAT,
        FRONT_Y_ATTRS,
        PIPELINE_RESULTS,
        AnalysisOptions,
        case_kind,
        summarize,
    )
    from grainfall.analysis.events import Windows
    from grainfall.analysis.pipeline import field_statistics
    from grainfall.io.experiment import ExperimentError
    from grainfall.io.rundir import ANALYSIS_VERSION_ATTR

    opt = options or AnalysisOptions()
    cfg = exp.config
    civ = exp.fields
    t_all = np.asarray(civ["time"].values, np.float64)
    prim = np.nonzero(t_all >= -1e-12)[0]
    if prim.size < 2:
        raise ExperimentError(
            f"{exp.path}: {prim.size} CIV pair(s) from the flip on (t >= 0); the analysis needs "
            "at least 2: check --t0 (the flip's time in the recording)"
        )
    t_prim = t_all[prim]
    rest = float(opt.rest_speed) if opt.rest_speed is not None else experiment_rest_speed(exp)
    stats = exp.statistics
    t_imp = float(stats.get("impact_time", np.nan))
    names = ["ux", "uy", "rho_d", "mask"]
    rows: list[dict[str, float]] = []
    present = presence_density(exp, opt.min_density)

    def field_at(n: int) -> xr.Dataset:
        f = civ[names].isel(time=[int(prim[n])]).load()
        rho = np.nan_to_num(f["rho_d"].values)
        grains = rho >= present
        ok = np.asarray(f["mask"].values, bool) & grains
        ok &= np.isfinite(f["ux"].values) & np.isfinite(f["uy"].values)
        f["mask"] = (f["mask"].dims, ok, {"long_name": "valid CIV vector where grains are"})
        for v in ("ux", "uy"):  # u = 0 where no valid vector, as the simulation's fields
            f[v] = (f[v].dims, np.where(ok, np.nan_to_num(f[v].values), 0.0), f[v].attrs)
        # the gray-level density wherever grains are, valid CIV vector or not (the spectra of
        # Eqs. 33-34 take rho_d unmasked: an empty cell is rho_d = 0, a failed vector is not)
        f["rho_d"] = (f["rho_d"].dims, np.where(grains, rho, 0.0), f["rho_d"].attrs)
        return f

    # the end of the fall needs the motion of every pair: one pass for it, then the statistics
    for n in range(prim.size):
        rows.append(_motion_row(field_at(n), rest))
    moving = np.asarray([r["moving_fraction"] for r in rows])
    t_end = float("nan")
    if np.isfinite(t_imp):
        after = np.nonzero((t_prim > t_imp) & (moving < float(cfg.stop.rest_fraction)))[0]
        t_end = float(t_prim[after[0]]) if after.size else float("nan")
    ev = {"flip": 0.0, "first_impact": t_imp, "end_of_fall": t_end}
    win = Windows.from_events(ev, float(t_prim[-1]), opt.late_fraction)
    out = field_statistics(field_at, t_prim, win, opt, rest)
    res: dict[str, xr.Dataset] = {k: out[k] for k in PIPELINE_RESULTS}
    sp = res["spectra"]
    win = win.with_fall(t_prim, sp["fall_progress"].values, opt.late_window, opt.fall_window,
                        opt.landed_fraction)  # fmt: skip
    ys = np.asarray(sp["surface"].values, np.float64)
    speed = np.gradient(ys, t_prim) if t_prim.size > 1 else np.zeros(t_prim.size)
    motion = xr.Dataset(
        {
            k: ("time", np.asarray([r[k] for r in rows]), {"units": "m/s" if "speed" in k else "1"})
            for k in rows[0]
        },  # fmt: skip
        coords={"time": ("time", t_prim, {"units": "s"})},
        attrs={"v_min": rest, "points": "valid CIV vectors where grains are"},
    )
    motion["interface_y"] = ("time", ys, {"units": "m", "long_name": "upper surface height"})
    motion["interface_speed"] = ("time", speed, {"units": "m/s", "long_name": "d interface/dt"})
    motion["u_a"] = res["histograms"]["u_a"]
    # the front of the whole cell from the images; the CIV grid's where a frame has no profile
    first = np.asarray(civ["frame_pair"].values[prim, 0], np.int64)
    front_y = image_front_y(exp, first)
    front_y = np.where(np.isfinite(front_y), front_y, out["front_y"])
    motion["front_y"] = ("time", front_y, {**FRONT_Y_ATTRS, "source": "images (front.nc profile)"})
    res["motion"] = motion
    res["front"] = _front(exp, t_imp)
    attrs = {
        "name": str(exp.path.name),
        "kind": case_kind(cfg),
        "source": "civ",
        "experiment": str(exp.path),
        "run": str(exp.path),
        "seed": -1,
        "scale": float("nan"),
        "width": float(cfg.width),
        "height": float(cfg.height),
        "diameter": 2.0 * float(cfg.mean_radius),
        "gravity": float(cfg.time.gravity),
        "rest_speed": rest,
        "presence_density": present,
        "events_source": "images (front.nc) and CIV",
        "events_warning": "",
        "stop_reason": "",
        **win.as_attrs(),
        "options": str(asdict(opt)),
        "analysis_format": ANALYSIS_FORMAT,
        ANALYSIS_VERSION_ATTR: __version__,
    }
    for ds in res.values():
        ds.attrs.update({k: v for k, v in attrs.items() if k not in ds.attrs})
    res["summary"] = summarize(res, opt.late_fraction)
    for k in ("front_speed", "front_speed_err", "interface_speed", "impact_time"):
        if k in stats:
            res["summary"][f"images_{k}"] = ((), float(stats[k]), {"source": "front.nc"})
    res["summary"].attrs.update(attrs)
    return res
