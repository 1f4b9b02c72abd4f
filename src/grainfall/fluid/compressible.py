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

import numpy as np
from numba import njit

from grainfall.fluid.incompressible import harmonic_mean

__all__ = ["gas_system", "advection_dt_limit"]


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
        tx[j, 0] = 0.0
        tx[j, nx] = 0.0
        for i in range(1, nx):
            kf = harmonic_mean(k_over_mu[j, i - 1], k_over_mu[j, i])
            tx[j, i] = gx * kf * 0.5 * (P[j, i - 1] + P[j, i])
    for i in range(nx):
        ty[0, i] = 0.0
        ty[ny, i] = 0.0
    for j in range(1, ny):
        for i in range(nx):
            kf = harmonic_mean(k_over_mu[j - 1, i], k_over_mu[j, i])
            ty[j, i] = gy * kf * 0.5 * (P[j - 1, i] + P[j, i])
    for j in range(ny):
        for i in range(nx):
            gw = (P[j, i] - P[j, i - 1]) / dx if i > 0 else 0.0
            ge = (P[j, i + 1] - P[j, i]) / dx if i < nx - 1 else 0.0
            gs = (P[j, i] - P[j - 1, i]) / dy if j > 0 else 0.0
            gn = (P[j + 1, i] - P[j, i]) / dy if j < ny - 1 else 0.0
            dpdx[j, i] = 0.5 * (gw + ge)
            dpdy[j, i] = 0.5 * (gs + gn)
    for j in range(ny):
        for i in range(nx):
            out = fx[j, i + 1] - fx[j, i] + fy[j + 1, i] - fy[j, i]  # V div u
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


@njit(cache=True, error_model="numpy")
def advection_dt_limit(P, phi, k_over_mu, ux, uy):
    """Largest dt for which explicit advection is stable, ``min 2 D / |u|^2`` [s] (inf if u = 0).

    D = P kappa / (phi mu) per cell [m^2/s].
    """
    ny, nx = P.shape
    lim = np.inf
    for j in range(ny):
        for i in range(nx):
            u2 = ux[j, i] * ux[j, i] + uy[j, i] * uy[j, i]
            if u2 > 0.0:
                D = P[j, i] * k_over_mu[j, i] / phi[j, i]
                v = 2.0 * D / u2
                if v < lim:
                    lim = v
    return lim
