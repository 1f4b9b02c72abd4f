"""The CPU engine: grain steps in Numba-compiled loops on the host arrays (docs/architecture.md).

:class:`CpuEngine` steps the :class:`~grainfall.state.State` arrays in place with
:func:`grainfall.physics.stepper.advance` (many steps per compiled call), and finishes the steps
that call hands back: a neighbour rebuild due for a re-sort of the grains by cell, or a neighbour
row that overflowed. Results are bitwise independent of the thread count (each grain sums its own
contacts in a fixed order).

With tangential friction (``state.frictional``: ``contacts.grain_friction`` or
``contacts.wall_friction`` above zero) the engine steps the rotation and the contact springs too
(:mod:`grainfall.physics.tangential`) and moves each spring to its contact's new slot whenever the
neighbour list is rebuilt or the grains are re-sorted.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from grainfall.backends.coupling import host_couple, host_external
from grainfall.physics import tangential
from grainfall.physics.contacts import contact_forces
from grainfall.physics.integrate import ExternalParams, kick
from grainfall.physics.neighbours import NeighbourList
from grainfall.physics.stepper import FUSED_MIN_GRAINS, STATUS_DONE, STATUS_OVERFLOW, advance
from grainfall.state import GrainParams, State

if TYPE_CHECKING:  # pragma: no cover
    from grainfall.fluid import FluidModel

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
        if state.frictional and nl.builds == 0 and nl.nbr.shape[1] != state.xi.shape[1]:
            # a list not built yet (a resumed run, built next from the checkpoint's positions):
            # rows as wide as the springs' (the rows fill in the same order whatever the width)
            nl.nbr = np.zeros((state.n, state.xi.shape[1]), np.int32)
        self.nl = nl

    # -- the interface ---------------------------------------------------------------------
    def set_params(self, params: GrainParams) -> None:
        """Use ``params`` from the next step."""
        self.params = params
        self.walls = params.walls_array()

    def set_external(self) -> None:
        """Nothing to do: the kernels read the host arrays."""

    def sync_to_host(self, full: bool = True, fluid: bool = False) -> None:
        """Nothing to do: the host arrays are the engine's."""

    def update_external(self, ext: ExternalParams) -> None:
        """``f_ext``, ``inv_m``, ``m_inertial`` from the held fluid terms and ``ext`` (Eq. 25)."""
        host_external(self.state, ext)

    def attach_fluid(self, fluid: FluidModel, on_device: bool = True) -> FluidModel:
        """The fluid model to couple to: ``fluid`` itself (``on_device`` is for the GPU)."""
        return fluid

    def couple_fluid(self, fluid: FluidModel, dt_fluid: float, ext: ExternalParams) -> float:
        """One fluid update on the host arrays (:func:`~grainfall.backends.coupling.host_couple`);
        returns the largest squared grain speed [m^2/s^2]."""
        return host_couple(self.state, fluid, dt_fluid, ext)

    def describe(self) -> dict[str, Any]:
        """No backend facts beyond ``backend = "cpu"``."""
        return {}

    def advance(self, n_steps: int) -> None:
        """``n_steps`` grain steps in the compiled loop (no fluid coupling, no writers)."""
        st = self.state
        nl = self.nl
        p = self.params
        done = 0
        while done < n_steps:
            s, status = self._loop(n_steps - done)
            done += s
            if status == STATUS_DONE:
                break
            # the step's drift is done; finish it after the rebuild the loop handed back
            if status == STATUS_OVERFLOW:
                nl.builds -= 1
                if st.frictional:  # back to the list (and springs) before the truncated build
                    old_nbr, old_nnb, old_xi = self._old
                    nl.nbr[:], nl.nnb[:], st.xi[:] = old_nbr, old_nnb, old_xi
            self.rebuild()
            self.compute_forces(spring_dt=p.dt)
            kick(
                st.vel, st.force, st.f_ext, st.inv_m, st.radius, st.p_inplane,
                p.gamma_lambda, p.dt, p.damp,
            )  # fmt: skip
            if st.frictional:
                tangential.kick_rotation(st.omega, st.torque, st.mass, st.radius, p.dt, p.damp)
            done += 1

    def _loop(self, n_steps: int) -> tuple[int, int]:
        """The compiled loop of the model: up to ``n_steps`` steps; (steps done, status)."""
        st = self.state
        nl = self.nl
        g = nl.grid
        p = self.params
        if not st.frictional:
            fuse = st.n >= FUSED_MIN_GRAINS
            return advance(
                n_steps, st.pos, st.vel, st.vel_pred, st.f_prev, st.force, st.f_ext,
                st.inv_m, st.m_inertial, st.radius, st.p_inplane, st.max_overlap,
                nl.nbr, nl.nnb, nl.ref, nl.counter, *self._drift_buffers(fuse), fuse,
                p.reorder_interval, nl.skin,
                g.sx, g.sy, g.ncx, g.ncy, p.k, p.zeta, p.width, p.height, p.gap, self.walls,
                p.gamma_lambda, p.dt, p.damp,
            )  # fmt: skip
        self._match_slots()
        return tangential.advance_frictional(
            n_steps, st.pos, st.vel, st.vel_pred, st.f_prev, st.force, st.f_ext,
            st.inv_m, st.m_inertial, st.mass, st.radius, st.p_inplane, st.max_overlap,
            st.omega, st.omega_pred, st.torque, st.torque_prev, nl.nbr, nl.nnb, st.xi,
            st.xi_wall, *self._old_list(), nl.ref, nl.counter, p.reorder_interval, nl.skin,
            g.sx, g.sy, g.ncx, g.ncy, p.k, p.zeta, p.kt_ratio * p.k, p.mu, p.mu_wall, p.width,
            p.height, p.gap, self.walls, p.gamma_lambda, p.dt, p.damp,
        )  # fmt: skip

    def _drift_buffers(self, fuse: bool) -> tuple[np.ndarray, np.ndarray]:
        """The compiled loop's second buffers of the positions and predicted velocities (it
        drifts into them and back when it fuses the steps,
        :func:`grainfall.physics.stepper.advance`), shaped like the state's; without ``fuse``
        the loop does not touch them, and the state's own arrays stand in (nothing allocated)."""
        st = self.state
        if not fuse:
            return st.pos, st.vel_pred
        buf = getattr(self, "_drift_buf", None)
        if buf is None or buf[0].shape != st.pos.shape:
            buf = (np.empty_like(st.pos), np.empty_like(st.vel_pred))
            self._drift_buf = buf
        return buf

    def _old_list(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Buffers for the neighbour list and springs before a rebuild inside the loop."""
        nl, st = self.nl, self.state
        buf = getattr(self, "_old", None)
        if buf is None or buf[0].shape != nl.nbr.shape:
            buf = (np.zeros_like(nl.nbr), np.zeros_like(nl.nnb), np.zeros_like(st.xi))
            self._old = buf
        return buf

    def _match_slots(self) -> None:
        """Springs sized like the neighbour rows (the rows fill in the same order whatever
        their width, so the first slots carry over)."""
        st, nl = self.state, self.nl
        k = nl.nbr.shape[1]
        if st.xi.shape != (st.n, k):
            xi = np.zeros((st.n, k))
            m = min(k, st.xi.shape[1])
            xi[:, :m] = st.xi[:, :m]
            st.xi = xi

    def _transfer(self, old_nbr: np.ndarray, old_nnb: np.ndarray, old_xi: np.ndarray) -> None:
        """Move the springs from the list ``old_*`` to their slots in the current list."""
        st, nl = self.state, self.nl
        xi = np.zeros((st.n, nl.nbr.shape[1]))
        tangential.transfer_history(old_nbr, old_nnb, old_xi, nl.nbr, nl.nnb, xi)
        st.xi = xi

    def _build(self, count: bool = True, order: np.ndarray | None = None) -> None:
        """Rebuild the list (after re-ordering the grains by ``order``), springs following."""
        st, nl = self.state, self.nl
        if not st.frictional:
            if order is not None:
                st.permute(order)
            nl.build(st.pos, st.radius, count=count)
            return
        self._match_slots()
        old_nbr, old_nnb = nl.nbr.copy(), nl.nnb.copy()
        if order is not None:
            inv = np.empty_like(order)
            inv[order] = np.arange(order.size)
            old_nbr = inv[old_nbr[order]].astype(old_nbr.dtype)
            old_nnb = old_nnb[order]
            st.permute(order)
        old_xi = st.xi
        nl.build(st.pos, st.radius, count=count)
        self._transfer(old_nbr, old_nnb, old_xi)

    # -- host-side procedures (deposition, set-up) ----------------------------------------
    def build_neighbours(self, count: bool = True) -> None:
        """Rebuild the neighbour list from the current positions and radii."""
        self._build(count=count)

    def rebuild(self) -> None:
        """Neighbour rebuild; every ``reorder_interval`` builds, re-sort the grains by cell."""
        nl = self.nl
        self._build()
        ri = self.params.reorder_interval
        if ri > 0 and nl.builds % ri == 0:
            self.sort_by_cell()

    def sort_by_cell(self) -> None:
        """Re-order the grains (every per-grain array) by neighbour cell, for memory locality;
        the neighbour list must be current. Rebuilds it without counting a build."""
        self._build(count=False, order=self.nl.cell_order())

    def compute_forces(self, initial: bool = False, spring_dt: float = 0.0) -> None:
        """Contact forces, in-plane pressures and overlaps at the current positions (Eqs. 26, 27,
        31); ``initial`` first sets the predicted velocity to the velocity and the previous force
        to zero (the start of a run). With tangential friction also the torques, the springs
        advanced by ``spring_dt`` [s] (0: as they are) with the velocities in ``state.vel`` and
        ``state.omega``: those of the step's middle when the drift's half-kick is done and the
        second is not (the steps the compiled loop hands back)."""
        st = self.state
        p = self.params
        if initial:
            st.vel_pred[:] = st.vel
            st.f_prev[:] = 0.0
            if st.frictional:
                st.omega_pred[:] = st.omega
                st.torque_prev[:] = 0.0
        if st.frictional:
            self._match_slots()
            tangential.frictional_contacts(
                st.pos, st.vel_pred, st.omega_pred, st.vel, st.omega, st.radius, st.m_inertial,
                self.nl.nbr, self.nl.nnb, st.xi, st.xi_wall, p.k, p.zeta, p.kt_ratio * p.k, p.mu,
                p.mu_wall, p.width, p.height, p.gap, p.dt, spring_dt, self.walls, st.force,
                st.torque, st.p_inplane, st.max_overlap,
            )  # fmt: skip
            return
        contact_forces(
            st.pos, st.vel_pred, st.radius, st.m_inertial, self.nl.nbr, self.nl.nnb, p.k,
            p.zeta, p.width, p.height, p.gap, p.dt, self.walls, st.force, st.p_inplane,
            st.max_overlap,
        )  # fmt: skip
