"""Calibrating a config key to a recording (issue 12): the fit and its uncertainty on synthetic
sweep results, and the round trip end to end: a tiny air run (gamma*lambda = 0.06, air viscosity
1.8e-5 Pa s) rendered with the realistic camera defects, made an experiment by ``grainfall civ
--t0``, then ``calibrate`` on the Dask runner.

What the round trip shows (measured here, docs/experiments.md): the front speed does not depend
on gamma*lambda at all in this model (the gas carries the packing, the plate friction never
engages: docs/model.md, "The top section in air"), so ``calibrate`` must report gamma*lambda as
not identifiable, its interval the whole range (which holds 0.06); the same recording gives the
air viscosity back within the uncertainty it reports (1.8e-5 Pa s, about 25 % here)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import grainfall
from grainfall.config import ConfigError
from grainfall.sweep.calibfit import fit_calibration, pooled_std
from grainfall.sweep.calibrate import sweep_values

GL, MU = 0.06, 1.8e-5  # the recording's gamma*lambda and air viscosity
PX = 2.5e-5  # pixel size of the recording [m]: the 2 x 3.2 mm cell is 80 x 128 pixels
UNTIL = 0.03  # s: the front lands at about 14 ms


# ---------------------------------------------------------------------------------------------
# the fit, on synthetic sweep results
# ---------------------------------------------------------------------------------------------
def _sweep(f, x, sd, seeds, rng):
    y = np.array([f(v) + rng.normal(0.0, sd, seeds) for v in x])
    return y.mean(1), y.std(1, ddof=1) if seeds > 1 else np.full(len(x), np.nan)


@pytest.mark.parametrize(
    ("name", "f", "sd"),
    [("linear", lambda x: 0.03 + 0.2 * x, 2e-3), ("curved", lambda x: 1e-3 / (x + 0.01), 7e-4)],
)
def test_the_uncertainty_covers_the_truth_as_often_as_it_says(name, f, sd):
    """200 synthetic calibrations (4 points x 2 seeds, the target one more realisation): the
    one-sigma uncertainty and the 68 % interval hold the truth about 68 % of the time, the 95 %
    interval about 95 %."""
    rng = np.random.default_rng(3)
    x = np.linspace(0.01, 0.12, 4)
    n = np.full(4, 2)
    hits = np.zeros(3)
    reps = 200
    for _ in range(reps):
        m, s = _sweep(f, x, sd, 2, rng)
        fit = fit_calibration(x, m, s, n, f(GL) + rng.normal(0.0, sd), n_boot=300,
                              seed=int(rng.integers(1 << 30)))  # fmt: skip
        assert fit.identifiable and fit.in_range and fit.degree == 2
        hits += [abs(fit.value - GL) <= fit.sigma, fit.interval68[0] <= GL <= fit.interval68[1],
                 fit.interval95[0] <= GL <= fit.interval95[1]]  # fmt: skip
    cover = hits / reps
    assert 0.58 <= cover[0] <= 0.78 and 0.58 <= cover[1] <= 0.78, (name, cover)
    assert 0.90 <= cover[2] <= 0.995, (name, cover)


def test_exact_points_give_the_root_and_the_delta_method():
    x = np.array([1.0, 2.0, 3.0])
    fit = fit_calibration(x, 2.0 * x + 1.0, np.full(3, 0.1), np.full(3, 4), 4.0, degree=1,
                          target_sigma=0.0)  # fmt: skip
    assert fit.value == pytest.approx(1.5) and fit.slope == pytest.approx(2.0)
    # sigma = t(dof = 9) * sem of the line at x = 1.5 / slope, sem_i = 0.1 / 2
    sem_line = 0.05 * np.sqrt(1 / 3 + (1.5 - 2.0) ** 2 / 2.0)
    from scipy.stats import t

    assert fit.sigma == pytest.approx(t.ppf(0.8413447, 9) * sem_line / 2.0, rel=1e-6)
    assert fit.seed_std == pytest.approx(0.1) and fit.seed_dof == 9
    assert pooled_std(np.array([1.0, 3.0, np.nan]), np.array([2, 2, 1])) == (
        pytest.approx(np.sqrt(5.0)), 2)  # fmt: skip


def test_flat_statistic_is_not_identifiable():
    x = np.linspace(0.01, 0.12, 4)
    m = np.array([0.0347, 0.03465, 0.03465, 0.03469])
    fit = fit_calibration(x, m, np.full(4, 9e-4), np.full(4, 2), 0.035)
    assert not fit.identifiable and "not identifiable" in fit.message
    assert fit.interval68 == (0.01, 0.12) and fit.interval95 == (0.01, 0.12)


def test_outside_the_range_and_one_seed():
    x = np.linspace(1.0, 2.0, 3)
    fit = fit_calibration(x, 10.0 * x, np.full(3, 0.2), np.full(3, 3), 23.0, degree=1)
    assert not fit.in_range and fit.value == pytest.approx(2.3) and "widen" in fit.message
    # one seed per point: the scatter comes from the residuals about the curve
    rng = np.random.default_rng(0)
    x = np.linspace(0.0, 1.0, 6)
    y = 1.0 + x + rng.normal(0, 0.05, 6)
    fit = fit_calibration(x, y, np.full(6, np.nan), np.ones(6), 1.5, degree=1)
    assert fit.seed_dof == 4 and 0.02 < fit.seed_std < 0.1 and np.isfinite(fit.sigma)
    with pytest.raises(ValueError, match="two points"):
        fit_calibration(x[:1], y[:1], [np.nan], [1], 1.0)


def test_sweep_values():
    cfg = grainfall.preset("air")
    assert sweep_values(cfg, "friction.gamma_lambda", 0.01, 0.12, 4) == pytest.approx(
        [0.01, 0.04666667, 0.08333333, 0.12])  # fmt: skip
    assert sweep_values(cfg, "grains.layers", 2, 5, 3) == [2, 4, 5]  # an integer key
    for key, lo, hi, words in [
        ("friction.nothing", 0.0, 1.0, ["friction.nothing", "unknown"]),
        ("friction.gamma_lambda", -1.0, 0.1, ["friction.gamma_lambda", ">= 0"]),
        ("friction.gamma_lambda", 0.2, 0.1, ["LOW < HIGH"]),
        ("fluid.model", 0.0, 1.0, ["not a number"]),
        ("run.seed", 1.0, 3.0, ["seeds"]),
    ]:
        with pytest.raises(ConfigError) as err:
            sweep_values(cfg, key, lo, hi, 3)
        assert all(w in str(err.value) for w in words), str(err.value)


# ---------------------------------------------------------------------------------------------
# the round trip
# ---------------------------------------------------------------------------------------------
def base_config(**over):
    """A 2 x 3.2 mm air cell (about 260 grains) with a short deposition, one Numba thread."""
    kw = {
        "output.progress": False,
        "output.snapshot_interval": 0.001,
        "output.pair_interval": None,
        "output.fluid": False,
        "deposition.growth_time": 50.0,
        "deposition.damping": 0.05,
        "run.threads": 1,
    }
    kw.update(over)
    return grainfall.preset("air").with_overrides(kw)


@pytest.fixture(scope="module")
def client(dask_client):
    """The session's LocalCluster (tests/conftest.py): 2 workers, 1 thread and 1 Numba thread
    each."""
    return dask_client


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """The 'experiment': a run at gamma*lambda = 0.06 (seed 11, none of the sweep's), rendered
    with the realistic camera, through ``grainfall civ --t0``."""
    from grainfall.cli import app

    root = tmp_path_factory.mktemp("calibrate")
    cfg = base_config(**{"cell.scale": 0.04, "run.seed": 11, "friction.gamma_lambda": GL})
    assert cfg.fluid.viscosity == MU
    grainfall.Simulation(cfg, out=root / "run", progress=False).run(until=UNTIL)
    runner = CliRunner()
    res = runner.invoke(app, ["render", str(root / "run"), "--out", str(root / "frames"),
                              "--pixel-size", str(PX), "--camera", "realistic"])  # fmt: skip
    assert res.exit_code == 0, res.output
    civ = ["civ", str(root / "frames"), "--pixel-size", str(PX), "--fps", "1000", "--t0", "0"]
    res = runner.invoke(app, [*civ, "--out", str(root / "exp"), "--no-figures"])
    assert res.exit_code == 0, res.output
    return root


def test_the_recording_is_an_experiment(recording):
    exp = grainfall.open_experiment(recording / "exp")
    assert exp.fields.sizes["time"] == 30 and exp.width == pytest.approx(0.002)
    st = exp.statistics
    assert 0.02 < st["front_speed"] < 0.05 and 0.008 < st["impact_time"] < 0.02
    exp.close()


def test_calibrate_gamma_lambda_and_viscosity(recording, client, tmp_path):
    from grainfall.cli import app
    from grainfall.sweep.calibrate import calibrate

    exp = recording / "exp"
    base = base_config()
    gl = calibrate(exp, base, "friction.gamma_lambda", 0.01, 0.12, points=4, seeds=2,
                   client=client, progress=False, out=tmp_path / "gl")  # fmt: skip
    f = gl.fit
    assert not f.identifiable and not gl.ok
    assert f.interval68[0] <= GL <= f.interval68[1]  # the whole range: any value fits
    for name in ("calibration.json", "curve.csv", "curve.nc", "calibration.png"):
        assert (tmp_path / "gl" / name).is_file(), name
    rec = json.loads((tmp_path / "gl" / "calibration.json").read_text())
    assert rec["identifiable"] is False and rec["statistic"] == "front_speed"
    assert rec["values"] == pytest.approx([0.01, 0.046667, 0.083333, 0.12], rel=1e-4)

    mu = calibrate(exp, base, "fluid.viscosity", 0.9e-5, 3.6e-5, points=4, seeds=2,
                   client=client, progress=False, out=tmp_path / "mu")  # fmt: skip
    f = mu.fit
    assert mu.ok and f.identifiable and f.in_range, f.message
    assert abs(f.value - MU) <= 2.0 * f.sigma, (f.value, f.sigma)
    assert f.interval95[0] <= MU <= f.interval95[1]
    assert f.sigma < 0.35 * MU
    assert np.all(np.diff(mu.points["mean"].values) < 0)  # a thicker gas: a slower front

    # the command: the finished members are reused, the result is the same; gamma*lambda is
    # refused on one line (exit 1) after its files are written
    (tmp_path / "base.toml").write_text(base.to_toml())
    common = ["--config", str(tmp_path / "base.toml"), "--workers", "2",
              "--threads-per-worker", "1", "--quiet"]  # fmt: skip
    res = CliRunner().invoke(app, [
        "calibrate", str(exp), "--param", "fluid.viscosity", "--range", "0.9e-5", "3.6e-5",
        "--out", str(tmp_path / "mu"), "--no-figure", *common,
    ], env={"GRAINFALL_DEBUG": ""})  # fmt: skip
    assert res.exit_code == 0, (res.output, res.exception)
    assert f"fluid.viscosity = {f.value:.4g}" in res.output
    res = CliRunner().invoke(app, ["calibrate", str(exp), "--out", str(tmp_path / "gl"), *common],
                             env={"GRAINFALL_DEBUG": ""})  # fmt: skip
    assert res.exit_code == 1
    line = res.stderr.strip().splitlines()[-1]
    assert line.startswith("error: friction.gamma_lambda: not identifiable"), res.stderr
