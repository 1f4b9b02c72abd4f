"""Permeability of the granular packing (Niebling et al. 2010, Sec. III A).

* Carman-Kozeny, Eq. (9): ``kappa = a^2 / (9 K) * (1 - rho_s)^3 / rho_s^2`` with K = 5, on the
  3D-equivalent solid fraction ``rho_s = (2/3) rho_s2d``; ``rho_s`` is clamped to ``>= cutoff``
  (0.15) inside kappa only (the relation is not valid for dilute zones; Sec. III A).
* Plate permeability (definition after Eq. 17): ``1/kappa_p = 12 phi^-2.5 / h^2``.
* Their ratio ``f = kappa / (phi kappa_p)`` measures the plates' share of the fluid friction
  (0.0057 at rho_s = 0.6, 0.063 at rho_s = 0.15 for the paper's cell).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "RHO_S_3D_PER_2D",
    "RHO_S_MAX",
    "carman_kozeny",
    "kappa_plate",
    "plate_ratio",
    "kappa_field",
]

#: ratio of random close packing of spheres to that of cylinders (disks): rho_s = (2/3) rho_s2d
RHO_S_3D_PER_2D = 2.0 / 3.0

#: upper bound on rho_s inside kappa (only pathological overlaps exceed it); keeps kappa > 0
RHO_S_MAX = 0.95


def _ck_py(rho_s: float, a: float, K: float, cutoff: float) -> float:
    """Carman-Kozeny permeability, Eq. (9), of one value of rho_s [-] (clamped) [m^2]."""
    r = rho_s
    if r < cutoff:
        r = cutoff
    if r > RHO_S_MAX:
        r = RHO_S_MAX
    phi = 1.0 - r
    return a * a / (9.0 * K) * phi * phi * phi / (r * r)


_ck = njit(inline="always", cache=True, error_model="numpy")(_ck_py)


def _kappa_cell_py(j, i, rho_s2d, a, K, cutoff, mu, out_kappa, out_phi, out_k_over_mu):
    """Cell ``(j, i)`` of :func:`kappa_field` (Eq. 9): kappa [m^2], phi [-], kappa/mu."""
    rs = RHO_S_3D_PER_2D * rho_s2d[j, i]
    if rs > RHO_S_MAX:
        rs = RHO_S_MAX
    k = _ck(rs, a, K, cutoff)
    out_kappa[j, i] = k
    out_phi[j, i] = 1.0 - rs
    out_k_over_mu[j, i] = k / mu


_kappa_cell = njit(inline="always", cache=True, error_model="numpy")(_kappa_cell_py)


def carman_kozeny(rho_s, a: float, K: float = 5.0, cutoff: float = 0.15):
    """Carman-Kozeny permeability, Eq. (9) [m^2].

    Parameters
    ----------
    rho_s : 3D-equivalent solid volume fraction (scalar or array) [-]
    a : grain radius [m]
    K : Carman-Kozeny constant [-] (5 for spheres)
    cutoff : lower bound of rho_s used in kappa [-] (also bounded above by ``RHO_S_MAX``)
    """
    r = np.clip(np.asarray(rho_s, dtype=float), cutoff, RHO_S_MAX)
    k = a * a / (9.0 * K) * (1.0 - r) ** 3 / r**2
    return float(k) if k.ndim == 0 else k


def kappa_plate(phi, h: float):
    """Plate permeability kappa_p [m^2] from ``1/kappa_p = 12 phi^-2.5 / h^2`` (after Eq. 17).

    Parameters
    ----------
    phi : porosity [-]
    h : plate spacing [m]
    """
    phi = np.asarray(phi, dtype=float)
    k = h * h * phi**2.5 / 12.0
    return float(k) if k.ndim == 0 else k


def plate_ratio(rho_s, a: float, h: float, K: float = 5.0, cutoff: float = 0.15):
    """``f = kappa / (phi kappa_p)`` (Sec. III A, after Eq. 20) [-], with phi = 1 - rho_s."""
    rho_s = np.asarray(rho_s, dtype=float)
    phi = 1.0 - rho_s
    return carman_kozeny(rho_s, a, K, cutoff) / (phi * kappa_plate(phi, h))


@njit(cache=True, error_model="numpy")
def kappa_field(
    rho_s2d: np.ndarray,
    a: float,
    K: float,
    cutoff: float,
    mu: float,
    out_kappa: np.ndarray,
    out_phi: np.ndarray,
    out_k_over_mu: np.ndarray,
) -> None:
    """Grid fields from the deposited 2D solid fraction (Eq. 9, Sec. III A).

    Parameters
    ----------
    rho_s2d : (ny, nx) 2D solid area fraction [-]
    a : mean grain radius [m]
    K : Carman-Kozeny constant [-]
    cutoff : lower bound of rho_s inside kappa [-]
    mu : fluid viscosity [Pa s]
    out_kappa : (ny, nx) out, permeability [m^2]
    out_phi : (ny, nx) out, porosity ``1 - (2/3) rho_s2d`` (bounded below by 1 - RHO_S_MAX) [-]
    out_k_over_mu : (ny, nx) out, mobility kappa / mu [m^2 / (Pa s)]
    """
    ny, nx = rho_s2d.shape
    for j in range(ny):
        for i in range(nx):
            _kappa_cell(j, i, rho_s2d, a, K, cutoff, mu, out_kappa, out_phi, out_k_over_mu)
