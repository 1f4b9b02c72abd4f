"""The events of the fall detected offline and the analysis windows (grainfall.analysis.events)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import xarray as xr

import grainfall
from grainfall.analysis.events import (
    Windows,
    detect_events,
    events_from_particles,
    nearest_indices,
    sample_indices,
)

R = 50e-6  # grain radius [m]


def _falling(t_stop: float = 0.05, n: int = 40, resting: int = 5) -> xr.Dataset:
    """``n`` grains falling at 0.1 m/s from 6 mm; they land at y = R at t = (6 mm - R) / v and
    stop; ``resting`` more lie on the bottom from the start. Snapshots every 2 ms to t_stop."""
    t = np.arange(0.0, t_stop + 1e-12, 0.002)
    v = 0.1
    y0 = np.r_[np.full(n, 6e-3) + np.linspace(0, 1e-3, n), np.full(resting, R)]
    y = np.maximum(y0[None, :] - v * t[:, None], R)
    vy = np.where(y > R, -v, 0.0)
    vy[:, n:] = 0.0
    m = n + resting
    return xr.Dataset(
        {"x": (("time", "grain"), np.zeros((t.size, m))), "y": (("time", "grain"), y),
         "vx": (("time", "grain"), np.zeros((t.size, m))), "vy": (("time", "grain"), vy),
         "radius": ("grain", np.full(m, R))},
        coords={"time": t},
    )  # fmt: skip


def test_first_impact_and_end_of_fall():
    p = _falling()
    ev = events_from_particles(p, impact_gap=0.1, rest_speed=2e-3, rest_fraction=0.01)
    t = p["time"].values
    # the lowest falling grain reaches the bottom at (6 mm - R) / 0.1 m/s = 0.0595 s: not yet
    assert np.isnan(ev["first_impact"]) and np.isnan(ev["end_of_fall"])
    p = _falling(0.1)
    t = p["time"].values
    ev = events_from_particles(p, 0.1, 2e-3, 0.01)
    t_land = (6e-3 - R) / 0.1
    assert ev["flip"] == 0.0
    assert ev["first_impact"] == t[np.searchsorted(t, t_land - 1e-12)]
    # the last grain (1 mm higher) lands 10 ms later: the first snapshot at which all rest
    t_last = (7e-3 - R) / 0.1
    assert ev["end_of_fall"] == t[np.searchsorted(t, t_last - 1e-12)]
    # a larger rest fraction: the fall ends as soon as fewer than 50 % move (after the impact)
    ev2 = events_from_particles(p, 0.1, 2e-3, 0.5)
    assert ev["first_impact"] < ev2["end_of_fall"] < ev["end_of_fall"]


def _run(p: xr.Dataset, meta: dict) -> SimpleNamespace:
    cfg = grainfall.preset("air", **{"output.snapshot_interval": 0.002})
    return SimpleNamespace(config=cfg, particles=p, meta=meta, path="fake")


def test_detect_events_prefers_the_snapshots_and_warns_on_meta():
    p = _falling(0.1)
    off = events_from_particles(p, 0.1, 2e-3, 0.01)
    ev = detect_events(_run(p, {}))
    assert ev["source"] == "snapshots" and ev["warning"] == ""
    assert ev["first_impact"] == off["first_impact"]
    # meta.json within one snapshot interval: no warning; farther: a warning, offline kept
    near = {"event_first_impact": off["first_impact"] + 0.0015, "stop_reason": "end of the fall"}
    ev = detect_events(_run(p, near))
    assert ev["warning"] == "" and ev["stop_reason"] == "end of the fall"
    far = {"event_first_impact": off["first_impact"] + 0.01}
    ev = detect_events(_run(p, far))
    assert "first_impact" in ev["warning"] and ev["first_impact"] == off["first_impact"]
    # an event the snapshots do not show is taken from meta.json
    short = _falling(0.05)
    ev = detect_events(_run(short, {"event_first_impact": 0.0595}))
    assert ev["first_impact"] == 0.0595 and "meta.json" in ev["source"]
    assert np.isnan(ev["end_of_fall"])


def test_windows_from_events():
    w = Windows(0.0, 0.03, 0.15, 0.3)
    assert w.fall_ended and w.t_end == 0.15
    assert w.late == pytest.approx((0.0375, 0.15))
    assert w.pre_impact == (0.0, 0.03)
    assert w.dynamic == (0.0, 0.15)
    assert w.phase(0.075) == pytest.approx(0.5)
    np.testing.assert_allclose(w.at_fractions([0.0, 1.0]), [0.0, 0.15])
    assert w.inside([0.0, 0.0375, 0.15, 0.2], "late").tolist() == [False, True, True, False]
    a = w.as_attrs()
    assert a["window_late_start"] == pytest.approx(0.0375) and a["fall_ended"] == 1
    # the fall did not end: the windows end at the last snapshot; no impact: pre_impact = all
    w = Windows(0.0, np.nan, np.nan, 1.5)
    assert not w.fall_ended and w.t_end == 1.5
    assert w.pre_impact == (0.0, 1.5) and w.late == pytest.approx((0.375, 1.5))
    # an end of the fall after the data (meta.json of a longer run) does not count
    assert Windows(0.0, 0.1, 2.0, 1.5).t_end == 1.5


def test_sample_indices_are_distinct_times_inside_the_window():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    # two wanted times nearest to the same snapshot: the second takes the next free one
    idx = sample_indices(t, [0.19, 0.21, 0.22], (0.0, 0.4))
    assert len(set(idx.tolist())) == 3 and idx.tolist() == sorted(idx.tolist())
    assert 2 in idx
    # never outside the window, never repeated: fewer samples than wanted
    idx = sample_indices(t, [0.1, 0.1, 0.1, 0.1], (0.05, 0.25))
    assert idx.tolist() == [1, 2]
    assert sample_indices(t, [0.5], (0.45, 0.5)).size == 0
    # only where something moves: a degenerate snapshot is never a sample
    live = np.array([True, True, False, True, True])
    assert sample_indices(t, [0.15, 0.25], (0.0, 0.4), live).tolist() == [1, 3]
    assert nearest_indices(t, [0.2], (0.0, 0.4), k=3) == {1, 2, 3}


def test_fall_progress_of_a_packing_falling_as_a_block():
    # a uniform packing of thickness L against the top wall of an H cell: centre at H - L/2;
    # resting on the bottom: L/2. Falling as a block by s, the progress is s / (H - L)
    from grainfall.analysis.events import fall_progress, first_reaching

    H, L = 9.6e-3, 7.2e-3
    s = np.linspace(0.0, H - L, 13)
    p = fall_progress(H - L / 2 - s, H)
    np.testing.assert_allclose(p, s / (H - L), atol=1e-12)
    t = np.linspace(0.0, 1.2, 13)
    assert first_reaching(t, p, 0.25) == pytest.approx(0.3)
    assert first_reaching(t, p, 0.95) == pytest.approx(1.2)
    assert np.isnan(first_reaching(t, p, 1.01))
    # a packing resting on the bottom (centre below mid-height) does not fall: no progress
    assert np.isnan(fall_progress([2e-3, 2e-3], H)).all()


def test_the_late_window_of_each_reading():
    t = np.linspace(0.0, 2.0, 21)
    prog = np.clip(t / 1.6, 0.0, 1.02)  # lands (95 %) at t = 1.52 -> the snapshot at 1.6 s
    base = Windows(0.0, 0.3, float("nan"), 2.0)  # the fall did not end: t_end = 2 s
    assert base.late == pytest.approx((0.5, 2.0))  # "time": after the first quarter
    landed = base.with_fall(t, prog, "landed")
    assert landed.t_landed == pytest.approx(1.6)
    assert landed.late == pytest.approx((0.4, 1.6))  # the first quarter of the time to 95 %
    fall = base.with_fall(t, prog, "fall", (0.25, 0.75))
    assert fall.late == pytest.approx((0.4, 1.2))  # the first snapshots at 25 % and 75 %
    assert landed.with_fall(t, prog, "time").late == base.late
    # never landed within the data: the window ends with it
    assert base.with_fall(t, 0.5 * prog, "landed").late == pytest.approx((0.5, 2.0))
    a = landed.as_attrs()
    assert a["late_window_mode"] == 0 and a["t_landed"] == pytest.approx(1.6)
    assert (a["window_late_start"], a["window_late_end"]) == pytest.approx((0.4, 1.6))
    from grainfall.analysis.events import late_window_label

    assert late_window_label(a) == "after 1/4 of the time to 95% fallen"
    assert late_window_label(fall.as_attrs()) == "25%-75% fallen"
    assert late_window_label({}) == "after the first quarter"  # results before the option
    never = base.with_fall(t, 0.5 * prog, "landed").as_attrs()  # the mass never landed
    assert late_window_label(never) == "after the first quarter (not 95% fallen)"


def test_analysis_options_name_the_bad_window_or_fill():
    from grainfall.analysis.ensemble import AnalysisOptions

    with pytest.raises(ValueError, match="late_window: must be one of landed, fall, time"):
        AnalysisOptions(late_window="quarter")
    with pytest.raises(ValueError, match="fall_window: must be"):
        AnalysisOptions(fall_window=(0.8, 0.2))
    with pytest.raises(ValueError, match="velocity_fill: must be one of none, zero"):
        AnalysisOptions(velocity_fill="mean")
    with pytest.raises(ValueError, match="surface_method: must be one of columns, rows"):
        AnalysisOptions(surface_method="row")
