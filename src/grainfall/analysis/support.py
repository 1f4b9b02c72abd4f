"""What carries the weight of a hanging packing: plate friction, the gas, the walls.

Diagnostics for the top section of the flipped packing (Niebling et al. 2010, Sec. III D: plate
friction "prevents the top section of compacted particles from getting unstable"; Sec. IV: "even
further toward the top of the cell particles are still compacted and hardly moving"). For a set of
grains (by default the upper third of the packing) :func:`support_budget` reports, at the current
state of a :class:`grainfall.simulation.Simulation`:

- the buoyant weight ``W = sum (rho_m - rho_f) V_a g`` [N] and the vertical forces on the grains
  from the fluid (Eq. 25: pressure and plate stress), from the walls (spring part of the contact
  law) and their sum from the contacts with other grains [N];
- the in-plane stress ``P_g|| = -(sigma_11 + sigma_22)/2`` of Eq. (27) (median and mean) [Pa] and
  the plate friction it allows, ``sum 2 gamma lambda S_a P_g||`` (Eq. 30) [N], against the stress a
  grain at rest needs to be held, ``P_hold = |F| / (2 gamma lambda S_a)`` with ``F`` the other
  in-plane forces on it [Pa];
- the share of the weight that friction could carry (``capacity / W``), that the fluid carries and
  that the walls carry, and the fraction of grains whose friction bound exceeds the other forces;
- the gas (or liquid head) pressure difference across the packing, the mean ``P`` in the row of
  fluid cells at the top wall minus that in the cells below the packing's lower surface [Pa],
  against the packing's weight per unit area ``W / (width h)`` [Pa].

All in SI units. The function only reads the simulation; call it from a loop or a callback.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["SupportBudget", "support_budget", "top_section"]


@dataclass(frozen=True)
class SupportBudget:
    """The weight budget of a set of grains at one instant (SI units; see module docstring)."""

    t: float
    n_grains: int
    weight: float
    fluid_force: float
    wall_force: float
    contact_force: float
    p_inplane_median: float
    p_inplane_mean: float
    p_hold_median: float
    friction_capacity: float
    held_fraction: float
    friction_share: float
    fluid_share: float
    wall_share: float
    pressure_difference: float
    weight_per_area: float
    mean_speed: float

    def to_dict(self) -> dict[str, Any]:
        """Plain floats and ints (for JSON)."""
        return {k: (float(v) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def top_section(sim: Any, fraction: float = 1.0 / 3.0) -> np.ndarray:
    """Boolean mask (working order) of the grains in the upper ``fraction`` of the packing."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction: must be in (0, 1], got {fraction}")
    y = sim.state.pos[:, 1]
    return y >= np.quantile(y, 1.0 - fraction)


def _wall_forces_y(sim: Any) -> np.ndarray:
    """Vertical spring force of the walls on each grain [N]: the bottom and top walls' normal
    springs (Eq. 26) and, with the tangential-friction option, the side walls' tangential springs
    (``f_t = -k_t xi`` along the wall's tangent; grainfall.physics.tangential)."""
    st = sim.state
    y, a = st.pos[:, 1], st.radius
    h = sim.cfg.height
    f = np.zeros(st.n)
    if sim.params.walls[2]:
        f += sim.k * np.maximum(a - y, 0.0)  # bottom wall pushes up
    if sim.params.walls[3]:
        f -= sim.k * np.maximum(a - (h - y), 0.0)  # top wall pushes down
    if st.frictional:
        kt = sim.params.kt_ratio * sim.k
        # tangents t = (-n_y, n_x): (0, -1) at the left wall, (0, +1) at the right one
        f += kt * st.xi_wall[:, 0] - kt * st.xi_wall[:, 1]
    return f


def support_budget(sim: Any, mask: np.ndarray | None = None) -> SupportBudget:
    """The weight budget of the grains ``mask`` (working order; default :func:`top_section`).

    Parameters
    ----------
    sim : a :class:`grainfall.simulation.Simulation` (read only)
    mask : (n,) bool, the grains to sum over

    Returns a :class:`SupportBudget`. Shares are fractions of the buoyant weight (positive =
    upward support).
    """
    st = sim.state
    cfg = sim.cfg
    if mask is None:
        mask = top_section(sim)
    mask = np.asarray(mask, bool)
    if mask.shape != (st.n,):
        raise ValueError(f"mask: expected shape ({st.n},), got {mask.shape}")
    vol = st.mass / cfg.grains.density
    g = sim.gravity
    weight_each = (cfg.grains.density - sim.rho_f_buoy) * vol * g
    weight = float(weight_each[mask].sum())
    fluid_y = st.f_fluid[:, 1]
    wall_y = _wall_forces_y(sim)
    contact_y = st.force[:, 1]  # grains and walls (contact law, dashpot included)
    s_a = math.pi * st.radius**2
    gl = cfg.friction.gamma_lambda if cfg.friction.enabled else 0.0
    p = np.maximum(st.p_inplane, 0.0)
    bound = 2.0 * gl * s_a * p
    # the other in-plane forces on each grain: contacts + gravity + fluid
    fx = st.force[:, 0] + st.f_ext[:, 0]
    fy = st.force[:, 1] + st.f_ext[:, 1]
    f_other = np.hypot(fx, fy)
    p_hold = f_other / np.maximum(2.0 * gl * s_a, 1e-300) if gl > 0 else np.full(st.n, np.inf)
    capacity = float(bound[mask].sum())
    held = float(np.mean(bound[mask] >= f_other[mask])) if mask.any() else float("nan")
    dp = float("nan")
    fl = getattr(sim, "fluid", None)
    if fl is not None:
        grid = fl.grid
        P = fl.P
        y_low = float(np.min(st.pos[mask, 1] - st.radius[mask])) if mask.any() else 0.0
        y_all_low = float(np.quantile(st.pos[:, 1] - st.radius, 0.01))
        below = grid.y < min(y_low, y_all_low) - grid.dy
        if below.any():
            dp = float(P[-1].mean() - P[below].mean())
    w_per_area = weight / (cfg.width * cfg.cell.gap)
    wsafe = weight if weight > 0 else float("nan")
    return SupportBudget(
        t=float(st.t),
        n_grains=int(mask.sum()),
        weight=weight,
        fluid_force=float(fluid_y[mask].sum()),
        wall_force=float(wall_y[mask].sum()),
        contact_force=float(contact_y[mask].sum()),
        p_inplane_median=float(np.median(st.p_inplane[mask])) if mask.any() else float("nan"),
        p_inplane_mean=float(np.mean(st.p_inplane[mask])) if mask.any() else float("nan"),
        p_hold_median=float(np.median(p_hold[mask])) if mask.any() else float("nan"),
        friction_capacity=capacity,
        held_fraction=held,
        friction_share=min(capacity, weight) / wsafe,
        fluid_share=float(fluid_y[mask].sum()) / wsafe,
        wall_share=float(wall_y[mask].sum()) / wsafe,
        pressure_difference=dp,
        weight_per_area=w_per_area,
        mean_speed=float(np.mean(np.hypot(st.vel[mask, 0], st.vel[mask, 1])))
        if mask.any()
        else 0.0,
    )
