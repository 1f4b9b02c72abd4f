"""Grain and fluid dynamics of a run: Sec. III C (Fig. 7), Sec. IV (Re_h) and Sec. V (Figs. 18-19),
Niebling et al. 2010.

- :func:`front_dynamics`: the ten lowest grains until the first impact on the bottom wall:
  mean u_y mu (Fig. 18) and the fluid acceleration a_f = grad P / (rho rho_m) (Fig. 19).
- :func:`relative_motion`: the fluid velocity and acceleration relative to the grains against the
  grains' own (Fig. 7), from the fluid grid.
- :func:`reynolds_number`: Re_h = rho_f |v_f| h / mu over time (Sec. IV: <= 5 water, <= 10 air).
- :func:`grain_motion`: maximum grain speed and the fraction of moving grains that move up.
- :func:`interface_motion`: height and speed of the upper surface (top of the falling zone).

Conventions. y points up, gravity down. The fluid acceleration is reported as the *upward*
component a_f,y = -dP/dy / (rho rho_m), so a_f,y = g' would balance the buoyancy-reduced gravity
g' = g (1 - rho_f / rho_m) that the grain core applies (the pressure P is the non-hydrostatic head).
``rho`` is the solid fraction interpolated to the grain with the deposition kernel: by default the
2D area fraction rho_s2d, the density the simulation's pressure force uses (1/rho_n = V_a/rho_s2d,
SPEC §2), so a_f is the acceleration the grain actually feels; the paper writes rho_s (3D
equivalent, (2/3) rho_s2d), which gives a value 1.5 x larger (``density="rho_s"``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import xarray as xr

from grainfall.analysis.fields import interpolate_bilinear, surface_heights
from grainfall.analysis.snapshots import Snapshots

__all__ = [
    "first_impact",
    "front_dynamics",
    "terminal_measures",
    "relative_motion",
    "reynolds_number",
    "grain_motion",
    "interface_motion",
]


def _fluid_density(cfg: Any, P: np.ndarray | None) -> np.ndarray | float:
    """rho_f [kg/m^3]: constant for a liquid, rho_f0 P / P0 for the ideal gas (P absolute)."""
    rho0 = float(cfg.fluid.density)
    if cfg.fluid.model == "gas" and P is not None:
        return rho0 * np.asarray(P) / float(cfg.fluid.pressure0)
    return rho0


def first_impact(
    particles: xr.Dataset, tol: float | None = None
) -> tuple[int | None, float, np.ndarray]:
    """First snapshot at which a falling grain touches the bottom wall (y = 0).

    A grain touches when its gap y - a <= ``tol`` (default 0.1 mean radius). Grains already that
    close at the first snapshot (resting on the bottom) are ignored. Returns (index or None, time
    [s] or NaN, boolean (n,) selection of the grains considered).
    """
    r = np.asarray(particles["radius"].values, np.float64)
    tol = 0.1 * float(np.mean(r)) if tol is None else float(tol)
    t = np.asarray(particles["time"].values, np.float64)
    snaps = Snapshots(particles, ("y",))
    gap0 = np.asarray(snaps[0]["y"].values, np.float64) - r
    considered = gap0 > tol
    for i in range(t.size):
        gap = np.asarray(snaps[i]["y"].values, np.float64) - r
        if np.any(gap[considered] <= tol):
            return i, float(t[i]), considered
    return None, float("nan"), considered


def front_dynamics(
    particles: xr.Dataset,
    cfg: Any,
    fluid: xr.Dataset | None = None,
    n_lowest: int = 10,
    density: str = "rho_s2d",
    rho_floor: float | None = None,
    tol: float | None = None,
    indices: Any = None,
) -> xr.Dataset:
    """u_y mu and a_f of the ``n_lowest`` lowest grains until the first impact (Figs. 18-19).

    The first impact is found on every snapshot (:func:`first_impact`, gap ``tol`` [m]; camera
    pair companions included, for time resolution). At every snapshot of ``indices`` (positions;
    default all; :func:`grainfall.analysis.ensemble.analyze_run` passes the scheduled ones, so
    that no companion enters the time series) before the first impact (the collision itself is
    left out; ``first_impact_time`` and ``impacted`` are attributes), the ``n_lowest`` grains
    with the lowest centres are the falling front. Their mean vertical
    velocity times the viscosity, u_y mu [Pa m] (Fig. 18), and their mean upward fluid
    acceleration a_f,y = -dP/dy / (rho rho_m) [m/s^2] (Fig. 19; per-grain dpdy from the run, rho
    interpolated from the fluid grid at the nearest fluid snapshot, floored at ``rho_floor``,
    default 1.5 x fluid.rho_s_cutoff, the 2D equivalent of the permeability cutoff) are
    returned with ``af_over_g`` = a_f,y / g and ``af_over_geff`` = a_f,y / (g (1 - rho_f/rho_m)).
    """
    mu = float(cfg.fluid.viscosity)
    g = float(cfg.time.gravity)
    rho_m = float(cfg.grains.density)
    g_eff = g * (1.0 - float(cfg.fluid.density) / rho_m)
    floor = 1.5 * float(cfg.fluid.rho_s_cutoff) if rho_floor is None else float(rho_floor)
    if density == "rho_s":
        floor /= 1.5
    i_imp, t_imp, considered = first_impact(particles, tol)
    t_all = np.asarray(particles["time"].values, np.float64)
    idx = np.arange(t_all.size) if indices is None else np.asarray(indices, np.int64)
    if i_imp is not None:
        idx = idx[t_all[idx] < t_imp]  # before the impact: the collision is not free flight
    t = t_all[idx]
    cand = np.nonzero(considered)[0]
    n = min(n_lowest, cand.size)
    have_grad = "dpdy" in particles
    ft = None if fluid is None else np.asarray(fluid["time"].values, np.float64)
    rows: dict[str, list[float]] = {k: [] for k in ("vy", "vx", "af_y", "af_x", "y_low")}
    snaps = Snapshots(particles, ("x", "y", "vx", "vy", "dpdx", "dpdy"), order=idx)
    fsnaps = None if fluid is None else Snapshots(fluid, (density,))
    for n_i, i in enumerate(idx):
        snap = snaps[int(i)]
        y = np.asarray(snap["y"].values, np.float64)[cand]
        low = cand[np.argpartition(y, n - 1)[:n]] if n < cand.size else cand
        rows["vy"].append(float(np.mean(snap["vy"].values[low])))
        rows["vx"].append(float(np.mean(snap["vx"].values[low])))
        rows["y_low"].append(float(np.mean(snap["y"].values[low])))
        if have_grad and fluid is not None and density in fluid:
            j = int(np.argmin(np.abs(ft - t[n_i])))
            f = fsnaps[j]
            rho = interpolate_bilinear(
                np.asarray(f[density].values),
                fluid["x"].values,
                fluid["y"].values,
                snap["x"].values[low],
                snap["y"].values[low],
            )
            rho = np.maximum(rho, floor)
            gy = np.asarray(snap["dpdy"].values[low], np.float64)
            gx = np.asarray(snap["dpdx"].values[low], np.float64)
            rows["af_y"].append(float(np.mean(-gy / (rho * rho_m))))
            rows["af_x"].append(float(np.mean(-gx / (rho * rho_m))))
        else:
            rows["af_y"].append(float("nan"))
            rows["af_x"].append(float("nan"))
    vy = np.asarray(rows["vy"])
    afy = np.asarray(rows["af_y"])
    ds = xr.Dataset(
        {
            "uy_mu": (
                "time",
                vy * mu,
                {"units": "Pa m", "long_name": "u_y mu of the lowest grains"},
            ),
            "vy_low": ("time", vy, {"units": "m/s", "long_name": "u_y of the lowest grains"}),
            "vx_low": ("time", np.asarray(rows["vx"]), {"units": "m/s"}),
            "y_low": ("time", np.asarray(rows["y_low"]), {"units": "m"}),
            "af_y": ("time", afy, {"units": "m/s^2", "long_name": "upward fluid acceleration a_f"}),
            "af_x": ("time", np.asarray(rows["af_x"]), {"units": "m/s^2"}),
            "af_over_g": ("time", afy / g, {"units": "1", "long_name": "a_f / g"}),
            "af_over_geff": ("time", afy / g_eff, {"units": "1", "long_name": "a_f / g'"}),
        },
        coords={"time": ("time", t, {"units": "s"})},
        attrs={
            "n_lowest": int(n),
            "first_impact_time": t_imp,
            "impacted": int(i_imp is not None),
            "viscosity": mu,
            "gravity": g,
            "reduced_gravity": g_eff,
            "density_variable": density,
        },
    )
    return ds


def terminal_measures(front: xr.Dataset) -> dict[str, float]:
    """Is terminal velocity reached before the impact? (Sec. V, Fig. 18.)

    The snapshots before the impact count (the impact snapshot itself, t >= the front's
    ``first_impact_time``, is left out: the window "before the impact" of
    :class:`grainfall.analysis.events.Windows`).
    ``accel_ratio``: the mean downward acceleration of the lowest grains over the second half of
    the pre-impact time, in units of g (about 1 - drag for free fall, near 0 at terminal velocity;
    least-squares slope of u_y). ``speed_ratio``: |u_y| at the end over |u_y| at half time (2 for
    constant acceleration from rest, 1 at terminal velocity). ``af_over_g``, ``af_over_geff``:
    mean a_f,y / g and / g' over the same second half. NaN with fewer than three snapshots.
    """
    t_imp = float(front.attrs.get("first_impact_time", np.nan))
    if int(front.attrs.get("impacted", 0)) and np.isfinite(t_imp):
        keep = np.asarray(front["time"].values, np.float64) < t_imp * (1 - 1e-12)
        front = front.isel(time=np.nonzero(keep)[0])  # the impact itself is not free flight
    t = np.asarray(front["time"].values, np.float64)
    vy = np.asarray(front["vy_low"].values, np.float64)
    out = {k: float("nan") for k in ("accel_ratio", "speed_ratio", "af_over_g", "af_over_geff")}
    if t.size < 3:
        return out
    g = float(front.attrs.get("gravity", 9.81))
    half = t >= t[0] + 0.5 * (t[-1] - t[0])
    if np.count_nonzero(half) >= 2:
        slope = np.polyfit(t[half], vy[half], 1)[0]
        out["accel_ratio"] = float(-slope / g)
    v_half = np.interp(t[0] + 0.5 * (t[-1] - t[0]), t, vy)
    if abs(v_half) > 0:
        out["speed_ratio"] = float(abs(vy[-1]) / abs(v_half))
    for k in ("af_over_g", "af_over_geff"):
        v = np.asarray(front[k].values)[half]
        if np.any(np.isfinite(v)):
            out[k] = float(np.nanmean(v))
    return out


def _pairs(t: np.ndarray, max_dt: float | None) -> list[tuple[int, int]]:
    d = np.diff(t)
    if d.size == 0:
        return []
    if max_dt is None:
        pos = d[d > 0]
        max_dt = 1.5 * float(np.min(pos)) if pos.size else 0.0
    return [(i, i + 1) for i in range(d.size) if 0 < d[i] <= max_dt]


def _binned_mean(x: np.ndarray, y: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    which = np.digitize(x, edges) - 1
    ok = (which >= 0) & (which < edges.size - 1)
    s = np.bincount(which[ok], weights=y[ok], minlength=edges.size - 1)
    c = np.bincount(which[ok], minlength=edges.size - 1).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, s / c, np.nan), c


def relative_motion(
    fluid: xr.Dataset,
    v_cut: float = 0.01,
    a_cut: float = 0.2,
    rho_min: float = 0.05,
    max_dt: float | None = None,
    nbins: int = 24,
) -> xr.Dataset:
    """Fluid velocity and acceleration relative to the grains against the grains' (Fig. 7).

    On the fluid grid, where grains are (rho_s2d >= ``rho_min``): the grain velocity u, the fluid
    velocity v_f (Eq. 12) and the relative velocity v_d = v_f - u = -kappa/(phi mu) grad P.
    Accelerations are Eulerian finite differences between successive fluid snapshots no more
    than ``max_dt`` apart (default 1.5 x the shortest interval: the camera-pair companions when
    the run has them): a = |du/dt|, a_rel = |d(v_f - u)/dt|.

    Returns
    -------
    Dataset with Fig. 7(a) ``vrel_of_u`` on bins ``u_bin`` [m/s] (mean |v_d| against |u|, all
    times), Fig. 7(b) ``arel_of_a`` on ``a_bin`` [m/s^2], Fig. 7(c) ``ratio_v`` (time): mean
    |v_d|/|u| over |u| >= ``v_cut`` (paper: 1 cm/s), Fig. 7(d) ``ratio_a`` (time_a): mean
    a_rel/a over a >= ``a_cut`` (paper: 20 cm/s^2, 2 % of g).
    """
    t = np.asarray(fluid["time"].values, np.float64)
    speeds, vrels, ratio_v = [], [], []
    names = ("rho_s2d", "ux", "uy", "vfx", "vfy")
    snaps = Snapshots(fluid, names)
    for i in range(t.size):
        f = snaps[i]
        m = np.asarray(f["rho_s2d"].values) >= rho_min
        u = np.hypot(f["ux"].values, f["uy"].values)[m]
        vd = np.hypot(f["vfx"].values - f["ux"].values, f["vfy"].values - f["uy"].values)[m]
        speeds.append(u)
        vrels.append(vd)
        sel = u >= v_cut
        ratio_v.append(float(np.mean(vd[sel] / u[sel])) if np.any(sel) else float("nan"))
    accs, arels, ratio_a, ta = [], [], [], []
    pairs = list(_pairs(t, max_dt))
    snaps = Snapshots(fluid, names, order=[k for ij in pairs for k in ij])
    for i, j in pairs:
        f0, f1 = snaps[i], snaps[j]
        dt = t[j] - t[i]
        m = (np.asarray(f0["rho_s2d"].values) >= rho_min) & (
            np.asarray(f1["rho_s2d"].values) >= rho_min
        )
        dux = (f1["ux"].values - f0["ux"].values) / dt
        duy = (f1["uy"].values - f0["uy"].values) / dt
        drx = ((f1["vfx"].values - f1["ux"].values) - (f0["vfx"].values - f0["ux"].values)) / dt
        dry = ((f1["vfy"].values - f1["uy"].values) - (f0["vfy"].values - f0["uy"].values)) / dt
        a = np.hypot(dux, duy)[m]
        ar = np.hypot(drx, dry)[m]
        accs.append(a)
        arels.append(ar)
        sel = a >= a_cut
        ratio_a.append(float(np.mean(ar[sel] / a[sel])) if np.any(sel) else float("nan"))
        ta.append(0.5 * (t[i] + t[j]))
    allu = np.concatenate(speeds) if speeds else np.zeros(0)
    allv = np.concatenate(vrels) if vrels else np.zeros(0)
    alla = np.concatenate(accs) if accs else np.zeros(0)
    allar = np.concatenate(arels) if arels else np.zeros(0)

    def _edges(v: np.ndarray, lo_default: float) -> np.ndarray:
        pos = v[v > 0]
        hi = float(np.max(pos)) if pos.size else 10 * lo_default
        lo = max(float(np.percentile(pos, 1)) if pos.size else lo_default, hi * 1e-4)
        return np.geomspace(lo, max(hi, lo * 1.01), nbins + 1)

    ue = _edges(allu, 1e-4)
    ae = _edges(alla, 1e-3)
    vb, vc = _binned_mean(allu, allv, ue)
    ab, ac = _binned_mean(alla, allar, ae)
    return xr.Dataset(
        {
            "vrel_of_u": ("u_bin", vb, {"units": "m/s", "long_name": "mean |v_f - u| (Fig. 7a)"}),
            "n_u": ("u_bin", vc, {"units": "1"}),
            "arel_of_a": ("a_bin", ab, {"units": "m/s^2", "long_name": "mean relative accel (7b)"}),
            "n_a": ("a_bin", ac, {"units": "1"}),
            "ratio_v": ("time", np.asarray(ratio_v), {"units": "1", "long_name": "|v_d|/|u| (7c)"}),
            "ratio_a": ("time_a", np.asarray(ratio_a), {"units": "1", "long_name": "a_rel/a (7d)"}),
        },
        coords={
            "u_bin": ("u_bin", np.sqrt(ue[1:] * ue[:-1]), {"units": "m/s", "long_name": "|u|"}),
            "a_bin": (
                "a_bin",
                np.sqrt(ae[1:] * ae[:-1]),
                {"units": "m/s^2", "long_name": "|du/dt|"},
            ),
            "time": ("time", t, {"units": "s"}),
            "time_a": ("time_a", np.asarray(ta, np.float64), {"units": "s"}),
        },
        attrs={"v_cut": v_cut, "a_cut": a_cut, "rho_min": rho_min},
    )


def reynolds_number(fluid: xr.Dataset, cfg: Any, rho_min: float = 0.0) -> xr.Dataset:
    """Re_h(t) = rho_f |v_f| h / mu with respect to the plate spacing h (Sec. IV).

    ``Re_h_max``: the largest cell value; ``Re_h_p99``: its 99th percentile over the cells (robust
    to single cells); ``Re_h_typ``: the median over the cells where grains move (|u| above a tenth
    of its largest value), the paper's "typical" value; ``Re_grain_max``: the grain Reynolds
    number Re = 2 rho_f |u| a / mu of Sec. III from the grid grain velocity. Cells with
    rho_s2d < ``rho_min`` are left out.
    """
    h = float(cfg.cell.gap)
    mu = float(cfg.fluid.viscosity)
    a = float(cfg.mean_radius)
    t = np.asarray(fluid["time"].values, np.float64)
    rmax, r99, rg, rtyp = [], [], [], []
    snaps = Snapshots(fluid, ("P", "vfx", "vfy", "ux", "uy", "rho_s2d"))
    for i in range(t.size):
        f = snaps[i]
        P = f["P"].values if "P" in f else None
        rho_f = _fluid_density(cfg, P)
        vf = np.hypot(f["vfx"].values, f["vfy"].values)
        u = np.hypot(f["ux"].values, f["uy"].values)
        re = rho_f * vf * h / mu
        reg = 2 * rho_f * u * a / mu
        m = np.asarray(f["rho_s2d"].values) >= rho_min if rho_min > 0 else np.ones(vf.shape, bool)
        moving = m & (u > 0.1 * float(np.max(u))) if np.max(u) > 0 else np.zeros(vf.shape, bool)
        ret = np.broadcast_to(re, vf.shape)[moving]
        rtyp.append(float(np.median(ret)) if ret.size else float("nan"))
        re = np.broadcast_to(re, vf.shape)[m]
        reg = np.broadcast_to(reg, vf.shape)[m]
        rmax.append(float(np.max(re)) if re.size else float("nan"))
        r99.append(float(np.percentile(re, 99)) if re.size else float("nan"))
        rg.append(float(np.max(reg)) if reg.size else float("nan"))
    return xr.Dataset(
        {
            "Re_h_max": ("time", np.asarray(rmax), {"units": "1", "long_name": "max Re_h"}),
            "Re_h_p99": ("time", np.asarray(r99), {"units": "1", "long_name": "99th pct Re_h"}),
            "Re_h_typ": (
                "time",
                np.asarray(rtyp),
                {"units": "1", "long_name": "median Re_h where grains move"},
            ),
            "Re_grain_max": (
                "time",
                np.asarray(rg),
                {"units": "1", "long_name": "max 2 rho_f u a/mu"},
            ),
        },
        coords={"time": ("time", t, {"units": "s"})},
    )


def grain_motion(particles: xr.Dataset, indices: Any = None, v_min: float = 1e-3) -> xr.Dataset:
    """Per-snapshot grain speeds: ``max_speed``, ``p99_speed``, ``mean_speed`` (moving grains)
    [m/s], and ``up_fraction``, the fraction of moving grains (|v| >= ``v_min`` [m/s]) with v_y > 0.
    """
    t = np.asarray(particles["time"].values, np.float64)
    idx = np.arange(t.size) if indices is None else np.asarray(indices, np.int64)
    cols: dict[str, list[float]] = {k: [] for k in ("max", "p99", "mean", "up", "moving")}
    snaps = Snapshots(particles, ("vx", "vy"), order=idx)
    for i in idx:
        s = snaps[int(i)]
        vx = np.asarray(s["vx"].values, np.float64)
        vy = np.asarray(s["vy"].values, np.float64)
        sp = np.hypot(vx, vy)
        mov = sp >= v_min
        cols["max"].append(float(sp.max()) if sp.size else float("nan"))
        cols["p99"].append(float(np.percentile(sp, 99)) if sp.size else float("nan"))
        cols["mean"].append(float(sp[mov].mean()) if np.any(mov) else 0.0)
        cols["up"].append(float(np.mean(vy[mov] > 0)) if np.any(mov) else float("nan"))
        cols["moving"].append(float(np.mean(mov)) if sp.size else float("nan"))
    return xr.Dataset(
        {
            "max_speed": ("time", np.asarray(cols["max"]), {"units": "m/s"}),
            "p99_speed": ("time", np.asarray(cols["p99"]), {"units": "m/s"}),
            "mean_speed": ("time", np.asarray(cols["mean"]), {"units": "m/s"}),
            "up_fraction_grains": (
                "time",
                np.asarray(cols["up"]),
                {"units": "1", "long_name": "fraction of moving grains moving up"},
            ),
            "moving_fraction": ("time", np.asarray(cols["moving"]), {"units": "1"}),
        },
        coords={"time": ("time", t[idx], {"units": "s"})},
        attrs={"v_min": v_min},
    )


def interface_motion(fields: xr.Dataset, dense_fraction: float = 0.7) -> xr.Dataset:
    """Height [m] and upward speed [m/s] of the upper surface (top of the falling zone) over time.

    The height comes from the density field (:func:`grainfall.analysis.fields.detect_surface`);
    the speed is its time derivative (``np.gradient``), positive as the compact top layer erodes
    upward.
    """
    ys = surface_heights(fields, dense_fraction)
    t = np.asarray(ys["time"].values, np.float64)
    v = np.gradient(ys.values, t) if t.size > 1 else np.zeros(t.size)
    return xr.Dataset(
        {
            "interface_y": ("time", ys.values, {"units": "m", "long_name": "upper surface height"}),
            "interface_speed": ("time", v, {"units": "m/s", "long_name": "d(interface_y)/dt"}),
        },
        coords={"time": ("time", t, {"units": "s"})},
    )
