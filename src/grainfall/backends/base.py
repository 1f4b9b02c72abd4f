"""The engine interface: what the driver asks of a backend.

An engine advances the grains of one :class:`~grainfall.state.State` with one
:class:`~grainfall.state.GrainParams` and its neighbour list. The driver
(:class:`grainfall.simulation.Simulation`) picks one at construction (``run.backend``) and never
branches on it again: everything it needs goes through these methods.

Between :meth:`Engine.sync_to_host` calls the engine's copy of the state is the master (the CPU
engine steps the host arrays themselves, so its sync is free). The fluid update, the snapshots and
the blow-up checks read the host state after ``sync_to_host(full=False)``; a checkpoint or a
switch of engines needs ``sync_to_host(full=True)``.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from grainfall.physics.neighbours import NeighbourList
from grainfall.state import GrainParams, State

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

    def sync_to_host(self, full: bool = True) -> None:
        """Bring the host state up to date: positions, velocities and largest overlaps
        (``full=False``), or everything a bitwise continuation needs (``full=True``)."""

    def set_external(self) -> None:
        """The host's ``state.f_ext``, ``state.inv_m`` and ``state.m_inertial`` changed (a fluid
        update, a change of gravity): use them from the next step."""

    def set_params(self, params: GrainParams) -> None:
        """Use ``params`` from the next step (friction, damping, stiffness, time step)."""

    def describe(self) -> dict[str, Any]:
        """Facts about the backend for meta.json (device, launch settings, counters)."""
