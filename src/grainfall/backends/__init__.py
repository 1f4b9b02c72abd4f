"""Grain engines: the :class:`~grainfall.backends.base.Engine` interface and its backends.

- :mod:`grainfall.backends.cpu`: :class:`~grainfall.backends.cpu.CpuEngine`, Numba on the host;
- :mod:`grainfall.backends.cuda`: :class:`~grainfall.backends.cuda.CudaGrainEngine`, the grain
  step on a CUDA device (docs/gpu.md); it imports ``numba.cuda`` only when constructed.

Engines import :mod:`grainfall.state` and :mod:`grainfall.physics`, never the driver.
"""

from __future__ import annotations

from typing import Any

from grainfall.backends.base import Engine
from grainfall.physics.neighbours import NeighbourList
from grainfall.state import GrainParams, State

__all__ = ["Engine", "make_engine", "BACKENDS"]

#: the values of ``run.backend``
BACKENDS = ("cpu", "cuda")


def make_engine(
    backend: str, state: State, params: GrainParams, nl: NeighbourList, **options: Any
) -> Engine:
    """The engine for ``backend`` (``"cpu"`` or ``"cuda"``) on ``state``, whose neighbour list
    ``nl`` is current; ``options`` go to the engine's constructor."""
    if backend == "cpu":
        from grainfall.backends.cpu import CpuEngine

        return CpuEngine(state, params, nl, **options)
    if backend == "cuda":
        from grainfall.backends.cuda import CudaGrainEngine

        if state.frictional:
            raise ValueError("the CUDA engine has no tangential friction (run.backend = 'cpu')")

        return CudaGrainEngine(state, params, nl, **options)
    raise ValueError(f"run.backend = {backend!r} (allowed: {', '.join(BACKENDS)})")
