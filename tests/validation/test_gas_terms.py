"""Gas, Eq. (14), Niebling et al. 2010: the two grain-velocity terms, against analytic solutions.

Eq. (14), Niebling et al. 2010: ``phi (dP/dt + u . grad P) = div(P kappa/mu grad P) - P div u``.
The kernels of :mod:`grainfall.fluid.compressible` (``gas_system``, solved for the increment with
:class:`grainfall.fluid.multigrid.MultigridSolver`, as ``FluidModel._gas_step`` does) are driven
directly with prescribed, exactly uniform grid fields: a uniform packing ``rho_s2d = 0.8``
(``rho_s = 2/3 * 0.8``, ``phi = 0.467``), grains of radius 70 um, the Carman-Kozeny permeability of
:func:`grainfall.fluid.permeability.kappa_field` (``kappa = 3.89e-11 m^2``), a gas of 100x the
viscosity of air (``mu = 1.8e-3 Pa s``) at ``P0 = 1.013e5 Pa``, so the linear diffusivity is
``D = P0 kappa / (phi mu) = 4.69e-3 m^2/s``; cells of 350 um (2.5 grain diameters). The grain face
fluxes come from :func:`grainfall.fluid.incompressible.grain_face_flux` (0 through the walls).

* ``-P div u``: a full-width band moving down at U in a tall closed cell; its edges are line
  sources of strength ``+-P0 U`` (compression below, expansion above), compared with the linear
  diffusion solution of a constant line source (with wall images).
* ``u . grad P``: a rigidly moving packing carrying a small Gaussian bump: its centroid moves
  ``U t`` and its variance grows by ``2 D t``; a uniform P in the same flow stays P0 in the
  interior.

Fail-on-flip check (done without touching ``src/``)::

    cp -r /work/main/src /tmp/gasflip_src
    # edit /tmp/gasflip_src/grainfall/fluid/compressible.py, last line of gas_system:
    #   "- out * p" -> "+ out * p"    (the sign of -P div u), or
    #   "- V * adv" -> "+ V * adv"    (the sign of u . grad P)
    PYTHONPATH=/tmp/gasflip_src NUMBA_CACHE_DIR=/tmp/gasflip_cache \\
        .venv/bin/python -m pytest tests/validation/test_gas_terms.py -q

Flipping the sign of ``-P div u`` makes ``test_band_edges_are_line_sources`` fail (rise and drop
swap: measured/expected = -1.00 at both edge cells, so the maximum sits at the upper edge) and the
wall-sign check of both advection tests fail (the wall the grains leave gains 0.59 P0; their bump
moments still pass). Flipping the sign of ``u . grad P`` makes
``test_rigid_translation_advects_a_pressure_bump[x]`` and ``[y]`` fail (centroid shift
-1.00 U t) while the band test passes (its profile error goes from 0.16 % to 0.19 %). With the
signs as in the source all three pass (0.8 s with a warm Numba cache).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import erfc

from grainfall.fluid.compressible import advection_dt_limit, gas_system
from grainfall.fluid.incompressible import grain_face_flux
from grainfall.fluid.multigrid import MultigridSolver
from grainfall.fluid.permeability import RHO_S_3D_PER_2D, carman_kozeny, kappa_field

P0 = 1.013e5  # [Pa]
MU = 100 * 1.8e-5  # 100x air [Pa s], brings D down to 4.7e-3 m^2/s
A = 70e-6  # grain radius [m]
K_CK = 5.0  # Carman-Kozeny constant [-]
CUTOFF = 0.15  # rho_s cutoff inside kappa [-]
RHO_S2D = 0.8  # uniform packing [-]
DX = DY = 3.5e-4  # 2.5 grain diameters [m]
TOL = 1e-10  # relative residual of every increment solve


def packing(ny, nx):
    """phi and kappa/mu of the uniform packing on a (ny, nx) grid, and the diffusivity D."""
    rho = np.full((ny, nx), RHO_S2D)
    kappa, phi, k_over_mu = (np.empty_like(rho) for _ in range(3))
    kappa_field(rho, A, K_CK, CUTOFF, MU, kappa, phi, k_over_mu)
    rs = RHO_S_3D_PER_2D * RHO_S2D
    assert kappa == pytest.approx(np.full_like(rho, carman_kozeny(rs, A, K_CK, CUTOFF)), rel=1e-14)
    D = P0 * carman_kozeny(rs, A, K_CK, CUTOFF) / ((1.0 - rs) * MU)
    return phi, k_over_mu, D


def gas_steps(P, phi, k_over_mu, ux, uy, ux_face, uy_face, dt, nstep):
    """``nstep`` backward-Euler steps of Eq. (14) on P in place, as ``FluidModel._gas_step``."""
    ny, nx = P.shape
    fx, tx = np.zeros((ny, nx + 1)), np.zeros((ny, nx + 1))
    fy, ty = np.zeros((ny + 1, nx)), np.zeros((ny + 1, nx))
    m, b, gx, gy, delta = (np.zeros((ny, nx)) for _ in range(5))
    grain_face_flux(ux_face, uy_face, DX, DY, fx, fy)
    solver = MultigridSolver(nx, ny)
    for _ in range(nstep):
        assert dt < 0.9 * advection_dt_limit(P, phi, k_over_mu, ux, uy)  # no sub-steps needed
        gas_system(P, phi, k_over_mu, ux, uy, fx, fy, DX, DY, dt, tx, ty, m, b, gx, gy)
        solver.set_operator(tx, ty, m)
        solver.solve(b, delta, TOL, 200)
        P += delta
    return P


def line_source(y, ys, q, t, phi, D, H):
    """Pressure of a constant line source of strength q [Pa m/s] at y = ys, switched on at t = 0.

    ``phi dp/dt = phi D d2p/dy2 + q delta(y - ys)``, i.e. ``p = (q/phi) int_0^t G(y, t') dt'``
    with the heat kernel ``G = exp(-y^2/(4 D t'))/sqrt(4 pi D t')``::

        p = (q/phi) [sqrt(t/(pi D)) exp(-y^2/(4 D t)) - |y|/(2 D) erfc(|y|/(2 sqrt(D t)))]

    plus its mirror images in the no-flux walls y = 0 and y = H (two reflections each way).
    """
    p = np.zeros_like(y)
    for img in (ys, -ys, 2 * H - ys, 2 * H + ys, -2 * H + ys, -2 * H - ys):
        z = np.abs(y - img)
        p += (q / phi) * (
            math.sqrt(t / (math.pi * D)) * np.exp(-(z**2) / (4 * D * t))
            - z / (2 * D) * erfc(z / (2 * math.sqrt(D * t)))
        )
    return p


def test_band_edges_are_line_sources():
    """-P div u, Eq. (14), Niebling et al. 2010: a band falling compresses ahead, dilates behind.

    Closed cell of 3 x 200 cells (1.05 mm x 70 mm); the band (cells 80..119 and half of the edge
    cells 79 and 120, i.e. the grain face velocity is -U on faces 80..120) moves down at
    U = 1 mm/s, the rest is at rest, all at the same packing. In the discrete divergence the band
    edges are the cells 79 (net inflow dx U: source +P0 U) and 120 (-P0 U). Linearised (p = P - P0
    << P0), Eq. (14) reads ``phi dp/dt = phi D d2p/dy2 + sum q delta(y - y_edge)`` with
    ``q = +-P0 U`` per unit length: the sum of two line-source solutions (:func:`line_source`).
    The time is ``t = (10 dy)^2 / D = 2.6 ms``, the band moves U t = 2.6 um << dy in it, the peak
    is 9e-4 P0 (linear regime) and the Peclet number of the band's own motion over the
    diffusion length, ``U sqrt(t/D)``, is 7e-4 (advection negligible here).
    """
    ny, nx = 200, 3
    phi, k_over_mu, D = packing(ny, nx)
    ph = float(phi[0, 0])
    U = 1e-3  # [m/s]
    t = (10 * DY) ** 2 / D
    nstep = 200
    j1, j2 = 80, 120  # faces with grain velocity -U
    uy_face = np.zeros((ny + 1, nx))
    uy_face[j1 : j2 + 1] = -U
    uy = np.zeros((ny, nx))
    uy[j1:j2] = -U
    uy[[j1 - 1, j2]] = -U / 2  # the half-covered edge cells
    ux, ux_face = np.zeros((ny, nx)), np.zeros((ny, nx + 1))
    P = np.full((ny, nx), P0)
    gas_steps(P, phi, k_over_mu, ux, uy, ux_face, uy_face, t / nstep, nstep)

    y = (np.arange(ny) + 0.5) * DY
    H = ny * DY
    exact = line_source(y, y[j1 - 1], P0 * U, t, ph, D, H) + line_source(
        y, y[j2], -P0 * U, t, ph, D, H
    )
    p = P.mean(axis=1) - P0
    peak = exact.max()
    assert 1e-4 * P0 < peak < 2e-3 * P0  # measurable, and linear
    assert np.ptp(P, axis=1).max() < 1e-9 * peak  # stays 1D
    # Tolerance 0.5 % of the peak: backward Euler with 200 steps errs by ~0.07 % (error ~ 0.14/n,
    # measured from n = 50 to 400), the O(dy^2/(D t)) space error is <~0.1 % (the discrete Green's
    # function of a cell source reproduces the |y| cusp exactly), the linearisation O(p/P0) ~
    # 0.1 %; measured 0.11 % (rise), 0.16 % (drop), 0.16 % (whole profile). A flipped sign of the
    # term gives -100 %, a missing 1/phi +114 %.
    i_rise, i_drop = int(np.argmax(p)), int(np.argmin(p))
    assert i_rise == j1 - 1 and i_drop == j2  # compression ahead (below), expansion behind (above)
    assert p[i_rise] / exact[i_rise] == pytest.approx(1.0, abs=5e-3)
    assert p[i_drop] / exact[i_drop] == pytest.approx(1.0, abs=5e-3)
    assert np.abs(p - exact).max() < 5e-3 * peak


@pytest.mark.parametrize("axis", ["x", "y"])
def test_rigid_translation_advects_a_pressure_bump(axis):
    """u . grad P of Eq. (14), Niebling et al. 2010: a rigidly moving packing carries a bump along.

    A closed cell of 256 x 3 cells (90 mm long); the whole packing moves at U along it (+x, or -y
    like falling grains), face fluxes from ``grain_face_flux`` (0 through the walls). A Gaussian
    bump ``eps exp(-r^2/(2 s0^2))``, eps = 1e-3 P0, s0 = 6 dx, is followed for ``t = s0^2/D`` =
    0.94 ms (variance s0^2 -> 3 s0^2) with U = 0.2 s0/t = 0.45 m/s, i.e. a Peclet number
    ``Pe = U s0 / D = 0.2`` and a displacement of 0.2 s0 (12 % of the final width). Linearised,
    ``p_t + U p_r = D p_rr``: the exact solution is the Gaussian moving at U with variance
    ``s0^2 + 2 D t``. Pe is kept small because the walls are where the closed cell's grain flux
    stops (the no-flux walls are line sources of strength P0 U, -P div u): the wall the grains
    leave loses 39 % of P0 and the other gains 51 % by the end. Their effect is removed by
    subtracting a run without the bump (linear in the bump); the bump starts 60 cells = 10
    sqrt(D t) clear of the wall disturbances. That reference run is also the rigid translation
    of a uniform P: away from the walls it must leave P at P0.
    """
    n_long, n_side = 256, 3
    shape = (n_side, n_long) if axis == "x" else (n_long, n_side)
    ny, nx = shape
    phi, k_over_mu, D = packing(ny, nx)
    s0 = 6 * DX
    t = s0**2 / D
    nstep = 200
    U = (0.2 * s0 / t) * (1.0 if axis == "x" else -1.0)  # signed velocity along the axis
    ux, uy = np.zeros(shape), np.zeros(shape)
    ux_face, uy_face = np.zeros((ny, nx + 1)), np.zeros((ny + 1, nx))
    if axis == "x":
        ux[:], ux_face[:] = U, U
    else:
        uy[:], uy_face[:] = U, U
    r = (np.arange(n_long) + 0.5) * DX
    r0 = 0.5 * n_long * DX - 0.5 * U * t  # start and end equally far from the walls
    eps = 1e-3 * P0
    bump = eps * np.exp(-((r - r0) ** 2) / (2 * s0**2))
    P_ref = np.full(shape, P0)
    P = P_ref + (bump[None, :] if axis == "x" else bump[:, None])
    for field in (P, P_ref):
        gas_steps(field, phi, k_over_mu, ux, uy, ux_face, uy_face, t / nstep, nstep)

    along = 0 if axis == "x" else 1  # average over the transverse direction
    p = (P - P_ref).mean(axis=along)
    assert np.ptp(P - P_ref, axis=along).max() < 1e-9 * eps  # stays 1D
    # moments: the discrete first moment advances by exactly U dt M0 per step (central advection
    # and conservative diffusion, summed by parts; time step and P-dependent diffusivity do not
    # enter) and the variance by 2 D dt - U^2 dt^2 (relative error U^2 dt / (2 D) = 1e-4), so the
    # shift is held to 1e-3 of U t (measured 7e-7: solver tolerance) and D to 0.5 % (measured
    # 1.6e-4, the O(eps/P0) nonlinearity of the diffusivity). A flipped sign gives shift -U t.
    m0 = p.sum()
    assert m0 == pytest.approx(bump.sum(), rel=1e-6)  # the bump's gas is conserved
    c = (p * r).sum() / m0
    var = (p * (r - c) ** 2).sum() / m0
    assert (c - r0) / (U * t) == pytest.approx(1.0, abs=1e-3)
    assert (var - s0**2) / (2 * t) == pytest.approx(D, rel=5e-3)
    # profile: 0.5 % of the peak (measured 0.15 %: first-order time error ~0.07 % at 200 steps,
    # O(dx^2/s^2) space error); the bump left in place would be off by 7 %, advected the wrong
    # way by 14 %.
    s2 = s0**2 + 2 * D * t
    exact = eps * s0 / math.sqrt(s2) * np.exp(-((r - r0 - U * t) ** 2) / (2 * s2))
    assert np.abs(p - exact).max() < 5e-3 * exact.max()

    # rigid translation of a uniform P: no change in the interior, more than 10 sqrt(D t) = 60
    # cells from the walls (the analytic wall disturbance there is ~1e-13 P0, backward Euler's
    # tails ~1e-12 P0; tolerance 1e-9 P0), and sources at the walls only, of the right sign
    p_ref = P_ref.mean(axis=along) - P0
    assert np.abs(p_ref[60:-60]).max() < 1e-9 * P0
    leave, enter = (0, -1) if U > 0 else (-1, 0)  # the wall the grains leave / move towards
    assert p_ref[leave] < -0.1 * P0 and p_ref[enter] > 0.1 * P0
