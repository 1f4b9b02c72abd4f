"""The events of the fall, detected offline from a run's snapshots, and the analysis windows.

Events (``cfg.stop``, :class:`grainfall.config.StopConfig`; docs/analysis.md), times [s] from
t = 0 at the flip (the end of the turn, Niebling et al. 2010, Sec. II):

- **flip**: t = 0;
- **first impact**: the first snapshot at which a falling grain (one not resting on the bottom at
  the first snapshot) comes within ``stop.impact_gap`` mean radii of the bottom wall
  (:func:`grainfall.analysis.dynamics.first_impact`); every snapshot counts, camera-pair
  companions included, for time resolution;
- **end of the fall**: the first snapshot after the first impact at which fewer than
  ``stop.rest_fraction`` of the grains move faster than ``stop.rest_speed``.

These are the definitions of the run-time detector (:class:`grainfall.callbacks.FallEvents`),
which writes ``event_first_impact`` / ``event_end_of_fall`` into meta.json. :func:`detect_events`
prefers the offline values (they work for old runs too), falls back on meta.json where the
snapshots do not show an event, and reports a disagreement of more than one snapshot interval.

:class:`Windows` turns the events into the time windows of the paper's statistics (Sec. IV-V),
so that they transfer across cell sizes: "after the first quarter of the run" (⟨k⟩, σ_k,
Figs. 16-17), "before the impact" (terminal velocity and fluid acceleration, Figs. 18-19), and
"the whole dynamic region" from the flip to the end of the fall (histograms, speeds, Re_h).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import xarray as xr

from grainfall.analysis.snapshots import Snapshots

__all__ = [
    "detect_events",
    "events_from_particles",
    "fall_progress",
    "first_reaching",
    "LATE_WINDOWS",
    "check_window",
    "late_window_label",
    "Windows",
    "sample_indices",
    "nearest_indices",
]

NAN = float("nan")
#: the windows of ⟨k⟩ and σ_k (:attr:`Windows.late`); ``late_window_mode`` is the index
LATE_WINDOWS = ("landed", "fall", "time")


def _fin(x: Any) -> bool:
    try:
        return x is not None and math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def events_from_particles(
    particles: xr.Dataset,
    impact_gap: float = 0.1,
    rest_speed: float = 2e-3,
    rest_fraction: float = 0.01,
) -> dict[str, float]:
    """Flip, first impact and end of the fall [s] of a particles dataset (time, grain).

    ``impact_gap`` [mean radii], ``rest_speed`` [m/s] and ``rest_fraction`` [-] are those of
    :class:`grainfall.config.StopConfig`. An event not reached is NaN.
    """
    from grainfall.analysis.dynamics import first_impact

    r = np.asarray(particles["radius"].values, np.float64)
    tol = float(impact_gap) * float(np.mean(r)) if r.size else 0.0
    t = np.asarray(particles["time"].values, np.float64)
    i_imp, t_imp, _ = first_impact(particles, tol)
    t_rest = NAN
    if i_imp is not None:
        snaps = Snapshots(particles, ("vx", "vy"), order=range(i_imp + 1, t.size))
        for i in range(i_imp + 1, t.size):
            s = snaps[i]
            vx = np.asarray(s["vx"].values, np.float64)
            vy = np.asarray(s["vy"].values, np.float64)
            moving = float(np.mean(vx * vx + vy * vy > rest_speed**2)) if vx.size else 0.0
            if moving < rest_fraction:
                t_rest = float(t[i])
                break
    return {"flip": 0.0, "first_impact": t_imp, "end_of_fall": t_rest}


def check_window(late_window: str, fall_window: Sequence[float], prefix: str = "") -> None:
    """ValueError naming the option and its allowed values unless ``late_window`` is one of
    :data:`LATE_WINDOWS` and ``fall_window`` two fractions of the fall [-], 0 <= lo < hi <= 1.5."""
    if late_window not in LATE_WINDOWS:
        raise ValueError(f"{prefix}late_window: must be one of {', '.join(LATE_WINDOWS)}, "
                         f"got {late_window!r}")  # fmt: skip
    fw = tuple(float(v) for v in fall_window)
    if len(fw) != 2 or not 0 <= fw[0] < fw[1] <= 1.5:
        raise ValueError(f"{prefix}fall_window: must be (lo, hi) with 0 <= lo < hi <= 1.5 "
                         f"(fractions of the fall), got {tuple(fall_window)!r}")  # fmt: skip


def fall_progress(centre: Any, height: float) -> np.ndarray:
    """The fraction of its fall that the granular mass has covered, per snapshot [-].

    p(t) = (Y_0 - Y(t)) / (Y_0 - Y_inf): ``centre`` the height of the centre of mass of the
    density field at each snapshot [m] from the bottom of the cell (first: the flip, the packing
    against the top wall; :func:`grainfall.analysis.pipeline.density_centre`), Y_inf = ``height``
    - Y_0 that of the same packing resting on the bottom (its mirror image). 0 at the flip, 1
    once the packing lies on the bottom at its initial density (a denser sediment ends a little
    above 1). A phase of the fall that means the same in air and in water, whether or not a run
    reached the end of its fall, and is measured alike on a run's fields and a recording's. NaN
    for a packing that does not fall (Y_0 at mid-height or below).
    """
    c = np.asarray(centre, np.float64).reshape(-1)
    if not c.size or not np.isfinite(c[0]) or not 2.0 * c[0] - float(height) > 0:
        return np.full(c.size, NAN)
    return (c[0] - c) / (2.0 * c[0] - float(height))


def first_reaching(times: Any, values: Any, level: float) -> float:
    """The first time [s] at which ``values`` reach ``level`` (NaN if never)."""
    v = np.asarray(values, np.float64)
    hit = np.nonzero(np.isfinite(v) & (v >= level))[0]
    return float(np.asarray(times, np.float64)[hit[0]]) if hit.size else NAN


def detect_events(run: Any) -> dict[str, Any]:
    """The events of a run (an object from ``grainfall.open_run``), from its snapshots.

    Returns a dict: ``flip``, ``first_impact``, ``end_of_fall`` [s] (NaN if not reached),
    ``source`` ("snapshots", "meta.json" where the snapshots miss an event that meta.json has, or
    "snapshots+meta.json"), ``meta_first_impact`` / ``meta_end_of_fall`` (meta.json's, NaN if
    absent), ``stop_reason`` (meta.json's, "" if none), ``snapshot_interval`` [s] and
    ``warning`` ("" or the disagreements of more than one snapshot interval with meta.json).
    """
    cfg = run.config
    st = cfg.stop
    ev: dict[str, Any] = events_from_particles(
        run.particles, st.impact_gap, st.rest_speed, st.rest_fraction
    )
    meta = getattr(run, "meta", {}) or {}
    dt = float(cfg.output.snapshot_interval)
    sources, warnings = ["snapshots"], []
    for key in ("first_impact", "end_of_fall"):
        mv = meta.get(f"event_{key}")
        mv = float(mv) if _fin(mv) else NAN
        ev[f"meta_{key}"] = mv
        if not _fin(mv):
            continue
        if not _fin(ev[key]):
            ev[key] = mv
            sources.append("meta.json")
        elif abs(ev[key] - mv) > dt * (1 + 1e-9):
            warnings.append(
                f"{key}: snapshots {ev[key]:.4g} s, meta.json {mv:.4g} s "
                f"(more than one snapshot interval, {dt:.3g} s, apart)"
            )
    ev["source"] = "+".join(dict.fromkeys(sources))
    ev["stop_reason"] = str(meta.get("stop_reason") or "")
    ev["snapshot_interval"] = dt
    ev["warning"] = "; ".join(warnings)
    return ev


@dataclass(frozen=True)
class Windows:
    """The analysis windows of one run, from its events [s] (docs/analysis.md, "Windows").

    t_flip, t_first_impact, t_end_of_fall : the events (NaN if not reached).
    t_last : the last scheduled snapshot.
    late_fraction : "after the first quarter of the run" (Sec. IV): 0.25.

    ``t_end`` is the end of the fall, or ``t_last`` when the fall did not end (the end is then
    the end of the data, flagged by ``fall_ended`` = False).
    """

    t_flip: float
    t_first_impact: float
    t_end_of_fall: float
    t_last: float
    late_fraction: float = 0.25
    late_window: str = "time"
    t_fall_lo: float = NAN
    t_fall_hi: float = NAN
    fall_window: tuple[float, float] = (0.25, 0.75)
    t_landed: float = NAN
    landed_fraction: float = 0.95

    @classmethod
    def from_events(cls, events: dict[str, Any], t_last: float, late_fraction: float = 0.25):
        """Windows from :func:`detect_events`'s dict and the last scheduled snapshot [s]."""
        return cls(
            float(events.get("flip", 0.0)),
            float(events.get("first_impact", NAN)),
            float(events.get("end_of_fall", NAN)),
            float(t_last),
            float(late_fraction),
        )

    @classmethod
    def from_attrs(cls, a: Any, late_fraction: float = 0.25):
        """The windows whose :meth:`as_attrs` are ``a`` (results without the fall-progress
        attributes used the "time" window); ``late_fraction`` where ``a`` has none."""
        ev = [float(a[k]) for k in ("t_flip", "t_first_impact", "t_end_of_fall", "t_last")]
        times = {k: float(a.get(k, NAN)) for k in ("t_fall_lo", "t_fall_hi", "t_landed")}
        return cls(
            *ev,
            float(a.get("late_fraction", late_fraction)),
            late_window=LATE_WINDOWS[int(round(float(a.get("late_window_mode", 2))))],
            fall_window=(
                float(a.get("fall_window_lo", 0.25)),
                float(a.get("fall_window_hi", 0.75)),
            ),
            landed_fraction=float(a.get("landed_fraction", 0.95)),
            **times,
        )

    @property
    def fall_ended(self) -> bool:
        """True when the end of the fall was seen within the data."""
        return _fin(self.t_end_of_fall) and self.t_end_of_fall <= self.t_last + 1e-12

    @property
    def t_end(self) -> float:
        """End of the dynamic region [s]: the end of the fall, else the last snapshot."""
        return self.t_end_of_fall if self.fall_ended else self.t_last

    @property
    def dynamic(self) -> tuple[float, float]:
        """The whole dynamic region, flip to end of the fall [s] (histograms, speeds, Re_h)."""
        return (self.t_flip, self.t_end)

    @property
    def late(self) -> tuple[float, float]:
        """The window of ⟨k⟩, σ_k [s] (Sec. IV, Figs. 16-17; ``late_window``, one of
        :data:`LATE_WINDOWS`; docs/analysis.md, "Windows").

        ``"time"``: after the first quarter of the run, flip + ``late_fraction`` (t_end - flip)
        .. t_end. ``"landed"``: the same form with the run's end at ``t_landed``, the first
        snapshot at which the fall progress (:func:`fall_progress`) reaches ``landed_fraction``
        (t_end if never): "the total time" of the fall as an event both fluids reach, whether or
        not the last grains have come to rest. ``"fall"``: from the first snapshot at which the
        progress reaches ``fall_window[0]`` to the first at which it reaches ``fall_window[1]``
        (t_end if never). Without a measured progress the "time" window."""
        if self.late_window == "fall" and _fin(self.t_fall_lo):
            hi = self.t_fall_hi if _fin(self.t_fall_hi) else self.t_end
            return (self.t_fall_lo, min(hi, self.t_end))
        end = self.t_end
        if self.late_window == "landed" and _fin(self.t_landed):
            end = min(self.t_landed, self.t_end)
        return (self.t_flip + self.late_fraction * (end - self.t_flip), end)

    def with_fall(self, times: Any, progress: Any, mode: str, bounds: Any = (0.25, 0.75),
                  landed: float = 0.95):  # fmt: skip
        """These windows with ``late_window`` = ``mode`` and the times [s] at which the fall
        progress (per snapshot at ``times``) first reaches ``bounds`` and ``landed`` [-]."""
        import dataclasses

        lo, hi = (float(b) for b in bounds)
        return dataclasses.replace(
            self,
            late_window=str(mode),
            t_fall_lo=first_reaching(times, progress, lo),
            t_fall_hi=first_reaching(times, progress, hi),
            fall_window=(lo, hi),
            t_landed=first_reaching(times, progress, float(landed)),
            landed_fraction=float(landed),
        )

    @property
    def pre_impact(self) -> tuple[float, float]:
        """Before the first impact [s] (terminal velocity, a_f; Sec. V, Figs. 18-19); the
        dynamic region when there was no impact."""
        end = self.t_first_impact if _fin(self.t_first_impact) else self.t_end
        return (self.t_flip, min(end, self.t_end))

    def phase(self, t: Any) -> np.ndarray:
        """(t - t_flip) / (t_end - t_flip): 0 at the flip, 1 at the end of the fall [-]."""
        span = self.t_end - self.t_flip
        return (np.asarray(t, np.float64) - self.t_flip) / (span if span > 0 else 1.0)

    def at_fractions(self, fractions: Sequence[float]) -> np.ndarray:
        """Times [s] at these fractions of the dynamic region."""
        return self.t_flip + np.asarray(fractions, np.float64) * (self.t_end - self.t_flip)

    def inside(self, t: Any, which: str) -> np.ndarray:
        """Boolean: which times [s] lie in the window ``which`` ("dynamic", "late",
        "pre_impact"; edges included)."""
        lo, hi = getattr(self, which)
        tt = np.asarray(t, np.float64)
        eps = 1e-9 * max(abs(hi), 1.0)
        return (tt >= lo - eps) & (tt <= hi + eps)

    def as_attrs(self) -> dict[str, float | int]:
        """The events and window edges [s] as netCDF attributes (numbers only, so that an
        ensemble's attributes are the mean over its runs)."""
        return {
            "t_flip": self.t_flip,
            "t_first_impact": self.t_first_impact,
            "t_end_of_fall": self.t_end_of_fall,
            "t_last": self.t_last,
            "t_end": self.t_end,
            "fall_ended": int(self.fall_ended),
            "late_fraction": self.late_fraction,
            "late_window_mode": LATE_WINDOWS.index(self.late_window),
            "fall_window_lo": self.fall_window[0],
            "fall_window_hi": self.fall_window[1],
            "t_fall_lo": self.t_fall_lo,
            "t_fall_hi": self.t_fall_hi,
            "landed_fraction": self.landed_fraction,
            "t_landed": self.t_landed,
            "window_late_start": self.late[0],
            "window_late_end": self.late[1],
            "window_pre_impact_start": self.pre_impact[0],
            "window_pre_impact_end": self.pre_impact[1],
            "window_dynamic_start": self.dynamic[0],
            "window_dynamic_end": self.dynamic[1],
        }


def late_window_label(attrs: Any) -> str:
    """What the ⟨k⟩ window of a result is, in words, from its attributes (:meth:`Windows.as_attrs`;
    results without ``late_window_mode`` used the "time" window)."""
    mode = LATE_WINDOWS[int(round(float(attrs.get("late_window_mode", 2))))]
    if mode == "landed" and not _fin(attrs.get("t_landed")):
        return f"after the first quarter (not {float(attrs['landed_fraction']):.0%} fallen)"
    if mode == "landed":
        return f"after 1/4 of the time to {float(attrs['landed_fraction']):.0%} fallen"
    if mode == "fall":
        return f"{float(attrs['fall_window_lo']):.0%}-{float(attrs['fall_window_hi']):.0%} fallen"
    return "after the first quarter"


def sample_indices(
    times: Any, wanted: Sequence[float], within: tuple[float, float], ok: Any = None
) -> np.ndarray:
    """Distinct indices of ``times`` [s] nearest to each ``wanted`` time, inside ``within``.

    One sample per time: when two wanted times fall on the same snapshot the second takes the
    nearest snapshot not yet taken (if it lies inside ``within``), else it is dropped. ``ok``
    (boolean, like ``times``) restricts the choice, e.g. to the snapshots where something moves
    (no degenerate sample). Sorted.
    """
    t = np.asarray(times, np.float64)
    lo, hi = within
    eps = 1e-9 * max(abs(hi), 1.0)
    good = (t >= lo - eps) & (t <= hi + eps)
    if ok is not None:
        good &= np.asarray(ok, bool)
    cand = np.nonzero(good)[0]
    taken: list[int] = []
    for w in wanted:
        free = [int(i) for i in cand if int(i) not in taken]
        if not free:
            break
        taken.append(min(free, key=lambda i: abs(t[i] - w)))
    return np.asarray(sorted(taken), np.int64)


def nearest_indices(times: Any, wanted: Sequence[float], within: tuple[float, float],
                    k: int = 3) -> set[int]:  # fmt: skip
    """The ``k`` snapshots nearest to each wanted time inside ``within`` (the candidates of
    :func:`sample_indices` when the choice waits for what the snapshots hold)."""
    t = np.asarray(times, np.float64)
    lo, hi = within
    eps = 1e-9 * max(abs(hi), 1.0)
    cand = np.nonzero((t >= lo - eps) & (t <= hi + eps))[0]
    out: set[int] = set()
    for w in wanted:
        out.update(int(i) for i in cand[np.argsort(np.abs(t[cand] - w), kind="stable")[:k]])
    return out
