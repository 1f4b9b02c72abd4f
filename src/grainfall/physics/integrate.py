"""Velocity Verlet with plate friction (Sec. III B, Niebling et al. 2010).

One grain step of length dt:

1. kick and drift: v <- v + (F/m) dt/2 with friction, x <- x + v dt
   (:func:`grainfall.physics.stepper.kick_drift_displacement`);
2. the contact forces at the new positions (the dashpot with the predicted end-of-step velocity);
3. ``kick``: v <- v + (F/m) dt/2 with friction.

``F`` is the sum of the contact force and the external force (gravity with buoyancy,
(rho_m - rho_f) V_a g, and the fluid force of Eq. 25, held between fluid solves); ``m`` is the
inertial mass m + rho_f phi / rho_n (Eq. 25). ``damp`` is a global viscous damping rate [1/s],
zero in a physical run and used only by the dry deposition that makes the initial packing.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from grainfall.physics.friction import apply_plate_friction, friction_bound

__all__ = ["kick", "external_forces", "ExternalParams"]


class ExternalParams(NamedTuple):
    """The scalars of the external force of Eq. (25) besides the fluid terms
    (:func:`external_forces`): grain density rho_m [kg/m^3], buoyant fluid density rho_f
    [kg/m^3] (0 without buoyancy), gravity g [m/s^2], and the unit direction (g_x, g_y) of
    gravity [-]."""

    grain_density: float
    rho_f: float
    gravity: float
    g_x: float
    g_y: float


def _kick_one_py(
    i: int,
    vel: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    gamma_lambda: float,
    half_dt: float,
    damp: float,
) -> tuple[float, float]:
    im = inv_m[i]
    vx = vel[i, 0] + (force[i, 0] + f_ext[i, 0]) * im * half_dt
    vy = vel[i, 1] + (force[i, 1] + f_ext[i, 1]) * im * half_dt
    if damp > 0.0:
        s = 1.0 / (1.0 + damp * half_dt)
        vx *= s
        vy *= s
    if gamma_lambda > 0.0:
        dv = friction_bound(gamma_lambda, radius[i], p_inplane[i]) * im * half_dt
        vx, vy = apply_plate_friction(vx, vy, dv)
    return vx, vy


# plain body, compiled for the CPU here and for the GPU by grainfall.backends.cuda
_kick_one = njit(inline="always", cache=True)(_kick_one_py)


@njit(parallel=True, cache=True)
def kick(
    vel: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    gamma_lambda: float,
    dt: float,
    damp: float,
) -> None:
    """Second half-kick (with plate friction), in place. Units: SI; dt [s]."""
    half = 0.5 * dt
    for i in prange(vel.shape[0]):
        vx, vy = _kick_one(i, vel, force, f_ext, inv_m, radius, p_inplane, gamma_lambda, half, damp)
        vel[i, 0] = vx
        vel[i, 1] = vy


def external_forces(
    mass: np.ndarray,
    m_added: np.ndarray,
    f_fluid: np.ndarray,
    grain_density: float,
    rho_f: float,
    gravity: float,
    g_x: float,
    g_y: float,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    m_inertial: np.ndarray,
) -> None:
    """The external force and the inertial mass of every grain, in place (Eq. 25).

    ``m_inertial = m + m_added`` [kg] (the added fluid mass rho_f phi / rho_n) and its inverse;
    ``f_ext = f_fluid + (rho_m - rho_f) V_a g e`` [N]: the fluid force held since the last update
    plus gravity with buoyancy, ``V_a = m / rho_m``, along the unit direction
    ``e = (g_x, g_y)`` (``(0, -1)`` after the flip, ``(0, +1)`` during the deposition against the
    top wall, a turning direction while the cell turns). ``rho_f`` is the fluid density if
    buoyancy is on, else 0 [kg/m^3]; ``gravity`` g [m/s^2].
    """
    _external_kernel(
        mass, m_added, f_fluid, grain_density, gravity, g_x, g_x * (grain_density - rho_f),
        g_y * (grain_density - rho_f), f_ext, inv_m, m_inertial,
    )  # fmt: skip


@njit(cache=True)
def _external_kernel(mass, m_added, f_fluid, grain_density, gravity, g_x, cx, cy, f_ext, inv_m, mi):
    """:func:`external_forces` grain by grain, in the order its former NumPy expressions
    evaluated (``cx = g_x (rho_m - rho_f)`` formed first, then ``(cx V_a) g``): bitwise the same
    values, without the five temporary arrays. Returns nothing; units as there."""
    for i in range(mass.shape[0]):
        m = mass[i] + m_added[i]
        mi[i] = m
        inv_m[i] = 1.0 / m
        vol = mass[i] / grain_density
        fx = f_fluid[i, 0]
        if g_x != 0.0:  # only while the cell turns (flip.duration > 0)
            fx = fx + cx * vol * gravity
        f_ext[i, 0] = fx
        f_ext[i, 1] = f_fluid[i, 1] + cy * vol * gravity
