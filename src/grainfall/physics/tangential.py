"""Tangential friction between grains and at the walls, with grain rotation: an option beyond the
paper's model (docs/model.md, "Tangential friction: an option").

The paper's grains are frictionless (Sec. III: only the normal spring of Eq. 26 and the normal
dashpot of Eq. 31 act between grains) and feel friction only from the two plates (Eq. 30). With
``contacts.grain_friction`` or ``contacts.wall_friction`` above zero, each contact also carries a
Cundall-Strack tangential spring with a Coulomb limit, and the grains rotate:

- the tangential displacement ``xi`` of each contact [m] grows by ``v_t dt`` per step, with
  ``v_t = (v_a - v_b) . t + omega_a l_a + omega_b l_b`` the sliding speed of grain *a*'s surface
  over *b*'s at the contact point, ``t = (-n_y, n_x)`` the tangent (``n`` from *a*'s centre to the
  contact) and ``l = a - d/2`` the lever arms (the contact point at the middle of the overlap);
  a wall moves with ``v = 0``, ``omega = 0``; the spring grows with ``v_t`` at the step's middle
  (the velocities the drift moves the grains with, so an undamped sticking contact stores and
  returns its energy), the dashpot reads ``v_t`` predicted at the step's end;
- the tangential force on *a* is ``f_t t`` with ``f_t = -k_t xi - gamma_t v_t``, limited to
  ``|f_t| <= mu max(f_n, 0)``; at the limit the spring is set to ``xi = -f_t / k_t`` (sliding);
- ``k_t = contacts.tangential_stiffness * k`` and ``gamma_t = 2 zeta sqrt(k_t m*)`` (the normal
  contact's damping ratio);
- the torque on *a* is ``l_a f_t``; the moment of inertia is that of a cylinder between the plates,
  ``I = m a^2 / 2`` (no added fluid mass in rotation);
- a contact that opens forgets its spring (``xi = 0``); when the neighbour list is rebuilt, each
  contact's spring moves with it to its new slot (:func:`transfer_history`).

The in-plane stress of Eq. (27) is unchanged: the tangential force is perpendicular to the lever
``x^b = l n``, so it adds nothing to the trace ``x^b . f^b``. Both grains of a pair compute the same
``xi`` and ``f_t`` in the same floating-point operations, so Newton's third law holds exactly and
results stay bitwise independent of the thread count.

The plain bodies (``_*_py``) are compiled here for the CPU; the CUDA engine does not run this
option (``run.backend = "cuda"`` with friction between grains is refused).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from grainfall.physics.contacts import normal_force
from grainfall.physics.integrate import kick
from grainfall.physics.neighbours import bin_cells, build_neighbours
from grainfall.physics.stepper import STATUS_DONE, STATUS_OVERFLOW, STATUS_REORDER, _drift_one

__all__ = [
    "tangential_force",
    "frictional_contacts",
    "transfer_history",
    "advance_frictional",
    "kick_rotation",
]

#: the walls' outward normals (from the grain's centre towards the wall): left, right, bottom, top
_WALL_NX = (-1.0, 1.0, 0.0, 0.0)
_WALL_NY = (0.0, 0.0, -1.0, 1.0)


def _tangential_force_py(
    xi: float,
    vs: float,
    vt: float,
    fn: float,
    kt: float,
    zeta: float,
    m_red: float,
    mu: float,
    dt: float,
) -> tuple[float, float]:
    """Tangential force f_t [N] (along the tangent t, on grain *a*) and the new spring xi [m].

    ``xi`` the spring before this step [m], ``vs`` the sliding speed over the step (at its
    middle, where the positions' drift takes the velocities: the spring then stores no energy
    that the grains' motion did not put in) [m/s], ``vt`` the sliding speed at the end of the
    step (predicted, for the dashpot) [m/s], ``fn`` the normal
    force [N] (Eqs. 26, 31), ``kt`` the tangential stiffness [N/m], ``zeta`` the damping ratio,
    ``m_red`` the pair's reduced mass [kg], ``mu`` the Coulomb coefficient [-], ``dt`` the spring's
    time increment [s] (0: evaluate without advancing the spring).
    """
    x = xi + vs * dt
    ft = -kt * x - 2.0 * zeta * math.sqrt(kt * m_red) * vt
    cap = mu * fn if fn > 0.0 else 0.0
    if abs(ft) > cap:
        ft = cap if ft > 0.0 else -cap
        x = -ft / kt
    return ft, x


tangential_force = njit(inline="always", cache=True)(_tangential_force_py)


def _frictional_contacts_py(
    i: int,
    pos: np.ndarray,
    vel: np.ndarray,
    omega: np.ndarray,
    vel_h: np.ndarray,
    omega_h: np.ndarray,
    radius: np.ndarray,
    m_inertial: np.ndarray,
    nbr: np.ndarray,
    nnb: np.ndarray,
    xi: np.ndarray,
    xi_wall: np.ndarray,
    k: float,
    zeta: float,
    kt: float,
    mu: float,
    mu_wall: float,
    width: float,
    height: float,
    dt: float,
    dt_spring: float,
    walls: np.ndarray,
) -> tuple[float, float, float, float, float]:
    """Contact force (fx, fy) [N] and torque [N m] on grain ``i``, its stress sum
    ``s = sum_b (a - d/2) f_n`` [N m] (Eq. 27) and its largest overlap [m]; advances the grain's
    springs ``xi[i, :]`` and ``xi_wall[i, :]`` by ``dt_spring`` [s]. ``vel`` and ``omega`` are the
    velocities the dashpots read (predicted at the end of the step), ``vel_h`` and ``omega_h``
    those of the step's middle, which advance the springs (the drift's)."""
    xi_ = pos[i, 0]
    yi = pos[i, 1]
    vxi = vel[i, 0]
    vyi = vel[i, 1]
    wi = omega[i]
    vxh = vel_h[i, 0]
    vyh = vel_h[i, 1]
    wh = omega_h[i]
    ri = radius[i]
    mi = m_inertial[i]
    fx = 0.0
    fy = 0.0
    tq = 0.0
    s = 0.0
    ov = 0.0
    for c in range(nnb[i]):
        j = nbr[i, c]
        dx = pos[j, 0] - xi_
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
            m_red = mi * mj / (mi + mj)
            fn = normal_force(d, vn, k, zeta, m_red, dt)
            li = ri - 0.5 * d
            lj = radius[j] - 0.5 * d
            # the same sum, in the same order, as grain j computes for this pair
            vt = ((vxi - vel[j, 0]) * -ny + (vyi - vel[j, 1]) * nx) + (wi * li + omega[j] * lj)
            vs = ((vxh - vel_h[j, 0]) * -ny + (vyh - vel_h[j, 1]) * nx) + (
                wh * li + omega_h[j] * lj
            )
            ft, x = tangential_force(xi[i, c], vs, vt, fn, kt, zeta, m_red, mu, dt_spring)
            xi[i, c] = x
            fx += -fn * nx - ft * ny
            fy += -fn * ny + ft * nx
            tq += li * ft
            s += li * fn
            if d > ov:
                ov = d
        else:
            xi[i, c] = 0.0
    for w in range(4):
        if not walls[w]:
            continue
        if w == 0:
            d = ri - xi_
        elif w == 1:
            d = ri - (width - xi_)
        elif w == 2:
            d = ri - yi
        else:
            d = ri - (height - yi)
        if d > 0.0:
            nx = _WALL_NX[w]
            ny = _WALL_NY[w]
            fn = normal_force(d, vxi * nx + vyi * ny, k, zeta, mi, dt)
            li = ri - 0.5 * d
            vt = (vxi * -ny + vyi * nx) + wi * li
            vs = (vxh * -ny + vyh * nx) + wh * li
            ft, x = tangential_force(xi_wall[i, w], vs, vt, fn, kt, zeta, mi, mu_wall, dt_spring)
            xi_wall[i, w] = x
            fx += -fn * nx - ft * ny
            fy += -fn * ny + ft * nx
            tq += li * ft
            s += li * fn
            if d > ov:
                ov = d
        else:
            xi_wall[i, w] = 0.0
    return fx, fy, tq, s, ov


_frictional_contacts = njit(inline="always", cache=True)(_frictional_contacts_py)


@njit(parallel=True, cache=True)
def frictional_contacts(
    pos: np.ndarray,
    vel: np.ndarray,
    omega: np.ndarray,
    vel_h: np.ndarray,
    omega_h: np.ndarray,
    radius: np.ndarray,
    m_inertial: np.ndarray,
    nbr: np.ndarray,
    nnb: np.ndarray,
    xi: np.ndarray,
    xi_wall: np.ndarray,
    k: float,
    zeta: float,
    kt: float,
    mu: float,
    mu_wall: float,
    width: float,
    height: float,
    gap: float,
    dt: float,
    dt_spring: float,
    walls: np.ndarray,
    force: np.ndarray,
    torque: np.ndarray,
    p_inplane: np.ndarray,
    max_overlap: np.ndarray,
) -> None:
    """Contact forces and torques of every grain with tangential friction, the in-plane pressure
    (Eq. 27) and the largest overlaps (see the module docstring; units SI). ``vel``, ``omega``:
    the predicted end-of-step velocities (the dashpots); ``vel_h``, ``omega_h``: those of the
    step's middle, which advance the springs by ``dt_spring`` [s] (0: evaluate them as they
    are)."""
    for i in prange(pos.shape[0]):
        fx, fy, tq, s, ov = _frictional_contacts(
            i, pos, vel, omega, vel_h, omega_h, radius, m_inertial, nbr, nnb, xi, xi_wall, k,
            zeta, kt, mu, mu_wall, width, height, dt, dt_spring, walls,
        )  # fmt: skip
        ri = radius[i]
        force[i, 0] = fx
        force[i, 1] = fy
        torque[i] = tq
        p_inplane[i] = s / (2.0 * math.pi * ri * ri * gap)
        max_overlap[i] = ov / ri


@njit(parallel=True, cache=True)
def transfer_history(
    old_nbr: np.ndarray,
    old_nnb: np.ndarray,
    old_xi: np.ndarray,
    nbr: np.ndarray,
    nnb: np.ndarray,
    xi: np.ndarray,
) -> None:
    """Move each contact's spring from its slot in the old neighbour list to its slot in the new
    one (a pair missing from the old list starts at ``xi = 0``); ``xi`` [m] is written."""
    for i in prange(nbr.shape[0]):
        for c in range(nnb[i]):
            j = nbr[i, c]
            v = 0.0
            for q in range(old_nnb[i]):
                if old_nbr[i, q] == j:
                    v = old_xi[i, q]
                    break
            xi[i, c] = v


def _inv_inertia(mass: float, radius: float) -> float:
    return 2.0 / (mass * radius * radius)


_inv_I = njit(inline="always", cache=True)(_inv_inertia)


@njit(parallel=True, cache=True)
def kick_rotation(
    omega: np.ndarray,
    torque: np.ndarray,
    mass: np.ndarray,
    radius: np.ndarray,
    dt: float,
    damp: float,
) -> None:
    """Half-kick of the angular velocities [rad/s], in place: ``omega += torque / I dt/2`` with
    ``I = m a^2 / 2`` [kg m^2] and the global damping rate ``damp`` [1/s]."""
    half = 0.5 * dt
    for i in prange(omega.shape[0]):
        w = omega[i] + torque[i] * _inv_I(mass[i], radius[i]) * half
        if damp > 0.0:
            w *= 1.0 / (1.0 + damp * half)
        omega[i] = w


@njit(parallel=True, cache=True)
def _drift_frictional(
    pos: np.ndarray,
    vel: np.ndarray,
    vel_pred: np.ndarray,
    f_prev: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    mass: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    omega: np.ndarray,
    omega_pred: np.ndarray,
    torque: np.ndarray,
    torque_prev: np.ndarray,
    ref: np.ndarray,
    gamma_lambda: float,
    dt: float,
    damp: float,
) -> float:
    """First half-kick (translation with plate friction, rotation) and drift; the predicted
    end-of-step velocities for the dashpots; returns the largest displacement since the last
    neighbour build [m]. The translation is the frictionless engine's body
    (:func:`grainfall.physics.stepper._drift_one_py`); the rotation follows it."""
    half = 0.5 * dt
    m = 0.0
    for i in prange(pos.shape[0]):
        d2 = _drift_one(
            i, pos, pos, vel, vel_pred, f_prev, force, f_ext, inv_m, radius, p_inplane, ref,
            gamma_lambda, dt, damp,
        )  # fmt: skip
        ii = _inv_I(mass[i], radius[i]) * half
        w = omega[i] + torque[i] * ii
        if damp > 0.0:
            w *= 1.0 / (1.0 + damp * half)
        omega[i] = w
        omega_pred[i] = w + (2.0 * torque[i] - torque_prev[i]) * ii
        torque_prev[i] = torque[i]
        m = max(m, d2)
    return math.sqrt(m)


@njit(cache=True)
def advance_frictional(
    n_steps: int,
    pos: np.ndarray,
    vel: np.ndarray,
    vel_pred: np.ndarray,
    f_prev: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    m_inertial: np.ndarray,
    mass: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    max_overlap: np.ndarray,
    omega: np.ndarray,
    omega_pred: np.ndarray,
    torque: np.ndarray,
    torque_prev: np.ndarray,
    nbr: np.ndarray,
    nnb: np.ndarray,
    xi: np.ndarray,
    xi_wall: np.ndarray,
    old_nbr: np.ndarray,
    old_nnb: np.ndarray,
    old_xi: np.ndarray,
    ref: np.ndarray,
    builds: np.ndarray,
    reorder_interval: int,
    skin: float,
    sx: float,
    sy: float,
    ncx: int,
    ncy: int,
    k: float,
    zeta: float,
    kt: float,
    mu: float,
    mu_wall: float,
    width: float,
    height: float,
    gap: float,
    walls: np.ndarray,
    gamma_lambda: float,
    dt: float,
    damp: float,
) -> tuple[int, int]:
    """Advance up to ``n_steps`` steps with tangential friction; returns (steps done, status),
    as :func:`grainfall.physics.stepper.advance`. At a neighbour rebuild inside the loop the
    springs move to their new slots; with STATUS_OVERFLOW the list before the (truncated) build
    is in ``old_nbr``, ``old_nnb``, ``old_xi`` for the caller to go back to."""
    half_skin = 0.5 * skin
    for s in range(n_steps):
        disp = _drift_frictional(
            pos, vel, vel_pred, f_prev, force, f_ext, inv_m, mass, radius, p_inplane, omega,
            omega_pred, torque, torque_prev, ref, gamma_lambda, dt, damp,
        )  # fmt: skip
        if disp > half_skin:
            if reorder_interval > 0 and (builds[0] + 1) % reorder_interval == 0:
                return s, STATUS_REORDER
            old_nbr[:, :] = nbr
            old_nnb[:] = nnb
            old_xi[:, :] = xi
            cell_of, cell_start, cell_items = bin_cells(pos, sx, sy, ncx, ncy)
            need = build_neighbours(
                pos, radius, skin, cell_of, cell_start, cell_items, ncx, ncy, nbr, nnb
            )
            builds[0] += 1
            ref[:, :] = pos
            if need > nbr.shape[1]:
                return s, STATUS_OVERFLOW
            transfer_history(old_nbr, old_nnb, old_xi, nbr, nnb, xi)
        # contact forces and torques, the springs advanced by dt with the mid-step velocities,
        # then the second half-kicks (separate parallel loops: the kicks overwrite the mid-step
        # velocities the neighbours' springs read)
        frictional_contacts(
            pos, vel_pred, omega_pred, vel, omega, radius, m_inertial, nbr, nnb, xi, xi_wall, k,
            zeta, kt, mu, mu_wall, width, height, gap, dt, dt, walls, force, torque, p_inplane,
            max_overlap,
        )  # fmt: skip
        kick(vel, force, f_ext, inv_m, radius, p_inplane, gamma_lambda, dt, damp)
        kick_rotation(omega, torque, mass, radius, dt, damp)
    return n_steps, STATUS_DONE
