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
            out[i, j] = worst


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
    _median_test(np.nan_to_num(u), np.nan_to_num(v), valid, int(radius), float(eps), r)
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
