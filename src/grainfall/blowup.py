"""The blow-up check: is the grain state still physical?

Used by the run's :class:`grainfall.callbacks.BlowUpCheck` (on a schedule), before every snapshot
and by the deposition. Each failure names the setting to change.
"""

from __future__ import annotations

import numpy as np

from grainfall.config import Config
from grainfall.state import State

__all__ = ["BlowUpError", "check_state"]


class BlowUpError(RuntimeError):
    """The simulation became unphysical; the message says which setting to change."""


def check_state(state: State, cfg: Config, where: str = "run") -> None:
    """Raise :class:`BlowUpError` on non-finite positions or velocities, grains outside the cell
    (by more than a radius) or an overlap beyond ``contacts.max_overlap`` (radii).

    ``state.max_overlap`` must be current (an engine's ``sync_to_host(full=False)``); ``where``
    names the phase in the message.
    """
    st = state
    t = st.t
    if not np.isfinite(st.pos).all() or not np.isfinite(st.vel).all():
        raise BlowUpError(
            f"non-finite grain positions or velocities at t = {t:.6g} s ({where}); lower "
            f"time.safety (now {cfg.time.safety}) or time.dt, or check the fluid settings"
        )
    r = st.radius
    out = (
        (st.pos[:, 0] < -r) | (st.pos[:, 0] > cfg.width + r)
        | (st.pos[:, 1] < -r) | (st.pos[:, 1] > cfg.height + r)
    )  # fmt: skip
    if out.any():
        raise BlowUpError(
            f"{int(out.sum())} grains left the cell at t = {t:.6g} s ({where}); raise "
            f"contacts.stiffness or lower contacts.target_overlap (now "
            f"{cfg.contacts.target_overlap}) or time.safety (now {cfg.time.safety})"
        )
    mo = float(st.max_overlap.max()) if st.n else 0.0
    if mo > cfg.contacts.max_overlap:
        raise BlowUpError(
            f"overlap of {mo:.3g} radii at t = {t:.6g} s ({where}) exceeds "
            f"contacts.max_overlap = {cfg.contacts.max_overlap}; lower "
            f"contacts.target_overlap (now {cfg.contacts.target_overlap}) or set a larger "
            "contacts.stiffness"
        )
