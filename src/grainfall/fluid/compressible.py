"""Compressible gas: the pressure diffusion equation, Eq. (14).

Niebling et al. 2010, Eq. (14): ``phi (dP/dt + u . grad P) = div(P kappa/mu grad P) - P div u``,
no-flux walls, P the full gas pressure starting at P0 (ideal gas, rho_f proportional to P).

Time step (one backward-Euler step of length dt per fluid update)
------------------------------------------------------------------
With the Picard linearisation around the current pressure ``P^n`` (the diffusivity
``P^n_face kappa_face / mu``, face pressure = mean of the two cells, face mobility = harmonic mean)
the step is, per cell of volume V::

    V (phi/dt + d+) P^{n+1} + sum_f T_f^n (P^{n+1}_c - P^{n+1}_nb)
        = V (phi/dt) P^n - V phi (u . grad P^n) - V d- P^n,

with ``d = div u`` from the same face fluxes as the liquid (:mod:`.incompressible`), split into
``d+ = max(d, 0)`` (expansion, implicit) and ``d- = min(d, 0)`` (compression, explicit). This
Patankar-type split keeps the matrix a symmetric M-matrix (positive diagonal, non-positive
off-diagonal, diagonally dominant) and the right-hand side positive, so **P stays positive** for any
dt. The system is solved for the increment ``P^{n+1} - P^n`` with the multigrid-preconditioned CG of
:mod:`.multigrid` (warm start: the previous increment).

Advection ``u . grad P`` is explicit (central, cell-centred gradient). Justification: with the
implicit diffusion, a Fourier mode is amplified by ``|1 - i a| / (1 + d)`` with
``a = u dt sin(k dx)/dx`` and ``d = 4 D dt sin^2(k dx/2)/dx^2``; ``|g| <= 1`` holds for every k when
``dt <= 2 D / |u|^2`` (D = P kappa/(phi mu)). In air D is 0.3-20 m^2/s and |u| < 2 m/s, so the bound
is > 0.1 s, far above any fluid step; :func:`advection_dt_limit` checks it and the caller sub-steps
if it were ever violated. Keeping advection explicit keeps the matrix symmetric (CG + symmetric
multigrid). The scheme is first order in time: an error ``O(D k^2 dt)`` per unit time, fine for the
fluid steps used (the pressure is slaved to the grains on time scales much longer than dt).

With u = 0 and fixed grains the face fluxes telescope, so the gas mass ``sum phi P V`` is conserved
to the solver tolerance.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from grainfall.fluid.incompressible import _cell_gradient, _outflow, harmonic_mean

__all__ = ["gas_system", "advection_dt_limit"]


def _gas_tx_py(j, i, P, k_over_mu, gx):
    """Vertical face ``(j, i)``: ``gx (kappa/mu)_face P_face`` (walls 0) [m^2/s]."""
    nx = P.shape[1]
    if i == 0 or i == nx:
        return 0.0
    kf = harmonic_mean(k_over_mu[j, i - 1], k_over_mu[j, i])
    return gx * kf * 0.5 * (P[j, i - 1] + P[j, i])


_gas_tx = njit(inline="always", cache=True, error_model="numpy")(_gas_tx_py)


def _gas_ty_py(j, i, P, k_over_mu, gy):
    """Horizontal face ``(j, i)``: ``gy (kappa/mu)_face P_face`` (walls 0) [m^2/s]."""
    ny = P.shape[0]
    if j == 0 or j == ny:
        return 0.0
    kf = harmonic_mean(k_over_mu[j - 1, i], k_over_mu[j, i])
    return gy * kf * 0.5 * (P[j - 1, i] + P[j, i])


_gas_ty = njit(inline="always", cache=True, error_model="numpy")(_gas_ty_py)


def _gas_cell_py(j, i, P, phi, ux, uy, fx, fy, V, dt, tx, ty, m, b, dpdx, dpdy):
    """Cell ``(j, i)`` of the Eq. (14) increment system: diagonal ``m`` [m^2/s] and right-hand
    side ``b`` [Pa m^2/s] from the faces ``tx, ty`` and the cell gradient ``dpdx, dpdy`` of P^n."""
    ny, nx = P.shape
    out = _outflow(j, i, fx, fy)  # V div u
    dplus = out if out > 0.0 else 0.0
    m[j, i] = V * phi[j, i] / dt + dplus
    p = P[j, i]
    # - sum_f T_f (P_c - P_nb): the diffusion of P^n
    diff = 0.0
    if i > 0:
        diff -= tx[j, i] * (p - P[j, i - 1])
    if i < nx - 1:
        diff -= tx[j, i + 1] * (p - P[j, i + 1])
    if j > 0:
        diff -= ty[j, i] * (p - P[j - 1, i])
    if j < ny - 1:
        diff -= ty[j + 1, i] * (p - P[j + 1, i])
    adv = phi[j, i] * (ux[j, i] * dpdx[j, i] + uy[j, i] * dpdy[j, i])
    b[j, i] = diff - V * adv - out * p


_gas_cell = njit(inline="always", cache=True, error_model="numpy")(_gas_cell_py)


def _advection_limit_py(j, i, P, phi, k_over_mu, ux, uy):
    """``2 D / |u|^2`` of cell ``(j, i)`` [s] (inf where u = 0), D = P kappa / (phi mu)."""
    u2 = ux[j, i] * ux[j, i] + uy[j, i] * uy[j, i]
    if u2 > 0.0:
        D = P[j, i] * k_over_mu[j, i] / phi[j, i]
        return 2.0 * D / u2
    return math.inf


_advection_limit = njit(inline="always", cache=True, error_model="numpy")(_advection_limit_py)


@njit(cache=True, error_model="numpy")
def gas_system(P, phi, k_over_mu, ux, uy, fx, fy, dx, dy, dt, tx, ty, m, b, dpdx, dpdy):
    """Assemble the backward-Euler increment system of Eq. (14) around ``P`` (= P^n).

    Parameters
    ----------
    P : (ny, nx) current gas pressure P^n [Pa]
    phi : (ny, nx) porosity [-]
    k_over_mu : (ny, nx) mobility kappa/mu [m^2/(Pa s)]
    ux, uy : (ny, nx) grain velocity field [m/s]
    fx, fy : grain face fluxes from :func:`.incompressible.grain_face_flux` [m^2/s]
    dx, dy : cell size [m]
    dt : time step [s]
    tx, ty : out, transmissibilities ``P_face (kappa/mu)_face * dy/dx`` (resp. dx/dy) [m^2/s]
    m : (ny, nx) out, diagonal ``V (phi/dt + max(div u, 0))`` [m^2/s]
    b : (ny, nx) out, right-hand side for the increment ``P^{n+1} - P^n`` [Pa m^2/s]
    dpdx, dpdy : (ny, nx) scratch, gradient of P^n [Pa/m]
    """
    ny, nx = P.shape
    V = dx * dy
    gx = dy / dx
    gy = dx / dy
    for j in range(ny):
        for i in range(nx + 1):
            tx[j, i] = _gas_tx(j, i, P, k_over_mu, gx)
    for j in range(ny + 1):
        for i in range(nx):
            ty[j, i] = _gas_ty(j, i, P, k_over_mu, gy)
    for j in range(ny):
        for i in range(nx):
            _cell_gradient(j, i, P, dx, dy, dpdx, dpdy)
    for j in range(ny):
        for i in range(nx):
            _gas_cell(j, i, P, phi, ux, uy, fx, fy, V, dt, tx, ty, m, b, dpdx, dpdy)


@njit(cache=True, error_model="numpy")
def advection_dt_limit(P, phi, k_over_mu, ux, uy):
    """Largest dt for which explicit advection is stable, ``min 2 D / |u|^2`` [s] (inf if u = 0).

    D = P kappa / (phi mu) per cell [m^2/s].
    """
    ny, nx = P.shape
    lim = np.inf
    for j in range(ny):
        for i in range(nx):
            v = _advection_limit(j, i, P, phi, k_over_mu, ux, uy)
            if v < lim:
                lim = v
    return lim
