"""Stage 2 of CIV: the correlation-weighted running average, Eqs. (6)-(7) of Niebling et al. 2010.

The displacement of Eq. (5) is averaged over running windows with the weight
``w = 1 / (3 - 2 C_max)`` (Sec. II, before Eq. 6)::

    dx_fa = <w dx>_i / <w>_i,        dy_fa = <w dy>_i / <w>_i

The text says "running square windows of linear size l" while Eqs. (6)-(7) use ``<.>_i``, the
``(2i+1)^2`` zone of Eq. (2); we follow the equations (``average_half_window = i`` by default).
Invalid pixels carry zero weight; the windows are truncated at the edges of the field.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from grainfall.civ.correlate import _box_sum_nb
from grainfall.civ.options import PAPER_HALF_WINDOW

__all__ = ["correlation_weight", "weighted_average"]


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


def correlation_weight(cmax: np.ndarray) -> np.ndarray:
    """The paper's weight ``w = 1 / (3 - 2 C_max)`` (Sec. II, before Eq. 6); 1 at C_max = 1."""
    return 1.0 / (3.0 - 2.0 * np.asarray(cmax, dtype=np.float64))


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
