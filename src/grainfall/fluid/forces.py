"""The fluid terms of Eq. (25) per grain, and the fluid velocity of Eq. (12) they read.

Niebling et al. 2010, Eq. (25), per grain of radius a (``V_a = pi a^2 h``, ``S_a = pi a^2``)::

    (m + rho_f phi / rho_n) dv/dt = (rho_m - rho_f) V_a g + F_I - grad P / rho_n
                                    + sigma_t S_a / rho_s + F_gamma

This module supplies the fluid terms (buoyancy, ``(rho_m - rho_f) V_a g``, is applied by the grain
core):

* pressure force ``-grad P / rho_n`` with ``1/rho_n = V_a / rho_s2d``: the volume element ``dV`` of
  the fluid is shared among the grains in it in proportion to their volume, so the force density
  ``-grad P`` is fully given to the grains (2D number density ``rho_n = rho_s2d / V_a``);
* fluid-plate stress ``sigma_t S_a / rho_s`` with ``sigma_t = -12 mu phi^-2.5 v_f / h`` (Eq. 17)
  and ``v_f = u - kappa/(phi mu) grad P`` (Eq. 12), with the 3D-equivalent ``rho_s = (2/3)
  rho_s2d`` exactly as Eq. (25) prints it (``plate_stress_share = "paper"``, the default;
  the paper's check, Sec. III C: 18 % of g at 1 cm/s and rho_s = 0.6 in water). The option
  ``"momentum"`` divides by ``rho_s2d`` instead, the same volume share ``dV = V_a / rho_s2d`` as
  the pressure force (plate area ``dV / h = S_a / rho_s2d``), which makes the plate term the exact
  per-grain share of the stress ``sigma_t / h`` per unit volume; it is 2/3 of the printed term
  (docs/model.md);
* added mass ``rho_f phi / rho_n = rho_f phi V_a / rho_s2d`` (Eqs. 23-25). For the gas ``rho_f`` is
  the configured density (its change with P, below 1e-3 relative, is neglected).

``rho_s2d``, ``grad P`` and ``v_f`` are interpolated to the grain with the deposition kernel
(:mod:`.cic`): ``rho_s2d`` and ``v_f`` with the cell tents, the components of ``grad P`` with the
face tents on which the grain velocity was deposited (so the pressure force is the transpose of the
velocity deposit, which is what makes the drag act on every resolved velocity mode).

*Dilute limit (decision).* ``rho_s2d`` at a grain is bounded below by ``pi a^2 / (dx dy)``, the
solid fraction of the grain spread over one fluid cell: a grain is never given the fluid of more
than one cell (``1/rho_n <= dx dy h``). Interpolated with the cell tents, a lone grain sees its own
deposit only as ``pi a^2/(dx dy) * sum w^2``, which ranges over a factor 4 with the grain's place in
its cell (1/4 at a cell corner, 1 at a centre); the bound replaces that by the same value
everywhere, so the added mass and the pressure and plate forces of a dilute grain do not depend on
where it sits (its terminal velocity is the same to 1 % across a cell, docs/model.md). In packings
(``rho_s2d`` above ~0.13 at 2.5 diameters per cell) the bound is inactive.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from grainfall.fluid.cic import _gather, _grain_cells, _interp_xface, _interp_yface
from grainfall.fluid.permeability import RHO_S_3D_PER_2D, RHO_S_MAX
from grainfall.fluid.twins import twins

__all__ = ["darcy_velocity", "grain_fluid_forces"]


def _grain_force_one_py(
    p,
    stack,
    gpx,
    gpy,
    pos,
    radius,
    dx,
    dy,
    h,
    mu,
    rho_f,
    sw_pressure,
    sw_plate,
    sw_added,
    plate_paper,
    out_force,
    out_added_mass,
    out_gradp,
):
    """Eq. (25) fluid terms of grain p.

    ``stack`` (ny, nx, 3) = (rho_s2d, vfx, vfy) on the cells (cell tents); ``gpx`` (ny, nx+1) and
    ``gpy`` (ny+1, nx) the face pressure gradient (face tents, the transpose of the velocity
    deposit).
    """
    ny, nx, nf = stack.shape
    cell_area = dx * dy
    x = pos[p, 0]
    y = pos[p, 1]
    ia, ib, ja, jb, fx, fy = _grain_cells(x, y, dx, dy, nx, ny)
    rs2 = _gather(stack, 0, ia, ib, ja, jb, fx, fy)
    vx = _gather(stack, 1, ia, ib, ja, jb, fx, fy)
    vy = _gather(stack, 2, ia, ib, ja, jb, fx, fy)
    gx = _interp_xface(gpx, x, y, dx, dy)
    gy = _interp_yface(gpy, x, y, dx, dy)
    a = radius[p]
    s_a = math.pi * a * a
    floor = s_a / cell_area  # dilute bound: at most one cell of fluid per grain
    if rs2 < floor:
        rs2 = floor
    rs = RHO_S_3D_PER_2D * rs2
    if rs > RHO_S_MAX:
        rs = RHO_S_MAX
    phi = 1.0 - rs
    dV = s_a * h / rs2  # 1 / rho_n [m^3]
    fxp = 0.0
    fyp = 0.0
    if sw_pressure:
        fxp -= dV * gx
        fyp -= dV * gy
    if sw_plate:
        # sigma_t S_a / rho_s (Eq. 25 as printed, rho_s = (2/3) rho_s2d) or S_a / rho_s2d
        rho_share = rs if plate_paper else rs2
        c = -12.0 * mu / (phi * phi * math.sqrt(phi)) / h * (s_a / rho_share)
        fxp += c * vx
        fyp += c * vy
    out_force[p, 0] = fxp
    out_force[p, 1] = fyp
    out_added_mass[p] = rho_f * phi * dV if sw_added else 0.0
    out_gradp[p, 0] = gx
    out_gradp[p, 1] = gy


_grain_force_one = njit(inline="always", cache=True, error_model="numpy")(_grain_force_one_py)


def _darcy_cell_py(j, i, ux, uy, k_over_mu, phi, dpdx, dpdy, vfx, vfy, stack, rho_s2d):
    """Cell ``(j, i)`` of :func:`darcy_velocity`: v_f of Eq. (12) [m/s] and the stack row."""
    c = k_over_mu[j, i] / phi[j, i]
    vfx[j, i] = ux[j, i] - c * dpdx[j, i]
    vfy[j, i] = uy[j, i] - c * dpdy[j, i]
    stack[j, i, 0] = rho_s2d[j, i]
    stack[j, i, 1] = vfx[j, i]
    stack[j, i, 2] = vfy[j, i]


_darcy_cell = njit(inline="always", cache=True, error_model="numpy")(_darcy_cell_py)


@twins(cache=True, error_model="numpy")
def _grain_force(
    stack,
    gpx,
    gpy,
    pos,
    radius,
    dx,
    dy,
    h,
    mu,
    rho_f,
    sw_pressure,
    sw_plate,
    sw_added,
    plate_paper,
    out_force,
    out_added_mass,
    out_gradp,
):
    """:func:`_grain_force_one` for every grain (each writes only its own rows)."""
    for p in prange(pos.shape[0]):
        _grain_force_one(
            p,
            stack,
            gpx,
            gpy,
            pos,
            radius,
            dx,
            dy,
            h,
            mu,
            rho_f,
            sw_pressure,
            sw_plate,
            sw_added,
            plate_paper,
            out_force,
            out_added_mass,
            out_gradp,
        )


def grain_fluid_forces(
    stack: np.ndarray,
    gpx: np.ndarray,
    gpy: np.ndarray,
    pos: np.ndarray,
    radius: np.ndarray,
    dx: float,
    dy: float,
    gap: float,
    viscosity: float,
    density: float,
    switches: tuple[bool, bool, bool],
    plate_paper: bool,
    out_force: np.ndarray,
    out_added_mass: np.ndarray,
    out_gradp: np.ndarray,
) -> None:
    """Fluid terms of Eq. (25) for every grain (module docstring).

    Parameters
    ----------
    stack : (ny, nx, 3) rho_s2d [-], v_fx, v_fy [m/s] at the cell centres (:func:`darcy_velocity`)
    gpx, gpy : (ny, nx + 1), (ny + 1, nx) grad P on the vertical / horizontal faces [Pa/m]
    pos : (n, 2) grain positions [m]; radius : (n,) grain radii [m]
    dx, dy : cell size [m]; gap : plate spacing h [m]
    viscosity : mu [Pa s]; density : rho_f [kg/m^3]
    switches : (pressure, plate stress, added mass) on or off
    plate_paper : plate term ``sigma_t S_a / rho_s`` (True) or ``sigma_t S_a / rho_s2d``
    out_force : (n, 2) out, ``-grad P V_a/rho_s2d + sigma_t S_a/rho_s`` [N]
    out_added_mass : (n,) out, ``rho_f phi V_a / rho_s2d`` [kg] (0 if switched off)
    out_gradp : (n, 2) out, grad P at the grain [Pa/m] (always filled)
    """
    _grain_force(
        pos.shape[0],
        stack,
        gpx,
        gpy,
        pos,
        radius,
        dx,
        dy,
        gap,
        viscosity,
        density,
        bool(switches[0]),
        bool(switches[1]),
        bool(switches[2]),
        bool(plate_paper),
        out_force,
        out_added_mass,
        out_gradp,
    )


@njit(cache=True, error_model="numpy")
def darcy_velocity(ux, uy, k_over_mu, phi, dpdx, dpdy, vfx, vfy, stack, rho_s2d):
    """v_f = u - kappa/(phi mu) grad P (Eq. 12) [m/s] on the cells, and the interpolation stack.

    ``ux, uy`` (ny, nx) grain velocity [m/s], ``k_over_mu`` kappa/mu [m^2/(Pa s)], ``phi`` [-],
    ``dpdx, dpdy`` [Pa/m]; out: ``vfx, vfy`` (ny, nx) [m/s] and ``stack`` (ny, nx, 3) =
    (``rho_s2d``, vfx, vfy) for :func:`grain_fluid_forces`.
    """
    ny, nx = ux.shape
    for j in range(ny):
        for i in range(nx):
            _darcy_cell(j, i, ux, uy, k_over_mu, phi, dpdx, dpdy, vfx, vfy, stack, rho_s2d)
