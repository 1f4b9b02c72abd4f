"""What a panel of a figure draws, and what it says where it cannot draw (issue 24).

A figure is a result: no empty panel, no one-point "curve", no two panels of the same time, no
statistic drawn where nothing moves. The helpers here draw a time series only where it has
finite values at two distinct times at least, and otherwise write in the panel why not (no
value, and why it is NaN where the analysis says so; or the one value and its time). They take
matplotlib axes but import nothing of matplotlib (:mod:`grainfall.plotting` is the only module
that does, and re-exports these helpers under its older private names).
"""

from __future__ import annotations

import textwrap
from typing import Any

import numpy as np

__all__ = ["finite_float", "note", "legend", "series_gap", "band", "nan_reason", "flat_map",
           "too_few_note"]  # fmt: skip


def finite_float(x: Any) -> float:
    """``float(x)``, NaN where ``x`` is not a number (None, a string)."""
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def note(ax: Any, text: str, fontsize: float = 9) -> None:
    """Write ``text`` in the middle of the panel, each paragraph wrapped to the panel's width
    (a panel that cannot show its data says why)."""
    fig = ax.get_figure()
    width_in = ax.get_position().width * (fig.get_figwidth() if fig is not None else 4.0)
    chars = max(16, int(width_in * 72 / (0.6 * fontsize)))
    lines = [textwrap.fill(p, chars) if p else "" for p in str(text).split("\n")]
    ax.text(0.5, 0.5, "\n".join(lines), ha="center", va="center", transform=ax.transAxes,
            fontsize=fontsize)  # fmt: skip


def legend(ax: Any, **kw: Any) -> None:
    """``ax.legend(**kw)`` where some artist has a label (none in a panel saying why it is
    empty)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def series_gap(x: Any, y: Any, none: str, unit: str = "s") -> str | None:
    """Why ``y`` against ``x`` [``unit``] is no curve: None where it has finite values at two
    distinct ``x`` at least; ``none`` where it has no finite value; else its one value and time
    (a single snapshot, or several values at one time)."""
    x = np.asarray(x, np.float64).ravel()
    y = np.asarray(y, np.float64).ravel()
    ok = np.isfinite(x) & np.isfinite(y) if x.shape == y.shape else np.zeros(0, bool)
    times = np.unique(x[ok])
    if times.size >= 2:
        return None
    if times.size == 0:
        return none
    return f"one time only (t = {times[0]:.3g} {unit}): {float(np.mean(y[ok])):.3g}, no curve"


def nan_reason(ds: Any, var: str, default: str) -> str:
    """``default``, followed by why ``ds[var]`` is NaN where the analysis recorded it (its
    ``reason`` attribute)."""
    why = str(ds[var].attrs.get("reason", "")) if var in ds else ""
    return f"{default} ({why})" if why else default


def band(ax: Any, x: Any, ds: Any, var: str, label: str, scale: float = 1.0,
         why: str | None = None, **kw: Any) -> bool:  # fmt: skip
    """Draw ``ds[var]`` x ``scale`` against ``x`` (times [s]) with a band of ± ``var_std`` (the
    standard deviation over seeds); True if drawn.

    Drawn only where there are finite values at two distinct times at least (one point is no
    curve); otherwise nothing is drawn and, with ``why`` given, the panel says why: ``why`` (with
    the variable's recorded reason) where no value is finite, else the one value and its time
    (:func:`series_gap`).
    """
    y = np.asarray(ds[var].values, np.float64) * scale
    x = np.asarray(x, np.float64)
    gap = series_gap(x, y, nan_reason(ds, var, why or ""))
    if gap is not None:
        if why is not None:
            note(ax, gap)
        return False
    (line,) = ax.plot(x, y, label=label, **kw)
    if f"{var}_std" in ds:
        s = np.asarray(ds[f"{var}_std"].values, np.float64) * abs(scale)
        ok = np.isfinite(s) & np.isfinite(y)
        if np.any(ok):
            ax.fill_between(x, np.where(ok, y - s, np.nan), np.where(ok, y + s, np.nan),
                            color=line.get_color(), alpha=0.25, lw=0)  # fmt: skip
    return True


def flat_map(v: Any) -> bool:
    """True where a map shows nothing: no finite value, or zero everywhere (nothing moves)."""
    v = np.asarray(v, np.float64)
    ok = np.isfinite(v)
    return not np.any(ok) or not np.any(v[ok] != 0)


def too_few_note(n: Any, what: str) -> str:
    """Why a statistic of the moving points is missing, given their count ``n`` (the largest
    over the times or seeds considered): nothing moves, or too few move; ``what`` names the
    region, e.g. "below the surface"."""
    n_max = np.asarray(n, np.float64)
    n_max = float(np.nanmax(n_max)) if n_max.size and np.isfinite(n_max).any() else 0.0
    if n_max <= 0:
        return f"nothing moves {what}"
    return f"too few moving points {what} (at most {n_max:.0f})"
