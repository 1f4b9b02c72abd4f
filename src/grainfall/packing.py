"""Initial state: polydisperse disks placed loosely against the top wall, ready for the dry,
damped deposition (gravity pointing up) that the driver runs before the flip (SPEC §2,
"Decisions": the flip is instantaneous, deposition is dry and strongly damped).

Everything here is reproducible from ``cfg.run.seed``.
"""

from __future__ import annotations

import math

import numpy as np

from grainfall.config import Config, ConfigError
from grainfall.state import State

__all__ = ["grain_count", "initial_state", "assign_colours", "PACKING_FRACTION"]

#: Expected 2D area fraction of the settled, frictionless polydisperse packing [-]; used only to
#: choose the grain count that fills ``cell.fill_fraction`` of the height.
PACKING_FRACTION = 0.83

#: Radii start at this fraction of their final value and grow during deposition [-]; the room
#: this leaves on the lattice lets the jitter randomise the packing.
INITIAL_SHRINK = 0.9


def grain_count(cfg: Config) -> int:
    """Number of grains: ``grains.count`` or enough to fill ``cell.fill_fraction`` of the height."""
    if cfg.grains.count is not None:
        return int(cfg.grains.count)
    d = cfg.grains.diameter
    p = cfg.grains.polydispersity
    mean_area = math.pi / 4.0 * d * d * (1.0 + p * p / 3.0)  # <d^2> of a uniform spread
    return max(1, int(round(cfg.cell.fill_fraction * cfg.width * cfg.height * PACKING_FRACTION
                            / mean_area)))  # fmt: skip


def initial_state(cfg: Config) -> State:
    """Grains on a jittered triangular lattice against the top wall, radii shrunk for growth.

    The lattice spacing is 1.01 x the largest diameter, so rows fit the width at full size.

    Returns a State whose ``extra["final_radius"]`` holds the radii to grow to [m]. Raises
    ConfigError if the grains cannot fit the cell.
    """
    rng = np.random.default_rng(cfg.run.seed)
    n = grain_count(cfg)
    d0 = cfg.grains.diameter
    p = cfg.grains.polydispersity
    diam = rng.uniform(d0 * (1.0 - p), d0 * (1.0 + p), n)
    radius = 0.5 * diam
    w, h = cfg.width, cfg.height
    dmax = float(diam.max())
    # Triangular lattice of spacing s >= the largest diameter, so that the rows fit the width at
    # the final size (a row longer than the cell would jam between the side walls).
    s = dmax * 1.01
    ncol = int((w - s) // s) + 1
    row_h = s * math.sqrt(3.0) / 2.0
    nrow = int(math.ceil(n / ncol))
    if nrow * row_h + s > h:
        raise ConfigError(
            f"grains.count = {n} grains of diameter up to {dmax:.3g} m do not fit the "
            f"{w:.3g} x {h:.3g} m cell; lower grains.count or cell.fill_fraction"
        )
    shrink = INITIAL_SHRINK
    idx = np.arange(n)
    row = idx // ncol
    col = idx % ncol
    x = s / 2.0 + col * s + 0.5 * s * (row % 2)
    x = np.minimum(x, w - s / 2.0)
    y = h - s / 2.0 - row * row_h
    r0 = shrink * radius
    gapx = np.maximum(0.5 * s - r0, 0.0) * 0.9
    pos = np.empty((n, 2))
    pos[:, 0] = x + rng.uniform(-1.0, 1.0, n) * gapx
    pos[:, 1] = y + rng.uniform(-1.0, 1.0, n) * gapx * 0.5
    pos[:, 0] = np.clip(pos[:, 0], r0, w - r0)
    pos[:, 1] = np.clip(pos[:, 1], r0, h - r0)
    mass = cfg.grains.density * math.pi * radius**2 * cfg.cell.gap
    tracer = np.zeros(n, bool)
    nt = int(round(cfg.grains.tracer_fraction * n))
    tracer[rng.choice(n, size=nt, replace=False)] = True
    st = State(
        pos=pos,
        vel=np.zeros((n, 2)),
        radius=r0.copy(),
        mass=mass,
        ids=np.arange(n, dtype=np.int64),
        layer=np.zeros(n, np.int16),
        tracer=tracer,
    )
    st.extra["final_radius"] = radius.copy()
    return st


def assign_colours(state: State, layers: int) -> None:
    """Horizontal colour layers of equal grain count by height; layer 0 is the lowest after the
    flip (the bottom of the packing hanging from the top wall). Sets ``state.layer``."""
    y = state.permanent(state.pos[:, 1])
    order = np.argsort(y, kind="stable")
    lay = np.empty(state.n, np.int16)
    lay[order] = (np.arange(state.n) * layers // max(state.n, 1)).astype(np.int16)
    state.layer = lay
