"""Correlation image velocimetry (CIV), Sec. II of Niebling et al., PRE 82, 011301 (2010).

The paper's method, for two successive gray frames ``s1``, ``s2``:

1. For every pixel ``(x, y)``, the normalised gray-level cross correlation of the
   ``(2i+1) x (2i+1)`` zone around ``(x, y)`` in ``s1`` with the zone around
   ``(x + dx, y + dy)`` in ``s2``, Eqs. (1)-(4)::

       C(x, y, dx, dy) = <s1(x, y) s2(x+dx, y+dy)>_i
                         / sqrt(<s1(x, y) s1(x, y)>_i <s2(x+dx, y+dy) s2(x+dx, y+dy)>_i)

   where ``<.>_i`` is the sum over the zone, Eq. (2). (Eqs. 3-4 write the normalisation on the gray
   maps; read as above, it is the standard normalised correlation, ``C <= 1`` with equality for
   identical zones. The paper does not subtract the zone means; ``zero_mean=True`` does, as an
   option.)
2. The integer displacement maximising ``C`` over ``|dx|, |dy| <= l``, Eq. (5), and the maximum
   ``C_max(x, y)``.
3. The displacement averaged over running windows with weight ``w = 1 / (3 - 2 C_max)``,
   Eqs. (6)-(7)::

       dx_fa = <w dx>_i / <w>_i,        dy_fa = <w dy>_i / <w>_i

   The text says "running square windows of linear size l" while Eqs. (6)-(7) use ``<.>_i``, the
   ``(2i+1)^2`` zone of Eq. (2); we follow the equations (``average_half_window = i`` by default;
   set it to change the window).
4. Velocity = displacement * pixel size / frame interval
   (:class:`~grainfall.io.images.Camera`).

Defaults ``i = 3`` (7 x 7 zones) and ``l = 6`` are the paper's. Options beyond the paper: sub-pixel
peak location (Gaussian three-point fit, parabolic fallback), zero-mean correlation, a static region
mask, a low-texture mask (pixels outside the grains), the normalised median outlier test (returns a
mask; replacement is a separate step), and an output stride.

Implementation: Numba kernels over bands of rows; for every integer shift the window sums of
``s1 * s2_shifted`` are running (separable box) sums, the correlation map of that shift is formed
and compared with the running maximum. No per-pixel Python loops, no correlation volume in memory.
The field covers the pixels whose whole search area lies inside the image (a margin of ``i + l``
pixels is dropped at every edge).

Output is the velocity-field dataset of ``docs/architecture.md``: dims ``(time, y, x)``,
coordinates in m (y up, origin bottom-left), ``ux``, ``uy`` [m/s], ``quality`` (C_max), ``mask``
(True = valid vector), attrs ``source="civ"``, ``spacing``, ``pixel_size``, ``fps``,
``half_window``, ``search``. Invalid vectors (``mask == False``) are NaN in ``ux``, ``uy``.
"""

from __future__ import annotations

import json
import math
import os
import time as _time
import traceback
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
import xarray as xr
from numba import njit, prange

from grainfall.io.images import Camera, to_float_frame

PAPER_HALF_WINDOW = 3  #: i, Sec. II
PAPER_SEARCH = 6  #: l, Sec. II

__all__ = [
    "PAPER_HALF_WINDOW",
    "PAPER_SEARCH",
    "CorrelationResult",
    "correlation_weight",
    "correlate",
    "weighted_average",
    "normalized_median_test",
    "replace_outliers",
    "civ_pair",
    "civ_sequence",
    "civ_batch",
    "BatchReport",
    "CivTestResult",
    "civ_test",
    "civ_test_run",
    "simulation_field",
    "select_pair",
    "set_threads",
]


# =============================================================================================
# Numba kernels (pixel units; row 0 at the top)
# =============================================================================================
@njit(parallel=True, cache=True)
def _box_sum_nb(f, half, out):
    """``out = <f>_half``: sum over the ``(2 half + 1)^2`` window, truncated at the edges (float64).

    Separable running sums: along rows (parallel over rows), then down columns (parallel over
    column blocks, vectorised across columns).
    """
    ny, nx = f.shape
    h = np.empty((ny, nx))
    for r in prange(ny):
        t = 0.0
        for c in range(min(half, nx)):
            t += f[r, c]
        for c in range(nx):
            if c + half < nx:
                t += f[r, c + half]
            if c - half - 1 >= 0:
                t -= f[r, c - half - 1]
            h[r, c] = t
    nblk = (nx + 63) // 64
    for ib in prange(nblk):
        c0 = ib * 64
        c1 = min(nx, c0 + 64)
        acc = np.zeros(c1 - c0)
        for r in range(min(half, ny)):
            for c in range(c0, c1):
                acc[c - c0] += h[r, c]
        for r in range(ny):
            if r + half < ny:
                for c in range(c0, c1):
                    acc[c - c0] += h[r + half, c]
            if r - half - 1 >= 0:
                for c in range(c0, c1):
                    acc[c - c0] -= h[r - half - 1, c]
            for c in range(c0, c1):
                out[r, c] = acc[c - c0]


@njit(parallel=True, cache=True)
def _window_stats(img, half, zero_mean, inv_norm, mean):
    """Window norm and mean of a frame, for the normalisation of Eqs. (3)-(4).

    ``inv_norm = 1/sqrt(<s s>_i)`` (Eq. 3) or, for zero-mean correlation, ``1/sqrt(<(s-m)^2>_i)``
    with ``m = <s>_i / (2i+1)^2`` stored in ``mean`` (zero otherwise). ``inv_norm`` is zero where
    the zone leaves the image or has (numerically) no energy: such zones never correlate.
    """
    ny, nx = img.shape
    nh = 2 * half + 1
    n = nh * nh
    f = np.empty((ny, nx))
    f2 = np.empty((ny, nx))
    for r in prange(ny):
        for c in range(nx):
            v = float(img[r, c])
            f[r, c] = v
            f2[r, c] = v * v
    s = np.empty((ny, nx))
    q = np.empty((ny, nx))
    _box_sum_nb(f, half, s)
    _box_sum_nb(f2, half, q)
    for r in prange(ny):
        for c in range(nx):
            inv_norm[r, c] = 0.0
            mean[r, c] = 0.0
            if r < half or r >= ny - half or c < half or c >= nx - half:
                continue
            e = q[r, c]
            if zero_mean:
                m = s[r, c] / n
                e = e - s[r, c] * m
                mean[r, c] = m
            if e > 1e-6 * n:
                inv_norm[r, c] = 1.0 / math.sqrt(e)


@njit(parallel=True, cache=True)
def _gather_shift(best_k, shifts, inv2, margin, drow, dcol, valid):
    """Integer displacement of each pixel from its best shift; valid if both zones have texture."""
    nrow, ncol = best_k.shape
    for i in prange(nrow):
        for j in range(ncol):
            k = best_k[i, j]
            dr = shifts[k, 0]
            dc = shifts[k, 1]
            drow[i, j] = dr
            dcol[i, j] = dc
            valid[i, j] = valid[i, j] and inv2[i + margin + dr, j + margin + dc] > 0.0


@njit(parallel=True, cache=True)
def _weighted_average_nb(drow, dcol, cmax, valid, half, out_r, out_c, wsum):
    """Eqs. (6)-(7): ``d_fa = <w d>_i / <w>_i``, ``w = 1/(3 - 2 C_max)``, zero weight if invalid."""
    ny, nx = drow.shape
    w = np.empty((ny, nx))
    wr = np.empty((ny, nx))
    wc = np.empty((ny, nx))
    for i in prange(ny):
        for j in range(nx):
            if valid[i, j]:
                wt = 1.0 / (3.0 - 2.0 * cmax[i, j])
                w[i, j] = wt
                wr[i, j] = wt * drow[i, j]
                wc[i, j] = wt * dcol[i, j]
            else:
                w[i, j] = 0.0
                wr[i, j] = 0.0
                wc[i, j] = 0.0
    _box_sum_nb(w, half, wsum)
    _box_sum_nb(wr, half, out_r)
    _box_sum_nb(wc, half, out_c)
    for i in prange(ny):
        for j in range(nx):
            if wsum[i, j] > 1e-12:
                out_r[i, j] /= wsum[i, j]
                out_c[i, j] /= wsum[i, j]
            else:
                out_r[i, j] = np.nan
                out_c[i, j] = np.nan


@njit(parallel=True, fastmath=True, cache=True)
def _ncc_search(
    a, b, inv1, m1, inv2, m2, half, shifts, margin, band, tile, best_c, best_k, mode, bdr, bdc, nbhd
):
    """Running maximum over integer shifts of the normalised correlation, Eqs. (4)-(5).

    a, b: frames (float32, (ny, nx)); inv1/inv2, m1/m2 from :func:`_window_stats`;
    shifts: (ns, 2) int (drow, dcol), ordered by increasing length so that ties keep the
    shortest shift; output best_c (C_max) and best_k (index into ``shifts``) on the interior
    grid ``(ny - 2 margin, nx - 2 margin)``. Work items are tiles of ``band`` rows and ``tile``
    columns of that grid.

    For each tile and each shift: the products ``a * b_shifted`` are summed along rows ((2i+1)-tap
    sums, vectorised), then down the columns with a running sum (separable box sum), and
    ``C = (X - N m1 m2) inv1 inv2`` is compared with the running maximum. Row slices (not 2-D
    indexing with signed offsets) let LLVM vectorise the loops.

    mode 1 (second pass, for the sub-pixel fit): instead of the maximum, store in
    ``nbhd[row, col, 3 (dr - bdr + 1) + (dc - bdc + 1)]`` the correlation of the 3x3 shifts
    around each pixel's best shift ``(bdr, bdc)``; shifts no pixel of a tile needs are skipped
    (small tiles make that most of them).
    """
    ny, nx = a.shape
    nh = 2 * half + 1
    nwin = np.float32(nh * nh)
    nrow = ny - 2 * margin
    ncol = nx - 2 * margin
    nband = (nrow + band - 1) // band
    ntile = (ncol + tile - 1) // tile
    ns = shifts.shape[0]
    for item in prange(nband * ntile):
        ib = item // ntile
        it = item % ntile
        ra = margin + ib * band
        rb = min(ra + band, margin + nrow)
        nr = rb - ra
        ca = it * tile  # output columns [ca, cb)
        cb = min(ca + tile, ncol)
        nc = cb - ca
        hsum = np.empty((nr + 2 * half, nc), np.float32)
        acc = np.empty(nc, np.float32)
        prod = np.empty(nc + 2 * half, np.float32)
        lo_r = lo_c = 1 << 30
        hi_r = hi_c = -(1 << 30)
        for k in range(nr):
            orow = ra - margin + k
            if mode == 0:
                for j in range(ca, cb):
                    best_c[orow, j] = -3.0  # below any correlation (C >= -1)
                    best_k[orow, j] = 0
            else:
                for j in range(ca, cb):
                    lo_r = min(lo_r, bdr[orow, j])
                    hi_r = max(hi_r, bdr[orow, j])
                    lo_c = min(lo_c, bdc[orow, j])
                    hi_c = max(hi_c, bdc[orow, j])
        c_lo = margin + ca - half  # first image column of the products
        c_out = margin + ca  # first image column of the outputs
        for s in range(ns):
            dr = shifts[s, 0]
            dc = shifts[s, 1]
            if mode != 0 and (dr < lo_r - 1 or dr > hi_r + 1 or dc < lo_c - 1 or dc > hi_c + 1):
                continue
            for q in range(nr + 2 * half):
                r = ra - half + q
                arow = a[r, c_lo : c_lo + nc + 2 * half]
                brow = b[r + dr, c_lo + dc : c_lo + dc + nc + 2 * half]
                for j in range(nc + 2 * half):
                    prod[j] = arow[j] * brow[j]
                hrow = hsum[q]
                for j in range(nc):
                    hrow[j] = prod[j]
                for t in range(1, nh):
                    pt = prod[t : t + nc]
                    for j in range(nc):
                        hrow[j] += pt[j]
            for j in range(nc):
                acc[j] = 0.0
            for q in range(nh):
                hrow = hsum[q]
                for j in range(nc):
                    acc[j] += hrow[j]
            for k in range(nr):
                if k > 0:
                    hn = hsum[k + nh - 1]
                    ho = hsum[k - 1]
                    for j in range(nc):
                        acc[j] += hn[j] - ho[j]
                r = ra + k
                orow = r - margin
                i1 = inv1[r, c_out : c_out + nc]
                mm1 = m1[r, c_out : c_out + nc]
                i2 = inv2[r + dr, c_out + dc : c_out + dc + nc]
                mm2 = m2[r + dr, c_out + dc : c_out + dc + nc]
                if mode == 0:
                    bc = best_c[orow, ca:cb]
                    bk = best_k[orow, ca:cb]
                    for j in range(nc):
                        val = (acc[j] - nwin * mm1[j] * mm2[j]) * i1[j] * i2[j]
                        cur = bc[j]
                        upd = val > cur
                        bc[j] = val if upd else cur
                        bk[j] = s if upd else bk[j]
                else:
                    for j in range(nc):
                        ddr = dr - bdr[orow, ca + j]
                        ddc = dc - bdc[orow, ca + j]
                        if -1 <= ddr <= 1 and -1 <= ddc <= 1:
                            val = (acc[j] - nwin * mm1[j] * mm2[j]) * i1[j] * i2[j]
                            nbhd[orow, ca + j, 3 * (ddr + 1) + ddc + 1] = val


@njit(cache=True)
def _peak_offset(cm, c0, cp):
    """Sub-pixel offset of a three-point peak: Gaussian fit, parabolic fallback; in [-0.5, 0.5]."""
    if cm > 0.0 and c0 > 0.0 and cp > 0.0:
        lm = math.log(cm)
        l0 = math.log(c0)
        lp = math.log(cp)
        den = lm - 2.0 * l0 + lp
        if den < 0.0:
            d = 0.5 * (lm - lp) / den
            if -0.5 <= d <= 0.5:
                return d
    den = cm - 2.0 * c0 + cp
    if den < 0.0:
        d = 0.5 * (cm - cp) / den
        if d < -0.5:
            d = -0.5
        elif d > 0.5:
            d = 0.5
        return d
    return 0.0


def _quadfit_matrix() -> np.ndarray:
    """Least-squares operator (6, 9): 3x3 samples -> quadratic coefficients.

    ``f = f0 + bx x + by y + cxx x^2 + cyy y^2 + cxy x y``; coefficients in that order.

    Rows of the samples: ``(dy, dx)`` for ``dy, dx in (-1, 0, 1)``, row-major.
    """
    pts = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
    design = np.array([[1.0, dx, dy, dx * dx, dy * dy, dx * dy] for dy, dx in pts])
    return np.ascontiguousarray(np.linalg.pinv(design))


_QUADFIT = _quadfit_matrix()


@njit(cache=True)
def _peak_2d(cv, fit):
    """Peak of a 2-D quadratic fitted to 3x3 values ``cv`` (row-major (dy, dx)); (ok, dy, dx)."""
    bx = by = cxx = cyy = cxy = 0.0
    for q in range(9):
        v = cv[q]
        bx += fit[1, q] * v
        by += fit[2, q] * v
        cxx += fit[3, q] * v
        cyy += fit[4, q] * v
        cxy += fit[5, q] * v
    hxx = 2.0 * cxx
    hyy = 2.0 * cyy
    det = hxx * hyy - cxy * cxy
    if not (hxx < 0.0 and det > 0.0):
        return False, 0.0, 0.0
    dx = (-bx * hyy + by * cxy) / det
    dy = (-by * hxx + bx * cxy) / det
    if abs(dx) > 1.0 or abs(dy) > 1.0:
        return False, 0.0, 0.0
    return True, dy, dx


@njit(parallel=True, cache=True)
def _subpixel(nbhd, method, fit, drow, dcol, out_r, out_c):
    """Sub-pixel peak location around each integer maximum from its 3x3 correlations ``nbhd``.

    method 1: Gaussian three-point fit along rows and columns (parabolic fallback);
    method 2: 2-D Gaussian fit (least-squares quadratic of ln C on the 3x3 neighbourhood,
    Nobach & Honkanen, Exp. Fluids 38, 511, 2005), a 2-D parabola on C if a value is not
    positive, the three-point fits if the 2-D fit has no maximum. Neighbours outside the search
    area are NaN: no refinement in that direction.
    """
    nrow, ncol = drow.shape
    for i in prange(nrow):
        cv = np.empty(9)
        lv = np.empty(9)
        for j in range(ncol):
            pos = True
            full = True
            for q in range(9):
                v = float(nbhd[i, j, q])
                cv[q] = v
                if not np.isfinite(v):
                    full = False
                elif v <= 0.0:
                    pos = False
            done = False
            fr = 0.0
            fc = 0.0
            if method == 2 and full:
                if pos:
                    for q in range(9):
                        lv[q] = math.log(cv[q])
                    done, fr, fc = _peak_2d(lv, fit)
                if not done:
                    done, fr, fc = _peak_2d(cv, fit)
            if not done:
                if np.isfinite(cv[1]) and np.isfinite(cv[7]):
                    fr = _peak_offset(cv[1], cv[4], cv[7])
                if np.isfinite(cv[3]) and np.isfinite(cv[5]):
                    fc = _peak_offset(cv[3], cv[4], cv[5])
            out_r[i, j] = drow[i, j] + fr
            out_c[i, j] = dcol[i, j] + fc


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


# =============================================================================================
# Pixel-level steps
# =============================================================================================
_SUBPIXEL_METHODS = {True: 2, "gauss9": 2, "gauss2d": 2, "gauss3": 1}


def _shift_table(search: int) -> np.ndarray:
    """All integer shifts with ``|drow|, |dcol| <= search``, shortest first (ties keep short)."""
    g = np.arange(-search, search + 1)
    dr, dc = np.meshgrid(g, g, indexing="ij")
    dr, dc = dr.ravel(), dc.ravel()
    order = np.lexsort((dc, dr, dr * dr + dc * dc))
    return np.ascontiguousarray(np.stack([dr[order], dc[order]], axis=1).astype(np.int64))


@dataclass
class CorrelationResult:
    """Pixel-level CIV result on the interior grid (row 0 at the top of the image).

    All arrays have shape ``(rows - 2 margin, cols - 2 margin)``; ``margin = half + search``.

    Attributes
    ----------
    drow, dcol:
        Displacement at the correlation maximum [pixels per pair], integer-valued unless
        sub-pixel fitting was used.
    cmax:
        Maximum correlation ``C_max`` (Eq. 5), ``-inf`` never (0 for textureless zones).
    valid:
        Pixels with texture in both zones (and inside the region mask, if any).
    margin:
        Pixels dropped at every edge of the frame.
    """

    drow: np.ndarray
    dcol: np.ndarray
    cmax: np.ndarray
    valid: np.ndarray
    margin: int
    half_window: int
    search: int


def correlate(
    img1: np.ndarray,
    img2: np.ndarray,
    half_window: int = PAPER_HALF_WINDOW,
    search: int = PAPER_SEARCH,
    subpixel: bool | str = False,
    zero_mean: bool = False,
    band: int = 16,
) -> CorrelationResult:
    """Dense correlation displacement of ``img2`` relative to ``img1``, Eqs. (1)-(5).

    Parameters
    ----------
    img1, img2:
        Gray frames at t and t + dt, same shape ``(rows, cols)``, row 0 at the top.
    half_window:
        ``i``: the zones are ``(2i+1) x (2i+1)`` pixels.
    search:
        ``l``: integer shifts ``|dx|, |dy| <= l`` pixels are tried.
    subpixel:
        Refine the integer maximum (not in the paper): ``"gauss3"`` = Gaussian three-point fit
        along each axis (parabolic fallback); ``"gauss9"`` or ``True`` = 2-D Gaussian fit on the
        3x3 neighbourhood (handles tilted peaks; falls back to a 2-D parabola, then to the
        three-point fits); ``False`` = integer displacements (the paper).
    zero_mean:
        Subtract the zone means before correlating (not in the paper).
    band:
        Rows per parallel work item (performance only).
    """
    a = to_float_frame(img1)
    b = to_float_frame(img2)
    if a.shape != b.shape:
        raise ValueError(f"frames differ in shape: {a.shape} and {b.shape}")
    half, search = int(half_window), int(search)
    if half < 1 or search < 0:
        raise ValueError("half_window must be >= 1 and search >= 0")
    if subpixel and subpixel not in _SUBPIXEL_METHODS:
        raise ValueError(f"subpixel must be False, True, 'gauss3' or 'gauss9', not {subpixel!r}")
    margin = half + search
    ny, nx = a.shape
    if ny <= 2 * margin or nx <= 2 * margin:
        raise ValueError(
            f"frame {a.shape} too small for half_window={half}, search={search}: it needs more "
            f"than {2 * margin} pixels in each direction"
        )
    if zero_mean:  # ZNCC is invariant to a gray offset: centre for float32 accuracy
        a = a - np.float32(a.mean())
        b = b - np.float32(b.mean())
    f32 = np.float32
    inv1, m1, inv2, m2 = (np.empty(a.shape, f32) for _ in range(4))
    _window_stats(a, half, zero_mean, inv1, m1)
    _window_stats(b, half, zero_mean, inv2, m2)
    shifts = _shift_table(search)
    nrow, ncol = ny - 2 * margin, nx - 2 * margin
    best_c = np.empty((nrow, ncol), f32)
    best_k = np.empty((nrow, ncol), np.int32)
    no_int = np.zeros((1, 1), np.int64)
    no_nb = np.zeros((1, 1, 9), f32)
    args = (a, b, inv1, m1, inv2, m2, half, shifts, margin, int(band))
    _ncc_search(*args, ncol, best_c, best_k, 0, no_int, no_int, no_nb)
    inner = (slice(margin, ny - margin), slice(margin, nx - margin))
    valid = np.ascontiguousarray(inv1[inner] > 0)
    drow = np.empty((nrow, ncol), np.int64)
    dcol = np.empty((nrow, ncol), np.int64)
    _gather_shift(best_k, shifts, inv2, margin, drow, dcol, valid)
    if subpixel:
        # second pass: the 3x3 correlations around every maximum, then the peak fit
        nbhd = np.full((nrow, ncol, 9), np.nan, f32)
        _ncc_search(*args, 48, best_c, best_k, 1, drow, dcol, nbhd)
        fr = np.empty((nrow, ncol))
        fc = np.empty((nrow, ncol))
        _subpixel(nbhd, _SUBPIXEL_METHODS[subpixel], _QUADFIT, drow, dcol, fr, fc)
        drow_f, dcol_f = fr, fc
    else:
        drow_f, dcol_f = drow.astype(np.float64), dcol.astype(np.float64)
    cmax = np.where(valid, best_c, 0.0).astype(np.float64)
    return CorrelationResult(drow_f, dcol_f, cmax, valid, margin, half, search)


def correlation_weight(cmax: np.ndarray) -> np.ndarray:
    """The paper's weight ``w = 1 / (3 - 2 C_max)`` (Sec. II, before Eq. 6); 1 at C_max = 1."""
    return 1.0 / (3.0 - 2.0 * np.asarray(cmax, dtype=np.float64))


def _box_sum(f: np.ndarray, half: int) -> np.ndarray:
    """Sum of ``f`` over the ``(2 half + 1)^2`` window around each pixel, truncated at edges."""
    f = np.ascontiguousarray(f, dtype=np.float64)
    out = np.empty(f.shape)
    _box_sum_nb(f, int(half), out)
    return out


def weighted_average(
    drow: np.ndarray,
    dcol: np.ndarray,
    cmax: np.ndarray,
    valid: np.ndarray,
    half: int = PAPER_HALF_WINDOW,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Correlation-weighted running average of the displacement, Eqs. (6)-(7).

    ``d_fa = <w d>_i / <w>_i`` with ``w = 1/(3 - 2 C_max)`` over the ``(2 half + 1)^2`` window;
    invalid pixels carry zero weight and the window is truncated at the edges of the field.

    Returns
    -------
    drow_fa, dcol_fa, wsum:
        Averaged displacements [pixels] (NaN where no valid pixel is in the window) and the
        weight sum ``<w>_i``.
    """
    shape = np.shape(drow)
    dr = np.empty(shape)
    dc = np.empty(shape)
    wsum = np.empty(shape)
    _weighted_average_nb(
        np.ascontiguousarray(drow, dtype=np.float64),
        np.ascontiguousarray(dcol, dtype=np.float64),
        np.ascontiguousarray(cmax, dtype=np.float64),
        np.ascontiguousarray(valid, dtype=np.bool_),
        int(half),
        dr,
        dc,
        wsum,
    )
    return dr, dc, wsum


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


# =============================================================================================
# SI level: velocity-field datasets
# =============================================================================================
def civ_pair(
    img1: np.ndarray,
    img2: np.ndarray,
    pixel_size: float,
    fps: float,
    *,
    frame_gap: int = 1,
    half_window: int = PAPER_HALF_WINDOW,
    search: int = PAPER_SEARCH,
    average_half_window: int | None = None,
    subpixel: bool | str = False,
    zero_mean: bool = False,
    region_mask: np.ndarray | None = None,
    min_std: float | None = None,
    outlier_threshold: float | None = None,
    stride: int = 1,
    time: float = 0.0,
    origin: tuple[float, float] = (0.0, 0.0),
) -> xr.Dataset:
    """CIV of one frame pair -> velocity-field dataset (time dim of length 1).

    Parameters
    ----------
    img1, img2:
        Gray frames (row 0 at the top) at ``time`` and ``time + frame_gap / fps``.
    pixel_size:
        Pixel side in the cell plane [m] (paper: 1e-4).
    fps:
        Camera frame rate [1/s].
    frame_gap:
        Frame intervals between the two frames; ``dt = frame_gap / fps`` [s].
    half_window, search:
        ``i`` and ``l`` of Eqs. (1)-(5) [pixels] (paper: 3 and 6).
    average_half_window:
        Half-size of the Eqs. (6)-(7) averaging window [pixels]; default ``half_window``; 0
        disables the averaging.
    subpixel, zero_mean:
        Options beyond the paper, see :func:`correlate`.
    region_mask:
        Static boolean mask, image shape, True where vectors are wanted (e.g. inside the cell).
    min_std:
        Low-texture mask: zones whose gray-level standard deviation is below this [8-bit gray
        levels; 16-bit frames are scaled to 0-255] are invalid (pixels outside the grains, the
        empty cell); ``None`` = paper (only textureless zones).
    outlier_threshold:
        If set, the normalised median test (threshold, eps = 0.1 px) runs on the raw displacement
        and flagged pixels get zero weight in Eqs. (6)-(7).
    stride:
        Output every ``stride``-th pixel of the dense field (the spacing becomes
        ``stride * pixel_size``).
    time:
        Time of the first frame [s].
    origin:
        Cell coordinates [m] of the frame's bottom-left corner.
    """
    img1 = np.asarray(img1)
    img2 = np.asarray(img2)
    if img1.ndim != 2 or img2.ndim != 2:
        raise ValueError(f"CIV needs 2-D gray frames, got shapes {img1.shape} and {img2.shape}")
    if img1.shape != img2.shape:
        raise ValueError(f"frames differ in shape: {img1.shape} and {img2.shape}")
    cam = Camera(pixel_size, fps, img1.shape, origin)
    res = correlate(img1, img2, half_window, search, subpixel=subpixel, zero_mean=zero_mean)
    m = res.margin
    ny, nx = img1.shape
    inner = (slice(m, ny - m), slice(m, nx - m))
    valid = res.valid.copy()
    if region_mask is not None:
        rm = np.asarray(region_mask, dtype=bool)
        if rm.shape != img1.shape:
            raise ValueError(f"region_mask shape {rm.shape} differs from the frames' {img1.shape}")
        valid &= rm[inner]
    if min_std is not None:
        valid &= _window_std(to_float_frame(img1), res.half_window)[inner] >= min_std
    if outlier_threshold is not None:
        valid &= ~normalized_median_test(res.drow, res.dcol, valid, threshold=outlier_threshold)
    ah = half_window if average_half_window is None else int(average_half_window)
    if ah > 0:
        dr, dc, _ = weighted_average(res.drow, res.dcol, res.cmax, valid, ah)
        ok = valid & np.isfinite(dr)
    else:
        dr, dc, ok = res.drow.copy(), res.dcol.copy(), valid.copy()
    dr[~ok] = np.nan
    dc[~ok] = np.nan
    rows = np.arange(m, ny - m)
    cols = np.arange(m, nx - m)
    sel = (slice(None, None, stride), slice(None, None, stride))
    rows, cols = rows[::stride], cols[::stride]
    ux, uy = cam.velocity(dr[sel], dc[sel], frame_gap)
    # flip rows so that y increases with the index (origin bottom-left)
    flip = (slice(None, None, -1), slice(None))
    ds = xr.Dataset(
        {
            "ux": (("time", "y", "x"), ux[flip][None]),
            "uy": (("time", "y", "x"), uy[flip][None]),
            "quality": (("time", "y", "x"), res.cmax[sel][flip][None]),
            "mask": (("time", "y", "x"), ok[sel][flip][None]),
        },
        coords={
            "time": ("time", [float(time)]),
            "y": ("y", cam.y_of_row(rows)[::-1]),
            "x": ("x", cam.x_of_col(cols)),
        },
    )
    _annotate(
        ds,
        cam,
        frame_gap,
        half_window,
        search,
        ah,
        subpixel,
        zero_mean,
        stride,
        min_std,
        outlier_threshold,
    )
    return ds


def _window_std(img: np.ndarray, half: int) -> np.ndarray:
    """Gray-level standard deviation of the ``(2 half + 1)^2`` zone [gray levels]."""
    n = (2 * half + 1) ** 2
    f = img.astype(np.float64)
    s = _box_sum(f, half)
    q = _box_sum(f * f, half)
    return np.sqrt(np.maximum(q / n - (s / n) ** 2, 0.0))


def _annotate(ds, cam, frame_gap, half, search, ah, subpixel, zero_mean, stride, min_std, outl):
    ds["ux"].attrs = {"units": "m/s", "long_name": "CIV velocity, x component"}
    ds["uy"].attrs = {"units": "m/s", "long_name": "CIV velocity, y component (up)"}
    ds["quality"].attrs = {"units": "1", "long_name": "maximum correlation C_max (Eq. 5)"}
    ds["mask"].attrs = {"long_name": "valid vector (True) / masked or invalid (False)"}
    ds["time"].attrs = {"units": "s", "long_name": "time of the first frame of the pair"}
    ds["x"].attrs = {"units": "m", "long_name": "x (cell coordinates)"}
    ds["y"].attrs = {"units": "m", "long_name": "y (cell coordinates, up)"}
    ds.attrs.update(
        source="civ",
        spacing=float(stride * cam.pixel_size),
        pixel_size=float(cam.pixel_size),
        fps=float(cam.fps),
        frame_gap=int(frame_gap),
        dt=float(frame_gap / cam.fps),
        half_window=int(half),
        search=int(search),
        average_half_window=int(ah),
        subpixel=int(bool(subpixel)),
        zero_mean=int(bool(zero_mean)),
        stride=int(stride),
        min_std=float(min_std) if min_std is not None else -1.0,
        outlier_threshold=float(outl) if outl is not None else -1.0,
        method="Niebling et al. PRE 82, 011301 (2010), Sec. II, Eqs. 1-7",
    )


def civ_sequence(
    frames: Sequence[np.ndarray],
    pixel_size: float,
    fps: float,
    *,
    pairs: Iterable[tuple[int, int]] | None = None,
    stride: int = 1,
    gap: int = 1,
    t0: float = 0.0,
    **options: object,
) -> xr.Dataset:
    """CIV of frame pairs ``(k, k + gap)``, ``k = 0, stride, ...`` (or ``pairs``), in memory.

    ``frames`` is any indexable sequence of gray frames (a list, an array ``(n, rows, cols)``, or a
    :class:`~grainfall.io.images.FrameSequence`); ``options`` go to :func:`civ_pair` (whose
    ``stride`` is named ``grid_stride`` here). Time of pair ``(k, k')`` is ``t0 + k / fps``.
    """
    from grainfall.io.images import frame_pairs

    if pairs is None:
        pairs = frame_pairs(len(frames), stride=stride, gap=gap)
    grid_stride = int(options.pop("grid_stride", 1))
    out = []
    for k, k2 in pairs:
        out.append(
            civ_pair(
                frames[k],
                frames[k2],
                pixel_size,
                fps,
                frame_gap=k2 - k,
                time=t0 + k / fps,
                stride=grid_stride,
                **options,
            )
        )
    if not out:
        raise ValueError("no frame pairs to process")
    return _concat(out)


def _concat(parts: list[xr.Dataset]) -> xr.Dataset:
    ds = xr.concat(parts, dim="time", combine_attrs="override")
    return ds


# =============================================================================================
# Batch: incremental, failure-tolerant
# =============================================================================================
@dataclass
class BatchReport:
    """What a batch did: pairs done, pairs failed (with the error), where results are."""

    done: list[tuple[int, int]]
    failed: list[dict]
    out: Path
    dataset: Path | None
    seconds: float

    def to_json(self) -> str:
        d = {
            "done": [list(p) for p in self.done],
            "failed": self.failed,
            "out": str(self.out),
            "dataset": str(self.dataset) if self.dataset else None,
            "seconds": self.seconds,
        }
        return json.dumps(d, indent=2)


def civ_batch(
    frames,
    pixel_size: float,
    fps: float,
    out: str | os.PathLike,
    *,
    pairs: Iterable[tuple[int, int]] | None = None,
    stride: int = 1,
    gap: int = 1,
    t0: float = 0.0,
    on_error: str = "skip",
    fmt: str = "nc",
    progress: bool = False,
    **options: object,
) -> BatchReport:
    """CIV of many pairs, writing every pair as soon as it is done; never loses finished work.

    Each pair is written to ``OUT/pairs/pair_KKKKK_KKKKK.nc`` (temp file + rename) as it finishes;
    at the end (also after an error or Ctrl-C) the finished pairs are combined into ``OUT/civ.nc``
    (or ``OUT/civ.zarr`` with ``fmt="zarr"``) and ``OUT/report.json`` lists done and failed pairs.
    Pairs already in ``OUT/pairs`` are not recomputed (a batch can be resumed).

    Parameters
    ----------
    frames:
        A :class:`~grainfall.io.images.FrameSequence` (or any indexable of frames).
    on_error:
        ``"skip"``: a pair whose frames cannot be read (:class:`ImageError`) or processed is
        reported in ``report.json`` and skipped; ``"raise"``: the results so far are combined and
        saved, then the error is re-raised.
    options:
        Passed to :func:`civ_pair` (``grid_stride`` is its ``stride``).
    """
    from grainfall.io.images import frame_pairs

    if on_error not in ("skip", "raise"):
        raise ValueError("on_error must be 'skip' or 'raise'")
    outdir = Path(out)
    pair_dir = outdir / "pairs"
    pair_dir.mkdir(parents=True, exist_ok=True)
    if pairs is None:
        pairs = frame_pairs(len(frames), stride=stride, gap=gap)
    pairs = list(pairs)
    grid_stride = int(options.pop("grid_stride", 1))
    done: list[tuple[int, int]] = []
    failed: list[dict] = []
    start = _time.perf_counter()
    signature = json.dumps(
        {"pixel_size": pixel_size, "fps": fps, "grid_stride": grid_stride, **options},
        sort_keys=True,
        default=str,
    )
    ref = getattr(frames, "ref", None)

    def record(pair: tuple[int, int] | None, err: BaseException) -> None:
        names = [str(ref(k)) for k in pair] if (ref and pair) else None
        failed.append(
            {
                "pair": list(pair) if pair else None,
                "frames": names,
                "error": "".join(traceback.format_exception_only(err)).strip(),
                "type": type(err).__name__,
            }
        )

    error: BaseException | None = None
    current: tuple[int, int] | None = None
    try:
        for n, (k, k2) in enumerate(pairs):
            current = (k, k2)
            path = pair_dir / f"pair_{k:05d}_{k2:05d}.nc"
            if path.exists() and _pair_signature(path) == signature:
                done.append(current)
                continue
            try:
                ds = civ_pair(
                    frames[k],
                    frames[k2],
                    pixel_size,
                    fps,
                    frame_gap=k2 - k,
                    time=t0 + k / fps,
                    stride=grid_stride,
                    **options,
                )
            except Exception as err:  # noqa: BLE001 - reported per pair
                if on_error == "raise":
                    raise
                record(current, err)
                continue
            ds.attrs["frames"] = json.dumps([k, k2])
            ds.attrs["options"] = signature
            tmp = path.with_suffix(".tmp")
            ds.to_netcdf(tmp, engine="h5netcdf")
            os.replace(tmp, path)
            done.append(current)
            if progress:
                print(f"pair {n + 1}/{len(pairs)} ({k}, {k2}) done", flush=True)
        current = None
    except BaseException as err:  # also KeyboardInterrupt: save what is done, report, re-raise
        error = err
        record(current, err)
    finally:
        dataset = _combine_pairs(pair_dir, outdir, fmt, done)
        report = BatchReport(done, failed, outdir, dataset, _time.perf_counter() - start)
        (outdir / "report.json").write_text(report.to_json())
    if error is not None:
        raise error
    return report


def _pair_signature(path: Path) -> str | None:
    try:
        with xr.open_dataset(path, engine="h5netcdf") as d:
            return d.attrs.get("options")
    except Exception:  # noqa: BLE001 - a broken partial file is simply recomputed
        return None


def _combine_pairs(
    pair_dir: Path, outdir: Path, fmt: str, done: list[tuple[int, int]]
) -> Path | None:
    files = [pair_dir / f"pair_{k:05d}_{k2:05d}.nc" for k, k2 in sorted(done)]
    files = [f for f in files if f.exists()]
    if not files:
        return None
    parts = []
    for f in files:
        with xr.open_dataset(f, engine="h5netcdf") as d:
            parts.append(d.load())
    ds = _concat(parts)
    ds.attrs.pop("frames", None)
    ds.attrs.pop("options", None)
    ds["frame_pair"] = (("time", "pair"), np.array(sorted(done))[: ds.sizes["time"]])
    if fmt == "zarr":
        target = outdir / "civ.zarr"
        ds.to_zarr(target, mode="w")
    else:
        target = outdir / "civ.nc"
        tmp = target.with_suffix(".tmp")
        ds.to_netcdf(tmp, engine="h5netcdf")
        os.replace(tmp, target)
    return target


def set_threads(n: int | None) -> None:
    """Use ``n`` Numba threads for the CIV kernels (None or 0: all cores)."""
    numba.set_num_threads(n or numba.config.NUMBA_NUM_THREADS)


# =============================================================================================
# The CIV test (Figs. 3-4): CIV on rendered simulation frames vs the simulation itself
# =============================================================================================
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
    params: dict

    def summary(self) -> dict:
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
    snap_a,
    snap_b,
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
    c1 = _box_sum(cw, i)
    with np.errstate(invalid="ignore", divide="ignore"):
        u1 = _box_sum(cw * ux, i) / c1
        v1 = _box_sum(cw * uy, i) / c1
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
    snap_a,
    snap_b,
    *,
    dt: float | None = None,
    cell: tuple[float, float] | None = None,
    camera: Camera | None = None,
    pixel_size: float = 1e-4,
    frame_shape: tuple[int, int] | None = None,
    half_window: int = PAPER_HALF_WINDOW,
    search: int = PAPER_SEARCH,
    subpixel: bool | str = False,
    zero_mean: bool = False,
    stride: int = 1,
    velocity: str = "mean",
    displacement_range: tuple[float, float] = (0.9, 3.2),
    render_options: dict | None = None,
    bins: int = 41,
    **civ_options,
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
    ah = civ_options.get("average_half_window")
    us, vs, cov = simulation_field(ga, gb, camera, half_window, ah, search, velocity)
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
        "half_window": half_window,
        "search": search,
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


def civ_test_run(run, time: float | None = None, **options) -> CivTestResult:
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
