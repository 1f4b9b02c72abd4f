"""Sweeps on a Dask LocalCluster (issue 6): members finish and equal the same runs made one by
one; a failing member is reported without stopping the others; a re-run skips finished members
and resumes unfinished ones from their checkpoints; the summary table; CIV over the cluster."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

import grainfall
from grainfall.config import ConfigError
from grainfall.simulation import Simulation
from grainfall.sweep import Sweep, SweepError, choose_layout, member_point_name

pytest.importorskip("distributed")

UNTIL = 0.004  # simulated time of every member [s]
GOOD = (0.042, 0.07)  # gamma*lambda of the two good points
BAD = -1.0  # out of range: ConfigError in the member task


def base_config(**over):
    """A tiny, dry air cell (about 260 grains, < 1 s per member)."""
    kw = {
        "cell.scale": 0.04,
        "fluid.model": "none",
        "output.snapshot_interval": 0.002,
        "output.progress": False,
    }
    kw.update(over)
    return grainfall.preset("air", **kw)


def final_xy(path: Path) -> np.ndarray:
    """Final grain positions (grain, 2) [m] from RUN/particles.zarr."""
    p = grainfall.open_run(path).particles
    return np.stack([p["x"].isel(time=-1).values, p["y"].isel(time=-1).values], axis=1)


@pytest.fixture(autouse=True)
def _restore_numba_threads():
    """The reference runs here use one Numba thread (results do not depend on it; on a busy
    2-core machine it avoids oversubscription); restore the count afterwards."""
    import numba

    n = numba.get_num_threads()
    yield
    numba.set_num_threads(n)


@pytest.fixture(scope="module")
def client(dask_client):
    """The session's LocalCluster (tests/conftest.py): 2 workers, 1 thread and 1 Numba thread
    each."""
    return dask_client


@pytest.fixture(scope="module")
def swept(client, tmp_path_factory):
    """2 good gamma*lambda values and 1 bad one, x 2 seeds, run once on the cluster."""
    out = tmp_path_factory.mktemp("sweep") / "gl"
    sw = Sweep(
        base_config(),
        seeds=[1, 2],
        grid={"friction.gamma_lambda": [*GOOD, BAD]},
        until=UNTIL,
        out=out,
    )
    res = sw.run(client=client, progress=False)
    return sw, res


def test_members_finish_and_equal_sequential_runs(swept, tmp_path):
    sw, res = swept
    assert len(res.members) == 6
    good = [m for m in sw.members() if m.overrides["friction.gamma_lambda"] in GOOD]
    assert {res.status()[m.name] for m in good} == {"finished"}
    for m in good:
        gl = m.overrides["friction.gamma_lambda"]
        assert m.path == sw.out / f"friction.gamma_lambda={gl}" / f"seed={m.seed}"
        meta = json.loads((m.path / "meta.json").read_text())
        assert meta["status"] == "finished"
        ref = tmp_path / m.point / f"seed={m.seed}"
        Simulation(sw.member_config(m, threads=1), out=ref, progress=False).run(until=UNTIL)
        np.testing.assert_array_equal(final_xy(m.path), final_xy(ref))
    # different seeds and different gamma*lambda give different runs
    a, b, c = (final_xy(m.path) for m in good[:3])
    assert not np.array_equal(a, b) and not np.array_equal(a, c)


def test_failing_member_is_reported_and_the_others_finish(swept):
    sw, res = swept
    assert not res.ok
    failed = res.failed
    assert [m.name for m in failed] == [f"friction.gamma_lambda=-1.0/seed={s}" for s in (1, 2)]
    for m in failed:
        assert "friction.gamma_lambda" in m.error and "ConfigError" in m.error
    assert res.counts() == {"finished": 4, "failed": 2}
    rec = json.loads((sw.out / "sweep.json").read_text())
    assert [m["status"] for m in rec["members"]].count("failed") == 2


def test_summary_table(swept):
    import pandas as pd
    import xarray as xr

    sw, res = swept
    assert res.summary_error is None
    ds = res.summary
    assert list(ds["friction.gamma_lambda"].values) == [*GOOD, BAD]
    assert list(ds["n_members"].values) == [2, 2, 0]
    for name in ("front_speed", "max_speed", "interface_speed", "t_end"):
        assert {name, f"{name}_std", f"{name}_sem"} <= set(ds.data_vars)
    assert ds["front_speed"].attrs["units"] == "m/s"
    # the mean and error bars over the seeds of the members' own values
    members = pd.read_csv(sw.out / "members.csv")
    v = members[members["point"] == "friction.gamma_lambda=0.042"]["front_speed"].to_numpy()
    assert ds["front_speed"].values[0] == pytest.approx(v.mean())
    assert ds["front_speed_std"].values[0] == pytest.approx(v.std(ddof=1))
    assert ds["front_speed_sem"].values[0] == pytest.approx(v.std(ddof=1) / np.sqrt(2))
    assert np.isnan(ds["front_speed"].values[2])
    with xr.open_dataset(sw.out / "summary.nc", engine="h5netcdf") as f:
        np.testing.assert_allclose(f["front_speed"].values, ds["front_speed"].values)
    assert len(pd.read_csv(sw.out / "summary.csv")) == 3
    assert (sw.out / "ensembles" / "friction.gamma_lambda=0.042" / "summary.nc").exists()


def test_rerun_skips_finished_members(swept, client):
    sw, _ = swept
    good = [m for m in sw.members() if m.overrides["friction.gamma_lambda"] in GOOD]
    stamps = {m.name: (m.path / "meta.json").stat().st_mtime_ns for m in good}
    ckpt = {m.name: (m.path / "checkpoint" / "state.npz").stat().st_mtime_ns for m in good}
    time.sleep(0.05)
    again = Sweep(
        base_config(),
        seeds=[1, 2],
        grid={"friction.gamma_lambda": [*GOOD, BAD]},
        until=UNTIL,
        out=sw.out,
    )
    res = again.run(client=client, progress=False, summarize=False)
    assert res.counts() == {"skipped": 4, "failed": 2}
    for m in good:
        assert (m.path / "meta.json").stat().st_mtime_ns == stamps[m.name]
        assert (m.path / "checkpoint" / "state.npz").stat().st_mtime_ns == ckpt[m.name]
    assert {r["state"] for r in again.plan()} == {"finished", "invalid"}


def test_unfinished_member_resumes_from_its_checkpoint(client, tmp_path):
    sw = Sweep(base_config(), seeds=[3], grid={"friction.gamma_lambda": [0.042]},
               until=UNTIL, out=tmp_path / "s")  # fmt: skip
    (m,) = sw.members()
    # a member killed half way: a checkpoint at t = UNTIL/2, status still "running"
    Simulation(sw.member_config(m, threads=1), out=m.path, progress=False).run(until=0.5 * UNTIL)
    meta = json.loads((m.path / "meta.json").read_text())
    meta["status"] = "running"
    (m.path / "meta.json").write_text(json.dumps(meta))
    assert sw.plan()[0]["state"] == "resume"
    res = sw.run(client=client, progress=False, summarize=False)
    assert res.status() == {m.name: "resumed"}
    ref = tmp_path / "ref"
    Simulation(sw.member_config(m, threads=1), out=ref, progress=False).run(until=UNTIL)
    np.testing.assert_array_equal(final_xy(m.path), final_xy(ref))
    # a longer until continues the finished member
    longer = Sweep(base_config(), seeds=[3], grid={"friction.gamma_lambda": [0.042]},
                   until=1.5 * UNTIL, out=tmp_path / "s")  # fmt: skip
    assert longer.plan()[0]["state"] == "resume"
    # a member directory holding another configuration is reported, never overwritten
    cfg = base_config(**{"contacts.restitution": 0.6})
    grid = {"friction.gamma_lambda": [0.042]}
    other = Sweep(cfg, seeds=[3], grid=grid, until=UNTIL, out=tmp_path / "s")
    res = other.run(client=client, progress=False, summarize=False)
    assert res.members[0].status == "failed"
    assert "contacts.restitution" in res.members[0].error
    np.testing.assert_array_equal(final_xy(m.path), final_xy(ref))
    # ... and so is a directory that is not a run directory
    junk = Sweep(base_config(), seeds=[4], grid=grid, until=UNTIL, out=tmp_path / "s")
    (jm,) = junk.members()
    jm.path.mkdir(parents=True)
    (jm.path / "notes.txt").write_text("mine")
    assert junk.plan()[0]["state"] == "invalid"
    res = junk.run(client=client, progress=False, summarize=False)
    assert res.members[0].status == "failed"
    assert "not a grainfall run directory" in res.members[0].error
    assert (jm.path / "notes.txt").read_text() == "mine"


def test_cli_dry_run_and_external_scheduler(swept, client, tmp_path):
    from typer.testing import CliRunner

    from grainfall.cli import app

    sw, _ = swept
    toml = tmp_path / "sweep.toml"
    toml.write_text(
        f"""
seeds = [1, 2]
until = {UNTIL}
out = "{sw.out}"
[base]
preset = "air"
[base.set]
cell.scale = 0.04
fluid.model = "none"
output.snapshot_interval = 0.002
[grid]
friction.gamma_lambda = [0.042, 0.07]
"""
    )
    runner = CliRunner()
    r = runner.invoke(app, ["sweep", str(toml), "--dry-run"])
    assert r.exit_code == 0, r.output
    assert "friction.gamma_lambda=0.07/seed=2" in r.output and "4 finished" in r.output
    addr = client.scheduler.address
    r = runner.invoke(app, ["sweep", str(toml), "--scheduler", addr, "--quiet", "--no-summary"])
    assert r.exit_code == 0, r.output
    assert "4 skipped" in r.output


def test_sweep_toml_format_and_errors(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(
        """
seeds = 2
until = 0.01
out = "runs"
[base]
preset = "air"
[base.set]
"cell.scale" = 0.05
[grid]
friction.gamma_lambda = [0.03, 0.07]
[[points]]
"fluid.model" = "gas"
[[points]]
fluid.model = "none"
friction.enabled = false
"""
    )
    sw = Sweep.from_toml(f)
    assert sw.seeds == [1, 2] and sw.until == 0.01 and sw.out == tmp_path / "runs"
    assert sw.base.cell.scale == 0.05
    names = [m.name for m in sw.members()]
    assert len(names) == 8 and len(set(names)) == 8
    assert names[0] == "fluid.model=gas,friction.gamma_lambda=0.03/seed=1"
    assert "fluid.model=none,friction.enabled=false,friction.gamma_lambda=0.07/seed=2" in names
    assert sw.varied_keys() == ["fluid.model", "friction.gamma_lambda", "friction.enabled"]
    assert member_point_name({}) == "base"
    assert member_point_name({"name": "a b/c"}) == "name=a_b_c"
    long = member_point_name({f"k{i}": 0.1 for i in range(40)})
    assert len(long) <= 111 and long == member_point_name({f"k{i}": 0.1 for i in range(40)})

    def bad(text: str, match: str) -> None:
        f.write_text(text)
        with pytest.raises(SweepError, match=match):
            Sweep.from_toml(f)

    ok = '[base]\npreset = "air"\n'
    bad('out = "r"\n' + ok + "[grid]\nfriction.gama_lambda = [1]\n", "friction.gama_lambda")
    bad(
        'out = "r"\n' + ok + '[grid]\n"friction.gamma_lambda" = 0.1\n', "grid.friction.gamma_lambda"
    )
    bad('out = "r"\nseeds = [1, 1]\n' + ok, "seeds")
    bad('out = "r"\nuntil = -1\n' + ok, "until")
    bad('out = "r"\n' + ok + "[grid]\n'run.seed' = [1, 2]\n", "seeds")
    bad(ok, "out")
    bad('out = "r"\n[base]\npreset = "air"\nconfig = "c.toml"\n', "exactly one")
    bad('out = "r"\nsede = [1]\n' + ok, "sede")
    bad('out = "r"\n' + ok + "[grid]\nfriction = [1]\n", "section")
    bad('out = "r"\n' + ok + "[base.set]\n'friction.gamma_lambda' = -1\n", "base.set")
    # a bad value is not a sweep error: that member fails when it runs
    sw = Sweep(base_config(), grid={"friction.gamma_lambda": [-1.0]}, out=tmp_path / "x")
    with pytest.raises(ConfigError, match="gamma_lambda"):
        sw.member_config(sw.members()[0])


def test_choose_layout():
    assert choose_layout(10, cores=8) == (8, 1)
    assert choose_layout(2, cores=8) == (2, 4)
    assert choose_layout(10, threads_per_worker=4, cores=8) == (2, 4)
    assert choose_layout(10, workers=3, cores=8) == (3, 2)
    assert choose_layout(1, cores=1) == (1, 1)


def test_civ_on_cluster_equals_in_process(client, tmp_path):
    civ = pytest.importorskip("grainfall.civ")
    from grainfall.sweep import civ_on_cluster

    rng = np.random.default_rng(0)
    big = rng.random((80, 80)) * 200
    frames = [big[10 - k : 58 - k, 10:58].astype(np.uint8) for k in range(4)]  # 1 px/frame down
    import numba

    numba.set_num_threads(1)
    ref = civ.civ_sequence(frames, 1e-4, 100.0)
    got = civ_on_cluster(frames, client, 1e-4, 100.0, out=tmp_path / "civ")
    assert got.sizes["time"] == 3 and json.loads(got.attrs["failed"]) == []
    np.testing.assert_array_equal(got["ux"].values, ref["ux"].values)
    np.testing.assert_array_equal(got["uy"].values, ref["uy"].values)
    assert (tmp_path / "civ" / "civ.nc").exists()
    assert len(list((tmp_path / "civ" / "pairs").glob("pair_*.nc"))) == 3
    assert got["frame_pair"].values.tolist() == [[0, 1], [1, 2], [2, 3]]
