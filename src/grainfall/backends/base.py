"""The engine interface: what the driver asks of a backend.

An engine advances the grains of one :class:`~grainfall.state.State` with one
:class:`~grainfall.state.GrainParams` and its neighbour list. The driver
(:class:`grainfall.simulation.Simulation`) picks one at construction (``run.backend``) and never
branches on it again: everything it needs goes through these methods.

Between :meth:`Engine.sync_to_host` calls the engine's copy of the state is the master (the CPU
engine steps the host arrays themselves, so its sync is free). The fluid update, the snapshots and
the blow-up checks read the host state after ``sync_to_host(full=False)``; a checkpoint or a
switch of engines needs ``sync_to_host(full=True)``. The fluid coupling goes through the engine
(:meth:`Engine.couple_fluid`), so that the CUDA engine can keep the fluid on the device.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from grainfall.physics.integrate import ExternalParams
from grainfall.physics.neighbours import NeighbourList
from grainfall.state import GrainParams, State

if TYPE_CHECKING:  # pragma: no cover
    from grainfall.fluid import FluidModel

__all__ = ["Engine"]


@runtime_checkable
class Engine(Protocol):
    """A grain-step backend (see the module docstring)."""

    #: the backend's name, as in ``run.backend``
    name: str
    state: State
    params: GrainParams
    nl: NeighbourList

    def advance(self, n_steps: int) -> None:
        """Run ``n_steps`` velocity-Verlet grain steps (Sec. III B) with the held external force,
        rebuilding the neighbour list (and re-sorting the grains) when it is due."""

    def sync_to_host(self, full: bool = True, fluid: bool = False) -> None:
        """Bring the host state up to date: positions, velocities and largest overlaps
        (``full=False``), or everything a bitwise continuation needs (``full=True``); ``fluid``:
        the held fluid terms ``f_fluid``, ``gradp``, ``m_added`` too (a snapshot's fluid force;
        always with ``full``)."""

    def update_external(self, ext: ExternalParams) -> None:
        """Recompute ``f_ext``, ``inv_m``, ``m_inertial`` from the held fluid terms and the
        gravity of ``ext`` (Eq. 25; a change of gravity) and use them from the next step."""

    def attach_fluid(self, fluid: FluidModel, on_device: bool = True) -> Any:
        """The fluid model that :meth:`couple_fluid` takes, made from the host ``fluid`` after
        the engine was built (the CUDA engine's device copy with ``on_device``, else ``fluid``);
        it has the :class:`~grainfall.fluid.FluidModel` attributes the driver reads
        (``grid``, ``fields()``, ``state_dict()``, ``n_updates``, ``last_solve``)."""

    def couple_fluid(self, fluid: Any, dt_fluid: float, ext: ExternalParams) -> float:
        """One fluid update with this engine's grains (``dt_fluid`` [s] since the last one): the
        deposit, the pressure solve, the fluid terms of Eq. (25) and the external force, held
        from the next step. Returns the largest squared grain speed [m^2/s^2]."""

    def set_external(self) -> None:
        """The host's ``state.f_ext``, ``state.inv_m`` and ``state.m_inertial`` changed (a fluid
        update, a change of gravity): use them from the next step."""

    def set_params(self, params: GrainParams) -> None:
        """Use ``params`` from the next step (friction, damping, stiffness, time step)."""

    def describe(self) -> dict[str, Any]:
        """Facts about the backend for meta.json (device, launch settings, counters)."""
