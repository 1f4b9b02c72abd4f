"""A compiled loop over grain steps (velocity Verlet + neighbour-list maintenance).

Running many steps inside one compiled call removes the Python overhead per step, which
dominates for small systems. The loop returns early when the caller has work to do: a
neighbour rebuild that is due for a spatial re-sort, or a neighbour row that overflowed.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from grainfall.physics.contacts import contact_forces
from grainfall.physics.integrate import kick, kick_drift
from grainfall.physics.neighbours import bin_cells, build_neighbours, max_displacement

__all__ = ["advance", "STATUS_DONE", "STATUS_REORDER", "STATUS_OVERFLOW"]

STATUS_DONE = 0
STATUS_REORDER = 1
STATUS_OVERFLOW = 2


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
    evaluation of the step, which the caller completes with :func:`finish_step`. All units SI.
    """
    half_skin = 0.5 * skin
    for s in range(n_steps):
        kick_drift(
            pos, vel, vel_pred, f_prev, force, f_ext, inv_m, radius, p_inplane, gamma_lambda,
            dt, damp,
        )  # fmt: skip
        if max_displacement(pos, ref) > half_skin:
            if reorder_interval > 0 and (builds[0] + 1) % reorder_interval == 0:
                return s, STATUS_REORDER
            cell_of, cell_start, cell_items = bin_cells(pos, sx, sy, ncx, ncy)
            need = build_neighbours(
                pos, radius, skin, cell_of, cell_start, cell_items, ncx, ncy, nbr, nnb
            )
            builds[0] += 1
            ref[:, :] = pos
            if need > nbr.shape[1]:
                return s, STATUS_OVERFLOW
        contact_forces(
            pos, vel_pred, radius, m_inertial, nbr, nnb, k, zeta, width, height, gap, dt,
            walls, force, p_inplane, max_overlap,
        )  # fmt: skip
        kick(vel, force, f_ext, inv_m, radius, p_inplane, gamma_lambda, dt, damp)
    return n_steps, STATUS_DONE
