"""Struct-of-arrays grain state and the frozen grain-step parameters.

Per-grain arrays are kept in a *working order* that is re-sorted by contact cell now and then for
memory locality; ``ids`` maps working order to the grain's permanent index, so output is always
written in permanent order (``out[ids] = x``). Every array is a plain numpy array so that every
engine (``grainfall.backends``) holds the same layout: the CPU engine steps these arrays in place,
the CUDA engine uploads them and writes them back on ``sync_to_host``.

:class:`State` holds everything per grain; :class:`GrainParams` every scalar of the grain step.
Engines import this module, never the driver.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["State", "GrainParams", "WORK_2D", "WORK_1D", "CHECKPOINT_ARRAYS", "FRICTION_ARRAYS"]

#: per-grain (n, 2) working arrays besides pos and vel, all in working order
WORK_2D = ("force", "f_fluid", "gradp", "vel_pred", "f_prev", "f_ext")
#: per-grain (n,) working arrays besides radius, mass and ids
WORK_1D = ("p_inplane", "m_added", "inv_m", "m_inertial", "max_overlap")
#: the working arrays a checkpoint stores (the others are derived from them)
CHECKPOINT_ARRAYS = ("force", "f_fluid", "gradp", "vel_pred", "f_prev", "p_inplane", "m_added")
#: the rotation and contact springs of the tangential-friction option (None without it):
#: (n,) angular velocity, its prediction, torque and previous torque; (n, K) springs of the
#: neighbour-list slots; (n, 4) springs at the walls (grainfall.physics.tangential)
FRICTION_ARRAYS = ("omega", "omega_pred", "torque", "torque_prev", "xi", "xi_wall")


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

    Working arrays (working order, allocated as zeros when not given):

    force : (n, 2) contact force of the last evaluation [N] (Eqs. 26, 27, 31)
    f_fluid : (n, 2) fluid force held between fluid updates [N] (Eq. 25)
    gradp : (n, 2) pressure gradient at the grain [Pa/m]
    vel_pred : (n, 2) velocity predicted at the end of the step, read by the dashpot [m/s]
    f_prev : (n, 2) total force at the start of the last step [N]
    f_ext : (n, 2) external force: gravity with buoyancy plus the fluid force [N]
    p_inplane : (n,) in-plane pressure of the grain's contacts [Pa] (Janssen, Eq. 30)
    m_added : (n,) added fluid mass rho_f phi / rho_n [kg] (Eq. 25)
    inv_m : (n,) 1 / (m + m_added) [1/kg]
    m_inertial : (n,) m + m_added [kg]
    max_overlap : (n,) largest overlap of the grain's contacts / a [-]

    With tangential friction (:meth:`enable_friction`; None otherwise):

    omega, omega_pred : (n,) angular velocity and its end-of-step prediction [rad/s]
    torque, torque_prev : (n,) contact torque of the last and the previous evaluation [N m]
    xi : (n, K) tangential springs of the neighbour-list slots [m]
    xi_wall : (n, 4) tangential springs at the left, right, bottom and top walls [m]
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
    force: np.ndarray | None = None
    f_fluid: np.ndarray | None = None
    gradp: np.ndarray | None = None
    vel_pred: np.ndarray | None = None
    f_prev: np.ndarray | None = None
    f_ext: np.ndarray | None = None
    p_inplane: np.ndarray | None = None
    m_added: np.ndarray | None = None
    inv_m: np.ndarray | None = None
    m_inertial: np.ndarray | None = None
    max_overlap: np.ndarray | None = None
    omega: np.ndarray | None = None
    omega_pred: np.ndarray | None = None
    torque: np.ndarray | None = None
    torque_prev: np.ndarray | None = None
    xi: np.ndarray | None = None
    xi_wall: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = self.n
        for name in WORK_2D:
            if getattr(self, name) is None:
                setattr(self, name, np.zeros((n, 2)))
        for name in WORK_1D:
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(n))

    @property
    def n(self) -> int:
        """Number of grains."""
        return int(self.radius.shape[0])

    @property
    def frictional(self) -> bool:
        """True when the grains carry rotation and contact springs (tangential friction)."""
        return self.xi is not None

    def enable_friction(self, slots: int) -> None:
        """Allocate the rotation and the springs of the tangential-friction option at rest, for
        neighbour rows of ``slots`` entries (kept if already there)."""
        n = self.n
        if self.xi is None:
            for name in ("omega", "omega_pred", "torque", "torque_prev"):
                setattr(self, name, np.zeros(n))
            self.xi = np.zeros((n, slots))
            self.xi_wall = np.zeros((n, 4))

    def permanent(self, a: np.ndarray) -> np.ndarray:
        """Return a per-grain working-order array in permanent grain order."""
        out = np.empty_like(a)
        out[self.ids] = a
        return out

    def permute(self, order: np.ndarray) -> None:
        """Re-order every working-order array in place (``new[k] = old[order[k]]``)."""
        for name in ("pos", "vel", "radius", "mass", "ids", *WORK_2D, *WORK_1D):
            setattr(self, name, np.ascontiguousarray(getattr(self, name)[order]))
        if self.frictional:  # the springs' rows move with their grains (their slots: the caller)
            for name in FRICTION_ARRAYS:
                setattr(self, name, np.ascontiguousarray(getattr(self, name)[order]))

    def working_arrays(self) -> dict[str, np.ndarray]:
        """The per-grain arrays in working order, by name (what an engine steps)."""
        names = ("pos", "vel", "radius", "mass", "ids", *WORK_2D, *WORK_1D)
        return {name: getattr(self, name) for name in names}


@dataclass(frozen=True)
class GrainParams:
    """Every scalar of the grain step, in SI units (frozen: change with :meth:`replace`).

    k : normal spring constant [N/m] (Eq. 26)
    zeta : damping ratio of the contact dashpot [-] (Eq. 31)
    width, height : the cell's inner size [m]
    gap : plate separation h [m] (the in-plane pressure's area, Eq. 30)
    gamma_lambda : Janssen-Coulomb plate friction coefficient gamma lambda [-] (Eq. 30)
    dt : grain time step [s]
    damp : global viscous damping rate [1/s] (zero in a physical run; the deposition's)
    skin : neighbour-list skin [m]
    reorder_interval : re-sort the grains by cell every this many neighbour builds (0: never)
    walls : (left, right, bottom, top) walls present
    mu : Coulomb coefficient of the tangential friction between grains [-] (an option beyond the
        paper; 0 = frictionless grains)
    mu_wall : the same at the four walls [-]
    kt_ratio : tangential over normal spring constant, k_t / k [-]
    """

    k: float
    zeta: float
    width: float
    height: float
    gap: float
    gamma_lambda: float
    dt: float
    damp: float = 0.0
    skin: float = 0.0
    reorder_interval: int = 0
    walls: tuple[bool, bool, bool, bool] = (True, True, True, True)
    mu: float = 0.0
    mu_wall: float = 0.0
    kt_ratio: float = 2.0 / 7.0

    def replace(self, **changes: Any) -> GrainParams:
        """A copy with ``changes`` (e.g. ``params.replace(damp=0.0)``)."""
        return dataclasses.replace(self, **changes)

    def walls_array(self) -> np.ndarray:
        """The walls as the (4,) bool array the kernels take."""
        return np.array(self.walls, np.bool_)
