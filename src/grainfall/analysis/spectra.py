"""Row power spectra, mean wave number <k> and spread sigma_k (Eqs. 33-34, Figs. 16-17),
Niebling et al. 2010, Sec. IV "Mean wave number".

For each horizontal line j of a field f (u_x, u_y or rho_d) the mean of the line is removed,
a Hamming window applied and the power spectrum S_j(k) = |FFT|^2 taken; the rows are averaged
into one spectrum S(k). Then

    <k> = sum k S(k) / sum S(k)                       (Eq. 33)
    sigma_k = sqrt(sum k^2 S(k) / sum S(k) - <k>^2)    (Eq. 34)

Wave numbers are angular, k = 2 pi n / (N dx) [rad/m], n = 1 .. N/2; the k = 0 bin is left out
(the row mean has been removed; the window leaks a little power there that is not a pattern).
The rows used are those *below the upper surface* (detected from rho_d at each time by
:func:`grainfall.analysis.fields.detect_surface`, never hard-coded), "to avoid contributions
apart from the sediments and the bulk". Masked points are set to the row mean (zero after
removing it), so CIV fields with holes work unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import xarray as xr

from grainfall.analysis.fields import detect_surface

__all__ = ["row_power_spectrum", "mean_wavenumber", "spectra"]


def row_power_spectrum(
    field: np.ndarray,
    dx: float,
    rows: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    window: str = "hamming",
) -> tuple[np.ndarray, np.ndarray]:
    """Row-averaged power spectrum of a (ny, nx) field.

    Parameters
    ----------
    field : (ny, nx) values; dx : pixel spacing [m]; rows : boolean (ny,) selection of rows
    (default all); mask : (ny, nx) valid points (others take the row mean).
    window : "hamming" (the paper's) or "none".

    Returns
    -------
    k (nk,) [rad/m] for n = 1 .. nx//2 and the mean spectrum S(k) (nk,) [field units^2], the
    average over the selected rows of |rfft(w (f_j - <f_j>))|^2 / sum(w^2). If no row is
    selected S is all NaN.
    """
    f = np.asarray(field, np.float64)
    ny, nx = f.shape
    sel = np.ones(ny, bool) if rows is None else np.asarray(rows, bool)
    k = 2.0 * np.pi * np.fft.rfftfreq(nx, d=dx)[1:]
    if not np.any(sel):
        return k, np.full(k.size, np.nan)
    f = f[sel]
    if mask is not None:
        m = np.asarray(mask, bool)[sel]
        cnt = m.sum(axis=1, keepdims=True)
        mean = np.where(
            cnt > 0, np.where(m, f, 0.0).sum(axis=1, keepdims=True) / np.maximum(cnt, 1), 0.0
        )
        g = np.where(m, f - mean, 0.0)
    else:
        g = f - f.mean(axis=1, keepdims=True)
    w = np.hamming(nx) if window == "hamming" else np.ones(nx)
    spec = np.abs(np.fft.rfft(g * w, axis=1)) ** 2 / np.sum(w**2)
    return k, spec[:, 1:].mean(axis=0)


def mean_wavenumber(k: np.ndarray, s: np.ndarray) -> tuple[float, float]:
    """<k> (Eq. 33) and sigma_k (Eq. 34) [units of k] of a spectrum S(k); NaN if S sums to 0."""
    s = np.asarray(s, np.float64)
    tot = float(np.nansum(s))
    if not np.isfinite(tot) or tot <= 0:
        return float("nan"), float("nan")
    km = float(np.nansum(k * s) / tot)
    var = float(np.nansum(k**2 * s) / tot) - km**2
    return km, float(np.sqrt(max(var, 0.0)))


def spectra(
    ds: xr.Dataset,
    indices: Any = None,
    variables: Sequence[str] = ("ux", "uy", "rho_d"),
    dense_fraction: float = 0.7,
    surface: np.ndarray | None = None,
) -> xr.Dataset:
    """Mean row spectra, <k> and sigma_k versus time for u_x, u_y and rho_d (Figs. 16-17).

    Parameters
    ----------
    ds : velocity-field dataset (rho_d needed for the surface unless ``surface`` is given).
    indices : snapshot positions (default all).
    variables : fields to analyse (those absent from ``ds`` are skipped).
    dense_fraction : threshold of the surface detection (see ``detect_surface``).
    surface : optional upper-surface heights [m], one per selected snapshot (e.g. for a CIV field
        without density); by default detected from rho_d.

    Returns
    -------
    Dataset: ``S_<v>`` (time, k) [field units^2], ``kmean_<v>`` and ``sigmak_<v>`` (time) [rad/m],
    ``surface`` (time) [m] and ``n_rows`` (time).
    """
    idx = np.arange(ds.sizes["time"]) if indices is None else np.asarray(indices, np.int64)
    x = ds["x"].values
    y = ds["y"].values
    dx = float(x[1] - x[0])
    have = [v for v in variables if v in ds]
    specs: dict[str, list] = {v: [] for v in have}
    km: dict[str, list] = {v: [] for v in have}
    sk: dict[str, list] = {v: [] for v in have}
    surf, nrows = [], []
    k = 2.0 * np.pi * np.fft.rfftfreq(x.size, d=dx)[1:]
    for n, i in enumerate(idx):
        m = np.asarray(ds["mask"].values[i], bool) if "mask" in ds else None
        if surface is not None:
            ys = float(surface[n])
        elif "rho_d" in ds:
            ys = detect_surface(ds["rho_d"].values[i], y, m, dense_fraction)
        else:
            ys = float("inf")
        rows = y < ys  # all rows for +inf, none for NaN
        surf.append(ys)
        nrows.append(int(rows.sum()))
        for v in have:
            kk, s = row_power_spectrum(ds[v].values[i], dx, rows, m)
            specs[v].append(s)
            a, b = mean_wavenumber(kk, s)
            km[v].append(a)
            sk[v].append(b)
    res = xr.Dataset(
        coords={
            "time": ("time", ds["time"].values[idx], {"units": "s"}),
            "k": ("k", k, {"units": "rad/m", "long_name": "wave number k = 2 pi / lambda"}),
        },
        attrs={"source": ds.attrs.get("source", ""), "window": "hamming"},
    )
    for v in have:
        unit = ds[v].attrs.get("units", "1")
        res[f"S_{v}"] = (
            ("time", "k"),
            np.asarray(specs[v]).reshape(idx.size, k.size),
            {"units": f"({unit})^2", "long_name": f"row-averaged power spectrum of {v}"},
        )
        res[f"kmean_{v}"] = (
            "time",
            np.asarray(km[v]),
            {"units": "rad/m", "long_name": f"<k> of {v} (Eq. 33)"},
        )
        res[f"sigmak_{v}"] = (
            "time",
            np.asarray(sk[v]),
            {"units": "rad/m", "long_name": f"sigma_k of {v} (Eq. 34)"},
        )
    res["surface"] = ("time", np.asarray(surf), {"units": "m", "long_name": "upper surface height"})
    res["n_rows"] = (
        "time",
        np.asarray(nrows),
        {"units": "1", "long_name": "rows below the surface"},
    )
    return res
