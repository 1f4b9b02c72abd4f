"""Validation of CIV fields (beyond Niebling et al. 2010): the normalised median test, repairs.

The normalised median test (Westerweel & Scarano, Exp. Fluids 39, 1096, 2005) only *detects*
outliers (a mask, True = outlier); :func:`replace_outliers` is the separate, explicit repair.
``civ_pair(outlier_threshold=...)`` runs the test on the raw displacement of Eq. (5) and gives the
flagged pixels zero weight in Eqs. (6)-(7).
"""

from __future__ import annotations

import numpy as np
import xarray as xr
from numba import njit, prange

__all__ = ["normalized_median_test", "replace_outliers"]


@njit(cache=True)
def _median_inplace(buf, n):
    """Median of ``buf[:n]`` (sorts it in place: insertion sort, no allocation; n is small)."""
    for t in range(1, n):
        x = buf[t]
        k = t - 1
        while k >= 0 and buf[k] > x:
            buf[k + 1] = buf[k]
            k -= 1
        buf[k + 1] = x
    if n % 2:
        return buf[n // 2]
    return 0.5 * (buf[n // 2 - 1] + buf[n // 2])


@njit(parallel=True, cache=True)
def _median_test(u, v, valid, radius, eps, out):
    """Normalised median test (Westerweel & Scarano 2005): the larger of the two components'
    residuals ``|f0 - med| / (med(|f_i - med|) + eps)`` over valid neighbours (0 if < 3)."""
    ny, nx = u.shape
    nmax = (2 * radius + 1) ** 2 - 1
    for i in prange(ny):
        nb = np.empty(nmax)
        res = np.empty(nmax)
        for j in range(nx):
            out[i, j] = 0.0
            if not valid[i, j]:
                continue
            out[i, j] = _residual_at(u, v, valid, i, j, radius, eps, nb, res)


@njit(cache=True, inline="always")
def _residual_at(u, v, valid, i, j, radius, eps, nb, res):
    """The larger of the two components' normalised median residuals at pixel (i, j) over its
    valid neighbours within ``radius`` (a component with fewer than 3 counts 0); ``nb`` and
    ``res`` are scratch buffers of (2 radius + 1)^2 - 1 values."""
    ny, nx = u.shape
    worst = 0.0
    for comp in range(2):
        f = u if comp == 0 else v
        n = 0
        for p in range(max(0, i - radius), min(ny, i + radius + 1)):
            for q in range(max(0, j - radius), min(nx, j + radius + 1)):
                if (p != i or q != j) and valid[p, q]:
                    nb[n] = f[p, q]
                    n += 1
        if n < 3:
            continue
        med = _median_inplace(nb, n)
        for t in range(n):
            res[t] = abs(nb[t] - med)
        rm = _median_inplace(res, n)
        val = abs(f[i, j] - med) / (rm + eps)
        if val > worst:
            worst = val
    return worst


#: Compare-exchanges of a sorting network of 8 values (Batcher's 19) that place the 4th and 5th
#: smallest: enough for the median. The tests check it on all 0/1 inputs.
_MEDIAN8_NET = [
    (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7), (0, 1), (2, 3), (4, 5),
    (6, 7), (2, 4), (3, 5), (1, 4), (3, 6), (3, 4),
]  # fmt: skip


@njit(cache=True, inline="always")
def _median8(x0, x1, x2, x3, x4, x5, x6, x7):
    """Median of 8 values: the mean of the 4th and 5th smallest (as :func:`_median_inplace`)."""
    x0, x2 = min(x0, x2), max(x0, x2)
    x1, x3 = min(x1, x3), max(x1, x3)
    x4, x6 = min(x4, x6), max(x4, x6)
    x5, x7 = min(x5, x7), max(x5, x7)
    x0, x4 = min(x0, x4), max(x0, x4)
    x1, x5 = min(x1, x5), max(x1, x5)
    x2, x6 = min(x2, x6), max(x2, x6)
    x3, x7 = min(x3, x7), max(x3, x7)
    x0, x1 = min(x0, x1), max(x0, x1)
    x2, x3 = min(x2, x3), max(x2, x3)
    x4, x5 = min(x4, x5), max(x4, x5)
    x6, x7 = min(x6, x7), max(x6, x7)
    x2, x4 = min(x2, x4), max(x2, x4)
    x3, x5 = min(x3, x5), max(x3, x5)
    x1, x4 = min(x1, x4), max(x1, x4)
    x3, x6 = min(x3, x6), max(x3, x6)
    x3, x4 = min(x3, x4), max(x3, x4)
    return 0.5 * (x3 + x4)


@njit(cache=True, inline="always")
def _residual8(f, i, j, eps):
    """Normalised median residual of ``f[i, j]`` among its 8 neighbours (all valid)."""
    a0, a1, a2 = f[i - 1, j - 1], f[i - 1, j], f[i - 1, j + 1]
    a3, a4 = f[i, j - 1], f[i, j + 1]
    a5, a6, a7 = f[i + 1, j - 1], f[i + 1, j], f[i + 1, j + 1]
    med = _median8(a0, a1, a2, a3, a4, a5, a6, a7)
    rm = _median8(
        abs(a0 - med), abs(a1 - med), abs(a2 - med), abs(a3 - med),
        abs(a4 - med), abs(a5 - med), abs(a6 - med), abs(a7 - med),
    )  # fmt: skip
    return abs(f[i, j] - med) / (rm + eps)


@njit(parallel=True, cache=True)
def _median_test_3x3(u, v, valid, eps, out):
    """:func:`_median_test` with radius 1, the same numbers: pixels whose 3 x 3 neighbourhood is
    whole and valid go through a sorting network (a loop that vectorises), the others through the
    general kernel's code."""
    ny, nx = u.shape
    for i in prange(ny):
        nb = np.empty(8)
        res = np.empty(8)
        full = np.zeros(nx, np.bool_)
        if 0 < i < ny - 1:
            for j in range(1, nx - 1):
                f = True
                for p in range(i - 1, i + 2):
                    f = f and valid[p, j - 1] and valid[p, j] and valid[p, j + 1]
                full[j] = f
            for j in range(1, nx - 1):
                w = max(_residual8(u, i, j, eps), _residual8(v, i, j, eps))
                out[i, j] = max(w, 0.0)
        for j in range(nx):
            if full[j]:
                continue
            out[i, j] = 0.0
            if not valid[i, j]:
                continue
            out[i, j] = _residual_at(u, v, valid, i, j, 1, eps, nb, res)


def normalized_median_test(
    u: np.ndarray | xr.Dataset,
    v: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    threshold: float = 2.0,
    eps: float = 0.1,
    radius: int = 1,
) -> np.ndarray | xr.DataArray:
    """Normalised median test (Westerweel & Scarano, Exp. Fluids 39, 1096, 2005).

    For each vector and component, ``r = |u0 - u_med| / (r_med + eps)`` over the
    ``(2 radius + 1)^2 - 1`` neighbours; the vector is an outlier where ``r > threshold`` for either
    component. Only *detects*: returns a boolean mask (True = outlier); see
    :func:`replace_outliers`.

    Parameters
    ----------
    u, v:
        Displacement components [pixels] on a grid; or a velocity-field dataset as ``u`` (then
        ``eps`` is in pixels per pair and converted with the dataset's ``pixel_size``/``fps``;
        every time slice is tested), returning a DataArray ``(time, y, x)``.
    valid:
        Vectors taking part (default: finite ones).
    threshold:
        The test's threshold (2 is the usual choice).
    eps:
        Acceptable fluctuation level [pixels] (0.1 px usual).
    radius:
        Neighbourhood half-size [vectors].
    """
    if isinstance(u, xr.Dataset):
        ds = u
        scale = 1.0
        if "pixel_size" in ds.attrs and "fps" in ds.attrs:
            scale = ds.attrs["pixel_size"] * ds.attrs["fps"] / ds.attrs.get("frame_gap", 1)
        out = []
        for t in range(ds.sizes["time"]):
            ux = ds.ux.isel(time=t).values
            uy = ds.uy.isel(time=t).values
            ok = np.isfinite(ux) & np.isfinite(uy)
            if "mask" in ds:
                ok &= ds["mask"].isel(time=t).values.astype(bool)
            out.append(normalized_median_test(ux / scale, uy / scale, ok, threshold, eps, radius))
        return xr.DataArray(
            np.stack(out),
            dims=("time", "y", "x"),
            coords={k: ds.coords[k] for k in ("time", "y", "x")},
            name="outlier",
            attrs={"long_name": "normalised median test outlier", "threshold": threshold},
        )
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if valid is None:
        valid = np.isfinite(u) & np.isfinite(v)
    valid = np.ascontiguousarray(valid, dtype=np.bool_)
    r = np.empty(u.shape)
    uu, vv = np.nan_to_num(u), np.nan_to_num(v)
    if int(radius) == 1 and u.ndim == 2 and min(u.shape) >= 3:
        _median_test_3x3(uu, vv, valid, float(eps), r)
    else:
        _median_test(uu, vv, valid, int(radius), float(eps), r)
    return (r > threshold) & valid


def replace_outliers(
    ds: xr.Dataset, outliers: xr.DataArray | np.ndarray, method: str = "median", radius: int = 1
) -> xr.Dataset:
    """Replace flagged vectors: ``"nan"`` (and mask False) or ``"median"`` of valid neighbours.

    The replacement is a separate, explicit step after :func:`normalized_median_test`; the returned
    dataset carries ``replaced`` (bool) marking the vectors that were changed.
    """
    out = ds.copy(deep=True)
    bad = np.asarray(outliers, dtype=bool).reshape(ds.ux.shape)
    ux, uy = out.ux.values, out.uy.values
    if method == "nan":
        ux[bad] = np.nan
        uy[bad] = np.nan
        if "mask" in out:
            out["mask"].values[bad] = False
    elif method == "median":
        good = ~bad & np.isfinite(ux) & np.isfinite(uy)
        if "mask" in out:
            good &= out["mask"].values.astype(bool)
        for t, i, j in zip(*np.nonzero(bad), strict=True):
            sl = (
                t,
                slice(max(0, i - radius), i + radius + 1),
                slice(max(0, j - radius), j + radius + 1),
            )
            g = good[sl]
            if g.any():
                ux[t, i, j] = np.median(ux[sl][g])
                uy[t, i, j] = np.median(uy[sl][g])
            else:
                ux[t, i, j] = uy[t, i, j] = np.nan
                if "mask" in out:
                    out["mask"].values[t, i, j] = False
    else:
        raise ValueError(f"unknown replacement method {method!r} (use 'median' or 'nan')")
    out["replaced"] = (("time", "y", "x"), bad)
    out["replaced"].attrs = {"long_name": "vector replaced after outlier detection"}
    return out
