"""The flux-form operator of the pressure equations (Eqs. 14 and 21) on the cell-centred grid.

Every fluid solve is a symmetric M-matrix system on the ``(ny, nx)`` cell-centred grid::

    (A x)_c = m_c x_c + sum_{faces f of c} T_f (x_c - x_nb(f)) = b_c

with face transmissibilities ``T_f >= 0`` (``tx`` on the ``nx + 1`` vertical faces of each row,
``ty`` on the ``ny + 1`` horizontal faces of each column; wall faces carry 0, which is the no-flux
condition) and a non-negative diagonal ``m`` (0 for the incompressible Eq. 21; ``phi V / dt`` for
the gas, Eq. 14). Here: the compiled product ``A x`` (used by the solver of :mod:`.multigrid` on
every level) and two reference forms for tests and benchmarks, :func:`apply_operator` and the
sparse matrix :func:`assemble_csr`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["apply_operator", "assemble_csr"]


@njit(cache=True, inline="always", error_model="numpy")
def _ax_row(j, nx, ny, x, m, tx, ty, oc, ox, oy, out, ob):
    """out[ob + j*nx + i] = (A x) for the cells of row j."""
    row = oc + j * nx
    rtx = ox + j * (nx + 1)
    for i in range(nx):
        c = row + i
        xc = x[c]
        s = m[c] * xc
        t = tx[rtx + i]
        if t != 0.0:
            s += t * (xc - x[c - 1])
        t = tx[rtx + i + 1]
        if t != 0.0:
            s += t * (xc - x[c + 1])
        t = ty[oy + j * nx + i]
        if t != 0.0:
            s += t * (xc - x[c - nx])
        t = ty[oy + (j + 1) * nx + i]
        if t != 0.0:
            s += t * (xc - x[c + nx])
        out[ob + j * nx + i] = s


@njit(cache=True, error_model="numpy")
def _ax(nx, ny, x, m, tx, ty, oc, ox, oy, out, ob):
    """out[ob:ob + nx*ny] = A x on the level at offsets (oc, ox, oy)."""
    for j in range(ny):
        _ax_row(j, nx, ny, x, m, tx, ty, oc, ox, oy, out, ob)


def apply_operator(
    tx: np.ndarray, ty: np.ndarray, m: np.ndarray | None, x: np.ndarray
) -> np.ndarray:
    """``A x`` for the flux-form operator of this module (``(ny, nx)`` in, out)."""
    ny, nx = x.shape
    TX = np.ascontiguousarray(tx, dtype=float).copy()
    TY = np.ascontiguousarray(ty, dtype=float).copy()
    TX[:, 0] = TX[:, nx] = 0.0
    TY[0, :] = TY[ny, :] = 0.0
    M = np.zeros(nx * ny) if m is None else np.ascontiguousarray(m, dtype=float).ravel()
    out = np.empty(nx * ny)
    _ax(
        nx,
        ny,
        np.ascontiguousarray(x, dtype=float).ravel(),
        M,
        TX.ravel(),
        TY.ravel(),
        0,
        0,
        0,
        out,
        0,
    )
    return out.reshape(ny, nx)


def assemble_csr(tx: np.ndarray, ty: np.ndarray, m: np.ndarray | None):
    """The operator as a ``scipy.sparse.csr_matrix`` (row/column ``j * nx + i``)."""
    import scipy.sparse as sp

    ny, nxp1 = tx.shape
    nx = nxp1 - 1
    n = nx * ny
    idx = np.arange(n).reshape(ny, nx)
    rows, cols, vals = [], [], []
    diag = np.zeros((ny, nx)) if m is None else np.array(m, dtype=float)
    # x faces
    t = np.asarray(tx, dtype=float)[:, 1:nx]
    a, b = idx[:, :-1].ravel(), idx[:, 1:].ravel()
    tv = t.ravel()
    rows += [a, b]
    cols += [b, a]
    vals += [-tv, -tv]
    diag[:, :-1] += t
    diag[:, 1:] += t
    t = np.asarray(ty, dtype=float)[1:ny, :]
    a, b = idx[:-1, :].ravel(), idx[1:, :].ravel()
    tv = t.ravel()
    rows += [a, b]
    cols += [b, a]
    vals += [-tv, -tv]
    diag[:-1, :] += t
    diag[1:, :] += t
    rows.append(idx.ravel())
    cols.append(idx.ravel())
    vals.append(diag.ravel())
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
