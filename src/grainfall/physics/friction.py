"""Coulomb friction of a grain with the two plates (Eqs. 27-30, Niebling et al. 2010).

The bound on the friction force of grain *a* is ``F_max = 2 gamma lambda S_a P_g,par`` (Eq. 30),
with ``S_a = pi a^2`` and the in-plane pressure ``P_g,par = -(sigma_11 + sigma_22)/2`` from the
grain's contacts (Eq. 27, computed in :mod:`grainfall.physics.contacts`); tension gives no friction.

The friction impulse is applied implicitly within each velocity update (a projection): the trial
velocity ``v* = v + (F/m) dt'`` is reduced in magnitude by at most ``F_max dt'/m``; if that stops
the grain, it stops. Hence a grain at rest stays at rest while the other in-plane forces are below
the bound, a moving grain feels the bound opposite its velocity, and friction never reverses a
velocity within one step.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = ["friction_bound", "apply_plate_friction"]


def _friction_bound_py(gamma_lambda: float, radius: float, p_inplane: float) -> float:
    """``F_max = 2 gamma lambda S_a max(P_g,par, 0)`` [N] (Eq. 30); radius [m], pressure [Pa]."""
    p = p_inplane if p_inplane > 0.0 else 0.0
    return 2.0 * gamma_lambda * math.pi * radius * radius * p


# plain bodies, compiled for the CPU here and for the GPU by grainfall.backends.cuda
friction_bound = njit(inline="always", cache=True)(_friction_bound_py)


def _apply_plate_friction_py(vx: float, vy: float, dv_max: float) -> tuple[float, float]:
    """Reduce the trial velocity (vx, vy) [m/s] by at most ``dv_max = F_max dt'/m`` [m/s].

    Returns the new velocity; zero if the friction impulse suffices to stop the grain.

    Without a bound (``dv_max = 0``: no in-plane pressure, most grains of a falling packing) a
    moving grain keeps its velocity as it is: the general branch would scale it by
    ``1 - 0/|v| = 1`` exactly, so the shortcut gives the same bits without a square root and a
    division. A grain at rest (or a non-finite speed) takes the general branch.
    """
    sq = vx * vx + vy * vy
    if dv_max == 0.0 and sq > 0.0:
        return vx, vy
    sp = math.sqrt(sq)
    if sp <= dv_max:
        return 0.0, 0.0
    s = 1.0 - dv_max / sp
    return vx * s, vy * s


apply_plate_friction = njit(inline="always", cache=True)(_apply_plate_friction_py)
