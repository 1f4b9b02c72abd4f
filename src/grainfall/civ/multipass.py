"""Multi-pass CIV with window deformation (beyond Niebling et al., PRE 82, 011301, 2010).

Pass 1 is the paper's method (Eqs. 1-7, :mod:`~grainfall.civ.correlate` and
:mod:`~grainfall.civ.average`), or its sub-pixel variant, with the normalised median test
(threshold ``outlier_threshold``, default 2). Each later pass

1. deforms both frames symmetrically with the current field (half the displacement each way,
   cubic B-splines, :mod:`~grainfall.civ.deform`), so that the zones of the two frames see the
   same grains, sheared and rotated as the flow sheared and rotated them;
2. correlates the deformed frames again: zero-mean normalised correlation of ``(2i+1)^2`` zones
   (``i`` of the pass) at the shifts ``|dx|, |dy| <= r`` around zero (``r = refine_search``),
   symmetric in the shift (the mean of the zone at x in frame 1 with the zone at x + s in frame
   2 and of the zone at x - s with the zone at x: for equal frames the peak is exactly at zero);
   the maximum over ``|dx|, |dy| <= r - 1``, its sub-pixel position from the least-squares 2-D
   quadratic through the 3 x 3 correlations around it;
3. adds that correction to the predictor averaged over the zone (what the zones measured the
   residual of: the predictor's detail below the zone size is not seen, so it is not kept -- this
   keeps the passes stable), runs the normalised median test (outliers get no weight) and smooths
   lightly: the correlation-weighted average of Eqs. (6)-(7) over ``smooth_half_window``.

The field stays dense: one vector per pixel of the paper's grid. Passes 2 and later work with the
displacement of the grains that are at a pixel half-way between the frames (the symmetric
deformation measures that one; pass 1's field is taken as the first such predictor, the next pass
corrects the difference); the result is given, like the paper's, at the grains' positions in the
first frame (:func:`~grainfall.civ.deform.resample_field`). The rms change of the field by every
pass is recorded; the passes stop early when it falls below ``tolerance``. At the fixed point the
field is the true one averaged over the last zone and the smoothing window -- no peak locking, no
shear bias.

The correlation of the later passes is :mod:`~grainfall.civ.residual`; the smoothing, the update
and the filling of the predictor are Numba kernels here. Pixel units, row 0 at the top of the
image.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from grainfall.civ.average import weighted_average
from grainfall.civ.correlate import correlate
from grainfall.civ.deform import _fill_nb, deform_pair, resample_field, spline_coefficients
from grainfall.civ.options import CivOptions
from grainfall.civ.residual import residual_correlation
from grainfall.civ.validate import _median_test_3x3, normalized_median_test
from grainfall.io.images import to_float_frame

__all__ = ["MultipassResult", "multipass", "DEFAULT_OUTLIER_THRESHOLD"]

#: Threshold of the normalised median test between passes when ``outlier_threshold`` is None.
DEFAULT_OUTLIER_THRESHOLD = 2.0
MEDIAN_EPS = 0.1  #: the median test's acceptable fluctuation [pixels] (Westerweel & Scarano 2005)


@njit(parallel=True, fastmath=True, cache=True)
def _smooth_nb(dr, dc, q, ok, half, band, out_r, out_c):
    """The correlation-weighted average of Eqs. (6)-(7) (``w = 1/(3 - 2 q)``, zero weight where
    not ``ok``, windows of ``(2 half + 1)^2`` truncated at the edges; a 1 x 1 ``q``: uniform
    weights) over bands of rows, running sums down the columns; NaN where the window holds no
    weight. :func:`~grainfall.civ.average.weighted_average` in one sweep."""
    ny, nx = dr.shape
    uniform = q.shape[0] == 1 and q.shape[1] == 1
    nband = (ny + band - 1) // band
    for ib in prange(nband):
        ra = ib * band
        rb = min(ra + band, ny)
        ea = max(ra - half, 0)
        eb = min(rb + half, ny)
        hw = np.empty((eb - ea, nx), np.float32)
        hr = np.empty((eb - ea, nx), np.float32)
        hc = np.empty((eb - ea, nx), np.float32)
        w = np.zeros(nx + 2 * half, np.float32)  # zero-padded row of weights, w * dr, w * dc
        wr = np.zeros(nx + 2 * half, np.float32)
        wc = np.zeros(nx + 2 * half, np.float32)
        for r in range(ea, eb):
            for c in range(nx):
                good = ok[r, c]
                wt = 1.0 if uniform else 1.0 / (3.0 - 2.0 * q[r, c])
                wt = wt if good else 0.0
                w[c + half] = wt
                wr[c + half] = wt * dr[r, c] if good else 0.0
                wc[c + half] = wt * dc[r, c] if good else 0.0
            k = r - ea
            h_w = hw[k]
            h_r = hr[k]
            h_c = hc[k]
            for c in range(nx):
                h_w[c] = w[c]
                h_r[c] = wr[c]
                h_c[c] = wc[c]
            for t in range(1, 2 * half + 1):
                pw = w[t : t + nx]
                pr = wr[t : t + nx]
                pc = wc[t : t + nx]
                for c in range(nx):
                    h_w[c] += pw[c]
                    h_r[c] += pr[c]
                    h_c[c] += pc[c]
        sw = np.zeros(nx)
        sr = np.zeros(nx)
        sc = np.zeros(nx)
        for p in range(max(ra - half, 0), min(ra + half, ny)):  # rows above the first output
            k = p - ea
            for c in range(nx):
                sw[c] += hw[k, c]
                sr[c] += hr[k, c]
                sc[c] += hc[k, c]
        for r in range(ra, rb):
            if r + half < ny:
                k = r + half - ea
                for c in range(nx):
                    sw[c] += hw[k, c]
                    sr[c] += hr[k, c]
                    sc[c] += hc[k, c]
            if r - half - 1 >= 0 and r - half - 1 >= ea:
                k = r - half - 1 - ea
                for c in range(nx):
                    sw[c] -= hw[k, c]
                    sr[c] -= hr[k, c]
                    sc[c] -= hc[k, c]
            o_r = out_r[r]
            o_c = out_c[r]
            for c in range(nx):
                has = sw[c] > 1e-9
                o_r[c] = sr[c] / sw[c] if has else np.nan
                o_c[c] = sc[c] / sw[c] if has else np.nan


@dataclass
class MultipassResult:
    """Dense multi-pass CIV result on the paper's interior grid (row 0 at the top).

    Attributes
    ----------
    drow, dcol:
        Displacement of the grains at each pixel of the first frame [pixels per pair]; NaN where
        ``valid`` is False.
    cmax:
        Correlation at the maximum of the last pass (zero-mean correlation of the deformed zones
        for passes >= 2; ``C_max`` of Eq. 5 with one pass).
    valid:
        Valid vectors: texture in the zones, inside the masks, not an outlier of the last pass.
    margin:
        Pixels dropped at every edge of the frame (``i + l`` of pass 1).
    rms_corrections:
        Per pass from the second on: rms change of the field by that pass [pixels].
    half_windows:
        ``i`` of every pass run [pixels].
    """

    drow: np.ndarray
    dcol: np.ndarray
    cmax: np.ndarray
    valid: np.ndarray
    margin: int
    rms_corrections: list[float] = field(default_factory=list)
    half_windows: list[int] = field(default_factory=list)


@njit(cache=True)
def _rms_change(ar, ac, br, bc, ok):
    """rms of ``(ar - br, ac - bc)`` over ``ok`` [pixels] (0 if none)."""
    s = 0.0
    n = 0
    for i in range(ar.shape[0]):
        for j in range(ar.shape[1]):
            if ok[i, j]:
                s += (ar[i, j] - br[i, j]) ** 2 + (ac[i, j] - bc[i, j]) ** 2
                n += 1
    return np.sqrt(s / n) if n else 0.0


@njit(cache=True)
def _whole_frame_nb(dr, dc, ok, m, reach, fr, fc):
    """:func:`_whole_frame` into the frame-size arrays ``fr``, ``fc``."""
    nr, nc = dr.shape
    ny, nx = fr.shape
    good = np.empty((nr, nc), np.bool_)
    n_bad = 0
    for i in range(nr):
        for j in range(nc):
            g = ok[i, j] and np.isfinite(dr[i, j]) and np.isfinite(dc[i, j])
            good[i, j] = g
            fr[i + m, j + m] = dr[i, j] if g else 0.0
            fc[i + m, j + m] = dc[i, j] if g else 0.0
            n_bad += 0 if g else 1
    if n_bad == nr * nc:  # nothing valid: a zero field
        fr[:] = 0.0
        fc[:] = 0.0
        return
    if n_bad:
        rows = np.empty(n_bad, np.int64)
        cols = np.empty(n_bad, np.int64)
        t = 0
        for i in range(nr):
            for j in range(nc):
                if not good[i, j]:
                    rows[t] = i
                    cols[t] = j
                    t += 1
        ir = fr[m : ny - m, m : nx - m]
        ic = fc[m : ny - m, m : nx - m]
        if _fill_nb(ir, ic, good, rows, cols, reach):  # far from valid vectors: the median
            med_r = np.median(ir.ravel()[good.ravel()])
            med_c = np.median(ic.ravel()[good.ravel()])
            for i in range(nr):
                for j in range(nc):
                    if not good[i, j]:
                        ir[i, j] = med_r
                        ic[i, j] = med_c
    for f in (fr, fc):
        for i in range(m):
            for j in range(m, nx - m):
                f[i, j] = f[m, j]
                f[ny - 1 - i, j] = f[ny - 1 - m, j]
        for i in range(ny):
            for j in range(m):
                f[i, j] = f[i, m]
                f[i, nx - 1 - j] = f[i, nx - 1 - m]


def _whole_frame(
    dr: np.ndarray, dc: np.ndarray, ok: np.ndarray, m: int, reach: int
) -> tuple[np.ndarray, np.ndarray]:
    """A field of the interior grid on the whole frame [pixels]: invalid vectors filled from their
    valid neighbours up to ``reach`` pixels away, the others with the median of the field
    (:func:`~grainfall.civ.deform.fill_invalid`), the margin of ``m`` pixels by the nearest edge
    vector."""
    ny, nx = dr.shape[0] + 2 * m, dr.shape[1] + 2 * m
    fr, fc = np.empty((ny, nx)), np.empty((ny, nx))
    _whole_frame_nb(dr, dc, np.ascontiguousarray(ok), int(m), int(reach), fr, fc)
    return fr, fc


@njit(parallel=True, cache=True)
def _update_nb(fr, fc, wr, wc, rr, rc, q, mask, ok, cprev, m, box, new_r, new_c, got, qn):
    """One pass's new field on the interior grid (offset ``m`` in the frame): where the residual
    was measured (inside ``mask``), the zone average of the predictor ``(wr, wc)`` plus the
    residual ``(rr, rc)``, with its correlation ``q``; outside ``box`` (zones too large for the
    margin) the previous vector, validity ``ok`` and correlation ``cprev``; elsewhere invalid."""
    nr, nc = new_r.shape
    for i in prange(nr):
        r = i + m
        inside = box[0] <= r < box[1]
        for j in range(nc):
            c = j + m
            if mask[i, j] and np.isfinite(rr[r, c]):
                new_r[i, j] = wr[r, c] + rr[r, c]
                new_c[i, j] = wc[r, c] + rc[r, c]
                got[i, j] = True
                qn[i, j] = q[r, c]
            else:
                new_r[i, j] = fr[r, c]
                new_c[i, j] = fc[r, c]
                keep = not (inside and box[2] <= c < box[3])
                got[i, j] = keep and ok[i, j]
                qn[i, j] = cprev[i, j] if got[i, j] else 0.0


def multipass(
    img1: np.ndarray, img2: np.ndarray, options: CivOptions, base_valid: np.ndarray | None = None
) -> MultipassResult:
    """Dense multi-pass CIV of a frame pair with the settings ``options`` (module docstring).

    ``img1``, ``img2``: the gray frames (as for :func:`~grainfall.civ.correlate.correlate`);
    ``base_valid``: the masks on the interior grid (True = wanted), or None. With
    ``options.passes == 1`` this is pass 1 alone (the paper's method, or the sub-pixel variant).
    """
    o = options
    windows = o.half_windows
    h1 = windows[0]
    res = correlate(img1, img2, h1, o.search, subpixel=o.subpixel, zero_mean=o.zero_mean)
    m = res.margin
    ny, nx = img1.shape
    valid = res.valid.copy()
    if base_valid is not None:
        valid &= base_valid
    mask = valid.copy()  # the masks; the texture of the later passes' zones is checked there
    threshold = o.outlier_threshold
    if threshold is None and o.passes > 1:
        threshold = DEFAULT_OUTLIER_THRESHOLD
    if threshold is not None:
        valid &= ~normalized_median_test(res.drow, res.dcol, valid, threshold=threshold)
    ah = o.average_window
    if ah > 0:
        dr, dc, _ = weighted_average(res.drow, res.dcol, res.cmax, valid, ah)
        ok = valid & np.isfinite(dr)
    else:
        dr, dc, ok = res.drow.copy(), res.dcol.copy(), valid.copy()
    out = MultipassResult(dr, dc, res.cmax, ok, m, [], [h1])
    if o.passes == 1:
        return out

    # the predictor on the whole frame, taken as the half-way field (pass 2 corrects that)
    inner = (slice(m, ny - m), slice(m, nx - m))
    reach = max(windows) + 2 * o.refine_search + 2
    fr, fc = _whole_frame(dr, dc, ok, m, reach)
    coef1 = spline_coefficients(to_float_frame(img1))
    coef2 = spline_coefficients(to_float_frame(img2))
    box = np.array([m, ny - m, m, nx - m], np.int64)
    shape = dr.shape
    cmax = res.cmax
    uniform = np.ones((1, 1))  # a 1 x 1 weight array: uniform weights
    every = np.ones((ny, nx), bool)
    wr, wc = np.empty((ny, nx)), np.empty((ny, nx))
    new_r, new_c, qn = np.empty(shape), np.empty(shape), np.empty(shape)
    got = np.empty(shape, bool)
    score = np.empty(shape)
    for k in range(1, o.passes):
        half = windows[k]
        a, b = deform_pair(coef1, coef2, fr, fc)
        rr, rc, q = residual_correlation(a, b, half, o.refine_search, tuple(box))
        # the zones measured the residual of the predictor averaged over them: add it to that
        # average (the predictor's detail below the zone size is not seen, hence not kept)
        _smooth_nb(fr, fc, uniform, every, half, 16, wr, wc)
        _update_nb(fr, fc, wr, wc, rr, rc, q, mask, ok, cmax, m, box, new_r, new_c, got, qn)
        _median_test_3x3(new_r, new_c, got, MEDIAN_EPS, score)
        good = got & (score <= threshold)
        if o.smooth_half_window > 0:
            sm_r, sm_c = np.empty(shape), np.empty(shape)
            _smooth_nb(new_r, new_c, qn, good, o.smooth_half_window, 16, sm_r, sm_c)
            ok = good & np.isfinite(sm_r)
        else:
            sm_r, sm_c, ok = new_r.copy(), new_c.copy(), good
        out.rms_corrections.append(float(_rms_change(sm_r, sm_c, fr[inner], fc[inner], ok)))
        out.half_windows.append(half)
        cmax = qn.copy()
        fr, fc = _whole_frame(sm_r, sm_c, ok, m, reach)
        if o.tolerance is not None and out.rms_corrections[-1] < o.tolerance:
            break
    # back to the grains' positions in the first frame (the grid of the paper's method)
    fr, fc = resample_field(fr, fc, 1.0)
    dr, dc = fr[inner].copy(), fc[inner].copy()
    dr[~ok] = np.nan
    dc[~ok] = np.nan
    out.drow, out.dcol, out.cmax, out.valid = dr, dc, cmax, ok
    return out
