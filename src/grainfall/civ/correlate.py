"""Stage 1 of CIV: the correlation search, Eqs. (1)-(5) of Niebling et al., PRE 82, 011301 (2010).

For two gray frames ``s1`` (t) and ``s2`` (t + dt) and every pixel ``(x, y)``: the normalised
gray-level cross correlation of the ``(2i+1)^2`` zone around ``(x, y)`` in ``s1`` with the zone
around ``(x + dx, y + dy)`` in ``s2``, Eqs. (1)-(4)::

    C(x, y, dx, dy) = <s1(x, y) s2(x+dx, y+dy)>_i
                      / sqrt(<s1(x, y) s1(x, y)>_i <s2(x+dx, y+dy) s2(x+dx, y+dy)>_i)

``<.>_i`` being the sum over the zone, Eq. (2); then the integer shift maximising ``C`` over
``|dx|, |dy| <= l`` and its ``C_max``, Eq. (5). Beyond the paper: sub-pixel peak fits, zero-mean
correlation.

Implementation: Numba kernels over tiles of rows and columns; for every integer shift the zone
sums of ``s1 * s2_shifted`` are running (separable box) sums, the correlation map of that shift is
formed and compared with the running maximum. No per-pixel Python loops, no correlation volume in
memory. Pixel units, row 0 at the top of the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from grainfall.civ.options import PAPER_HALF_WINDOW, PAPER_SEARCH, SUBPIXEL_METHODS
from grainfall.io.images import to_float_frame

__all__ = ["CorrelationResult", "correlate", "box_sum"]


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
    if subpixel and subpixel not in SUBPIXEL_METHODS:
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
        _subpixel(nbhd, SUBPIXEL_METHODS[subpixel], _QUADFIT, drow, dcol, fr, fc)
        drow_f, dcol_f = fr, fc
    else:
        drow_f, dcol_f = drow.astype(np.float64), dcol.astype(np.float64)
    cmax = np.where(valid, best_c, 0.0).astype(np.float64)
    return CorrelationResult(drow_f, dcol_f, cmax, valid, margin, half, search)


def box_sum(f: np.ndarray, half: int) -> np.ndarray:
    """``<f>_half``, Eq. (2): the sum of ``f`` over the ``(2 half + 1)^2`` window around each pixel
    (``half`` in pixels), truncated at the edges; float64, in the units of ``f``."""
    f = np.ascontiguousarray(f, dtype=np.float64)
    out = np.empty(f.shape)
    _box_sum_nb(f, int(half), out)
    return out
