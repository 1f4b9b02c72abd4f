"""The table of ``grainfall compare`` (grainfall.analysis.compare) on synthetic summaries: means and
standard errors per side, differences, NaN reasons, the writers, the common front speed."""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr

from grainfall.analysis.compare import (
    COLUMNS,
    STATISTICS,
    common_front_speed,
    comparison_table,
    format_comparison,
    write_comparison,
)


def summary(run, **values):
    ds = xr.Dataset({k: ((), float(v)) for k, v in values.items()}, attrs={"run": run})
    for k, v in values.items():
        if not math.isfinite(float(v)):
            ds[k].attrs["reason"] = f"why {k} of {run}"
    return ds


def test_means_sems_differences_and_reasons():
    exps = [summary("e1", u_a=0.04, front_descent_speed=0.030, kmean_ux=0.0)]
    sims = [summary("s1", u_a=0.05, front_descent_speed=0.036, kmean_ux=2.0),
            summary("s2", u_a=0.07, front_descent_speed=np.nan, kmean_ux=4.0)]  # fmt: skip
    t = comparison_table(exps, sims)
    assert list(t["statistic"].values) == list(STATISTICS)
    r = t.sel(statistic="u_a")
    assert float(r["exp_mean"]) == 0.04 and np.isnan(float(r["exp_sem"])) and int(r["exp_n"]) == 1
    assert float(r["sim_mean"]) == pytest.approx(0.06) and int(r["sim_n"]) == 2
    assert float(r["sim_sem"]) == pytest.approx(np.std([0.05, 0.07], ddof=1) / np.sqrt(2))
    assert float(r["difference"]) == pytest.approx(0.02)
    assert float(r["relative_difference"]) == pytest.approx(0.5)
    assert np.isnan(float(r["difference_sem"])) and r["units"].item() == "m/s"
    f = t.sel(statistic="front_descent_speed")  # one run NaN: the other's value and the reason
    assert float(f["sim_mean"]) == pytest.approx(0.036) and int(f["sim_n"]) == 1
    assert "1 of 2 NaN: why front_descent_speed of s2" in f["reason"].item()
    k = t.sel(statistic="kmean_ux")  # an experiment's 0: no relative difference, and why
    assert float(k["difference"]) == 3.0 and np.isnan(float(k["relative_difference"]))
    assert "the experiment's value is 0" in k["reason"].item()
    m = t.sel(statistic="corr_length_x")  # in neither summary
    assert np.isnan(float(m["difference"])) and "not in the summary" in m["reason"].item()
    assert t.attrs["n_experiments"] == 1 and t.attrs["n_simulations"] == 2
    with pytest.raises(ValueError, match="at least one"):
        comparison_table([], sims)


def test_writers_and_formatter(tmp_path):
    t = comparison_table([summary("e", u_a=0.04), summary("f", u_a=0.05)],
                         [summary("s", u_a=0.045)])  # fmt: skip
    csv, nc, md = write_comparison(t, tmp_path)
    rows = csv.read_text().splitlines()
    assert rows[0].split(",") == list(COLUMNS) and len(rows) == len(STATISTICS) + 1
    assert rows[1].startswith("u_a,m/s,0.045")
    with xr.open_dataset(nc, engine="h5netcdf") as back:
        assert float(back.sel(statistic="u_a")["exp_sem"]) == pytest.approx(0.005)
        assert back["reason"].sel(statistic="max_speed").item().startswith("experiment:")
    text = md.read_text()
    assert "| u_a | m/s | 0.045 ± 0.005 | 0.045 | 0 | +0% |  |" in text
    term = format_comparison(t, width=20).splitlines()
    assert term[0].startswith("statistic") and len(term) == len(STATISTICS) + 1
    assert all(len(line) < 140 for line in term)


def test_common_front_speed_is_one_window_for_both():
    """Fronts falling at 30 and 40 mm/s from 2 mm, one grid reaching the bottom and one (a CIV's)
    starting 0.25 mm above it: the fits end where both fronts are 0.25 + 0.28 mm high."""
    t = np.arange(0, 0.06, 0.001)

    def result(v, y0_grid):
        y = np.maximum(2e-3 - v * t, y0_grid)
        m = xr.Dataset({"front_y": ("time", y)}, coords={"time": t})
        f = xr.Dataset(coords={"y": np.linspace(y0_grid, 3e-3, 20)})
        s = xr.Dataset(attrs={"diameter": 1.4e-4, "t_flip": 0.0})
        return {"motion": m, "fields": f, "summary": s}

    res = [result(0.03, 2.5e-4), result(0.04, 1e-5)]
    y_stop = common_front_speed(res)
    assert y_stop == pytest.approx(2.5e-4 + 2.8e-4)
    for r, v in zip(res, (0.03, 0.04), strict=True):
        assert float(r["summary"]["front_speed_common"]) == pytest.approx(v, rel=1e-9)
