"""The `grainfall run` / `export` commands and blow-up handling, end to end on a tiny cell."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

import grainfall
from grainfall.cli import app
from grainfall.simulation import BlowUpError, Simulation

runner = CliRunner()


def test_run_then_export_vtk(tmp_path):
    out = tmp_path / "r"
    res = runner.invoke(
        app,
        [
            "run", "--preset", "air", "--scale", "0.05", "--until", "0.004", "--out", str(out),
            "--set", 'fluid.model="none"', "--set", "output.snapshot_interval=0.002", "--quiet",
        ],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    run = grainfall.open_run(out)
    assert run.meta["status"] == "finished"
    p = run.particles
    assert {"x", "y", "vx", "vy", "radius", "layer", "tracer"} <= set(p.variables)
    assert p.x.attrs["units"] == "m" and p.vx.attrs["units"] == "m/s"
    assert p.sizes["time"] == 5  # t = 0, 0.001 (pair), 0.002, 0.003 (pair), 0.004
    assert run.config.cell.scale == 0.05
    res = runner.invoke(app, ["export", str(out), "--format", "vtk"])
    assert res.exit_code == 0, res.output
    assert len(list((out / "vtk").glob("grains_*.vtu"))) == 5
    assert (out / "vtk" / "grains.pvd").exists()


def test_bad_set_is_a_clear_cli_error(tmp_path):
    res = runner.invoke(
        app, ["run", "--preset", "air", "--set", "friction.gamma_lambda=-2", "--out", str(tmp_path)]
    )
    assert res.exit_code != 0
    assert "friction.gamma_lambda" in str(res.exception) + res.output


def test_blow_up_stops_with_advice_and_keeps_snapshots(tmp_path):
    cfg = grainfall.preset(
        "air",
        **{
            "cell.scale": 0.05,
            "fluid.model": "none",
            "output.progress": False,
            "output.snapshot_interval": 0.001,
            "output.pair_interval": None,
        },
    )
    sim = Simulation(cfg, out=tmp_path / "b")
    sim.run(until=0.002)
    sim.set_params(k=sim.k * 1e-4)  # far too soft: the packing collapses into itself
    with pytest.raises(BlowUpError, match="contacts"):
        sim.run(until=0.1)
    meta = json.loads((tmp_path / "b" / "meta.json").read_text())
    assert meta["status"].startswith("failed")
    assert grainfall.open_run(tmp_path / "b").particles.sizes["time"] >= 3
