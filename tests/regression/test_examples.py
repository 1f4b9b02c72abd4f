"""Every script in examples/ runs to the end (exit status 0) and prints what it promises.

Each example runs in a subprocess from an empty working directory, writing under ``--out`` (or
``GRAINFALL_EXAMPLES_OUT``); the working directory must stay empty. The examples are tiny (cells
of ``cell.scale`` 0.04, 10-20 ms of simulated time): about 10-30 s each on 2 cores, the whole
file about 1.5 min; ``-m "not slow"`` leaves out the sweep (a Dask cluster) and the analysis of a
run of its own (about 50 s together).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
TIMEOUT = 300  # s per example, far above what they need

#: every example and the tests that run it (a new example needs a test here)
TESTED = {
    "run_with_callback.py",
    "analyse_run.py",
    "civ_frames.py",
    "small_sweep.py",
    "top_section_support.py",
    "spectra_readings.py",  # tests/regression/test_study.py, on its tiny study
    "roughening_study.py",
    "scale_invariance.py",
}


def run_example(name: str, *args: str, tmp: Path, env: dict[str, str] | None = None) -> str:
    """Run ``examples/name`` with ``args`` from an empty directory under ``tmp``; returns its
    stdout (stderr is shown when it fails) and checks that the working directory stays empty."""
    cwd = tmp / "cwd"
    cwd.mkdir(parents=True, exist_ok=True)
    (tmp / "tmp").mkdir(exist_ok=True)
    full_env = {**os.environ, "MPLBACKEND": "Agg", "TMPDIR": str(tmp / "tmp")}
    full_env.pop("GRAINFALL_EXAMPLES_OUT", None)
    full_env.update(env or {})
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        cwd=cwd,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    if proc.returncode != 0:
        pytest.fail(
            f"examples/{name} {' '.join(args)} exited with {proc.returncode}\n"
            f"--- stdout ---\n{proc.stdout[-4000:]}\n--- stderr ---\n{proc.stderr[-4000:]}"
        )
    left = sorted(p.name for p in cwd.iterdir())
    assert not left, f"examples/{name} wrote into its working directory: {left}"
    return proc.stdout


def test_every_example_is_tested():
    found = {p.name for p in EXAMPLES.glob("*.py") if not p.name.startswith("_")}
    assert found == TESTED, f"untested: {sorted(found - TESTED)}, gone: {sorted(TESTED - found)}"


@pytest.fixture(scope="module")
def callback_run(tmp_path_factory):
    """examples/run_with_callback.py, run once: (stdout, output directory)."""
    tmp = tmp_path_factory.mktemp("run_with_callback")
    out = tmp / "out"
    return run_example("run_with_callback.py", "--out", str(out), tmp=tmp), out


def test_run_with_callback(callback_run):
    stdout, out = callback_run
    assert "ran 15 ms of simulated time" in stdout
    assert re.search(r"step +500 +t = +2\.\d\d ms +front at y = [\d.]+ mm", stdout), stdout
    rows = re.findall(r"^ +(\d+\.\d\d) +(\d+\.\d\d) +(\d+\.\d\d)$", stdout, re.M)
    assert len(rows) == 16, stdout  # the Recorder: t = 0, 1, ..., 15 ms
    speeds = [float(r[1]) for r in rows]
    assert speeds[0] == 0.0 and speeds[-1] > 0.0  # at rest at the flip, then falling
    meta = json.loads((out / "run" / "meta.json").read_text())
    assert meta["status"] == "finished"


def test_analyse_run_of_a_given_run(callback_run, tmp_path):
    _, run_out = callback_run
    out = tmp_path / "out"
    stdout = run_example("analyse_run.py", str(run_out / "run"), "--out", str(out), tmp=tmp_path)
    assert "u_a [mm/s]" in stdout and "analyze_run in" in stdout
    assert re.search(r"max_speed += +[\d.]+ mm/s", stdout), stdout
    assert (out / "figures" / "fields.png").stat().st_size > 0
    assert (out / "analysis" / "summary.nc").exists()
    assert not (out / "run").exists()  # the given run is used, none made


@pytest.mark.slow
def test_analyse_run_makes_its_own_run(tmp_path):
    out = tmp_path / "out"
    stdout = run_example("analyse_run.py", tmp=tmp_path, env={"GRAINFALL_EXAMPLES_OUT": str(out)})
    assert "made a tiny run" in stdout and "figure:" in stdout
    assert (out / "run" / "meta.json").exists()
    assert (out / "figures" / "fields.png").stat().st_size > 0


def test_civ_frames(tmp_path):
    out = tmp_path / "out"
    stdout = run_example("civ_frames.py", "--out", str(out), tmp=tmp_path)
    assert "known shift per frame (2.40, -1.70) px" in stdout
    assert "run_pairs, gauss9 sub-pixel fit: 3 pairs" in stdout
    m = re.search(r"mean displacement error: ([\d.]+) px", stdout)
    assert m, stdout
    assert float(m.group(1)) < 0.3  # sub-pixel: measured 0.1 px
    m = re.search(r"paper settings \(integer\): +mean shift \(([-\d.]+), ([-\d.]+)\) px", stdout)
    assert m, stdout
    assert abs(float(m.group(1)) - 2.4) < 0.6 and abs(float(m.group(2)) + 1.7) < 0.6
    assert (out / "frame_0.png").exists() and (out / "civ_pair.nc").exists()


@pytest.mark.slow
def test_small_sweep(tmp_path):
    pytest.importorskip("distributed")
    out = tmp_path / "out"
    stdout = run_example("small_sweep.py", "--out", str(out), tmp=tmp_path)
    assert "2 members: 2 finished" in stdout
    assert "summary (mean over the seeds of each point):" in stdout
    assert re.search(r"^ +0\.03 +[\d.e+-]+", stdout, re.M), stdout
    assert re.search(r"^ +0\.07 +[\d.e+-]+", stdout, re.M), stdout
    assert "n_members per point: [1, 1]" in stdout
    for f in ("summary.nc", "summary.csv", "members.csv", "sweep.json"):
        assert (out / "sweep" / f).exists(), f


def test_top_section_support(tmp_path):
    stdout = run_example("top_section_support.py", "0.04", tmp=tmp_path)
    assert "grains; packing rho_s2D" in stdout
    assert re.search(r"^ +0\.100 ", stdout, re.M), stdout  # the last row, t = 0.1 s


def _tiny_roughening_sweep(root: Path) -> None:
    """Four members laid out as a sweep's (``d=.../seed=...``): two grain diameters, two seeds,
    air in a 5 x 6 mm cell filled to 40 %, each stopped at its first impact."""
    import grainfall
    from grainfall.simulation import Simulation

    for d in (200e-6, 280e-6):
        for seed in (1, 2):
            cfg = grainfall.preset("air", **{
                "cell.scale": 1.0, "cell.width": 5e-3, "cell.height": 6e-3,
                "cell.fill_fraction": 0.4, "grains.diameter": d, "run.seed": seed,
                "stop.at_impact": True, "output.snapshot_interval": 1e-3,
                "output.progress": False, "run.threads": 1,
            })  # fmt: skip
            Simulation(cfg, out=root / f"grains.diameter={d}" / f"seed={seed}").run(until=0.1)


@pytest.fixture(scope="module")
def tiny_roughening(tmp_path_factory) -> Path:
    sweep = tmp_path_factory.mktemp("rough") / "sweep"
    _tiny_roughening_sweep(sweep)
    return sweep


@pytest.mark.slow
def test_roughening_study(tiny_roughening, tmp_path):
    out = tmp_path / "study"
    stdout = run_example("roughening_study.py", str(tiny_roughening), "--out", str(out),
                         tmp=tmp_path)  # fmt: skip
    assert "200 um: 2 seeds" in stdout and "280 um: 2 seeds" in stdout, stdout
    import xarray as xr

    with xr.open_dataset(out / "roughening.nc") as t:
        assert list(t["case"].values) == ["200 um", "280 um"]
        assert (t["t_impact"] > 0).all() and (t["beta_n"] >= 1).all()
    assert (out / "roughening.md").read_text().count("|\n") >= 4
    assert (out / "roughening_collapse.png").stat().st_size > 10_000


@pytest.mark.slow
def test_scale_invariance(tiny_roughening, tmp_path):
    """The script's machinery on the same tiny members (two factors, two seeds each; they stop
    at the first impact, so the late-window measures may be NaN, the others are not)."""
    out = tmp_path / "study"
    stdout = run_example("scale_invariance.py", str(tiny_roughening), "--out", str(out),
                         "--reference", "200e-6", tmp=tmp_path)  # fmt: skip
    assert "4 members, factors 1, 1.4" in stdout, stdout
    rows = {ln.split(",")[0] for ln in (out / "scale_invariance.csv").read_text().splitlines()}
    assert {"kW_ux", "xi_x", "v_i/u_D", "T u_D/H"} <= rows
    assert "| T u_D/H |" in (out / "scale_invariance.md").read_text()
    claims = (out / "scale_invariance_claims.csv").read_text().splitlines()
    assert claims[0] == "claim,text,paper,rule,exponent,sem,verdict" and len(claims) == 7
