"""Compiled cell-centred geometric multigrid for the pressure equations (Eqs. 14 and 21).

Problem
-------
Every fluid solve is a symmetric M-matrix system on the ``(ny, nx)`` cell-centred grid in flux
form::

    (A x)_c = m_c x_c + sum_{faces f of c} T_f (x_c - x_nb(f)) = b_c

with face transmissibilities ``T_f >= 0`` (``tx`` on the ``nx + 1`` vertical faces of each row,
``ty`` on the ``ny + 1`` horizontal faces of each column; wall faces carry 0, which is the no-flux
condition) and a non-negative diagonal ``m`` (0 for the incompressible Eq. 21: the all-Neumann
operator is singular with the constants as null space; ``phi V / dt`` for the gas, Eq. 14). The
product ``A x`` and the reference forms (:func:`apply_operator`, :func:`assemble_csr`, re-exported
here) are :mod:`.operator`.

Method
------
* Hierarchy: 2 x 2 cell agglomeration, any ``nx, ny`` (odd sizes give a last coarse cell of one fine
  cell); coarsening stops at <= 64 cells. Coarse coefficients are rebuilt at every solve (the
  permeability changes every solve): ``m_C = sum m_c`` (Galerkin for piecewise-constant transfer)
  and ``T_F = 1/2 sum_{f in F} T_f`` -- the Galerkin sum scaled by 1/2, which equals a
  rediscretisation with face-averaged mobility on the twice-coarser grid (the plain Galerkin sum
  would make the coarse operator twice too stiff for piecewise-constant transfer).
* Transfer: restriction = sum over the 2 x 2 children, prolongation = injection (its transpose), so
  the V-cycle is a symmetric operator.
* Smoother: red-black Gauss-Seidel, ``nu`` sweeps red->black before and black->red after the coarse
  correction (adjoint pair, so the V-cycle is symmetric positive definite). The whole solve runs in
  one serial compiled call: measured on the 2-core development container, a Numba parallel region
  costs more (~1 ms launch under load) than a whole serial half sweep of the full grid (0.08 ms).
* Coarsest level: dense symmetric inverse (for the singular case of the operator plus
  ``mean(diag) 1 1^T / n``, exact for consistent right-hand sides).
* Outer iteration: conjugate gradients preconditioned by one V-cycle (for the singular case the
  residual and the preconditioned residual are projected on zero mean), warm-started from the
  caller's ``x``, stopped when ``||b - A x||_2 <= tol ||b||_2``. Not converging in ``maxiter``
  iterations or a non-finite / exploding residual raises :class:`FluidSolverError`.

All reductions are serial so results are bitwise independent of the thread count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from grainfall.fluid.operator import _ax, apply_operator, assemble_csr

__all__ = [
    "FluidSolverError",
    "MultigridSolver",
    "SolveInfo",
    "apply_operator",
    "assemble_csr",
]

#: coarsening stops at or below this many cells (then a dense inverse)
_COARSEST_CELLS = 64


class FluidSolverError(RuntimeError):
    """The pressure solver did not converge or diverged."""


@dataclass
class SolveInfo:
    """Outcome of one solve: PCG iterations, final relative residual, initial relative residual."""

    iterations: int
    residual: float
    initial_residual: float


def solve_error(status: int, info: SolveInfo, tol: float, nx: int, ny: int) -> FluidSolverError:
    """The error of a failed solve (``status`` 1: stalled, 2: diverged) on an ``nx`` x ``ny``
    grid, naming ``fluid.tolerance`` (shared by the CPU and the device solver)."""
    what = "diverged (non-finite or exploding residual)" if status == 2 else "stalled"
    return FluidSolverError(
        f"pressure solve {what}: relative residual {info.residual:.3e} after {info.iterations} "
        f"multigrid-PCG iterations (initial {info.initial_residual:.3e}, target fluid.tolerance "
        f"= {tol:.1e}) on a {nx} x {ny} grid; check for NaN grain positions or an extreme "
        "permeability contrast"
    )


# --------------------------------------------------------------------------------------------
# Level kernels (flat arrays with per-level offsets)
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always", error_model="numpy")
def _gs_row(j, colour, nx, ny, x, b, tx, ty, diag, oc, ox, oy):
    i_start = (colour + j) % 2
    row = oc + j * nx
    rtx = ox + j * (nx + 1)
    for i in range(i_start, nx, 2):
        c = row + i
        s = b[c]
        t = tx[rtx + i]
        if t != 0.0:
            s += t * x[c - 1]
        t = tx[rtx + i + 1]
        if t != 0.0:
            s += t * x[c + 1]
        t = ty[oy + j * nx + i]
        if t != 0.0:
            s += t * x[c - nx]
        t = ty[oy + (j + 1) * nx + i]
        if t != 0.0:
            s += t * x[c + nx]
        x[c] = s * diag[c]  # diag holds 1 / diagonal (0 for a decoupled cell)


@njit(cache=True, error_model="numpy")
def _gs_pair(first, nx, ny, x, b, tx, ty, diag, oc, ox, oy):
    """A full red-black sweep, colour ``first`` then the other, fused row by row.

    Row j of the first colour is followed by row j - 1 of the second, whose neighbours (rows
    j - 2 .. j of the first colour) are then final: bitwise the same result as two half sweeps,
    with one pass over the level's memory.
    """
    second = 1 - first
    for j in range(ny + 1):
        if j < ny:
            _gs_row(j, first, nx, ny, x, b, tx, ty, diag, oc, ox, oy)
        if j > 0:
            _gs_row(j - 1, second, nx, ny, x, b, tx, ty, diag, oc, ox, oy)


@njit(cache=True, error_model="numpy")
def _build_levels(nxs, nys, oc, ox, oy, TX, TY, M, D, scale):
    """Coarse coefficients from the finest (level 0 must be filled) and the inverse diagonals
    ``D`` of all levels."""
    L = nxs.shape[0]
    for lev in range(L - 1):
        nx = nxs[lev]
        ny = nys[lev]
        nxc = nxs[lev + 1]
        nyc = nys[lev + 1]
        for J in range(nyc):
            j1 = min(2 * J + 2, ny)
            for I in range(nxc):
                i1 = min(2 * I + 2, nx)
                s = 0.0
                for j in range(2 * J, j1):
                    for i in range(2 * I, i1):
                        s += M[oc[lev] + j * nx + i]
                M[oc[lev + 1] + J * nxc + I] = s
            base = ox[lev + 1] + J * (nxc + 1)
            TX[base] = 0.0
            TX[base + nxc] = 0.0
            for I in range(1, nxc):
                s = 0.0
                for j in range(2 * J, j1):
                    s += TX[ox[lev] + j * (nx + 1) + 2 * I]
                TX[base + I] = scale * s
        for I in range(nxc):
            i1 = min(2 * I + 2, nx)
            TY[oy[lev + 1] + I] = 0.0
            TY[oy[lev + 1] + nyc * nxc + I] = 0.0
            for J in range(1, nyc):
                s = 0.0
                for i in range(2 * I, i1):
                    s += TY[oy[lev] + (2 * J) * nx + i]
                TY[oy[lev + 1] + J * nxc + I] = scale * s
    for lev in range(L):
        nx = nxs[lev]
        ny = nys[lev]
        for j in range(ny):
            for i in range(nx):
                c = oc[lev] + j * nx + i
                d = (
                    M[c]
                    + TX[ox[lev] + j * (nx + 1) + i]
                    + TX[ox[lev] + j * (nx + 1) + i + 1]
                    + TY[oy[lev] + j * nx + i]
                    + TY[oy[lev] + (j + 1) * nx + i]
                )
                D[c] = 1.0 / d if d > 0.0 else 0.0


@njit(cache=True, error_model="numpy")
def _coarse_inverse(nx, ny, oc, ox, oy, TX, TY, M, singular, Ainv):
    n = nx * ny
    # The five-point operator assembled entry by entry, each entry bitwise what the operator
    # applied to a unit vector gave it (M + t + t ... on the diagonal, in the order left, right,
    # below, above; 0.0 - t for a neighbour, so that a closed face gives +0.0 as it did), at
    # O(n) instead of O(n^2) per column.
    A = np.zeros((n, n))
    for j in range(ny):
        for i in range(nx):
            c = j * nx + i
            s = M[oc + c]
            if i > 0:
                t = TX[ox + j * (nx + 1) + i]
                s += t
                A[c, c - 1] = 0.0 - t
            if i < nx - 1:
                t = TX[ox + j * (nx + 1) + i + 1]
                s += t
                A[c, c + 1] = 0.0 - t
            if j > 0:
                t = TY[oy + j * nx + i]
                s += t
                A[c, c - nx] = 0.0 - t
            if j < ny - 1:
                t = TY[oy + (j + 1) * nx + i]
                s += t
                A[c, c + nx] = 0.0 - t
            A[c, c] = s
    if singular:
        dmean = 0.0
        for k in range(n):
            dmean += A[k, k]
        dmean /= n
        if dmean <= 0.0:
            dmean = 1.0
        for a in range(n):
            for b in range(n):
                A[a, b] += dmean / n
    # a decoupled cell (zero row) would make A singular: put 1 on its diagonal
    for k in range(n):
        if A[k, k] == 0.0:
            A[k, k] = 1.0
    inv = np.linalg.inv(A)
    for a in range(n):
        for b in range(n):
            Ainv[a, b] = 0.5 * (inv[a, b] + inv[b, a])


@njit(cache=True, error_model="numpy")
def _vcycle(nxs, nys, oc, ox, oy, TX, TY, M, D, X, B, R, Ainv, nu):
    """X[level 0] = V-cycle approximation of A^{-1} B[level 0] (from X = 0)."""
    L = nxs.shape[0]
    for lev in range(L - 1):
        nx = nxs[lev]
        ny = nys[lev]
        n = nx * ny
        o = oc[lev]
        for c in range(o, o + n):
            X[c] = 0.0
        for _ in range(nu):
            _gs_pair(0, nx, ny, X, B, TX, TY, D, o, ox[lev], oy[lev])
        # residual R = B - A X
        _ax(nx, ny, X, M, TX, TY, o, ox[lev], oy[lev], R, o)
        for c in range(o, o + n):
            R[c] = B[c] - R[c]
        # restriction (sum over children)
        nxc = nxs[lev + 1]
        nyc = nys[lev + 1]
        occ = oc[lev + 1]
        for c in range(occ, occ + nxc * nyc):
            B[c] = 0.0
        for j in range(ny):
            J = j // 2
            for i in range(nx):
                B[occ + J * nxc + i // 2] += R[o + j * nx + i]
    # coarsest: dense inverse
    lev = L - 1
    n = nxs[lev] * nys[lev]
    o = oc[lev]
    for a in range(n):
        s = 0.0
        for b in range(n):
            s += Ainv[a, b] * B[o + b]
        X[o + a] = s
    for lev in range(L - 2, -1, -1):
        nx = nxs[lev]
        ny = nys[lev]
        o = oc[lev]
        nxc = nxs[lev + 1]
        occ = oc[lev + 1]
        for j in range(ny):
            J = j // 2
            for i in range(nx):
                X[o + j * nx + i] += X[occ + J * nxc + i // 2]
        for _ in range(nu):
            _gs_pair(1, nx, ny, X, B, TX, TY, D, o, ox[lev], oy[lev])


@njit(cache=True, error_model="numpy")
def _dot(a, b, n):
    s = 0.0
    for k in range(n):
        s += a[k] * b[k]
    return s


@njit(cache=True, error_model="numpy")
def _project_mean(a, n):
    s = 0.0
    for k in range(n):
        s += a[k]
    s /= n
    for k in range(n):
        a[k] -= s


@njit(cache=True, error_model="numpy")
def _pcg(
    nxs, nys, oc, ox, oy, TX, TY, M, D, X, B, R, Ainv, nu, x, b, r, z, p, q, tol, maxiter, singular
):
    """Preconditioned CG; returns (iterations, relres, initial relres, status).

    status: 0 converged, 1 not converged in maxiter, 2 non-finite or exploding residual.
    """
    nx = nxs[0]
    ny = nys[0]
    n = nx * ny
    if singular:
        _project_mean(b, n)
    bnorm = np.sqrt(_dot(b, b, n))
    if bnorm == 0.0:
        for k in range(n):
            x[k] = 0.0
        return 0, 0.0, 0.0, 0
    _ax(nx, ny, x, M, TX, TY, 0, 0, 0, r, 0)
    for k in range(n):
        r[k] = b[k] - r[k]
    if singular:
        _project_mean(r, n)
    rnorm = np.sqrt(_dot(r, r, n))
    rel0 = rnorm / bnorm
    if not np.isfinite(rel0):
        return 0, rel0, rel0, 2
    if rel0 <= tol:
        return 0, rel0, rel0, 0
    # z = B r
    for k in range(n):
        B[k] = r[k]
    _vcycle(nxs, nys, oc, ox, oy, TX, TY, M, D, X, B, R, Ainv, nu)
    for k in range(n):
        z[k] = X[k]
    if singular:
        _project_mean(z, n)
    for k in range(n):
        p[k] = z[k]
    rz = _dot(r, z, n)
    rel = rel0
    for it in range(1, maxiter + 1):
        _ax(nx, ny, p, M, TX, TY, 0, 0, 0, q, 0)
        pq = _dot(p, q, n)
        if not (pq > 0.0) or not np.isfinite(pq):
            return it, rel, rel0, 2
        alpha = rz / pq
        for k in range(n):
            x[k] += alpha * p[k]
            r[k] -= alpha * q[k]
        rel = np.sqrt(_dot(r, r, n)) / bnorm
        if not np.isfinite(rel) or rel > 1e8 * max(rel0, 1.0):
            return it, rel, rel0, 2
        if rel <= tol:
            return it, rel, rel0, 0
        for k in range(n):
            B[k] = r[k]
        _vcycle(nxs, nys, oc, ox, oy, TX, TY, M, D, X, B, R, Ainv, nu)
        for k in range(n):
            z[k] = X[k]
        if singular:
            _project_mean(z, n)
        rz_new = _dot(r, z, n)
        beta = rz_new / rz
        rz = rz_new
        for k in range(n):
            p[k] = z[k] + beta * p[k]
    return maxiter, rel, rel0, 1


@njit(cache=True, error_model="numpy")
def _load_operator(tx, ty, m, TX, TY, M):
    """The fine level of ``TX``, ``TY``, ``M`` from ``tx`` (ny, nx+1), ``ty`` (ny+1, nx) with the
    wall faces set to 0, and ``m`` (ny, nx); returns True when ``m`` is all zero. One compiled
    pass for what NumPy slices did (same values)."""
    ny = tx.shape[0]
    nx = ty.shape[1]
    for j in range(ny):
        r = j * (nx + 1)
        TX[r] = 0.0
        for i in range(1, nx):
            TX[r + i] = tx[j, i]
        TX[r + nx] = 0.0
    for i in range(nx):
        TY[i] = 0.0
        TY[ny * nx + i] = 0.0
    for j in range(1, ny):
        for i in range(nx):
            TY[j * nx + i] = ty[j, i]
    zero = True
    for j in range(ny):
        for i in range(nx):
            v = m[j, i]
            M[j * nx + i] = v
            if v != 0.0:
                zero = False
    return zero


# --------------------------------------------------------------------------------------------
# Python API
# --------------------------------------------------------------------------------------------
class MultigridSolver:
    """Reusable multigrid-preconditioned CG solver for one grid size.

    Parameters
    ----------
    nx, ny : grid size [-]
    nu : red-black Gauss-Seidel sweeps before and after each coarse correction
    coarse_scale : factor on the summed fine transmissibilities of a coarse face (1/2, see module)
    """

    def __init__(self, nx: int, ny: int, nu: int = 2, coarse_scale: float = 0.5) -> None:
        sizes = [(int(nx), int(ny))]
        while sizes[-1][0] * sizes[-1][1] > _COARSEST_CELLS:
            a, b = sizes[-1]
            sizes.append(((a + 1) // 2, (b + 1) // 2))
        self.nx, self.ny = int(nx), int(ny)
        self.nu = int(nu)
        self.coarse_scale = float(coarse_scale)
        self.nxs = np.array([s[0] for s in sizes], np.int64)
        self.nys = np.array([s[1] for s in sizes], np.int64)
        ncell = self.nxs * self.nys
        nfx = self.nys * (self.nxs + 1)
        nfy = (self.nys + 1) * self.nxs
        self.oc = np.concatenate([[0], np.cumsum(ncell)[:-1]]).astype(np.int64)
        self.ox = np.concatenate([[0], np.cumsum(nfx)[:-1]]).astype(np.int64)
        self.oy = np.concatenate([[0], np.cumsum(nfy)[:-1]]).astype(np.int64)
        self.TX = np.zeros(int(nfx.sum()))
        self.TY = np.zeros(int(nfy.sum()))
        nc = int(ncell.sum())
        self.M = np.zeros(nc)
        self.D = np.zeros(nc)
        self.X = np.zeros(nc)
        self.B = np.zeros(nc)
        self.R = np.zeros(nc)
        nco = int(ncell[-1])
        self.Ainv = np.zeros((nco, nco))
        n = self.nx * self.ny
        self._no_m = np.zeros((self.ny, self.nx))  # m of an operator without one
        lev = len(sizes) - 1
        self._coarsest = tuple(int(a[lev]) for a in (self.nxs, self.nys, self.oc, self.ox, self.oy))
        self._b = np.zeros(n)
        self._r = np.zeros(n)
        self._z = np.zeros(n)
        self._p = np.zeros(n)
        self._q = np.zeros(n)

    @property
    def levels(self) -> list[tuple[int, int]]:
        """(nx, ny) of every level, finest first."""
        return list(zip(self.nxs.tolist(), self.nys.tolist(), strict=True))

    def set_operator(self, tx: np.ndarray, ty: np.ndarray, m: np.ndarray | None) -> None:
        """Load the fine operator (``tx`` (ny, nx+1), ``ty`` (ny+1, nx), ``m`` (ny, nx) or None)
        and rebuild the coarse levels. Wall faces of ``tx``/``ty`` are ignored (treated as 0)."""
        nx, ny = self.nx, self.ny
        if tx.shape != (ny, nx + 1) or ty.shape != (ny + 1, nx):
            raise ValueError(f"tx must be {(ny, nx + 1)} and ty {(ny + 1, nx)}")
        mm = self._no_m if m is None else np.asarray(m, dtype=np.float64).reshape(ny, nx)
        # singular: no diagonal term (the coarse M are sums of the fine, all zero with it)
        self._singular = bool(_load_operator(tx, ty, mm, self.TX, self.TY, self.M))
        _build_levels(
            self.nxs,
            self.nys,
            self.oc,
            self.ox,
            self.oy,
            self.TX,
            self.TY,
            self.M,
            self.D,
            self.coarse_scale,
        )
        _coarse_inverse(*self._coarsest, self.TX, self.TY, self.M, self._singular, self.Ainv)

    @property
    def singular(self) -> bool:
        """True when the loaded operator has no diagonal term (all-Neumann, constants in kernel)."""
        return self._singular

    def solve(
        self,
        b: np.ndarray,
        x: np.ndarray,
        tol: float,
        maxiter: int = 100,
        raise_on_fail: bool = True,
    ) -> SolveInfo:
        """Solve ``A x = b`` in place in ``x`` (warm start from its content), operator from
        :meth:`set_operator`.

        For a singular operator ``b`` is projected on zero mean (the solvability condition; the
        caller should already have made it so to rounding) and ``x`` is returned with zero mean.
        Stops at ``||b - A x|| <= tol ||b||``; raises :class:`FluidSolverError` when this is not
        reached in ``maxiter`` iterations or the iteration diverges (``raise_on_fail``).
        """
        n = self.nx * self.ny
        xf = x.reshape(-1)
        if xf.base is not None and not np.shares_memory(xf, x):
            raise ValueError("x must be contiguous")
        self._b[:] = b.ravel()
        if self._singular:
            xf -= xf.mean()
        its, rel, rel0, status = _pcg(
            self.nxs,
            self.nys,
            self.oc,
            self.ox,
            self.oy,
            self.TX,
            self.TY,
            self.M,
            self.D,
            self.X,
            self.B,
            self.R,
            self.Ainv,
            self.nu,
            xf,
            self._b,
            self._r,
            self._z,
            self._p,
            self._q,
            float(tol),
            int(maxiter),
            self._singular,
        )
        if self._singular:
            _project_mean(xf, n)
        info = SolveInfo(int(its), float(rel), float(rel0))
        if status != 0 and raise_on_fail:
            raise solve_error(status, info, tol, self.nx, self.ny)
        return info

    def residual(self, b: np.ndarray, x: np.ndarray) -> float:
        """Relative residual ``||b - A x|| / ||b||`` of the loaded operator (b as given)."""
        out = np.empty(self.nx * self.ny)
        _ax(self.nx, self.ny, x.ravel(), self.M, self.TX, self.TY, 0, 0, 0, out, 0)
        bb = b.ravel()
        nb = np.linalg.norm(bb)
        return float(np.linalg.norm(bb - out) / nb) if nb > 0 else float(np.linalg.norm(out))
