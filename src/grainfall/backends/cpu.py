"""The CPU engine: grain steps in Numba-compiled loops on the host arrays (docs/architecture.md).

:class:`CpuEngine` steps the :class:`~grainfall.state.State` arrays in place with
:func:`grainfall.physics.stepper.advance` (many steps per compiled call), and finishes the steps
that call hands back: a neighbour rebuild due for a re-sort of the grains by cell, or a neighbour
row that overflowed. Results are bitwise independent of the thread count (each grain sums its own
contacts in a fixed order).
"""

from __future__ import annotations

from typing import Any

from grainfall.physics.contacts import contact_forces
from grainfall.physics.integrate import kick
from grainfall.physics.neighbours import NeighbourList
from grainfall.physics.stepper import STATUS_DONE, STATUS_OVERFLOW, advance
from grainfall.state import GrainParams, State

__all__ = ["CpuEngine"]


class CpuEngine:
    """Grain steps on the CPU (the :class:`~grainfall.backends.base.Engine` interface).

    Parameters
    ----------
    state : the grains; stepped in place.
    params : the step's scalars.
    nl : the neighbour list (built by the caller); a new one sized for ``state`` if None.
    """

    name = "cpu"

    def __init__(self, state: State, params: GrainParams, nl: NeighbourList | None = None) -> None:
        self.state = state
        self.params = params
        self.walls = params.walls_array()
        if nl is None:
            a_max = float(state.radius.max()) if state.n else 0.0
            nl = NeighbourList(state.n, params.width, params.height, a_max, params.skin)
            nl.build(state.pos, state.radius)
        self.nl = nl

    # -- the interface ---------------------------------------------------------------------
    def set_params(self, params: GrainParams) -> None:
        """Use ``params`` from the next step."""
        self.params = params
        self.walls = params.walls_array()

    def set_external(self) -> None:
        """Nothing to do: the kernels read the host arrays."""

    def sync_to_host(self, full: bool = True) -> None:
        """Nothing to do: the host arrays are the engine's."""

    def describe(self) -> dict[str, Any]:
        """No backend facts beyond ``backend = "cpu"``."""
        return {}

    def advance(self, n_steps: int) -> None:
        """``n_steps`` grain steps in the compiled loop (no fluid coupling, no writers)."""
        st = self.state
        nl = self.nl
        g = nl.grid
        p = self.params
        done = 0
        while done < n_steps:
            s, status = advance(
                n_steps - done, st.pos, st.vel, st.vel_pred, st.f_prev, st.force, st.f_ext,
                st.inv_m, st.m_inertial, st.radius, st.p_inplane, st.max_overlap,
                nl.nbr, nl.nnb, nl.ref, nl.counter, p.reorder_interval, nl.skin,
                g.sx, g.sy, g.ncx, g.ncy, p.k, p.zeta, p.width, p.height, p.gap, self.walls,
                p.gamma_lambda, p.dt, p.damp,
            )  # fmt: skip
            done += s
            if status == STATUS_DONE:
                break
            # the step's drift is done; finish it after the rebuild the loop handed back
            if status == STATUS_OVERFLOW:
                nl.builds -= 1
            self.rebuild()
            self.compute_forces()
            kick(
                st.vel, st.force, st.f_ext, st.inv_m, st.radius, st.p_inplane,
                p.gamma_lambda, p.dt, p.damp,
            )  # fmt: skip
            done += 1

    # -- host-side procedures (deposition, set-up) ----------------------------------------
    def build_neighbours(self, count: bool = True) -> None:
        """Rebuild the neighbour list from the current positions and radii."""
        self.nl.build(self.state.pos, self.state.radius, count=count)

    def rebuild(self) -> None:
        """Neighbour rebuild; every ``reorder_interval`` builds, re-sort the grains by cell."""
        nl = self.nl
        nl.build(self.state.pos, self.state.radius)
        ri = self.params.reorder_interval
        if ri > 0 and nl.builds % ri == 0:
            self.sort_by_cell()

    def sort_by_cell(self) -> None:
        """Re-order the grains (every per-grain array) by neighbour cell, for memory locality;
        the neighbour list must be current. Rebuilds it without counting a build."""
        self.state.permute(self.nl.cell_order())
        self.nl.build(self.state.pos, self.state.radius, count=False)

    def compute_forces(self, initial: bool = False) -> None:
        """Contact forces, in-plane pressures and overlaps at the current positions (Eqs. 26, 27,
        31); ``initial`` first sets the predicted velocity to the velocity and the previous force
        to zero (the start of a run)."""
        st = self.state
        p = self.params
        if initial:
            st.vel_pred[:] = st.vel
            st.f_prev[:] = 0.0
        contact_forces(
            st.pos, st.vel_pred, st.radius, st.m_inertial, self.nl.nbr, self.nl.nnb, p.k,
            p.zeta, p.width, p.height, p.gap, p.dt, self.walls, st.force, st.p_inplane,
            st.max_overlap,
        )  # fmt: skip
