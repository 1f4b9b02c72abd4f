"""The correlation of the later passes of multi-pass CIV (:mod:`~grainfall.civ.multipass`).

On frames deformed with the current field (:mod:`~grainfall.civ.deform`) the displacement left is
small: zero-mean normalised correlation (Eqs. 3-4 with zone means subtracted) of ``(2i+1)^2``
zones at the shifts ``|dx|, |dy| <= r`` around zero, symmetric in the shift, the maximum over
``|dx|, |dy| <= r - 1`` and the least-squares 2-D quadratic through the 3 x 3 correlations around
it. Numba kernels over tiles of rows and columns in the house style of
:mod:`~grainfall.civ.correlate` (separable box sums of the products for every shift, a small
buffer of the correlations per tile). Pixel units, row 0 at the top of the image.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["residual_correlation"]


@njit(parallel=True, fastmath=True, cache=True)
def _zone_stats(img, half, band, inv, mean):
    """Zone mean ``m = <s>_i / (2i+1)^2`` and ``1 / sqrt(<(s - m)^2>_i)`` of a float32 frame (the
    zero-mean normalisation of Eqs. 3-4; :func:`~grainfall.civ.correlate._window_stats` with
    ``zero_mean``), over bands of rows, sums in float64; both 0 where the zone leaves the frame or
    has (numerically) no energy."""
    ny, nx = img.shape
    nh = 2 * half + 1
    n = nh * nh
    nband = (ny + band - 1) // band
    for ib in prange(nband):
        ra = ib * band
        rb = min(ra + band, ny)
        for r in range(ra, rb):
            for c in range(nx):
                inv[r, c] = 0.0
                mean[r, c] = 0.0
        lo = max(ra, half)
        hi = min(rb, ny - half)
        if hi <= lo or nx <= 2 * half:
            continue
        nc = nx - 2 * half
        hs = np.empty((hi - lo + 2 * half, nc))
        hq = np.empty((hi - lo + 2 * half, nc))
        for q in range(hi - lo + 2 * half):
            row = img[lo - half + q]
            sr = hs[q]
            qr = hq[q]
            for j in range(nc):
                v = float(row[j])
                sr[j] = v
                qr[j] = v * v
            for t in range(1, nh):
                for j in range(nc):
                    v = float(row[j + t])
                    sr[j] += v
                    qr[j] += v * v
        acc_s = np.zeros(nc)
        acc_q = np.zeros(nc)
        for q in range(nh - 1):
            for j in range(nc):
                acc_s[j] += hs[q, j]
                acc_q[j] += hq[q, j]
        for k in range(hi - lo):
            for j in range(nc):
                acc_s[j] += hs[k + nh - 1, j]
                acc_q[j] += hq[k + nh - 1, j]
            r = lo + k
            for j in range(nc):
                m = acc_s[j] / n
                e = acc_q[j] - acc_s[j] * m
                ok = e > 1e-6 * n
                inv[r, j + half] = 1.0 / np.sqrt(e) if ok else 0.0
                mean[r, j + half] = m
            for j in range(nc):
                acc_s[j] -= hs[k, j]
                acc_q[j] -= hq[k, j]


@njit(cache=True, inline="always")
def _quadratic_peak(c00, c01, c02, c10, c11, c12, c20, c21, c22):
    """Peak (dy, dx) of the least-squares 2-D quadratic through 3 x 3 values ``c[dy+1][dx+1]``;
    the three-point parabolas along the axes (clamped to +-0.5) if it has no maximum within
    one pixel. Branch-free (selects), so that a loop over pixels vectorises."""
    left = c00 + c10 + c20
    mid_c = c01 + c11 + c21
    right = c02 + c12 + c22
    top = c00 + c01 + c02
    mid_r = c10 + c11 + c12
    bottom = c20 + c21 + c22
    bx = (right - left) / 6.0
    by = (bottom - top) / 6.0
    hxx = (left + right - 2.0 * mid_c) / 3.0  # 2 cxx
    hyy = (top + bottom - 2.0 * mid_r) / 3.0  # 2 cyy
    cxy = 0.25 * (c22 + c00 - c02 - c20)
    det = hxx * hyy - cxy * cxy
    sdet = det if det != 0.0 else 1.0
    dx = (-bx * hyy + by * cxy) / sdet
    dy = (-by * hxx + bx * cxy) / sdet
    ok = hxx < 0.0 and det > 0.0 and abs(dx) <= 1.0 and abs(dy) <= 1.0
    den_r = c01 - 2.0 * c11 + c21
    den_c = c10 - 2.0 * c11 + c12
    pr = 0.5 * (c01 - c21) / (den_r if den_r < 0.0 else -1.0)
    pc = 0.5 * (c10 - c12) / (den_c if den_c < 0.0 else -1.0)
    pr = min(max(pr, -0.5), 0.5) if den_r < 0.0 else 0.0
    pc = min(max(pc, -0.5), 0.5) if den_c < 0.0 else 0.0
    return (dy if ok else pr), (dx if ok else pc)


@njit(parallel=True, fastmath=True, cache=True)
def _residual_nb(a, b, inv1, m1, inv2, m2, half, reach, box, band, tile, out_r, out_c, out_q):
    """Sub-pixel correlation peak near zero shift, for the pixels of ``box`` (Eqs. 4-5 on
    deformed frames, symmetric in the shift).

    a, b: deformed frames (float32); inv1/m1, inv2/m2: their zone norms and means
    (:func:`~grainfall.civ.correlate._window_stats`). For a pixel x and a shift s the correlation
    is the mean of two zero-mean normalised correlations: the zone at x in ``a`` with the zone at
    x + s in ``b``, and the zone at x - s in ``a`` with the zone at x in ``b`` -- so that for two
    equal frames it is symmetric in s and its peak is at zero (a single pair of zones is not: its
    peak fit is off by up to 0.3 px on a real texture). The correlations of all shifts
    ``|dr|, |dc| <= reach`` are formed, the maximum is taken over ``|dr|, |dc| <= reach - 1``
    (ties keep the shorter shift) and the peak located by :func:`_quadratic_peak` on the 3 x 3
    correlations around it. box = (r0, r1, c0, c1): image rows and columns computed (all zones
    inside the frame). Output at those pixels: ``out_r, out_c`` [pixels], ``out_q`` the
    correlation at the integer maximum; NaN (and 0) where a zone has no texture.
    """
    keep = reach - 1
    ns = 2 * reach + 1
    nh = 2 * half + 1
    nwin = np.float32(nh * nh)
    r0, r1, c0, c1 = box[0], box[1], box[2], box[3]
    nband = (r1 - r0 + band - 1) // band
    ntile = (c1 - c0 + tile - 1) // tile
    for item in prange(nband * ntile):
        ib = item // ntile
        it = item % ntile
        ra = r0 + ib * band
        rb = min(ra + band, r1)
        ca = c0 + it * tile
        cb = min(ca + tile, c1)
        ntr = rb - ra
        ntc = cb - ca
        # the tile extended by ``reach`` on every side: the zones at x - s
        ea = ra - reach
        fa = ca - reach
        nr = ntr + 2 * reach
        nc = ntc + 2 * reach
        vol = np.empty((ns * ns, nr, nc), np.float32)
        hsum = np.empty((nr + 2 * half, nc), np.float32)
        acc = np.empty(nc, np.float32)
        prod = np.empty(nc + 2 * half, np.float32)
        for s in range(ns * ns):
            dr = s // ns - reach
            dc = s % ns - reach
            for q in range(nr + 2 * half):
                r = ea - half + q
                arow = a[r, fa - half : fa + nc + half]
                brow = b[r + dr, fa - half + dc : fa + nc + half + dc]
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
                r = ea + k
                i1 = inv1[r, fa : fa + nc]
                mm1 = m1[r, fa : fa + nc]
                i2 = inv2[r + dr, fa + dc : fa + nc + dc]
                mm2 = m2[r + dr, fa + dc : fa + nc + dc]
                vs = vol[s, k]
                for j in range(nc):
                    vs[j] = (acc[j] - nwin * mm1[j] * mm2[j]) * i1[j] * i2[j]
        # symmetric correlations of the tile's pixels
        sym = np.empty((ns * ns, ntr, ntc), np.float32)
        for s in range(ns * ns):
            dr = s // ns - reach
            dc = s % ns - reach
            for k in range(ntr):
                va = vol[s, k + reach, reach : reach + ntc]
                vb = vol[s, k + reach - dr, reach - dc : reach - dc + ntc]
                out = sym[s, k]
                for j in range(ntc):
                    out[j] = 0.5 * (va[j] + vb[j])
        if keep == 0:  # the 3 x 3 around zero: one loop over each row (vectorises)
            for k in range(ntr):
                r = ra + k
                p0, p1, p2 = sym[0, k], sym[1, k], sym[2, k]
                p3, p4, p5 = sym[3, k], sym[4, k], sym[5, k]
                p6, p7, p8 = sym[6, k], sym[7, k], sym[8, k]
                t1 = inv1[r, ca:cb]
                t2 = inv2[r, ca:cb]
                o_r = out_r[r, ca:cb]
                o_c = out_c[r, ca:cb]
                o_q = out_q[r, ca:cb]
                for j in range(ntc):
                    fr, fc = _quadratic_peak(
                        p0[j], p1[j], p2[j], p3[j], p4[j], p5[j], p6[j], p7[j], p8[j]
                    )
                    textured = t1[j] != 0.0 and t2[j] != 0.0
                    o_r[j] = fr if textured else np.nan
                    o_c[j] = fc if textured else np.nan
                    o_q[j] = p4[j] if textured else 0.0
            continue
        centre = reach * ns + reach
        best_s = np.full((ntr, ntc), centre, np.int64)
        for ring in range(1, keep + 1):  # shorter shifts first: ties keep the shorter
            for s in range(ns * ns):
                dr = s // ns - reach
                dc = s % ns - reach
                if max(abs(dr), abs(dc)) != ring:
                    continue
                for k in range(ntr):
                    for j in range(ntc):
                        if sym[s, k, j] > sym[best_s[k, j], k, j]:
                            best_s[k, j] = s
        for k in range(ntr):
            r = ra + k
            for j in range(ntc):
                c = ca + j
                bs = best_s[k, j]
                br = bs // ns - reach
                bc = bs % ns - reach
                sc = bs - ns - 1  # the 3 x 3 shifts around the best one
                fr, fc = _quadratic_peak(
                    sym[sc, k, j], sym[sc + 1, k, j], sym[sc + 2, k, j],
                    sym[sc + ns, k, j], sym[sc + ns + 1, k, j], sym[sc + ns + 2, k, j],
                    sym[sc + 2 * ns, k, j], sym[sc + 2 * ns + 1, k, j], sym[sc + 2 * ns + 2, k, j],
                )  # fmt: skip
                textured = inv1[r, c] != 0.0 and inv2[r, c] != 0.0
                out_r[r, c] = br + fr if textured else np.nan
                out_c[r, c] = bc + fc if textured else np.nan
                out_q[r, c] = sym[bs, k, j] if textured else 0.0


def residual_correlation(
    a: np.ndarray,
    b: np.ndarray,
    half_window: int,
    search: int = 1,
    box: tuple[int, int, int, int] | None = None,
    band: int = 16,
    tile: int = 128,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel displacement of ``b`` relative to ``a`` near zero shift, at every pixel.

    Zero-mean normalised correlation of ``(2i+1)^2`` zones (``i = half_window`` [pixels]),
    symmetric in the shift (:func:`_residual_nb`), at the integer shifts ``|dx|, |dy| <= search``
    [pixels, >= 1]; the maximum over ``|dx|, |dy| <= search - 1``, refined by the least-squares
    2-D quadratic through the 3 x 3 correlations around it. ``box = (r0, r1, c0, c1)``: the image
    rows and columns to compute (default, and at most: every pixel whose zones of all shifts, on
    both sides, lie in the frame: a margin of ``i + 2 search``).

    Returns ``(drow, dcol, cmax)`` of the frame shape [pixels, pixels, -]: NaN (and 0) outside
    ``box`` and where a zone has no texture.
    """
    a = np.ascontiguousarray(a, dtype=np.float32)
    b = np.ascontiguousarray(b, dtype=np.float32)
    half, reach = int(half_window), int(search)
    if half < 1 or reach < 1:
        raise ValueError(f"half_window and search must be >= 1, got {half} and {reach}")
    ny, nx = a.shape
    m = half + 2 * reach
    full = (m, ny - m, m, nx - m)
    if box is None:
        box = full
    box = (max(box[0], m), min(box[1], ny - m), max(box[2], m), min(box[3], nx - m))
    out_r = np.full(a.shape, np.nan)
    out_c = np.full(a.shape, np.nan)
    out_q = np.zeros(a.shape)
    if box[1] <= box[0] or box[3] <= box[2]:
        return out_r, out_c, out_q
    a = a - np.float32(a.mean())  # zero-mean correlation is invariant to it: float32 accuracy
    b = b - np.float32(b.mean())
    inv1, m1, inv2, m2 = (np.empty(a.shape, np.float32) for _ in range(4))
    _zone_stats(a, half, 32, inv1, m1)
    _zone_stats(b, half, 32, inv2, m2)
    args = (a, b, inv1, m1, inv2, m2, half, reach, np.array(box, np.int64), int(band), int(tile))
    _residual_nb(*args, out_r, out_c, out_q)
    return out_r, out_c, out_q
