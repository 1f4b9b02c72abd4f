"""Configuration: presets, overrides, and clear errors for each class of bad input."""

from __future__ import annotations

import pytest

import grainfall
from grainfall.config import ConfigError, apply_overrides, load_config, preset, preset_names


def test_presets_have_the_papers_values():
    assert set(preset_names()) >= {"air", "water"}
    air, water = preset("air"), preset("water")
    assert air.grains.density == 1050.0 and water.grains.density == 2500.0
    assert air.friction.gamma_lambda == 0.042 and water.friction.gamma_lambda == 0.07
    assert water.fluid.model == "liquid" and air.fluid.model == "gas"
    assert water.fluid.viscosity == pytest.approx(2.26e-3)
    assert air.width == pytest.approx(0.05) and air.height == pytest.approx(0.08)


def test_scale_shrinks_cell_not_grains():
    c = preset("water", **{"cell.scale": 0.1})
    assert c.width == pytest.approx(0.005) and c.grains.diameter == pytest.approx(140e-6)


def test_roundtrip_toml(tmp_path):
    c = preset("air", **{"friction.gamma_lambda": 0.05, "run.seed": 7})
    f = tmp_path / "c.toml"
    f.write_text(c.to_toml())
    assert load_config(f) == c


@pytest.mark.parametrize(
    "override, words",
    [
        ({"friction.gamma_lambda": -1.0}, ["friction.gamma_lambda", ">= 0"]),
        ({"grains.diameter": 0.0}, ["grains.diameter", "> 0"]),
        ({"contacts.restitution": 1.5}, ["contacts.restitution", "<= 1"]),
        ({"cell.colour": 3}, ["cell.colour", "unknown key"]),
        ({"fluid.model": "honey"}, ["fluid.model"]),
        ({"time.until": "soon"}, ["time.until"]),
        ({"cell.scale": 0.001}, ["cell.scale"]),
    ],
)
def test_bad_values_name_the_key_and_range(override, words):
    with pytest.raises(ConfigError) as err:
        preset("air", **override)
    for w in words:
        assert w in str(err.value)


def test_bad_files_and_overrides(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[cell\nwidth = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(f)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("mud")
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(preset("air"), ["friction.gamma_lambda"])
    f.write_text('preset = "water"\n[friction]\ngamma_lambda = 0.05\n')
    c = load_config(f)
    assert c.grains.density == 2500.0 and c.friction.gamma_lambda == 0.05


def test_existing_run_directory_is_not_overwritten(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "precious.txt").write_text("data")
    cfg = preset("air", **{"cell.scale": 0.05, "fluid.model": "none", "output.progress": False})
    with pytest.raises(ConfigError, match="not empty"):
        grainfall.Simulation(cfg, out=out)
    assert (out / "precious.txt").read_text() == "data"
    assert sorted(p.name for p in out.iterdir()) == ["precious.txt"]


def test_too_many_grains_is_a_clear_error():
    cfg = preset("air", **{"cell.scale": 0.05, "fluid.model": "none", "grains.count": 10**6})
    with pytest.raises(ConfigError, match="grains.count"):
        grainfall.Simulation(cfg)


def test_cuda_backend_refused_clearly_without_build():
    cfg = preset("air", **{"cell.scale": 0.05, "fluid.model": "none", "run.backend": "cuda"})
    with pytest.raises(ConfigError, match="run.backend"):
        grainfall.Simulation(cfg)
