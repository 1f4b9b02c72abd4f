"""Checkpoints: the last two are kept, each with a sha256 file; resume verifies the newest, falls
back to the older one (re-writing more snapshots), and still ends bitwise equal to an
uninterrupted run. Kills inside the writers are simulated in-process through the test hook
(``grainfall.io.rundir._test_pause``); tests/regression/test_kill_anywhere.py kills real processes.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

import grainfall
from grainfall.errors import CheckpointError, RunDirectoryError
from grainfall.io import rundir
from grainfall.io.rundir import RunDirectoryWarning
from grainfall.simulation import Simulation

UNTIL = 0.008
MID = 0.005  # a partial run stops here (between snapshots: its last checkpoint is at MID)


def coupled(**over):
    """A tiny coupled air run: 9 snapshots with pairs, gas and fluid stores."""
    base = {
        "cell.scale": 0.05,
        "output.progress": False,
        "output.snapshot_interval": 0.002,
        "output.checkpoint_wall": 1e4,  # checkpoints only with the snapshots and at the end
        "run.threads": 1,
        "time.until": UNTIL,
    }
    base.update(over)
    return grainfall.preset("air", **base)


def final(sim):
    st = sim.state
    return st.permanent(st.pos), st.permanent(st.vel)


def assert_same_run(a: Path, b: Path) -> None:
    """Both run directories finished with bitwise equal snapshot stores."""
    ra, rb = grainfall.open_run(a), grainfall.open_run(b)
    assert ra.meta["status"] == rb.meta["status"] == "finished"
    for name in ("particles", "fluid"):
        da, db = getattr(ra, name), getattr(rb, name)
        assert (da is None) == (db is None)
        if da is None:
            continue
        assert da.sizes == db.sizes
        assert set(da.variables) == set(db.variables)
        for v in da.variables:
            np.testing.assert_array_equal(da[v].values, db[v].values, err_msg=f"{name}.{v}")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "full"
    sim = Simulation(coupled(), out=path)
    sim.run()
    return path, final(sim)


@pytest.fixture(scope="module")
def partial_run(tmp_path_factory):
    """One run stopped at MID (between snapshots: its last checkpoint there), made once."""
    path = tmp_path_factory.mktemp("partial") / "r"
    Simulation(coupled(), out=path).run(until=MID)
    return path


@pytest.fixture
def partial(partial_run):
    """``partial(path)``: a copy of the run stopped at MID at ``path`` (each test damages its own
    copy; the files are those that ``Simulation(coupled(), out=path).run(until=MID)`` writes)."""

    def make(path: Path) -> None:
        shutil.copytree(partial_run, path, symlinks=True)

    return make


def resume_and_compare(path: Path, reference) -> Simulation:
    ref_path, ref_final = reference
    sim = Simulation.resume(path)
    sim.run()
    a, b = final(sim), ref_final
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert_same_run(ref_path, path)
    return sim


def sha_ok(f: Path) -> bool:
    expected = f.with_name(f.name + ".sha256").read_text().split()
    return expected == [hashlib.sha256(f.read_bytes()).hexdigest(), f.name]


def test_two_checksummed_checkpoints_and_consolidated_stores(reference):
    import xarray as xr

    path, _ = reference
    d = path / "checkpoint"
    new, old = d / "state.npz", d / "state.prev.npz"
    assert sha_ok(new) and sha_ok(old)
    with np.load(new) as a, np.load(old) as b:
        assert int(a["step"]) > int(b["step"])
        assert int(a["snap_idx"]) == grainfall.open_run(path).meta["snapshots"]
    assert not list(d.glob("*.tmp*"))
    # xarray opens the stores from their consolidated metadata, without a warning
    run = grainfall.open_run(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p = xr.open_zarr(path / "particles.zarr")
        f = xr.open_zarr(path / "fluid.zarr")
    assert p.sizes["time"] == run.meta["snapshots"] == 9
    assert f.sizes["time"] == run.meta["fluid_snapshots"] == 9
    np.testing.assert_array_equal(p.x.values, run.particles.x.values)
    np.testing.assert_array_equal(f.P.values, run.fluid.P.values)


def test_the_wall_time_adds_up_over_the_segments(tmp_path, reference, partial):
    """meta.json's ``wall_seconds`` is the last segment's stepping, ``wall_seconds_total`` the
    sum over the segments up to the last checkpoint (what a resumed run cost)."""
    path = tmp_path / "run"
    partial(path)
    first = grainfall.open_run(path).meta
    assert first["wall_seconds_total"] == pytest.approx(first["wall_seconds"], rel=0.05, abs=0.05)
    resume_and_compare(path, reference)
    meta = grainfall.open_run(path).meta
    assert meta["wall_seconds_total"] > meta["wall_seconds"]
    assert meta["wall_seconds_total"] >= first["wall_seconds_total"] + meta["wall_seconds"] - 0.05


def test_truncated_newest_falls_back_to_the_older(tmp_path, reference, partial):
    path = tmp_path / "r"
    partial(path)
    new = path / "checkpoint" / "state.npz"
    with np.load(path / "checkpoint" / "state.prev.npz") as z:
        older_snaps = int(z["snap_idx"])
    assert older_snaps < grainfall.open_run(path).meta["snapshots"]
    new.write_bytes(new.read_bytes()[:1000])  # the disk filled up, say
    with pytest.warns(RunDirectoryWarning, match=r"state\.npz fails its checksum.*older"):
        sim = Simulation.resume(path)
    assert sim.writer.checkpoint_file.name == "state.prev.npz"
    meta = json.loads((path / "meta.json").read_text())
    assert meta["snapshots"] == meta["fluid_snapshots"] == older_snaps
    assert grainfall.open_run(path).particles.sizes["time"] == older_snaps
    import zarr

    assert zarr.open_group(str(path / "particles.zarr"), mode="r")["x"].shape[0] == older_snaps
    sim.writer.release()
    resume_and_compare(path, reference)
    assert sha_ok(new) and sha_ok(path / "checkpoint" / "state.prev.npz")


def test_both_damaged_is_a_clear_error(tmp_path, partial):
    path = tmp_path / "r"
    partial(path)
    d = path / "checkpoint"
    (d / "state.npz").write_bytes(b"garbage")
    (d / "state.prev.npz").unlink()
    with pytest.raises(CheckpointError, match="no intact checkpoint") as err:
        Simulation.resume(path)
    msg = str(err.value)
    assert "state.npz fails its checksum" in msg and "state.prev.npz is missing" in msg
    assert "remove" in msg and "open_run" in msg
    # a damaged file without checksum: the zip CRCs catch it
    (d / "state.npz.sha256").unlink()
    with pytest.raises(CheckpointError, match=r"state\.npz is damaged"):
        Simulation.resume(path)
    # a checkpoint is there (damaged): a new run does not overwrite it silently
    with pytest.raises(RunDirectoryError, match="--resume"):
        Simulation(coupled(), out=path)


def test_old_run_directory_with_a_single_unchecked_checkpoint(tmp_path, reference, partial):
    path = tmp_path / "r"
    partial(path)
    d = path / "checkpoint"
    for f in ("state.npz.sha256", "state.prev.npz", "state.prev.npz.sha256"):
        (d / f).unlink()
    (path / ".lock").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resume_and_compare(path, reference)


def test_no_checkpoint_yet_then_start_again_in_the_same_directory(tmp_path, reference, partial):
    path = tmp_path / "r"
    partial(path)
    shutil.rmtree(path / "checkpoint")  # as if killed before the first checkpoint
    meta = json.loads((path / "meta.json").read_text())
    (path / "meta.json").write_text(json.dumps({**meta, "status": "running"}))
    with pytest.raises(CheckpointError, match="no checkpoint yet.*start the run again"):
        Simulation.resume(path)
    with pytest.warns(RunDirectoryWarning, match="removing an unfinished run without checkpoint"):
        sim = Simulation(coupled(), out=path)
    sim.run()
    assert_same_run(reference[0], path)
    # a finished run is not overwritten either
    with pytest.raises(RunDirectoryError, match="finished run.*--resume"):
        Simulation(coupled(), out=path)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(RunDirectoryError, match="not a grainfall run directory"):
        Simulation(coupled(), out=other)
    assert (other / "notes.txt").exists() and not (other / ".lock").exists()


class _Kill(BaseException):
    """Stands for SIGKILL: nothing after it runs except the writers' status line."""


@pytest.mark.parametrize(
    ("point", "n", "fallback"),
    [
        ("append-particles", 4, False),
        ("append-fluid", 7, False),
        ("checkpoint-temp", 5, False),
        ("checkpoint-rotate", 3, False),
        ("checkpoint-sha", 6, True),
        ("checkpoint-sha", 1, False),  # the first one: no checksum yet, no older one, read as is
    ],
)
def test_kill_inside_a_writer_then_resume(tmp_path, reference, monkeypatch, point, n, fallback):
    seen: dict[str, int] = {}

    def pause(run, where):
        seen[where] = seen.get(where, 0) + 1
        if where == point and seen[where] == n:
            raise _Kill(where)

    monkeypatch.setattr(rundir, "_test_pause", pause)
    path = tmp_path / "r"
    with pytest.raises(_Kill):
        Simulation(coupled(), out=path).run()
    monkeypatch.undo()
    d = path / "checkpoint"
    if point == "checkpoint-temp":
        assert (d / "state.tmp.npz").exists()
    if point.startswith("append"):  # the store is one snapshot ahead in some variables
        import zarr

        store = path / f"{point.split('-')[1]}.zarr"
        g = zarr.open_group(str(store), mode="r", use_consolidated=False)
        lengths = {a.shape[0] for name, a in g.arrays() if rundir._dims(a)[:1] == ("time",)}
        assert len(lengths) == 2
    if fallback:
        with pytest.warns(RunDirectoryWarning, match="fails its checksum"):
            sim = Simulation.resume(path)
        assert sim.writer.checkpoint_file.name == "state.prev.npz"
        sim.writer.release()
    resume_and_compare(path, reference)
