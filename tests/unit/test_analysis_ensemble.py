"""Ensemble averaging (grainfall.analysis.ensemble); the scorecard is in test_scorecard.py."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from grainfall.analysis.ensemble import combine


def test_combine_mean_std_sem():
    a = {"spectra": xr.Dataset({"kmean_ux": ("time", [1.0, 2.0])}, coords={"time": [0.0, 1.0]})}
    b = {"spectra": xr.Dataset({"kmean_ux": ("time", [3.0, 4.0])}, coords={"time": [0.0, 1.0]})}
    e = combine([a, b])["spectra"]
    np.testing.assert_allclose(e["kmean_ux"], [2.0, 3.0])
    np.testing.assert_allclose(e["kmean_ux_std"], [np.sqrt(2)] * 2)
    np.testing.assert_allclose(e["kmean_ux_sem"], [1.0, 1.0])
    assert e.attrs["n_runs"] == 2


def test_combine_aligns_the_snapshot_schedules():
    """Runs whose snapshots differ by a time step are one schedule, not interleaved (the
    zig-zag of Figs. 16 and 18); samples align by index; numeric attributes are averaged."""
    t = np.arange(5) * 0.01
    a = xr.Dataset({"v": ("time", np.ones(5))}, coords={"time": t}, attrs={"t_end": 0.1})
    b = xr.Dataset({"v": ("time", 3 * np.ones(5))}, coords={"time": t + 1e-5},
                   attrs={"t_end": 0.2})  # fmt: skip
    e = combine([{"front": a}, {"front": b}])["front"]
    assert e.sizes["time"] == 5
    np.testing.assert_allclose(e["v"], 2.0)
    np.testing.assert_allclose(e["time"], t + 5e-6)
    assert e.attrs["t_end"] == pytest.approx(0.15)
    coords = {"sample": np.arange(3), "bin": [0.0, 1.0]}
    h = [xr.Dataset({"p": (("sample", "bin"), np.full((3, 2), v)),
                     "sample_time": ("sample", [0.1 * v, 0.2 * v, 0.3 * v])},
                    coords=coords) for v in (1.0, 2.0)]  # fmt: skip
    e = combine([{"histograms": h[0]}, {"histograms": h[1]}])["histograms"]
    assert e.sizes["sample"] == 3
    np.testing.assert_allclose(e["sample_time"], [0.15, 0.3, 0.45])
    np.testing.assert_allclose(e["p"], 1.5)
