"""The CIV test of Sec. II (Figs. 3-4 of Niebling et al., PRE 82, 011301, 2010).

CIV (Eqs. 1-7) on camera-like frames rendered from two simulation snapshots, compared with the
simulation's grain velocities averaged "with an equivalent procedure": ``sigma_u`` (paper: 0.19)
and ``alpha`` (paper: 6.07 degrees) over the grains moving 0.9-3.2 diameters between the frames,
and the histograms of ``u / u_a`` (Eq. 8, Fig. 4).

The only module of :mod:`grainfall.civ` that uses the renderer (:mod:`grainfall.io.render`), run
directories (:mod:`grainfall.io.rundir`) and the figures (:mod:`grainfall.plotting`), all imported
where they are needed, so that ``import grainfall.civ`` loads none of them.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from grainfall.civ.average import weighted_average
from grainfall.civ.correlate import box_sum
from grainfall.civ.dataset import civ_pair
from grainfall.civ.options import PAPER_HALF_WINDOW, PAPER_SEARCH
from grainfall.io.images import Camera

__all__ = ["CivTestResult", "simulation_field", "civ_test", "select_pair", "civ_test_run"]


@dataclass
class CivTestResult:
    """Outcome of :func:`civ_test`.

    Attributes
    ----------
    sigma_u:
        ``<|u_civ - u_sim| / |u_sim|>`` over the region (paper: 0.19).
    alpha_deg:
        ``<|arccos(u_civ . u_sim / (|u_civ| |u_sim|))|>`` over the region [degrees] (paper: 6.07).
    n_points:
        Grid points in the region (grains moving 0.9-3.2 diameters between the frames, valid CIV).
    fields:
        Dataset ``(y, x)``: ``ux_civ, uy_civ, ux_sim, uy_sim`` [m/s], ``quality``, ``region``,
        ``displacement`` (simulation displacement in mean diameters).
    histograms:
        Dataset with the densities of Fig. 4 (``p_x_civ``, ``p_x_sim``, ``p_y_civ``, ``p_y_sim``
        over ``bin_x``, ``bin_y`` of ``u / u_a``, Eq. 8) and ``u_a_civ``, ``u_a_sim`` attrs.
    frames:
        The two rendered 8-bit frames.
    civ:
        The CIV velocity-field dataset.
    """

    sigma_u: float
    alpha_deg: float
    n_points: int
    fields: xr.Dataset
    histograms: xr.Dataset
    frames: tuple[np.ndarray, np.ndarray]
    civ: xr.Dataset
    params: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        """The numbers, with the paper's for comparison."""
        return {
            "sigma_u": self.sigma_u,
            "alpha_deg": self.alpha_deg,
            "n_points": self.n_points,
            "paper_sigma_u": 0.19,
            "paper_alpha_deg": 6.07,
            **self.params,
        }

    def save(self, out: str | os.PathLike, figures: bool = True) -> list[Path]:
        """Write ``summary.json``, ``civ_test_fields.nc``, ``civ_test_histograms.nc``, the two
        frames (PNG) and, with ``figures``, Fig. 3 and Fig. 4 (PNG + PDF)."""
        from grainfall.io.images import write_image

        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        written = [d / "summary.json"]
        written[0].write_text(json.dumps(self.summary(), indent=2))
        self.fields.to_netcdf(d / "civ_test_fields.nc", engine="h5netcdf")
        self.histograms.to_netcdf(d / "civ_test_histograms.nc", engine="h5netcdf")
        written += [d / "civ_test_fields.nc", d / "civ_test_histograms.nc"]
        written.append(write_image(d / "frame_a.png", self.frames[0]))
        written.append(write_image(d / "frame_b.png", self.frames[1]))
        if figures:
            from grainfall.plotting import plot_civ_test_fields, plot_civ_test_histograms

            written += plot_civ_test_fields(self, d / "fig3_civ_test_fields")
            written += plot_civ_test_histograms(self, d / "fig4_civ_test_histograms")
        return written


def simulation_field(
    snap_a: Any,
    snap_b: Any,
    camera: Camera,
    half_window: int = PAPER_HALF_WINDOW,
    average_half_window: int | None = None,
    search: int = PAPER_SEARCH,
    velocity: str = "mean",
    supersample: int = 4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The simulation's grain velocities averaged "with an equivalent procedure" (Sec. II).

    The grain velocity is put on the pixels (area-weighted,
    :func:`~grainfall.io.render.render_velocity`),
    averaged over the correlation zone ``(2i+1)^2`` with the covered area as weight (what a zone
    "sees"), then over the Eqs. (6)-(7) window with uniform weight, and cut to the CIV grid
    (margin ``i + l``), image orientation. ``velocity``: ``"mean"`` = (v_a + v_b)/2,
    ``"first"`` = v_a, ``"displacement"`` = (x_b - x_a)/dt (needs the same grains in both).

    Returns ``(ux, uy, coverage)`` [m/s, m/s, -], coverage = grains' area fraction in the zone.
    """
    from grainfall.io.render import grain_arrays, render_velocity

    ga, gb = grain_arrays(snap_a), grain_arrays(snap_b)
    if velocity == "mean":
        vx, vy = 0.5 * (ga["vx"] + gb["vx"]), 0.5 * (ga["vy"] + gb["vy"])
    elif velocity == "first":
        vx, vy = ga["vx"], ga["vy"]
    elif velocity == "displacement":
        dt = float(gb["time"] - ga["time"])
        vx, vy = (gb["x"] - ga["x"]) / dt, (gb["y"] - ga["y"]) / dt
    else:
        raise ValueError(f"velocity must be 'mean', 'first' or 'displacement', not {velocity!r}")
    ux, uy, cov = render_velocity(ga, camera, vx, vy, supersample)
    cw = np.minimum(cov, 1.0)
    i = int(half_window)
    c1 = box_sum(cw, i)
    with np.errstate(invalid="ignore", divide="ignore"):
        u1 = box_sum(cw * ux, i) / c1
        v1 = box_sum(cw * uy, i) / c1
    ok = c1 > 1e-9
    ah = i if average_half_window is None else int(average_half_window)
    if ah > 0:
        u1, v1, _ = weighted_average(u1, v1, np.ones_like(u1), ok, ah)  # C=1: uniform weight
    m = i + int(search)
    ny, nx = camera.shape
    inner = (slice(m, ny - m), slice(m, nx - m))
    nwin = (2 * i + 1) ** 2
    return u1[inner], v1[inner], (c1 / nwin)[inner]


def _u_a(ux: np.ndarray, uy: np.ndarray) -> float:
    """Eq. (8): mean speed of the field (finite points)."""
    s = np.hypot(ux, uy)
    return float(np.nanmean(s))


def civ_test(
    snap_a: Any,
    snap_b: Any,
    *,
    dt: float | None = None,
    cell: tuple[float, float] | None = None,
    camera: Camera | None = None,
    pixel_size: float = 1e-4,
    frame_shape: tuple[int, int] | None = None,
    half_window: int | tuple[int, ...] = PAPER_HALF_WINDOW,
    search: int = PAPER_SEARCH,
    subpixel: bool | str = False,
    zero_mean: bool = False,
    stride: int = 1,
    velocity: str = "mean",
    displacement_range: tuple[float, float] = (0.9, 3.2),
    render_options: dict[str, Any] | None = None,
    bins: int = 41,
    **civ_options: Any,
) -> CivTestResult:
    """The CIV test of Sec. II (Figs. 3-4) on two snapshots ``dt`` apart.

    Renders both snapshots as camera frames (:func:`~grainfall.io.render.render_frame`), runs
    :func:`civ_pair`, averages the simulation's grain velocities the same way
    (:func:`simulation_field`), and compares them over the region where the grains move
    ``displacement_range`` mean diameters between the frames (paper: 0.9-3.2):
    ``sigma_u = <|u_civ - u_sim| / |u_sim|>`` and
    ``alpha = <|arccos(u_civ.u_sim/|u_civ||u_sim|)|>``.

    Parameters
    ----------
    snap_a, snap_b:
        Snapshots (see :func:`~grainfall.io.render.grain_arrays`) with ``vx``, ``vy``; their
        ``time`` coordinates give ``dt`` unless it is passed [s].
    cell:
        ``(width, height)`` [m] of the cell (default: the grains' bounding box).
    camera:
        The frame (default: the whole cell at ``pixel_size`` [m], or a centred ``frame_shape``).
    half_window, search, subpixel, zero_mean, civ_options:
        CIV settings (:func:`civ_pair`); the same ``half_window`` is used for the simulation.
        With ``passes > 1`` in ``civ_options`` (multi-pass window deformation), the simulation
        is averaged like the result of the last pass: over its zone, then over the
        ``smooth_half_window`` of the passes.
    stride:
        Grid stride of the compared fields.
    velocity:
        Simulation velocity compared with: ``"mean"`` (default), ``"first"``, ``"displacement"``.
    bins:
        Bins of the Fig. 4 histograms.
    """
    from grainfall.io.render import grain_arrays, render_frame

    ga, gb = grain_arrays(snap_a), grain_arrays(snap_b)
    if dt is None:
        if "time" not in ga or "time" not in gb:
            raise ValueError("give dt, or snapshots with a time coordinate")
        dt = float(gb["time"] - ga["time"])
    if not dt > 0:
        raise ValueError(f"the second snapshot must be later than the first (dt = {dt})")
    if camera is None:
        from grainfall.io.render import _default_camera

        camera = _default_camera(ga, cell, pixel_size, frame_shape)
    camera = Camera(camera.pixel_size, 1.0 / dt, camera.shape, camera.origin)
    ropts = dict(render_options or {})
    ropts.setdefault("seed", 0)
    f1 = render_frame(ga, camera, noise_seed=1, **ropts)
    f2 = render_frame(gb, camera, noise_seed=2, **ropts)
    ds = civ_pair(
        f1,
        f2,
        camera.pixel_size,
        camera.fps,
        half_window=half_window,
        search=search,
        subpixel=subpixel,
        zero_mean=zero_mean,
        origin=camera.origin,
        time=float(ga.get("time", 0.0)),
        **civ_options,
    )
    i_sim, ah, l_sim = half_window, civ_options.get("average_half_window"), search
    if "half_windows" in ds.attrs:  # multi-pass: the zone of the last pass run, its smoothing
        i_sim = int(np.atleast_1d(ds.attrs["half_windows"])[-1])
        ah = int(ds.attrs["smooth_half_window"])
        l_sim = int(ds.attrs["half_window"]) + search - i_sim  # the same grid (margin i + l)
    us, vs, cov = simulation_field(ga, gb, camera, i_sim, ah, l_sim, velocity)
    sel = (slice(None, None, -1), slice(None))  # to y-up orientation like the dataset
    us, vs, cov = us[sel], vs[sel], cov[sel]
    uc = ds.ux.values[0]
    vc = ds.uy.values[0]
    ok = ds["mask"].values[0]
    if stride > 1:
        us, vs, cov = (a[::stride, ::stride] for a in (us, vs, cov))
        uc, vc, ok = (a[::stride, ::stride] for a in (uc, vc, ok))
        ds = ds.isel(x=slice(None, None, stride), y=slice(None, None, stride))
    diam = 2.0 * float(np.mean(ga["radius"]))
    disp = np.hypot(us, vs) * dt / diam
    region = ok & (cov > 0) & (disp >= displacement_range[0]) & (disp <= displacement_range[1])
    region &= np.isfinite(us) & np.isfinite(uc)
    ssim = np.hypot(us, vs)
    sciv = np.hypot(uc, vc)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.hypot(uc - us, vc - vs) / ssim
        cosang = np.clip((uc * us + vc * vs) / (sciv * ssim), -1.0, 1.0)
    n = int(region.sum())
    sigma = float(np.mean(rel[region])) if n else float("nan")
    alpha = float(np.degrees(np.mean(np.abs(np.arccos(cosang[region]))))) if n else float("nan")

    # Fig. 4 histograms over the grains' part of the field
    field = ok & (cov > 0) & np.isfinite(us) & np.isfinite(uc)
    ua_c = _u_a(uc[field], vc[field])
    ua_s = _u_a(us[field], vs[field])
    hist = {}
    coords = {}
    for comp, a_c, a_s in (("x", uc, us), ("y", vc, vs)):
        xc, xs = a_c[field] / ua_c, a_s[field] / ua_s
        both = np.concatenate([xc, xs])
        lo, hi = np.percentile(both, [0.5, 99.5]) if both.size else (-1.0, 1.0)
        edges = np.linspace(lo, hi, bins + 1)
        pc, _ = np.histogram(xc, edges, density=True)
        ps, _ = np.histogram(xs, edges, density=True)
        coords[f"bin_{comp}"] = 0.5 * (edges[1:] + edges[:-1])
        hist[f"p_{comp}_civ"] = (f"bin_{comp}", pc)
        hist[f"p_{comp}_sim"] = (f"bin_{comp}", ps)
    hists = xr.Dataset(hist, coords=coords, attrs={"u_a_civ": ua_c, "u_a_sim": ua_s})
    fields = xr.Dataset(
        {
            "ux_civ": (("y", "x"), uc),
            "uy_civ": (("y", "x"), vc),
            "ux_sim": (("y", "x"), us),
            "uy_sim": (("y", "x"), vs),
            "quality": (("y", "x"), ds.quality.values[0]),
            "region": (("y", "x"), region),
            "displacement": (("y", "x"), disp),
        },
        coords={"y": ds.y.values, "x": ds.x.values},
        attrs={"dt": dt, "mean_diameter": diam, "pixel_size": camera.pixel_size},
    )
    for k in ("ux_civ", "uy_civ", "ux_sim", "uy_sim"):
        fields[k].attrs["units"] = "m/s"
    fields["displacement"].attrs["units"] = "mean grain diameters per frame interval"
    params = {
        "dt": dt,
        "pixel_size": camera.pixel_size,
        "half_window": list(half_window) if isinstance(half_window, tuple) else half_window,
        "search": search,
        "passes": int(civ_options.get("passes", 1)),
        "subpixel": bool(subpixel),
        "zero_mean": bool(zero_mean),
        "velocity": velocity,
        "displacement_range": list(displacement_range),
        "region_fraction": float(n / max(field.sum(), 1)),
    }
    return CivTestResult(sigma, alpha, n, fields, hists, (f1, f2), ds, params)


def select_pair(
    particles: xr.Dataset, time: float | None = None, pair_interval: float | None = None
) -> tuple[int, int]:
    """Indices ``(ka, kb)`` of a snapshot pair in a run's particles dataset.

    With ``pair_interval`` [s] (``output.pair_interval``), the snapshot nearest ``time`` that has
    a companion ``pair_interval`` later (within 25 %); otherwise two consecutive snapshots. Default
    ``time``: the middle of the run.
    """
    t = np.asarray(particles["time"].values, dtype=np.float64)
    if t.size < 2:
        raise ValueError("the run needs at least two snapshots for a CIV pair")
    target = 0.5 * (t[0] + t[-1]) if time is None else float(time)
    cands: list[tuple[int, int]] = []
    if pair_interval:
        for ka in range(t.size - 1):
            kb = ka + 1 + int(np.argmin(np.abs(t[ka + 1 :] - t[ka] - pair_interval)))
            if abs(t[kb] - t[ka] - pair_interval) <= 0.25 * pair_interval:
                cands.append((ka, kb))
    if not cands:
        cands = [(k, k + 1) for k in range(t.size - 1)]
    return min(cands, key=lambda p: abs(t[p[0]] - target))


def civ_test_run(run: Any, time: float | None = None, **options: Any) -> CivTestResult:
    """:func:`civ_test` on a run directory (path or ``open_run`` result): a snapshot pair at
    ``time`` [s] (see :func:`select_pair`), the whole cell as the frame."""
    if isinstance(run, str | os.PathLike):
        from grainfall.io.rundir import open_run

        run = open_run(run)
    parts = run.particles
    cfg = run.config
    pair_interval = getattr(getattr(cfg, "output", None), "pair_interval", None)
    ka, kb = select_pair(parts, time, pair_interval)
    options.setdefault("cell", (cfg.width, cfg.height))
    res = civ_test(parts.isel(time=ka), parts.isel(time=kb), **options)
    res.params["snapshots"] = [ka, kb]
    res.params["times"] = [float(parts.time.values[ka]), float(parts.time.values[kb])]
    return res
