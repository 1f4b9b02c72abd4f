"""Ensemble averaging and the scorecard (grainfall.analysis.ensemble)."""

from __future__ import annotations

import numpy as np
import xarray as xr

from grainfall.analysis.ensemble import combine, format_scorecard, scorecard, write_scorecard


def test_combine_mean_std_sem():
    a = {"spectra": xr.Dataset({"kmean_ux": ("time", [1.0, 2.0])}, coords={"time": [0.0, 1.0]})}
    b = {"spectra": xr.Dataset({"kmean_ux": ("time", [3.0, 4.0])}, coords={"time": [0.0, 1.0]})}
    e = combine([a, b])["spectra"]
    np.testing.assert_allclose(e["kmean_ux"], [2.0, 3.0])
    np.testing.assert_allclose(e["kmean_ux_std"], [np.sqrt(2)] * 2)
    np.testing.assert_allclose(e["kmean_ux_sem"], [1.0, 1.0])
    assert e.attrs["n_runs"] == 2


def test_scorecard(tmp_path):
    air = xr.Dataset({k: ((), v) for k, v in {
        "kmean_ux": 1000.0, "sigmak_ux": 500.0, "accel_ratio": 0.6, "af_over_geff": 0.4,
        "skew_ux": 0.1, "skew_uy": -1.0, "std_ux": 0.5, "std_uy": 1.0, "up_fraction": 0.05,
        "sediment_lacey": 0.2, "max_speed": 0.5, "Re_h_p99": 8.0}.items()})  # fmt: skip
    water = xr.Dataset({k: ((), v) for k, v in {
        "kmean_ux": 2000.0, "sigmak_ux": 750.0, "accel_ratio": 0.01, "af_over_geff": 1.0,
        "skew_ux": -0.1, "skew_uy": -0.5, "std_ux": 0.8, "std_uy": 1.2, "up_fraction": 0.3,
        "sediment_lacey": 0.9, "max_speed": 0.05, "Re_h_p99": 3.0}.items()})  # fmt: skip
    rows = scorecard(air, water)
    byname = {r["claim"]: r for r in rows}
    assert byname["<k> water/air (u_x), late"]["ours"] == 2.0
    assert byname["<k> water/air (u_x), late"]["verdict"] == "yes"
    assert byname["sigma_k water/air (u_x), late"]["verdict"] == "yes"
    assert byname["Lacey index of the final sediment"]["verdict"] == "yes"
    assert byname["<k> water/air (u_y), late"]["verdict"] == "n/a"
    paths = write_scorecard(rows, tmp_path)
    assert all(p.exists() for p in paths)
    assert "Re_h" in format_scorecard(rows)
