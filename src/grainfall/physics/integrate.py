"""Velocity Verlet with plate friction (Sec. III B, Niebling et al. 2010).

One grain step of length dt:

1. ``kick_drift``: v <- v + (F/m) dt/2 with friction, x <- x + v dt;
2. the contact forces at the new positions (with the half-step velocity in the dashpot);
3. ``kick``: v <- v + (F/m) dt/2 with friction.

``F`` is the sum of the contact force and the external force (gravity with buoyancy,
(rho_m - rho_f) V_a g, and the fluid force of Eq. 25, held between fluid solves); ``m`` is the
inertial mass m + rho_f phi / rho_n (Eq. 25). ``damp`` is a global viscous damping rate [1/s],
zero in a physical run and used only by the dry deposition that makes the initial packing.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from grainfall.physics.friction import apply_plate_friction, friction_bound

__all__ = ["kick", "kick_drift"]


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


# plain body, compiled for the CPU here and for the GPU by grainfall.backends.cuda_grains
_kick_one = njit(inline="always", cache=True)(_kick_one_py)


@njit(parallel=True, cache=True)
def kick_drift(
    pos: np.ndarray,
    vel: np.ndarray,
    vel_pred: np.ndarray,
    f_prev: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    gamma_lambda: float,
    dt: float,
    damp: float,
) -> None:
    """First half-kick (with plate friction) and drift, in place. Units: SI; dt [s].

    Also writes ``vel_pred``, the velocity predicted at the end of the step from the last
    acceleration, ``v(t + dt/2) + a(t) dt/2``, which the dashpot (Eq. 31) uses: it keeps the
    restitution coefficient second-order accurate in dt.
    """
    half = 0.5 * dt
    for i in prange(pos.shape[0]):
        vx, vy = _kick_one(i, vel, force, f_ext, inv_m, radius, p_inplane, gamma_lambda, half, damp)
        vel[i, 0] = vx
        vel[i, 1] = vy
        pos[i, 0] += vx * dt
        pos[i, 1] += vy * dt
        im = inv_m[i] * half
        fx = force[i, 0] + f_ext[i, 0]
        fy = force[i, 1] + f_ext[i, 1]
        vel_pred[i, 0] = vx + (2.0 * fx - f_prev[i, 0]) * im
        vel_pred[i, 1] = vy + (2.0 * fy - f_prev[i, 1]) * im
        f_prev[i, 0] = fx
        f_prev[i, 1] = fy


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
