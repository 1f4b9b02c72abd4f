"""Experiment directories (issue 12): a recording through ``grainfall civ --t0`` into the directory
that ``open_experiment`` / ``grainfall.open_dataset`` read like a run; the gray-level density
(Sec. IV), the front, and bad recordings.

The recording is synthetic: a packing filling the upper half of a 4 x 6 mm cell (50 um pixels,
80 x 120), at rest for two frames before the flip, then falling as a block at 0.05 m/s (one pixel
per frame at 1000 frames/s), rendered with the realistic camera defects."""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

import grainfall
from grainfall.io import render
from grainfall.io.experiment import (
    ExperimentError,
    GrayCalibration,
    calibrate_gray,
    detect_front,
    front_statistics,
    open_experiment,
)
from grainfall.io.images import write_image, write_image_sequence

PX = 5e-5  # pixel size [m]
FPS = 1000.0
W, H = 0.004, 0.006  # cell [m]: 80 x 120 pixels
V = 0.05  # fall speed of the block [m/s]
BEFORE, AFTER = 2, 24  # frames before the flip, frames from the flip on
T0 = BEFORE / FPS  # the flip's time in the recording [s]
FRONT0 = 0.5 * H  # the packing's lower edge at the flip [m]


@pytest.fixture(scope="module")
def app():
    from grainfall.cli import app

    return app


def invoke(app, args):
    return CliRunner().invoke(app, [str(a) for a in args], env={"GRAINFALL_DEBUG": ""})


def one_line_error(res, code, *words):
    assert res.exit_code == code, (res.exit_code, res.output, res.exception)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    for w in words:
        assert str(w) in lines[0], (w, lines[0])
    return lines[0]


def fall_frames(camera: str = "realistic", background: float = 60.0) -> list[np.ndarray]:
    pack = render.synthetic_snapshot(W, 0.5 * H, seed=7)
    pack = pack.assign(y=pack.y + FRONT0)
    out = []
    for k in range(BEFORE + AFTER):
        t = max(0.0, (k - BEFORE) / FPS)
        snap = pack.assign(y=pack.y - V * t).assign_coords(time=t)
        out.append(render.render_frame(snap, cell=(W, H), pixel_size=PX, defects=camera,
                                       noise_seed=k, background=background))  # fmt: skip
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("recording")
    paths = write_image_sequence(d / "frames", fall_frames())
    return d, paths


@pytest.fixture(scope="module")
def experiment(app, recording):
    d, _ = recording
    out = d / "exp"
    res = invoke(app, ["civ", d / "frames", "--pixel-size", PX, "--fps", FPS, "--t0", T0,
                       "--out", out, "--no-figures"])  # fmt: skip
    assert res.exit_code == 0, (res.output, res.exception)
    return out


# ---------------------------------------------------------------------------------------------
def test_the_directory_reads_like_a_run(experiment):
    for name in ("experiment.json", "system.toml", "civ.nc", "density.nc", "front.nc",
                 "report.json"):  # fmt: skip
        assert (experiment / name).is_file(), name
    exp = grainfall.open_dataset(experiment)
    assert type(exp).__name__ == "Experiment" and exp.kind == "experiment"
    assert exp.path == experiment and exp.meta["kind"] == "experiment"
    assert exp.meta["status"] == "finished" and exp.meta["version"] == grainfall.__version__
    assert exp.config.width == pytest.approx(W) and exp.config.height == pytest.approx(H)
    assert exp.width == pytest.approx(W) and exp.config.fluid.model == "gas"  # air
    assert exp.camera.pixel_size == PX and exp.camera.fps == FPS and exp.t0 == T0
    assert exp.particles is None and exp.analysis_dir.is_dir() and exp.figures_dir.is_dir()
    f = exp.fields
    assert f.attrs["source"] == "civ" and f.attrs["kind"] == "experiment"
    assert set(f.dims) >= {"time", "y", "x"} and {"ux", "uy", "mask", "rho_d"} <= set(f)
    # times from the flip: pair (k, k + 1) at k / fps - t0
    np.testing.assert_allclose(f["time"].values, np.arange(BEFORE + AFTER - 1) / FPS - T0)
    # the CIV sees the block fall (-0.05 m/s) inside it, and the density there is ~1
    k = int(np.argmin(np.abs(f["time"].values - 0.01)))
    fk = f.isel(time=k).load()
    inside = (fk["y"] > FRONT0 - V * 0.01 + 5e-4) & (fk["y"] < H - 6e-4)
    uy = fk["uy"].where(fk["mask"] & inside)
    assert float(uy.median()) == pytest.approx(-V, rel=0.1)
    assert float(fk["rho_d"].where(inside).median()) == pytest.approx(1.0, abs=0.15)
    below = fk["y"] < FRONT0 - V * 0.01 - 6e-4
    assert float(fk["rho_d"].where(below).median()) == pytest.approx(0.0, abs=0.1)
    exp.close()


def test_density_and_front(experiment):
    exp = open_experiment(experiment)
    cal = exp.meta["density"]["calibration"]
    assert cal["method"] == "auto" and cal["frame"] == BEFORE  # the flip's frame
    assert cal["empty"] == pytest.approx(60, abs=10) and cal["dense"] > cal["empty"] + 60
    d = exp.density
    assert d["rho_d"].shape == (BEFORE + AFTER, 30, 20)  # 4 x 4 pixel blocks
    assert float(d["x"][0]) == pytest.approx(2 * PX) and float(d["y"][0]) == pytest.approx(2 * PX)
    fr = exp.front
    t = fr["time"].values
    np.testing.assert_allclose(t, (np.arange(BEFORE + AFTER) - BEFORE) / FPS)
    expect = FRONT0 - V * np.maximum(t, 0)
    np.testing.assert_allclose(fr["front_y"].values, expect, atol=2.5 * PX)
    np.testing.assert_allclose(fr["top_y"].values, expect + 0.5 * H, atol=2.5 * PX)
    st = exp.statistics
    assert st["front_speed"] == pytest.approx(V, rel=0.05)
    assert st["top_speed"] == pytest.approx(V, rel=0.05)
    assert np.isnan(st["impact_time"])  # the block never reaches the bottom here
    assert exp.meta["fill_fraction"] == pytest.approx(0.5, abs=0.03)
    exp.close()


def test_analyze_and_figures_of_an_experiment(app, experiment, tmp_path):
    """`analyze` / `figures` take an experiment directory: the run's statistics through the
    same field pipeline, the CIV mask respected, no grain-only figure."""
    import shutil

    from grainfall.analysis.experiment import (
        analyze_experiment,
        experiment_rest_speed,
        presence_density,
    )
    from grainfall.plotting import figure_names

    exp_dir = tmp_path / "exp"
    shutil.copytree(experiment, exp_dir)
    exp = open_experiment(exp_dir)
    assert not exp.analysis_is_current()
    res = analyze_experiment(exp)
    assert {"fields", "histograms", "autocorrelation", "spectra", "motion", "front"} <= set(res)
    assert "mixing" not in res and "relative" not in res  # a recording has no grains
    s = res["summary"]
    assert s.attrs["source"] == "civ" and s.attrs["kind"] == "gas"
    # the block falls at V: the density front from the CIV's rho_d, the images' front, and the
    # average speed of the moving points (Eq. 8) all say so
    assert float(s["front_descent_speed"]) == pytest.approx(V, rel=0.1)
    assert float(s["images_front_speed"]) == pytest.approx(V, rel=0.05)
    assert float(s["u_a"]) > 0
    # grains are present above the empty cell's gray-level noise (uneven illumination)
    present = presence_density(exp)
    assert s.attrs["presence_density"] == present and 0.05 <= present < 0.3
    frame0 = exp.density["rho_d"].isel(time=BEFORE).values
    empty = frame0[exp.density["y"].values < FRONT0 - 1e-3]
    assert present >= 2 * np.percentile(empty, 99) - 1e-12
    f = res["fields"]  # the statistics' points: valid CIV vectors with grains, below the surface
    for j in range(f.sizes["sample"]):
        mov = f["moving"].values[j]
        assert mov.any() and not (mov & ~f["mask"].values[j]).any()
        surf = float(res["spectra"]["surface"].sel(time=float(f["sample_time"][j])))
        assert not mov[f["y"].values >= surf].any()
    m = res["motion"]
    np.testing.assert_allclose(m["front_y"].values, FRONT0 - V * m["time"].values, atol=3 * PX)
    assert np.all(m["time"].values >= 0)  # from the flip on
    assert experiment_rest_speed(exp) == pytest.approx(max(2e-3, 0.05 * PX * FPS))
    assert np.isnan(float(s["lacey_final"])) and "colour" in s["lacey_final"].attrs["reason"]
    assert np.isnan(float(s["sediment_lacey"]))
    exp.close()
    res = invoke(app, ["analyze", exp_dir])
    assert res.exit_code == 0, (res.output, res.exception)
    assert (exp_dir / "analysis" / "summary.nc").is_file()
    assert open_experiment(exp_dir).analysis_is_current()
    res = invoke(app, ["figures", exp_dir, "--formats", "png"])  # PDFs: test_analyze_figures
    assert res.exit_code == 0, (res.output, res.exception)
    stems = {p.stem for p in (exp_dir / "figures").glob("*.png")}
    assert stems == set(figure_names(["gas"], grains=False)), stems
    assert "fig10_mixing" not in stems and "fig19_fluid_acceleration" not in stems


def test_gray_calibration_front_and_back_lit():
    for bg in (60.0, 240.0):
        frames = fall_frames("ideal", background=bg)
        cal = calibrate_gray(frames[BEFORE], window=7, frame_index=BEFORE)
        assert cal.empty == pytest.approx(bg, abs=3)
        assert (cal.dense < cal.empty) == (bg > 190)  # back-lit: the packing is darker
        rho = cal.density(frames[BEFORE])
        assert rho[10:50].mean() == pytest.approx(1.0, abs=0.05)  # packing (upper half)
        assert rho[65:].mean() == pytest.approx(0.0, abs=0.02)  # empty cell
    with pytest.raises(ValueError, match="give the gray levels"):
        calibrate_gray(np.full((40, 40), 90, np.uint8) + np.eye(40, dtype=np.uint8))
    with pytest.raises(ValueError, match="gray_dense"):
        GrayCalibration(60.0, 61.0)


def test_front_detection_and_statistics():
    y = (np.arange(100) + 0.5) * 1e-4  # rows' centres, bottom up
    prof = np.where((y > 3e-3) & (y < 7e-3), 1.0, 0.0)
    assert detect_front(prof, y, 0.3) == pytest.approx((3e-3, 7e-3))
    assert detect_front(prof[::-1], y[::-1], 0.3) == pytest.approx((3e-3, 7e-3))  # any order
    assert np.isnan(detect_front(0 * prof, y)[0])
    t = np.arange(-3, 40) * 1e-3
    front = np.clip(3e-3 - 0.1 * np.maximum(t, 0), 0, None)  # lands at t = 30 ms
    st = front_statistics(t, front, None, None, bottom=0.0, margin=2e-4)
    assert st["front_speed"] == pytest.approx(0.1, rel=1e-9)
    assert st["impact_time"] == pytest.approx((3e-3 - 2e-4) / 0.1, abs=1e-9)
    assert st["fall_frames"] == 28


def test_a_rerun_reuses_the_pairs_and_follows_t0(app, recording, tmp_path):
    d, _ = recording
    out = tmp_path / "exp"
    args = ["civ", d / "frames", "--pixel-size", PX, "--fps", FPS, "--out", out,
            "--no-figures", "--stride", 6]  # fmt: skip
    assert invoke(app, [*args, "--t0", T0]).exit_code == 0
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "pairs").glob("pair_*.nc")}
    assert len(stamps) == 5
    res = invoke(app, [*args, "--t0", 0.0])
    assert res.exit_code == 0 and "pair 1/5" not in res.output  # nothing computed again
    assert stamps == {p.name: p.stat().st_mtime_ns for p in (out / "pairs").glob("pair_*.nc")}
    exp = open_experiment(out)
    np.testing.assert_allclose(exp.fields["time"].values, [0.0, 0.006, 0.012, 0.018, 0.024])
    assert exp.front["time"].values[0] == 0.0
    exp.close()


def test_the_cell_box(app, recording, tmp_path):
    """A frame larger than the cell: --cell gives the cell's edges; coordinates are the cell's."""
    frames = fall_frames("ideal")[: BEFORE + 6]
    padded = [np.pad(f, ((4, 6), (10, 3)), constant_values=20) for f in frames]
    write_image_sequence(tmp_path / "frames", padded)
    out = tmp_path / "exp"
    rows, cols = padded[0].shape
    box = f"10,4,{cols - 3},{rows - 6}"
    res = invoke(app, ["civ", tmp_path / "frames", "--pixel-size", PX, "--fps", FPS, "--t0",
                       T0, "--out", out, "--no-figures", "--cell", box])  # fmt: skip
    assert res.exit_code == 0, res.output
    exp = open_experiment(out)
    assert exp.width == pytest.approx(W) and exp.height == pytest.approx(H)
    assert exp.camera.origin == pytest.approx((-10 * PX, -6 * PX))
    t = exp.front["time"].values
    np.testing.assert_allclose(exp.front["front_y"].values,
                               FRONT0 - V * np.maximum(t, 0), atol=2.5 * PX)  # fmt: skip
    assert not exp.fields["mask"].sel(x=slice(None, 0)).any()  # outside the cell: no vectors
    exp.close()
    bad = invoke(app, ["civ", tmp_path / "frames", "--pixel-size", PX, "--fps", FPS, "--t0",
                       T0, "--out", tmp_path / "e2", "--cell", "0,0,500,10"])  # fmt: skip
    one_line_error(bad, 2, "cell box", "COL1 <=")


# ---------------------------------------------------------------------------------------------
# bad recordings: one-line errors, finished work kept
# ---------------------------------------------------------------------------------------------
def test_missing_fps_and_t0_past_the_end(app, recording, tmp_path):
    d, _ = recording
    base = ["civ", d / "frames", "--out", tmp_path / "e", "--no-figures"]
    one_line_error(invoke(app, [*base, "--pixel-size", PX, "--t0", 0.0]), 2, "--fps", "missing")
    one_line_error(invoke(app, [*base, "--fps", FPS, "--t0", 0.0]), 2, "--pixel-size")
    end = (BEFORE + AFTER - 1) / FPS
    err = one_line_error(
        invoke(app, [*base, "--pixel-size", PX, "--fps", FPS, "--t0", 0.5]), 2, "--t0",
        "past the end", f"t0 <= {end:g}",
    )  # fmt: skip
    assert "0.5" in err
    assert not (tmp_path / "e").exists()  # refused before anything was written
    one_line_error(invoke(app, [*base, "--pixel-size", PX, "--fps", FPS, "--t0", 0.0,
                                "--gray-empty", 60]), 2, "--gray-empty")  # fmt: skip


def test_another_recording_is_refused(app, recording, experiment, tmp_path):
    d, paths = recording
    res = invoke(app, ["civ", *paths[:6], "--pixel-size", PX, "--fps", FPS, "--t0", 0.0,
                       "--out", experiment, "--no-figures"])  # fmt: skip
    one_line_error(res, 1, str(experiment), "another recording")


def test_unreadable_and_odd_frames_are_reported_and_the_rest_kept(app, recording, tmp_path):
    _, paths = recording
    frames = tmp_path / "frames"
    frames.mkdir()
    for p in paths[: BEFORE + 8]:
        (frames / p.name).write_bytes(p.read_bytes())
    bad = frames / paths[5].name
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"broken" * 10)  # an unreadable frame
    odd = frames / paths[8].name
    write_image(odd, np.zeros((50, 50), np.uint8))  # a frame of another size
    out = tmp_path / "exp"
    args = ["civ", frames, "--pixel-size", PX, "--fps", FPS, "--t0", T0, "--out", out,
            "--no-figures"]  # fmt: skip
    err = one_line_error(invoke(app, args), 1, "frame(s) unreadable", paths[5].name, str(out))
    assert "pair(s) failed" in err
    meta = json.loads((out / "experiment.json").read_text())
    assert meta["status"] == "partial"
    assert [b["frame"] for b in meta["bad_frames"]] == [5, 8]
    assert "differs" in meta["bad_frames"][1]["error"]
    pairs = sorted(p.name for p in (out / "pairs").glob("pair_*.nc"))
    assert pairs == [f"pair_{k:05d}_{k + 1:05d}.nc" for k in (0, 1, 2, 3, 6)]
    with xr.open_dataset(out / "civ.nc") as ds:
        assert ds.sizes["time"] == 5 and "rho_d" in ds
    exp = open_experiment(out)
    assert np.isnan(exp.front["front_y"].values[[5, 8]]).all()
    assert np.isfinite(exp.front["front_y"].values[[4, 6, 7, 9]]).all()
    exp.close()


def test_not_an_experiment(tmp_path):
    with pytest.raises(ExperimentError, match="no experiment.json"):
        open_experiment(tmp_path)
    with pytest.raises(ExperimentError, match="no such directory"):
        open_experiment(tmp_path / "nothing")
    cfg = grainfall.preset("air", **{"cell.scale": 0.1})
    (tmp_path / "config.toml").write_text(cfg.to_toml())
    (tmp_path / "meta.json").write_text(json.dumps({"status": "finished"}))
    run = grainfall.open_dataset(tmp_path)  # a run directory: open_run
    assert type(run).__name__ == "Run" and getattr(run, "kind", "run") == "run"
