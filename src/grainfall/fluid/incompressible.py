"""Incompressible liquid: the Poisson equation for the hydraulic head, Eq. (21).

Niebling et al. 2010, Eq. (21): ``div(kappa/mu grad P) = div u`` in the cell, no-flux walls,
P defined up to a constant (gauge: zero mean over the cell).

Discretisation (cell-centred finite volumes on the :class:`~grainfall.fluid.grid.Grid`)
-----------------------------------------------------------------------------------------
* Face mobility: harmonic mean of the two cell mobilities ``kappa/mu`` (exact for a series of two
  homogeneous half-cells, the standard choice for a permeability that jumps across a packing front).
  Transmissibilities in flux form ``tx = (kappa/mu)_face dy/dx``, ``ty = (kappa/mu)_face dx/dy``;
  wall faces carry 0 (no flux).
* Grain volume flux through a face: the grain velocity deposited on the face (staggered, see
  :mod:`.grid`) times the face length, 0 on the walls (grains do not cross them). The cell
  divergence is the net outflow of these face fluxes, so its sum over the cell telescopes to the
  wall fluxes, i.e. to zero: the discrete system is solvable. The remaining rounding error is
  removed by projecting the right-hand side on zero mean.
* Equation per cell c: ``sum_f T_f (P_c - P_nb) = -sum_f U_f`` (``U_f`` outward grain flux), i.e.
  ``A P = b`` with ``A`` the symmetric M-matrix of :mod:`grainfall.fluid.multigrid`.
* Pressure gradient on the faces, ``(P_c - P_{c-1}) / dx`` (0 on the walls, the no-flux condition),
  which is what the grains feel (:mod:`.coupling`); at cell centres (output, Darcy velocity) the
  mean of the two face gradients, second order in the interior.

The total volume flux through a face, ``U_f - T_f (P_nb - P_c)`` (= ``phi v_f + (1 - phi) u``
integrated over the face, Eq. 15 with Eq. 12), then sums to zero over any horizontal line of faces
to the solver tolerance: what goes down with the grains comes up with the liquid.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "harmonic_mean",
    "face_transmissibility",
    "face_gradient",
    "grain_face_flux",
    "net_outflow",
    "cell_gradient",
    "poisson_rhs",
    "volume_flux_y",
]


def _harmonic_mean_py(a: float, b: float) -> float:
    """Face permeability from its two cells, ``2 a b / (a + b)`` (0 if both are 0), in the units
    of ``a`` and ``b`` (e.g. kappa/mu [m^2/(Pa s)])."""
    s = a + b
    return 2.0 * a * b / s if s > 0.0 else 0.0


harmonic_mean = njit(inline="always", cache=True, error_model="numpy")(_harmonic_mean_py)


def _tx_face_py(j, i, k_over_mu, gx):
    """Vertical face ``(j, i)`` of :func:`face_transmissibility`: ``gx k_face`` (walls 0)."""
    nx = k_over_mu.shape[1]
    if i == 0 or i == nx:
        return 0.0
    return gx * harmonic_mean(k_over_mu[j, i - 1], k_over_mu[j, i])


_tx_face = njit(inline="always", cache=True, error_model="numpy")(_tx_face_py)


def _ty_face_py(j, i, k_over_mu, gy):
    """Horizontal face ``(j, i)`` of :func:`face_transmissibility`: ``gy k_face`` (walls 0)."""
    ny = k_over_mu.shape[0]
    if j == 0 or j == ny:
        return 0.0
    return gy * harmonic_mean(k_over_mu[j - 1, i], k_over_mu[j, i])


_ty_face = njit(inline="always", cache=True, error_model="numpy")(_ty_face_py)


def _flux_xface_py(j, i, ux_face, dy):
    """Grain volume flux through vertical face ``(j, i)``, ``dy ux_face`` (walls 0) [m^2/s]."""
    nx = ux_face.shape[1] - 1
    return dy * ux_face[j, i] if 0 < i < nx else 0.0


_flux_xface = njit(inline="always", cache=True, error_model="numpy")(_flux_xface_py)


def _flux_yface_py(j, i, uy_face, dx):
    """Grain volume flux through horizontal face ``(j, i)``, ``dx uy_face`` (walls 0)."""
    ny = uy_face.shape[0] - 1
    return dx * uy_face[j, i] if 0 < j < ny else 0.0


_flux_yface = njit(inline="always", cache=True, error_model="numpy")(_flux_yface_py)


def _grad_xface_py(j, i, P, dx):
    """``(P[j, i] - P[j, i-1]) / dx`` on vertical face ``(j, i)`` (walls 0) [Pa/m]."""
    nx = P.shape[1]
    if i == 0 or i == nx:
        return 0.0
    return (P[j, i] - P[j, i - 1]) / dx


_grad_xface = njit(inline="always", cache=True, error_model="numpy")(_grad_xface_py)


def _grad_yface_py(j, i, P, dy):
    """``(P[j, i] - P[j-1, i]) / dy`` on horizontal face ``(j, i)`` (walls 0) [Pa/m]."""
    ny = P.shape[0]
    if j == 0 or j == ny:
        return 0.0
    return (P[j, i] - P[j - 1, i]) / dy


_grad_yface = njit(inline="always", cache=True, error_model="numpy")(_grad_yface_py)


def _outflow_py(j, i, fx, fy):
    """Net outflow of the face fluxes of cell ``(j, i)`` (V div u) [m^2/s]."""
    return fx[j, i + 1] - fx[j, i] + fy[j + 1, i] - fy[j, i]


_outflow = njit(inline="always", cache=True, error_model="numpy")(_outflow_py)


def _cell_gradient_py(j, i, P, dx, dy, dpdx, dpdy):
    """Cell ``(j, i)`` of :func:`cell_gradient`: mean of its two face gradients [Pa/m]."""
    ny, nx = P.shape
    gw = (P[j, i] - P[j, i - 1]) / dx if i > 0 else 0.0
    ge = (P[j, i + 1] - P[j, i]) / dx if i < nx - 1 else 0.0
    dpdx[j, i] = 0.5 * (gw + ge)
    gs = (P[j, i] - P[j - 1, i]) / dy if j > 0 else 0.0
    gn = (P[j + 1, i] - P[j, i]) / dy if j < ny - 1 else 0.0
    dpdy[j, i] = 0.5 * (gs + gn)


_cell_gradient = njit(inline="always", cache=True, error_model="numpy")(_cell_gradient_py)


@njit(cache=True, error_model="numpy")
def face_transmissibility(k_over_mu, dx, dy, tx, ty):
    """Face transmissibilities of ``div(k grad .)`` in flux form (harmonic face mean).

    Parameters
    ----------
    k_over_mu : (ny, nx) cell mobility kappa/mu (or any diffusivity-like coefficient) [m^2/(Pa s)]
    dx, dy : cell size [m]
    tx : (ny, nx + 1) out, ``k_face * dy / dx`` on vertical faces; walls 0 [m^2/(Pa s)]
    ty : (ny + 1, nx) out, ``k_face * dx / dy`` on horizontal faces; walls 0 [m^2/(Pa s)]
    """
    ny, nx = k_over_mu.shape
    gx = dy / dx
    gy = dx / dy
    for j in range(ny):
        for i in range(nx + 1):
            tx[j, i] = _tx_face(j, i, k_over_mu, gx)
    for j in range(ny + 1):
        for i in range(nx):
            ty[j, i] = _ty_face(j, i, k_over_mu, gy)


@njit(cache=True, error_model="numpy")
def grain_face_flux(ux_face, uy_face, dx, dy, fx, fy):
    """Grain volume flux per unit depth through every face [m^2/s].

    Parameters
    ----------
    ux_face : (ny, nx + 1) grain v_x deposited on the vertical faces [m/s]
    uy_face : (ny + 1, nx) grain v_y deposited on the horizontal faces [m/s]
    dx, dy : cell size [m]
    fx : (ny, nx + 1) out, ``dy * ux_face`` (positive towards +x); walls 0
    fy : (ny + 1, nx) out, ``dx * uy_face`` (positive towards +y); walls 0
    """
    ny = ux_face.shape[0]
    nx = uy_face.shape[1]
    for j in range(ny):
        for i in range(nx + 1):
            fx[j, i] = _flux_xface(j, i, ux_face, dy)
    for j in range(ny + 1):
        for i in range(nx):
            fy[j, i] = _flux_yface(j, i, uy_face, dx)


@njit(cache=True, error_model="numpy")
def face_gradient(P, dx, dy, gx, gy):
    """Pressure gradient on the faces [Pa/m]: ``gx`` (ny, nx + 1), ``gy`` (ny + 1, nx); walls 0."""
    ny, nx = P.shape
    for j in range(ny):
        for i in range(nx + 1):
            gx[j, i] = _grad_xface(j, i, P, dx)
    for j in range(ny + 1):
        for i in range(nx):
            gy[j, i] = _grad_yface(j, i, P, dy)


@njit(cache=True, error_model="numpy")
def net_outflow(fx, fy, out):
    """Net outflow of face fluxes per cell, ``V * div`` [m^2/s for volume fluxes per depth]."""
    ny, nx = out.shape
    for j in range(ny):
        for i in range(nx):
            out[j, i] = _outflow(j, i, fx, fy)


@njit(cache=True, error_model="numpy")
def poisson_rhs(fx, fy, b):
    """Right-hand side of Eq. (21), ``b = -(net grain outflow)``, projected on zero mean.

    Returns the mean that was removed (rounding only, the sum telescopes) [m^2/s].
    """
    ny, nx = b.shape
    s = 0.0
    for j in range(ny):
        for i in range(nx):
            v = -_outflow(j, i, fx, fy)
            b[j, i] = v
            s += v
    s /= nx * ny
    for j in range(ny):
        for i in range(nx):
            b[j, i] -= s
    return s


@njit(cache=True, error_model="numpy")
def cell_gradient(P, dx, dy, dpdx, dpdy):
    """Cell-centred gradient: mean of the two face gradients, 0 on wall faces [Pa/m].

    Parameters
    ----------
    P : (ny, nx) pressure [Pa]
    dx, dy : cell size [m]
    dpdx, dpdy : (ny, nx) out [Pa/m]
    """
    ny, nx = P.shape
    for j in range(ny):
        for i in range(nx):
            _cell_gradient(j, i, P, dx, dy, dpdx, dpdy)


def volume_flux_y(P: np.ndarray, ty: np.ndarray, fy: np.ndarray) -> np.ndarray:
    """Total volume flux (grains + Darcy) through each horizontal face line, ``(ny + 1,)``.

    ``sum_i [fy - ty (P_j - P_{j-1})]`` per face row [m^2/s per unit depth]; zero for Eq. (21).
    """
    ny, nx = P.shape
    q = fy.copy()
    q[1:ny] -= ty[1:ny] * (P[1:] - P[:-1])
    return q.sum(axis=1)
