"""The ``civ``, ``render`` and ``civ-test`` commands end to end on synthetic grains."""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from grainfall.io import render
from grainfall.io.images import write_image

D = 140e-6
DT = 1e-3


def flow(x, y):
    """Uniform fall of 2 diameters per frame with a horizontal shear [m/s]."""
    return 0.5 * D / DT * np.sin(2 * np.pi * y / 0.01), -2.0 * D / DT + 0 * x


@pytest.fixture(scope="module")
def app():
    from grainfall.cli import app

    return app


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from grainfall.config import preset
    from grainfall.io.rundir import RunWriter

    cfg = preset("air").with_overrides({"cell.scale": 0.2, "output.pair_interval": DT})
    snap = render.synthetic_snapshot(cfg.width, cfg.height, seed=4)
    path = tmp_path_factory.mktemp("runs") / "synthetic"
    writer = RunWriter(path, cfg)
    static = {k: snap[k].values for k in ("radius", "layer", "tracer")}
    for t0 in (0.0, 0.02):
        a, b = render.advect_snapshot(snap, flow, DT, t0=t0)
        for s in (a, b):
            data = {k: s[k].values for k in ("x", "y", "vx", "vy")}
            writer.write_particles(float(s.time), data, static)
    writer.set_status("finished")
    return path


def test_civ_command(app, tmp_path):
    base = render.synthetic_snapshot(0.008, 0.006, seed=2)
    frames = []
    for k in range(3):
        moved = base.assign(y=base.y - k * 2.5e-4)  # 2.5 px down per frame
        img = render.render_frame(moved, cell=(0.008, 0.006))
        frames.append(write_image(tmp_path / "frames" / f"img_{k:03d}.tif", img))
    out = tmp_path / "out"
    res = CliRunner().invoke(
        app, ["civ", *map(str, frames), "--fps", "1000", "--out", str(out), "--subpixel"]
    )
    assert res.exit_code == 0, res.output
    with xr.open_dataset(out / "civ.nc", engine="h5netcdf") as ds:
        assert ds.sizes["time"] == 2
        assert ds.attrs["source"] == "civ" and ds.attrs["subpixel"] == 1
        assert float(ds.uy.where(ds["mask"]).mean()) == pytest.approx(-0.25, rel=0.05)
    assert (out / "figures" / "civ_first_pair.png").exists()
    # a corrupt frame is reported, the good pair is kept, exit status 1
    frames[2].write_bytes(b"II*\x00broken")
    res = CliRunner().invoke(app, ["civ", *map(str, frames), "--out", str(tmp_path / "o2")])
    assert res.exit_code != 0
    rep = json.loads((tmp_path / "o2" / "report.json").read_text())
    assert rep["done"] == [[0, 1]] and "img_002.tif" in json.dumps(rep["failed"])


def test_render_and_civ_test_commands(app, run_dir, tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["render", str(run_dir), "--video", "--layers", "--time", "0"])
    assert res.exit_code == 0, res.output
    assert (run_dir / "frames" / "frame_00000.png").exists()
    assert (run_dir / "frames" / "layers_00000.png").exists()
    assert (run_dir / "frames" / "frames.mp4").exists()
    res = runner.invoke(
        app, ["civ-test", str(run_dir), "--time", "0.02", "--subpixel", "--out", str(tmp_path)]
    )
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["paper"]["times"] == [pytest.approx(0.02), pytest.approx(0.021)]
    assert summary["paper"]["sigma_u"] <= 0.19 and summary["paper"]["alpha_deg"] <= 6.1
    assert summary["subpixel"]["sigma_u"] < summary["paper"]["sigma_u"]
    assert (tmp_path / "paper" / "fig3_civ_test_fields.pdf").exists()
    assert (tmp_path / "subpixel" / "fig4_civ_test_histograms.png").exists()
