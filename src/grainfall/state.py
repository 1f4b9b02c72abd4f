"""Struct-of-arrays simulation state.

Per-grain arrays are kept in a *working order* that is re-sorted by fluid/contact cell now and then
for memory locality; ``ids`` maps working order to the grain's permanent index, so output is always
written in permanent order (``out[ids] = x``). Every array is a plain numpy array so a GPU backend
can hold the same layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["State"]


@dataclass
class State:
    """Grain state in SI units.

    Attributes
    ----------
    pos : (n, 2) float64, positions [m] (x horizontal, y up, origin at the bottom-left corner)
    vel : (n, 2) float64, velocities [m/s]
    radius : (n,) float64, disk radii a [m]
    mass : (n,) float64, grain mass m = rho_m pi a^2 h [kg]
    ids : (n,) int64, permanent grain index of each working slot
    layer : (n,) int16, colour layer (permanent order), 0 = bottom after the flip
    tracer : (n,) bool, dark tracer flag (permanent order)
    t : simulated time [s]
    step : grain steps taken since t = 0
    """

    pos: np.ndarray
    vel: np.ndarray
    radius: np.ndarray
    mass: np.ndarray
    ids: np.ndarray
    layer: np.ndarray
    tracer: np.ndarray
    t: float = 0.0
    step: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of grains."""
        return int(self.radius.shape[0])

    def permanent(self, a: np.ndarray) -> np.ndarray:
        """Return a per-grain working-order array in permanent grain order."""
        out = np.empty_like(a)
        out[self.ids] = a
        return out

    def permute(self, order: np.ndarray) -> None:
        """Re-order the working arrays in place (``new[k] = old[order[k]]``)."""
        self.pos = np.ascontiguousarray(self.pos[order])
        self.vel = np.ascontiguousarray(self.vel[order])
        self.radius = np.ascontiguousarray(self.radius[order])
        self.mass = np.ascontiguousarray(self.mass[order])
        self.ids = np.ascontiguousarray(self.ids[order])
