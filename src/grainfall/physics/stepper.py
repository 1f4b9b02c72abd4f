"""A compiled loop over grain steps (velocity Verlet + neighbour-list maintenance).

Running many steps inside one compiled call removes the Python overhead per step, which
dominates for small systems. The loop returns early when the caller has work to do: a
neighbour rebuild that is due for a spatial re-sort, or a neighbour row that overflowed.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from grainfall.physics.contacts import grain_contacts as _grain_contacts
from grainfall.physics.integrate import _kick_one
from grainfall.physics.neighbours import bin_cells, build_neighbours

__all__ = [
    "advance",
    "forces_kick",
    "forces_kick_drift",
    "FUSED_MIN_GRAINS",
    "kick_drift_displacement",
    "STATUS_DONE",
    "STATUS_REORDER",
    "STATUS_OVERFLOW",
]

STATUS_DONE = 0
STATUS_REORDER = 1
STATUS_OVERFLOW = 2

#: Grains from which :func:`advance` fuses each step's forces with the next step's drift
#: (:func:`forces_kick_drift`). The fused pass reads the grains' arrays once per step instead of
#: twice, which pays where they overflow a core's L2 cache (about 250 bytes a grain against
#: 512 KiB); below, the fused body is the slower one. Measured on one core (issue 23,
#: benchmarks/README.md): the falling air packings of 5,847 / 24,447 / 97,652 grains +3 / +5 / +2 %
#: (the loop +7 % at 24,447), the demo's water cell (2,270 grains) -6 to -11 %. The results are
#: the same bits either way.
FUSED_MIN_GRAINS = 4096


def _drift_one_py(
    i: int,
    pos: np.ndarray,
    pos_out: np.ndarray,
    vel: np.ndarray,
    vel_pred_out: np.ndarray,
    f_prev: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    ref: np.ndarray,
    gamma_lambda: float,
    dt: float,
    damp: float,
) -> float:
    """First half-kick (with plate friction) and drift of grain ``i``; returns the square of its
    displacement since the last neighbour build [m^2].

    Writes the new position to ``pos_out`` and the velocity predicted at the end of the step,
    ``v(t + dt/2) + (2 a(t) - a(t - dt)) dt/2``, to ``vel_pred_out`` (the dashpot of Eq. 31 reads
    it), and keeps ``f_prev`` = the force of this step's start for the next prediction. The CPU
    passes the same arrays as input and output; the CUDA engine double-buffers them. The one body
    of the drift, compiled for the CPU here and for the device by :mod:`grainfall.backends.cuda`.
    """
    half = 0.5 * dt
    vx, vy = kick_one(i, vel, force, f_ext, inv_m, radius, p_inplane, gamma_lambda, half, damp)
    vel[i, 0] = vx
    vel[i, 1] = vy
    x = pos[i, 0] + vx * dt
    y = pos[i, 1] + vy * dt
    pos_out[i, 0] = x
    pos_out[i, 1] = y
    im = inv_m[i] * half
    fx = force[i, 0] + f_ext[i, 0]
    fy = force[i, 1] + f_ext[i, 1]
    vel_pred_out[i, 0] = vx + (2.0 * fx - f_prev[i, 0]) * im
    vel_pred_out[i, 1] = vy + (2.0 * fy - f_prev[i, 1]) * im
    f_prev[i, 0] = fx
    f_prev[i, 1] = fy
    dx = x - ref[i, 0]
    dy = y - ref[i, 1]
    return dx * dx + dy * dy


def _forces_one_py(
    i: int,
    pos: np.ndarray,
    vel: np.ndarray,
    vel_pred: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    m_inertial: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    max_overlap: np.ndarray,
    nbr: np.ndarray,
    nnb: np.ndarray,
    k: float,
    zeta: float,
    width: float,
    height: float,
    gap: float,
    walls: np.ndarray,
    gamma_lambda: float,
    dt: float,
    damp: float,
) -> None:
    """Contact force of grain ``i`` (Eqs. 26, 27, 31), its in-plane pressure (Eq. 30) and
    largest overlap, then its second half-kick (with plate friction). The one body of the force
    step, compiled for the CPU here and for the device by :mod:`grainfall.backends.cuda`."""
    fx, fy, s, ov = grain_contacts(
        i, pos, vel_pred, radius, m_inertial, nbr, nnb, k, zeta, width, height, dt, walls
    )
    ri = radius[i]
    force[i, 0] = fx
    force[i, 1] = fy
    p_inplane[i] = s / (2.0 * math.pi * ri * ri * gap)
    max_overlap[i] = ov / ri
    vx, vy = kick_one(i, vel, force, f_ext, inv_m, radius, p_inplane, gamma_lambda, 0.5 * dt, damp)
    vel[i, 0] = vx
    vel[i, 1] = vy


# the plain bodies above call these names; the CUDA engine re-binds them to device versions
kick_one = _kick_one
grain_contacts = _grain_contacts
_drift_one = njit(inline="always", cache=True)(_drift_one_py)
_forces_one = njit(inline="always", cache=True)(_forces_one_py)


@njit(parallel=True, cache=True)
def kick_drift_displacement(
    pos: np.ndarray,
    vel: np.ndarray,
    vel_pred: np.ndarray,
    f_prev: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    ref: np.ndarray,
    gamma_lambda: float,
    dt: float,
    damp: float,
) -> float:
    """First half-kick (with plate friction) and drift of every grain, in place, fused with the
    largest displacement since the last neighbour build [m] (one parallel region instead of
    two); the per-grain body is :func:`_drift_one_py`. Units: SI; dt [s]."""
    m = 0.0
    for i in prange(pos.shape[0]):
        d2 = _drift_one(
            i, pos, pos, vel, vel_pred, f_prev, force, f_ext, inv_m, radius, p_inplane, ref,
            gamma_lambda, dt, damp,
        )  # fmt: skip
        m = max(m, d2)
    return math.sqrt(m)


@njit(parallel=True, cache=True)
def forces_kick(
    pos: np.ndarray,
    vel: np.ndarray,
    vel_pred: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    m_inertial: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    max_overlap: np.ndarray,
    nbr: np.ndarray,
    nnb: np.ndarray,
    k: float,
    zeta: float,
    width: float,
    height: float,
    gap: float,
    walls: np.ndarray,
    gamma_lambda: float,
    dt: float,
    damp: float,
) -> None:
    """Contact forces (Eqs. 26, 27, 31) fused with the second half-kick (with plate friction);
    the per-grain body is :func:`_forces_one_py`.

    The dashpot reads the predicted velocities ``vel_pred`` of the neighbours, so each grain can
    update its own ``vel`` in the same parallel loop without a race.
    """
    for i in prange(pos.shape[0]):
        _forces_one(
            i, pos, vel, vel_pred, force, f_ext, inv_m, m_inertial, radius, p_inplane,
            max_overlap, nbr, nnb, k, zeta, width, height, gap, walls, gamma_lambda, dt, damp,
        )  # fmt: skip


@njit(parallel=True, cache=True)
def forces_kick_drift(
    pos: np.ndarray,
    pos_out: np.ndarray,
    vel: np.ndarray,
    vel_pred: np.ndarray,
    vel_pred_out: np.ndarray,
    f_prev: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    m_inertial: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    max_overlap: np.ndarray,
    nbr: np.ndarray,
    nnb: np.ndarray,
    ref: np.ndarray,
    k: float,
    zeta: float,
    width: float,
    height: float,
    gap: float,
    walls: np.ndarray,
    gamma_lambda: float,
    dt: float,
    damp: float,
) -> float:
    """:func:`forces_kick` of this step and :func:`kick_drift_displacement` of the next, grain
    by grain in one parallel region (one pass over the grains' arrays instead of two); returns
    the largest displacement since the last neighbour build [m].

    The forces read the positions ``pos`` and predicted velocities ``vel_pred`` of the
    neighbours, so the drift writes the new ones to the other buffers ``pos_out`` and
    ``vel_pred_out`` (as the CUDA engine's step does); everything else a grain writes is its own.
    Each grain does the same operations in the same order as the two kernels one after the
    other: the same bits. Units: SI; dt [s].
    """
    m = 0.0
    for i in prange(pos.shape[0]):
        _forces_one(
            i, pos, vel, vel_pred, force, f_ext, inv_m, m_inertial, radius, p_inplane,
            max_overlap, nbr, nnb, k, zeta, width, height, gap, walls, gamma_lambda, dt, damp,
        )  # fmt: skip
        d2 = _drift_one(
            i, pos, pos_out, vel, vel_pred_out, f_prev, force, f_ext, inv_m, radius, p_inplane,
            ref, gamma_lambda, dt, damp,
        )  # fmt: skip
        m = max(m, d2)
    return math.sqrt(m)


@njit(cache=True)
def advance(
    n_steps: int,
    pos: np.ndarray,
    vel: np.ndarray,
    vel_pred: np.ndarray,
    f_prev: np.ndarray,
    force: np.ndarray,
    f_ext: np.ndarray,
    inv_m: np.ndarray,
    m_inertial: np.ndarray,
    radius: np.ndarray,
    p_inplane: np.ndarray,
    max_overlap: np.ndarray,
    nbr: np.ndarray,
    nnb: np.ndarray,
    ref: np.ndarray,
    builds: np.ndarray,
    pos_b: np.ndarray,
    vel_pred_b: np.ndarray,
    fuse: bool,
    reorder_interval: int,
    skin: float,
    sx: float,
    sy: float,
    ncx: int,
    ncy: int,
    k: float,
    zeta: float,
    width: float,
    height: float,
    gap: float,
    walls: np.ndarray,
    gamma_lambda: float,
    dt: float,
    damp: float,
) -> tuple[int, int]:
    """Advance up to ``n_steps`` steps; returns (steps done, status).

    ``builds`` is a 1-element counter of neighbour builds. With STATUS_REORDER the positions have
    been drifted and the neighbour list must be rebuilt (after a re-sort) before the force
    evaluation of the step, which the caller completes (``CpuEngine.advance``). All units SI.

    With ``fuse`` (:data:`FUSED_MIN_GRAINS`) every step between the first drift and the last
    forces is one :func:`forces_kick_drift`, which drifts into the other of two buffers:
    ``pos``/``vel_pred`` and the scratch ``pos_b``/``vel_pred_b`` (same shapes) take turns, and
    the current ones are copied back into ``pos``/``vel_pred`` before the loop returns. Without,
    the two kernels run one after the other in place and ``pos_b``/``vel_pred_b`` are not
    touched (the caller may pass ``pos``/``vel_pred`` again). The same bits either way.
    """
    if n_steps <= 0:
        return 0, STATUS_DONE
    half_skin = 0.5 * skin
    pa = pos
    va = vel_pred
    pb = pos_b
    vb = vel_pred_b
    swapped = False
    done = n_steps
    status = STATUS_DONE
    disp = kick_drift_displacement(
        pa, vel, va, f_prev, force, f_ext, inv_m, radius, p_inplane, ref, gamma_lambda, dt, damp
    )
    for s in range(n_steps):
        # the drift of step s is done, into (pa, va)
        if disp > half_skin:
            if reorder_interval > 0 and (builds[0] + 1) % reorder_interval == 0:
                done, status = s, STATUS_REORDER
                break
            cell_of, cell_start, cell_items = bin_cells(pa, sx, sy, ncx, ncy)
            need = build_neighbours(
                pa, radius, skin, cell_of, cell_start, cell_items, ncx, ncy, nbr, nnb
            )
            builds[0] += 1
            ref[:, :] = pa
            if need > nbr.shape[1]:
                done, status = s, STATUS_OVERFLOW
                break
        last = s + 1 == n_steps
        if fuse and not last:
            disp = forces_kick_drift(
                pa, pb, vel, va, vb, f_prev, force, f_ext, inv_m, m_inertial, radius, p_inplane,
                max_overlap, nbr, nnb, ref, k, zeta, width, height, gap, walls, gamma_lambda, dt,
                damp,
            )  # fmt: skip
            pa, pb = pb, pa
            va, vb = vb, va
            swapped = not swapped
            continue
        forces_kick(
            pa, vel, va, force, f_ext, inv_m, m_inertial, radius, p_inplane, max_overlap,
            nbr, nnb, k, zeta, width, height, gap, walls, gamma_lambda, dt, damp,
        )  # fmt: skip
        if not last:
            disp = kick_drift_displacement(
                pa, vel, va, f_prev, force, f_ext, inv_m, radius, p_inplane, ref, gamma_lambda,
                dt, damp,
            )  # fmt: skip
    if swapped:  # the current buffers back into the caller's
        pos[:, :] = pa
        vel_pred[:, :] = va
    return done, status
