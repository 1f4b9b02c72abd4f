"""The reproduction study's machinery at a tiny scale (sweep/study.py, ``grainfall reproduce``):
two scales, one seed, both cases, short durations; resumed, it runs nothing again."""

from __future__ import annotations

import json

import pytest

from grainfall.config import ConfigError, preset
from grainfall.sweep.study import DURATION_MARGIN, SNAPSHOTS_PER_RUN, run_study, scaled_durations


def test_durations_follow_the_cell():
    air = scaled_durations(preset("air", **{"cell.scale": 0.25}))
    water = scaled_durations(preset("water", **{"cell.scale": 0.25}))
    # free fall in air: t ~ sqrt(H); terminal velocity in water: t ~ H
    assert air.time.until == pytest.approx(0.6 * 0.5 * DURATION_MARGIN)
    assert water.time.until == pytest.approx(16.8 * 0.25 * DURATION_MARGIN)
    assert air.output.snapshot_interval == pytest.approx(air.time.until / SNAPSHOTS_PER_RUN)
    assert water.output.snapshot_interval >= 2 * water.output.pair_interval
    assert air.stop.at_rest and water.stop.at_rest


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
