"""Grain-grain and grain-wall contacts: linear spring (Eq. 26), normal dashpot (Eq. 31), and the
per-grain in-plane stress of Eq. (27), Niebling et al. 2010.

One body per force law: :func:`normal_force` is the only place the contact law is written; the
CPU loop below and the GPU loop (:mod:`grainfall.backends.cuda`) call it. Each per-contact
and per-grain body is a plain function (``_normal_force_py``, ``_grain_contacts_py``) compiled by
``numba.njit`` here and by ``numba.cuda.jit(device=True)`` for the GPU.

Sign conventions: ``n`` is the unit vector from the centre of grain *a* to the contact (towards
grain *b* or the wall); the overlap ``d = a + b - |x_b - x_a| > 0`` in contact. The force on *a* is
``-f_n n`` with ``f_n = k d + gamma_d v_n`` and ``v_n = (v_a - v_b) . n`` the approach speed, so
Eqs. (26) and (31) read ``F_I = -k d n`` and ``F_d = -gamma_d (v_r . n) n``. The dashpot
coefficient of each contact is ``gamma_d = 2 zeta sqrt(k m*)`` with the pair's reduced (inertial)
mass ``m*``, which makes the restitution coefficient ``e`` the same for all mass ratios.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange, uint32

__all__ = [
    "damping_ratio",
    "contact_time",
    "restitution_from_damping",
    "normal_force",
    "grain_contacts",
    "contact_forces",
]


def damping_ratio(restitution: float) -> float:
    """Damping ratio zeta of a linear spring-dashpot with restitution ``e`` [-].

    ``e = exp(-pi zeta / sqrt(1 - zeta^2))``  =>  ``zeta = -ln e / sqrt(pi^2 + ln^2 e)``.
    e = 0.55 gives zeta = 0.187.
    """
    if not 0.0 < restitution <= 1.0:
        raise ValueError(f"contacts.restitution must be in (0, 1]; got {restitution}")
    le = math.log(restitution)
    return -le / math.sqrt(math.pi**2 + le**2)


def restitution_from_damping(zeta: float) -> float:
    """Restitution coefficient of a linear spring-dashpot with damping ratio ``zeta`` [-]."""
    return math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta**2))


def contact_time(k: float, m_reduced: float, zeta: float) -> float:
    """Duration of a binary linear spring-dashpot contact [s].

    ``t_c = pi / (omega_0 sqrt(1 - zeta^2))`` with ``omega_0 = sqrt(k / m*)``; ``k`` [N/m],
    ``m_reduced`` = m* [kg].
    """
    return math.pi / (math.sqrt(k / m_reduced) * math.sqrt(1.0 - zeta**2))


def _normal_force_py(d: float, vn: float, k: float, zeta: float, m_red: float, dt: float) -> float:
    """Normal contact force magnitude f_n [N] (Eqs. 26 and 31).

    ``d`` overlap [m], ``vn`` approach speed [m/s], ``k`` spring constant [N/m], ``zeta`` damping
    ratio [-], ``m_red`` reduced mass [kg], ``dt`` time step [s]. Positive is repulsive. The
    dashpot may make f_n slightly attractive at the end of a contact, as in the linear
    spring-dashpot model whose restitution is ``exp(-pi zeta / sqrt(1 - zeta^2))``.

    The dashpot force ``gamma_d v_n`` jumps at the start and the end of a contact, which happen
    between time steps. When the contact began (or will end) within one step of now,
    ``tau = d / |v_n| < dt``, the dashpot impulse of the step is weighted by
    ``w = tau / dt + 1/2`` so that the impulse over the contact matches the continuous one;
    otherwise ``w = 1``. This removes the O(dt / t_c) phase error of the restitution coefficient.
    """
    gamma = 2.0 * zeta * math.sqrt(k * m_red)
    avn = abs(vn)
    w = 1.0
    if d < avn * dt:
        w = d / (avn * dt) + 0.5
    return k * d + gamma * vn * w


# The law bodies are plain Python functions, compiled here for the CPU and by
# grainfall.backends.cuda with numba.cuda.jit(device=True) for the GPU.
normal_force = njit(inline="always", cache=True)(_normal_force_py)


def _grain_contacts_py(
    i: int,
    pos: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    m_inertial: np.ndarray,
    nbr: np.ndarray,
    nnb: np.ndarray,
    k: float,
    zeta: float,
    width: float,
    height: float,
    dt: float,
    walls: np.ndarray,
) -> tuple[float, float, float, float]:
    """Contact force (fx, fy) [N] on grain ``i``, its stress sum ``s = sum_b (a - d/2) f_n``
    [N m] (Eq. 27: P_g,par = s / (2 V_a)) and its largest overlap [m]. Arguments as in
    :func:`contact_forces`."""
    xi = pos[i, 0]
    yi = pos[i, 1]
    vxi = vel[i, 0]
    vyi = vel[i, 1]
    ri = radius[i]
    mi = m_inertial[i]
    fx = 0.0
    fy = 0.0
    s = 0.0  # sum_b x^b . (-f^b) = sum_b (a - d/2) f_n
    ov = 0.0
    for c in range(nnb[i]):
        # unsigned, so the compiled loads skip the wrap-around of negative indices (none occur)
        j = uint32(nbr[i, c])
        dx = pos[j, 0] - xi
        dy = pos[j, 1] - yi
        rs = ri + radius[j]
        r2 = dx * dx + dy * dy
        if r2 < rs * rs:
            dist = math.sqrt(r2)
            d = rs - dist
            nx = dx / dist
            ny = dy / dist
            vn = (vxi - vel[j, 0]) * nx + (vyi - vel[j, 1]) * ny
            mj = m_inertial[j]
            fn = normal_force(d, vn, k, zeta, mi * mj / (mi + mj), dt)
            fx -= fn * nx
            fy -= fn * ny
            s += (ri - 0.5 * d) * fn
            if d > ov:
                ov = d
    # The four rigid walls, same law with m* = m_a (Sec. III; SPEC §2).
    if walls[0]:
        d = ri - xi
        if d > 0.0:
            fn = normal_force(d, -vxi, k, zeta, mi, dt)
            fx += fn
            s += (ri - 0.5 * d) * fn
            if d > ov:
                ov = d
    if walls[1]:
        d = ri - (width - xi)
        if d > 0.0:
            fn = normal_force(d, vxi, k, zeta, mi, dt)
            fx -= fn
            s += (ri - 0.5 * d) * fn
            if d > ov:
                ov = d
    if walls[2]:
        d = ri - yi
        if d > 0.0:
            fn = normal_force(d, -vyi, k, zeta, mi, dt)
            fy += fn
            s += (ri - 0.5 * d) * fn
            if d > ov:
                ov = d
    if walls[3]:
        d = ri - (height - yi)
        if d > 0.0:
            fn = normal_force(d, vyi, k, zeta, mi, dt)
            fy -= fn
            s += (ri - 0.5 * d) * fn
            if d > ov:
                ov = d
    return fx, fy, s, ov


grain_contacts = njit(inline="always", cache=True)(_grain_contacts_py)


@njit(parallel=True, fastmath=False, cache=True)
def contact_forces(
    pos: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    m_inertial: np.ndarray,
    nbr: np.ndarray,
    nnb: np.ndarray,
    k: float,
    zeta: float,
    width: float,
    height: float,
    gap: float,
    dt: float,
    walls: np.ndarray,
    force: np.ndarray,
    p_inplane: np.ndarray,
    max_overlap: np.ndarray,
) -> None:
    """Contact force on every grain and its in-plane pressure (Eqs. 26, 27, 31).

    Parameters
    ----------
    pos, vel : (n, 2) positions [m] and velocities [m/s]
    radius : (n,) radii a [m]
    m_inertial : (n,) inertial mass m + added fluid mass [kg] (enters gamma_d via m*)
    nbr, nnb : neighbour list rows and counts (full list: each pair appears twice)
    k : spring constant [N/m]; zeta : damping ratio [-]
    width, height : cell size [m] (walls at x = 0, W and y = 0, H); gap : plate spacing h [m]
    dt : time step [s] (for the dashpot's onset correction, see :func:`normal_force`)
    walls : (4,) bool-like flags for the left, right, bottom, top walls
    force : (n, 2) out, contact force [N]
    p_inplane : (n,) out, P_g,par = -(sigma_11 + sigma_22)/2 [Pa] with
        sigma_ij = (1/V_a) sum_b x_i^b f_j^b (Eq. 27), x^b the contact point relative to the
        centre (at the middle of the overlap) and V_a = pi a^2 h
    max_overlap : (n,) out, largest overlap of the grain relative to its radius [-]
    """
    for i in prange(pos.shape[0]):
        fx, fy, s, ov = grain_contacts(
            i, pos, vel, radius, m_inertial, nbr, nnb, k, zeta, width, height, dt, walls
        )
        ri = radius[i]
        force[i, 0] = fx
        force[i, 1] = fy
        p_inplane[i] = s / (2.0 * math.pi * ri * ri * gap)
        max_overlap[i] = ov / ri
