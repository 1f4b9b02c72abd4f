"""``grainfall compare EXP RUN ...`` (issue 12): a recording and simulations side by side.

The 'recording' is a tiny air run (2 x 3.2 mm, seed 11, about 250 grains) rendered with the
realistic camera (defects seeded 5) and made an experiment directory by ``grainfall civ --t0 0``,
the recipe of tests/regression/test_calibrate.py. It is compared with

- (a) the same run through its grains, on the experiment's grid: what does not depend on how the
  events are defined agrees (u_a to 8 %; the density front's descent to a common height to
  2.4 %), while ``front_descent_speed`` ends each side's fit at its own first impact (the
  images' for the recording, 14 ms; the grains' for the run, 17 ms: the air front accelerates,
  so the run's is 28 % faster);
- (b) two runs of other seeds: standard errors over the runs, the figures;
- (c) the same run rendered and put through the experiment's CIV (``--via civ``, the camera's
  defects seeded 0): the same front to 2 % and the same impact, where the grains path is 28 %
  and 22 % off.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

import grainfall
from grainfall.analysis.compare import STATISTICS
from grainfall.cli import app
from grainfall.io.experiment import is_experiment
from grainfall.plotting_compare import compare_figure_names

PX = 2.5e-5  # pixel size of the recording [m]: the 2 x 3.2 mm cell is 80 x 128 pixels
UNTIL = 0.03  # s: the front lands at about 14 ms
runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args], env={"GRAINFALL_DEBUG": ""})


def _config(seed):
    return grainfall.preset("air").with_overrides({
        "output.progress": False, "output.snapshot_interval": 0.001,
        "output.pair_interval": None, "output.fluid": False, "deposition.growth_time": 50.0,
        "deposition.damping": 0.05, "run.threads": 1, "cell.scale": 0.04, "run.seed": seed,
    })  # fmt: skip


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Three runs (seeds 11, 12, 13) and the recording of seed 11."""
    root = tmp_path_factory.mktemp("compare")
    for seed in (11, 12, 13):
        sim = grainfall.Simulation(_config(seed), out=root / f"run{seed}", progress=False)
        sim.run(until=UNTIL)
    res = invoke("render", root / "run11", "--out", root / "frames", "--pixel-size", PX,
                 "--camera", "realistic", "--seed", 5)  # fmt: skip
    assert res.exit_code == 0, res.output
    res = invoke("civ", root / "frames", "--pixel-size", PX, "--fps", 1000, "--t0", 0,
                 "--out", root / "exp", "--no-figures")  # fmt: skip
    assert res.exit_code == 0, res.output
    return root


def _table(cmp):
    with xr.open_dataset(cmp / "comparison.nc", engine="h5netcdf") as ds:
        return ds.load()


@pytest.fixture(scope="module")
def grains(data):
    """(a): the recording against its own run, through the grains."""
    cmp = data / "cmp_grains"
    res = invoke("compare", data / "exp", data / "run11", "--out", cmp, "--no-figures")
    assert res.exit_code == 0, (res.output, res.exception)
    assert "front_speed_common" in res.output and str(cmp / "comparison.csv") in res.output
    return cmp


def test_the_same_run_through_its_grains(grains, data):
    t = _table(grains)
    assert list(t["statistic"].values) == list(STATISTICS)
    assert set(t["exp_n"].values) <= {0, 1} and set(t["sim_n"].values) <= {0, 1}
    assert int(t.sel(statistic="u_a")["exp_n"]) == 1 == int(t.sel(statistic="u_a")["sim_n"])
    assert np.isnan(t["exp_sem"]).all() and np.isnan(t["sim_sem"]).all()  # one each
    r = t.sel(statistic="front_descent_speed")
    assert r["units"].item() == "m/s"
    e, s = float(r["exp_mean"]), float(r["sim_mean"])
    assert 0.02 < e < 0.05 and 0.02 < s < 0.06  # the front falls at a few cm/s
    assert float(r["difference"]) == pytest.approx(s - e)
    assert float(r["relative_difference"]) == pytest.approx((s - e) / e)
    assert abs(float(r["relative_difference"])) < 0.4  # the impact times differ (docstring)
    c = t.sel(statistic="front_speed_common")  # one window on both sides: the same front
    rc = abs(float(c["relative_difference"]))  # the front rows are quantised: 25 um pixels
    assert rc < 0.06 and rc < abs(float(r["relative_difference"])) / 3, rc
    assert float(t.sel(statistic="front_speed_common")["exp_mean"]) < e  # the front accelerates
    ua = t.sel(statistic="u_a")  # the same grid and rest speed: the same moving points
    assert abs(float(ua["relative_difference"])) < 0.15
    for k in ("slope_ratio_ux", "interface_speed"):  # finite or NaN with its reason
        row = t.sel(statistic=k)
        assert math.isfinite(float(row["sim_mean"])) or row["reason"].item()
    rows = (grains / "comparison.csv").read_text().splitlines()
    assert rows[0].startswith("statistic,units,exp_mean") and len(rows) == len(STATISTICS) + 1
    assert "| front_speed_common | m/s |" in (grains / "comparison.md").read_text()
    rec = json.loads((grains / "compare.json").read_text())
    assert rec["via"] == "grains" and rec["experiments"] == [str(data / "exp")]
    assert rec["runs"] == [str(data / "run11")] and rec["version"] == grainfall.__version__
    assert "spacing': 2.5e-05" in rec["analysis_options"]["simulation"]  # the experiment's grid
    assert (grains / "grains" / "run11" / "summary.nc").is_file()
    # both sides at the same times, as the paper's Figs. 11-14 (the run's nearest snapshots)
    with (
        xr.open_dataset(data / "exp" / "analysis" / "fields.nc", engine="h5netcdf") as fe,
        xr.open_dataset(grains / "grains" / "run11" / "fields.nc", engine="h5netcdf") as fs,
    ):
        te, ts, t_end = fe["sample_time"].values, fs["sample_time"].values, fs.attrs["t_end"]
    inside = te <= float(t_end) + 1e-3  # the run's samples stay in its dynamic region
    assert inside.sum() >= 3
    np.testing.assert_allclose(ts[inside], te[inside], atol=1.01e-3)  # 1 ms snapshots


def test_two_runs_of_other_seeds_and_the_figures(data):
    cmp = data / "cmp_seeds"
    res = invoke("compare", data / "exp", data / "run12", data / "run13", "--out", cmp)
    assert res.exit_code == 0, (res.output, res.exception)
    assert "simulation (2 runs)" in res.output
    t = _table(cmp)
    for k in ("u_a", "front_descent_speed", "front_speed_common", "first_impact_time"):
        r = t.sel(statistic=k)
        assert int(r["sim_n"]) == 2 and float(r["sim_sem"]) > 0, k
        assert np.isnan(float(r["exp_sem"])) and np.isnan(float(r["difference_sem"]))  # 1 rec.
    r = t.sel(statistic="front_speed_common")  # other seeds: within the seeds' scatter
    assert abs(float(r["difference"])) < 0.15 * float(r["exp_mean"])
    stems = {p.stem for p in cmp.glob("*.png")}
    assert stems == set(compare_figure_names("gas")), stems
    assert stems == {p.stem for p in cmp.glob("*.pdf")}
    rec = json.loads((cmp / "compare.json").read_text())
    assert sorted(rec["runs"]) == [str(data / "run12"), str(data / "run13")]
    assert all((cmp / f"{s}.png").stat().st_size > 20_000 for s in stems)  # drawn, not blank


def test_via_civ_puts_the_run_through_the_same_civ(data, grains):
    cmp = data / "cmp_civ"
    res = invoke("compare", data / "exp", data / "run11", "--out", cmp, "--via", "civ",
                 "--no-figures")  # fmt: skip
    assert res.exit_code == 0, (res.output, res.exception)
    d = cmp / "via_civ" / "run11"
    assert is_experiment(d) and (d / "civ.nc").is_file() and (d / "frames").is_dir()
    meta = json.loads((d / "experiment.json").read_text())
    src = json.loads((data / "exp" / "experiment.json").read_text())
    assert meta["camera"]["pixel_size"] == PX and meta["civ"] == src["civ"]
    t_civ, t_gr = _table(cmp), _table(grains)
    for k in ("front_descent_speed", "first_impact_time"):
        civ = abs(float(t_civ.sel(statistic=k)["relative_difference"]))
        gr = abs(float(t_gr.sel(statistic=k)["relative_difference"]))
        assert civ <= max(gr, 0.02) and civ < 0.05, (k, civ, gr)
    assert json.loads((cmp / "compare.json").read_text())["via_civ"] == [str(d)]
    # a second call reuses the filmed run and its analysis
    again = invoke("compare", data / "exp", data / "run11", "--out", cmp, "--via", "civ",
                   "--no-figures")  # fmt: skip
    assert again.exit_code == 0 and "up to date" in again.output, again.output
    # the filmed run's maps at the recording's times (its frames are the run's snapshots)
    with (
        xr.open_dataset(data / "exp" / "analysis" / "fields.nc", engine="h5netcdf") as fe,
        xr.open_dataset(cmp / "via_civ_analysis" / "run11" / "fields.nc", engine="h5netcdf") as fc,
    ):
        te, tc, t_end = fe["sample_time"].values, fc["sample_time"].values, fc.attrs["t_end"]
    inside = te <= float(t_end) + 1e-3
    assert inside.sum() >= 3
    np.testing.assert_allclose(tc[inside], te[inside], atol=1.01e-3)
    assert "rendered" not in again.output


@pytest.mark.parametrize(
    ("which", "words"),
    [("no-exp", ["no experiment directory"]), ("no-run", ["no run directory"]),
     ("missing", ["nowhere", "no such file"]), ("via", ["--via", "grains, civ"])],
)  # fmt: skip
def test_bad_inputs_are_one_line_errors_and_lose_nothing(data, grains, which, words):
    before = {p: p.read_bytes() for p in grains.iterdir() if p.is_file()}
    args = {"no-exp": [data / "run11", data / "run12"], "no-run": [data / "exp"],
            "missing": [data / "exp", data / "run11", data / "nowhere"],
            "via": [data / "exp", data / "run11", "--via", "pixels"]}[which]  # fmt: skip
    res = invoke("compare", *args, "--out", grains)
    assert res.exit_code == 2, (res.output, res.exception)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert all(w in lines[0] for w in words), lines[0]
    assert {p: p.read_bytes() for p in grains.iterdir() if p.is_file()} == before


def test_a_warning_for_another_system(data):
    from types import SimpleNamespace

    from grainfall.commands.compare import _system_warnings

    exp = grainfall.open_experiment(data / "exp")
    same = SimpleNamespace(path=data / "run11", config=_config(11))
    water = SimpleNamespace(path=data / "w", config=grainfall.preset("water").with_overrides(
        {"cell.scale": 0.04}))  # fmt: skip
    wide = SimpleNamespace(path=data / "x", config=_config(11).with_overrides({"cell.scale": 0.05}))
    out = _system_warnings(exp, [same, water, wide])
    exp.close()
    assert len(out) == 2 and "fluid 'liquid'" in out[0] and "cell 2.5 x 4 mm" in out[1], out
