"""The reproduction study's machinery at a tiny scale (sweep/study.py, ``grainfall reproduce``):
two scales, one seed, both cases, short durations; resumed, it runs nothing again."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from grainfall.config import ConfigError, preset
from grainfall.sweep.study import (
    DURATION_MARGIN,
    SNAPSHOTS_PER_RUN,
    plan_study,
    run_study,
    scaled_durations,
)


def test_durations_follow_the_cell():
    air = scaled_durations(preset("air", **{"cell.scale": 0.25}))
    water = scaled_durations(preset("water", **{"cell.scale": 0.25}))
    # free fall in air: t ~ sqrt(H); terminal velocity in water: t ~ H
    assert air.time.until == pytest.approx(0.6 * 0.5 * DURATION_MARGIN)
    assert water.time.until == pytest.approx(16.8 * 0.25 * DURATION_MARGIN)
    assert air.output.snapshot_interval == pytest.approx(air.time.until / SNAPSHOTS_PER_RUN)
    assert water.output.snapshot_interval >= 2 * water.output.pair_interval
    assert air.stop.at_rest and water.stop.at_rest


def test_a_reduced_height_at_the_paper_width_scales_the_durations_with_the_height(tmp_path):
    # reproduce --scale 1 --set cell.width=0.05 --set cell.height=0.02 (issue 22, part 4): the
    # fall is a quarter of the paper's cell high, so its durations are those of scale 0.25
    sets = {"cell.width": 0.05, "cell.height": 0.02}
    sweeps, head = plan_study(tmp_path / "s", [1.0], 1, ["air", "water"], None, None, sets)
    cfgs = {c: sw.member_config(sw.members()[0]) for c, sw in sweeps}
    for case, ref in (("air", 0.6 * 0.5), ("water", 16.8 * 0.25)):
        cfg = cfgs[case]
        assert cfg.cell.width * cfg.cell.scale == 0.05 and cfg.cell.height * cfg.cell.scale == 0.02
        assert cfg.time.until == pytest.approx(ref * DURATION_MARGIN)
    assert [c for c, _ in sweeps] == ["air", "water"]  # the cheaper case first
    assert head["set"] == sets
    # a study directory is resumed only with the overrides it was made with
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "study.json").write_text(json.dumps({**head, "members": [{"case": "air"}]}))
    with pytest.raises(ConfigError, match="--set: .* cell.height=0.02"):
        plan_study(tmp_path / "s", [1.0], 1, ["air"], None, None, {"cell.width": 0.05})
    with pytest.raises(ConfigError, match="cell.scale"):
        plan_study(tmp_path / "t", [1.0], 1, ["air"], None, None, {"cell.scale": 0.5})


def test_bad_study_is_refused_before_running(tmp_path):
    with pytest.raises(ConfigError, match="cases"):
        run_study(tmp_path / "s", [0.05], 1, cases=["honey"], progress=False)
    with pytest.raises(ConfigError, match="cell.scale"):
        run_study(tmp_path / "s", [0.0001], 1, progress=False)
    assert not (tmp_path / "s").exists()


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    study = run_study(out, [0.04, 0.05], 1, until={"air": 0.03, "water": 0.08}, workers=1,
                      progress=False)  # fmt: skip
    return out, study


def test_study_runs_every_member_and_records_it(tiny_study):
    out, study = tiny_study
    rec = json.loads((out / "study.json").read_text())
    assert rec["scales"] == [0.04, 0.05] and rec["seeds"] == [1]
    got = {(m["case"], m["scale"], m["seed"]) for m in rec["members"]}
    assert got == {(c, s, 1) for c in ("air", "water") for s in (0.04, 0.05)}
    for m in rec["members"]:
        assert m["status"] == "finished", m
        run = out / m["path"]
        assert (run / "config.toml").exists() and (run / "analysis" / "summary.nc").exists()
        assert m["wall_seconds"] > 0 and m["n_grains"] > 100
        assert m["stop_reason"] in ("until", "end of the fall")
    assert rec["wall_seconds"] > 0
    # the scales of a case run at once in one directory: each keeps its own sweep record, and no
    # temporary file is left behind
    for case in ("air", "water"):
        for s in (0.04, 0.05):
            sweep = json.loads((out / case / f"sweep_scale={s:g}.json").read_text())
            assert [m["name"] for m in sweep["members"]] == [f"cell.scale={s}/seed=1"]
        assert not list((out / case).glob("*.tmp"))


def test_study_resumes_without_running_again(tiny_study):
    out, _ = tiny_study
    before = {m["path"]: (out / m["path"] / "meta.json").stat().st_mtime
              for m in json.loads((out / "study.json").read_text())["members"]}  # fmt: skip
    study = run_study(out, [0.04, 0.05], 1, until={"air": 0.03, "water": 0.08}, workers=1,
                      progress=False)  # fmt: skip
    for m in study["members"]:
        assert (out / m["path"] / "meta.json").stat().st_mtime == before[m["path"]]
    assert study["wall_seconds_total"] > study["wall_seconds"]


def test_a_run_added_to_the_study_is_a_scale_of_its_scorecard(tiny_study, tmp_path):
    """``add_member`` (the full-size run of docs/reproduction.md) joins the scorecard at its own
    scale, and a resumed study keeps it."""
    import grainfall
    from grainfall.analysis.study import study_scorecard
    from grainfall.sweep.study import add_member

    out, _ = tiny_study
    over = {"cell.scale": 0.03, "output.progress": False, "output.snapshot_interval": 0.005,
            "run.threads": 1}  # fmt: skip
    cfg = grainfall.preset("air", **over)
    run = tmp_path / "extra"
    grainfall.Simulation(cfg, out=run, progress=False).run(until=0.02)
    rec = add_member(out, run)
    assert rec["scale"] == 0.03 and rec["external"] and rec["wall_seconds_total"] > 0
    sc = study_scorecard(out)
    assert [float(s) for s in sc["scale"].values] == [0.03, 0.04, 0.05]
    run_study(out, [0.04, 0.05], 1, until={"air": 0.03, "water": 0.08}, workers=1, progress=False)
    members = json.loads((out / "study.json").read_text())["members"]
    assert any(m["path"] == str(run) for m in members)


def test_spectra_readings_of_a_study(tiny_study, tmp_path):
    """examples/spectra_readings.py: every reading and window of every scale, ratios in the
    table, and the default reading's values those of the members' own analysis."""
    import csv

    import xarray as xr

    from tests.regression.test_examples import run_example

    out, _ = tiny_study
    res = tmp_path / "readings"
    stdout = run_example("spectra_readings.py", str(out), "--out", str(res), tmp=tmp_path)
    assert "air 0.04 seed 1" in stdout and "water 0.05 seed 1" in stdout
    table = (res / "spectra_readings.md").read_text().splitlines()
    readings = ("before", "rho unmasked", "+ columns", "zero", "row_mean", "interpolate",
                "dynamic zone")  # fmt: skip
    rows = list(csv.DictReader(open(res / "spectra_readings_members.csv")))
    scales = {float(r["scale"]) for r in rows}
    assert {0.04, 0.05} <= scales  # (and the member another test may have added)
    assert len(table) == 2 + len(scales) * 3 * len(readings)  # scales x windows x readings
    both = [ln for ln in table if ln.startswith("| 0.05 | landed | zero |")]
    assert len(both) == 1 and "nan" not in both[0].split("|")[6], both  # ⟨k⟩ of rho_d w/a
    # each ratio carries the verdict of its scorecard claim; --rescore remakes the table from
    # the members' file alone
    assert re.search(r"± [\d.]+ \((yes|no|marginal)\)", both[0]), both
    again = tmp_path / "again"
    run_example("spectra_readings.py", str(res), "--rescore", "--out", str(again), tmp=tmp_path)
    assert (again / "spectra_readings.md").read_text().splitlines() == table
    assert {r["reading"] for r in rows} == set(readings)
    assert {r["window"] for r in rows} == {"landed", "time", "fall"}
    # the default reading and window are the analysis' own (the study's members, analysed by
    # run_study; not a member another test added)
    for r in rows:
        if (r["reading"], r["window"]) != ("zero", "landed") or float(r["scale"]) < 0.035:
            continue
        with xr.open_dataset(out / r["case"] / f"cell.scale={float(r['scale']):g}" / "seed=1"
                             / "analysis" / "summary.nc", engine="h5netcdf") as s:  # fmt: skip
            want = [float(s[q]) for q in ("kmean_rho_d", "sigmak_ux", "kmean_uy")]
        got = [float(r[q]) for q in ("kmean_rho_d", "sigmak_ux", "kmean_uy")]
        np.testing.assert_allclose(got, want, rtol=1e-9)  # NaN where nothing moves, in both
