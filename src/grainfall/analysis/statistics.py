"""Velocity-field statistics of Sec. II and IV: u_a (Eq. 8), histograms (Figs. 13-14) and the 2D
autocorrelation (Eq. 32, Fig. 15), Niebling et al. 2010.

Every function takes a velocity-field dataset (docs/architecture.md: dims (time, y, x), ``ux``,
``uy`` [m/s], optional ``mask``), so simulation fields (:mod:`grainfall.analysis.fields`) and CIV
fields go through the same code. Where a ``mask`` is present only its True points count; without
one, every point counts, as in the paper's sum over the whole field (Eq. 8).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import xarray as xr

__all__ = [
    "valid_mask",
    "average_speed",
    "average_speed_field",
    "histogram",
    "exponential_slope",
    "velocity_histograms",
    "resolving_bins",
    "FINE_BELOW",
    "autocorrelation_2d",
    "autocorrelations",
    "correlation_length",
]


def valid_mask(ds: xr.Dataset, i: int | None = None) -> np.ndarray:
    """The boolean validity mask of snapshot ``i`` (or all snapshots): ds.mask, else all True."""
    shape = ds["ux"].shape if i is None else ds["ux"].shape[1:]
    if "mask" not in ds:
        return np.ones(shape, bool)
    m = ds["mask"].values if i is None else ds["mask"].values[i]
    return np.asarray(m, bool)


def average_speed_field(ux: np.ndarray, uy: np.ndarray, mask: np.ndarray | None = None) -> float:
    """u_a of one field, Eq. (8): u_a = (1/XY) sum_ij sqrt(u_x^2 + u_y^2) [m/s] (valid points)."""
    s = np.hypot(ux, uy)
    if mask is not None:
        s = s[mask]
    return float(np.mean(s)) if s.size else float("nan")


def average_speed(ds: xr.DataArray | xr.Dataset) -> xr.DataArray:
    """u_a(t), Eq. (8), of a velocity-field dataset [m/s]."""
    vals = [
        average_speed_field(ds["ux"].values[i], ds["uy"].values[i], valid_mask(ds, i))
        for i in range(ds.sizes["time"])
    ]
    return xr.DataArray(
        np.asarray(vals),
        dims=("time",),
        coords={"time": ds["time"].values},
        attrs={"units": "m/s", "long_name": "average absolute velocity u_a (Eq. 8)"},
    )


def histogram(values: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Probability density [1/unit] and counts of ``values`` on bins ``edges``.

    The density is normalised by *all* values (those outside the bins included), so the areas of
    histograms with different tails stay comparable.
    """
    counts, _ = np.histogram(values, bins=edges)
    n = max(int(np.size(values)), 1)
    return counts / (n * np.diff(edges)), counts


def exponential_slope(
    centres: np.ndarray,
    density: np.ndarray,
    counts: np.ndarray,
    side: str,
    lo: float = 0.5,
    hi: float | None = None,
    min_count: int = 5,
) -> float:
    """Slope of log p against |v| on one branch (``side`` "pos" or "neg") of a histogram.

    For an exponential (Laplace) distribution p ~ exp(-|v|/b) the slope is -1/b. Bins with at
    least ``min_count`` counts and lo <= |v| <= hi are fitted by least squares weighted by the
    counts (Poisson errors on log p). NaN with fewer than three usable bins.
    """
    c = np.asarray(centres, np.float64)
    v = c if side == "pos" else -c
    sel = (v >= lo) & (counts >= min_count) & (density > 0)
    if hi is not None:
        sel &= v <= hi
    if np.count_nonzero(sel) < 3:
        return float("nan")
    w = np.sqrt(counts[sel].astype(np.float64))
    slope, _ = np.polyfit(v[sel], np.log(density[sel]), 1, w=w)
    return float(slope)


def _moments(v: np.ndarray) -> tuple[float, float, float]:
    if v.size < 2:
        return float("nan"), float("nan"), float("nan")
    m = float(np.mean(v))
    s = float(np.std(v))
    sk = float(np.mean((v - m) ** 3) / s**3) if s > 0 else float("nan")
    return m, s, sk


#: a histogram sample filling fewer bins than this is resolved by its fine bins (Figs. 13-14)
FINE_BELOW = 10


def resolving_bins(hists: Sequence[xr.Dataset], comp: str, r: int) -> str:
    """The histogram variable that resolves sample row ``r`` of component ``comp`` ("ux" or
    "uy") in every dataset of ``hists`` (one side, or the sides of a comparison, drawn on common
    bins): ``p_<comp>_fine`` where a sample fills at least 2 but fewer than :data:`FINE_BELOW`
    bins of ``p_<comp>`` in any of them and all have the fine bins (``velocity_histograms``
    ``fine``), else ``p_<comp>``."""
    var = f"p_{comp}"
    narrow = False
    for h in hists:
        if "sample" not in h.dims or var not in h or r >= h.sizes["sample"]:
            continue
        if f"{var}_fine" not in h:
            return var
        p = np.asarray(h[var].values[r], np.float64)
        narrow |= 2 <= np.count_nonzero(np.isfinite(p) & (p > 0)) < FINE_BELOW
    return f"{var}_fine" if narrow else var


def velocity_histograms(
    ds: xr.Dataset,
    indices: Any = None,
    bins: int = 201,
    limit: float = 10.0,
    fit_range: tuple[float, float] = (0.3, 6.0),
    up_threshold: float = 0.1,
    min_points: int = 2,
    fine: int = 1,
) -> xr.Dataset:
    """Histograms of u_x/u_a and u_y/u_a (Figs. 13-14), with their shape measures.

    Parameters
    ----------
    ds : velocity-field dataset; indices : snapshot positions (default all).
    bins, limit : ``bins`` equal bins on [-limit, limit] (in units of u_a).
    fit_range : |v|/u_a range of the exponential fits of each branch.
    up_threshold : a point moves up if u_y/u_a > up_threshold (and down if < -up_threshold).
    min_points : fewest valid points of a meaningful histogram; a snapshot with fewer (nothing
        moving, when ``mask`` is the dynamic region) or with u_a = 0 (0/0) is degenerate: its
        histogram and measures are NaN, never a spike at 0 (``n_points`` says how many).
    fine : with ``fine`` > 1 also the same histograms on bins ``fine`` times narrower
        (``p_ux_fine``, ``n_ux_fine``, ... on ``bin_fine``), for a distribution narrower than a
        few bins (early in the fall, u_x/u_a within +-0.1); the measures stay those of ``bins``.

    Returns
    -------
    Dataset with dims (time, bin): ``p_ux``, ``p_uy`` (probability density of u/u_a [-]) and
    ``n_ux``, ``n_uy`` (counts); per time: ``u_a`` [m/s], ``std_ux``, ``std_uy``, ``skew_ux``,
    ``skew_uy``, the fitted slopes ``slope_ux_pos``/``_neg``, ``slope_uy_pos``/``_neg`` [-]
    (d ln p / d|u/u_a|), and ``up_fraction``: the fraction of moving points (|u_y|/u_a above the
    threshold) that move up; ``n_points``: the valid points counted.
    """
    idx = np.arange(ds.sizes["time"]) if indices is None else np.asarray(indices, np.int64)
    # (suffix, edges): the bins of the measures, and with ``fine`` the finer ones
    binnings = [("", np.linspace(-limit, limit, bins + 1))]
    if fine > 1:
        binnings.append(("_fine", np.linspace(-limit, limit, bins * fine + 1)))
    centres = 0.5 * (binnings[0][1][1:] + binnings[0][1][:-1])
    out: dict[str, list] = {"u_a": []}
    scal: dict[str, list] = {}
    npts = []
    for i in idx:
        m = valid_mask(ds, int(i))
        ux = np.asarray(ds["ux"].values[i], np.float64)[m]
        uy = np.asarray(ds["uy"].values[i], np.float64)[m]
        ua = average_speed_field(ux, uy)
        npts.append(ux.size)
        if ux.size < max(int(min_points), 2) or not ua > 0:  # degenerate: NaN, not a spike at 0
            ua, ux, uy = float("nan"), np.full(1, np.nan), np.full(1, np.nan)
        out["u_a"].append(ua)
        for name, v in (("ux", ux), ("uy", uy)):
            vn = v / ua
            for sfx, edges in binnings:
                p, c = histogram(vn, edges)
                if not np.isfinite(ua):
                    p = np.full(p.shape, np.nan)
                out.setdefault(f"p_{name}{sfx}", []).append(p)
                out.setdefault(f"n_{name}{sfx}", []).append(c)
            p, c = out[f"p_{name}"][-1], out[f"n_{name}"][-1]  # the measures' bins
            _, s, sk = _moments(vn)
            scal.setdefault(f"std_{name}", []).append(s)
            scal.setdefault(f"skew_{name}", []).append(sk)
            for side in ("pos", "neg"):
                scal.setdefault(f"slope_{name}_{side}", []).append(
                    exponential_slope(centres, p, c, side, *fit_range)
                )
        vy = uy / ua
        moving = np.abs(vy) > up_threshold
        scal.setdefault("up_fraction", []).append(
            float(np.mean(vy[moving] > 0)) if np.any(moving) else float("nan")
        )
    t = ds["time"].values[idx]
    coords: dict[str, Any] = {"time": ("time", t, {"units": "s"})}
    for sfx, edges in binnings:
        what = "fine bin centre" if sfx else "bin centre"
        coords[f"bin{sfx}"] = (f"bin{sfx}", 0.5 * (edges[1:] + edges[:-1]),
                               {"units": "1", "long_name": f"u / u_a ({what})"})  # fmt: skip
        coords[f"bin_edges{sfx}"] = (f"edge{sfx}", edges, {"units": "1"})
    res = xr.Dataset(
        coords=coords,
        attrs={
            "source": ds.attrs.get("source", ""),
            "fit_range": list(fit_range),
            "min_points": int(min_points),
            "reason": f"NaN where fewer than {max(int(min_points), 2)} valid points or u_a = 0",
        },
    )
    for name in ("ux", "uy"):
        for sfx, edges in binnings:
            what = f"u_{name[1]}/u_a" + (f" on bins {fine} times narrower" if sfx else "")
            for q, long in (("p", "probability density"), ("n", "counts")):
                res[f"{q}_{name}{sfx}"] = (
                    ("time", f"bin{sfx}"),
                    np.asarray(out[f"{q}_{name}{sfx}"]).reshape(idx.size, edges.size - 1),
                    {"units": "1", "long_name": f"{long} of {what}"},
                )
    res["u_a"] = ("time", np.asarray(out["u_a"]), {"units": "m/s", "long_name": "u_a (Eq. 8)"})
    for k, v in scal.items():
        res[k] = ("time", np.asarray(v, np.float64), {"units": "1"})
    res["up_fraction"].attrs["long_name"] = "fraction of moving field points with u_y > 0"
    res["n_points"] = ("time", np.asarray(npts, np.int64), {"units": "1", "long_name": "points"})
    return res


def autocorrelation_2d(
    field: np.ndarray, mask: np.ndarray | None = None, max_lag: tuple[int, int] | None = None
) -> np.ndarray:
    """Normalised 2D autocorrelation C(d), Eq. (32), by FFT, of a (ny, nx) field.

    C(d) = sum_r f(r) f(r + d) / sum_r f(r)^2 with f = u - <u> (mean over valid points), the sum
    running over pairs r, r + d that are both inside the field and valid (zero-padded FFT, no
    periodic wrap-around). Returns (2 Ly + 1, 2 Lx + 1) with lag (0, 0) at the centre;
    ``max_lag`` = (Ly, Lx) in pixels (default the whole field, ny - 1, nx - 1).
    """
    u = np.asarray(field, np.float64)
    ny, nx = u.shape
    m = np.ones_like(u, bool) if mask is None else np.asarray(mask, bool)
    if not np.any(m):
        ly, lx = (ny - 1, nx - 1) if max_lag is None else max_lag
        return np.full((2 * ly + 1, 2 * lx + 1), np.nan)
    f = np.where(m, u - u[m].mean(), 0.0)
    py, px = 2 * ny, 2 * nx
    F = np.fft.rfft2(f, s=(py, px))
    corr = np.fft.irfft2(F * np.conj(F), s=(py, px))
    norm = corr[0, 0]
    ly, lx = (
        (ny - 1, nx - 1) if max_lag is None else (min(max_lag[0], ny - 1), min(max_lag[1], nx - 1))
    )
    rows = np.r_[py - ly : py, 0 : ly + 1]
    cols = np.r_[px - lx : px, 0 : lx + 1]
    c = corr[np.ix_(rows, cols)]
    if norm <= 0:
        return np.full_like(c, np.nan)
    return c / norm


def autocorrelations(
    ds: xr.Dataset, indices: Any = None, max_lag: float | None = 10e-3
) -> xr.Dataset:
    """C_x(d) and C_y(d), Eq. (32), for each snapshot; dims (time, lag_y, lag_x) with lags in m.

    ``max_lag`` [m] crops the lags (default 10 mm, the extent shown in Fig. 15); None = all.
    """
    idx = np.arange(ds.sizes["time"]) if indices is None else np.asarray(indices, np.int64)
    dx = float(ds["x"].values[1] - ds["x"].values[0])
    dy = float(ds["y"].values[1] - ds["y"].values[0])
    ny, nx = ds.sizes["y"], ds.sizes["x"]
    if max_lag is None:
        lag = (ny - 1, nx - 1)
    else:
        lag = (min(int(round(max_lag / dy)), ny - 1), min(int(round(max_lag / dx)), nx - 1))
    cx, cy = [], []
    for i in idx:
        m = valid_mask(ds, int(i))
        cx.append(autocorrelation_2d(ds["ux"].values[i], m, lag))
        cy.append(autocorrelation_2d(ds["uy"].values[i], m, lag))
    lag_y = np.arange(-lag[0], lag[0] + 1) * dy
    lag_x = np.arange(-lag[1], lag[1] + 1) * dx
    dims = ("time", "lag_y", "lag_x")
    return xr.Dataset(
        {
            "C_x": (dims, np.asarray(cx), {"units": "1", "long_name": "C_x(d), Eq. (32)"}),
            "C_y": (dims, np.asarray(cy), {"units": "1", "long_name": "C_y(d), Eq. (32)"}),
        },
        coords={
            "time": ("time", ds["time"].values[idx], {"units": "s"}),
            "lag_y": ("lag_y", lag_y, {"units": "m", "long_name": "lag d_y"}),
            "lag_x": ("lag_x", lag_x, {"units": "m", "long_name": "lag d_x"}),
        },
        attrs={"source": ds.attrs.get("source", "")},
    )


def correlation_length(c: np.ndarray, lags: np.ndarray, axis: int) -> float:
    """First lag [m] where the central cut of C(d) along ``axis`` (0: y, 1: x) falls below 1/e.

    Lags on the positive side are used; linear interpolation between samples; NaN if never.
    """
    c = np.asarray(c)
    cy, cx = c.shape[0] // 2, c.shape[1] // 2
    cut = c[cy:, cx] if axis == 0 else c[cy, cx:]
    lag = np.asarray(lags)[len(lags) // 2 :]
    below = np.nonzero(cut < np.exp(-1))[0]
    if below.size == 0 or below[0] == 0:
        return float("nan")
    k = below[0]
    c0, c1 = cut[k - 1], cut[k]
    frac = (c0 - np.exp(-1)) / (c0 - c1) if c0 != c1 else 0.0
    return float(lag[k - 1] + frac * (lag[k] - lag[k - 1]))
