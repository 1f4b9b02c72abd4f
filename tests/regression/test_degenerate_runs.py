"""Every command on a degenerate run makes its outputs or says in one line why not (issue 24).

The five runs of the issue: one snapshot, nothing moving, a run killed before its first
snapshot, a run of the deposition only (``--until`` shorter than one step: the packing turned,
one snapshot at t = 0), a cell a few grains wide; and a Hypothesis test drawing small runs
(preset, scale, duration, snapshot interval). On each, ``grainfall analyze``, ``figures`` and
``export`` run in-process through the CLI: exit 0 with their outputs, or one ``error:`` line and
a non-zero exit, never a traceback.

Every figure is checked as it is drawn (``grainfall.plotting._save`` wrapped,
:func:`panel_problems`): a figure is a result, so no panel may be empty without a note saying
why, none may hold a one-point "curve", and no two panels may show the same time.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from grainfall import plotting
from grainfall.cli import app
from tests.unit.test_experiment import invoke as shared_invoke
from tests.unit.test_experiment import one_line_error as shared_one_line_error

#: the options of every run here: one Numba thread (the tests share two cores), no progress bar
FAST = ["--quiet", "--set", "run.threads=1"]

DEGENERATE = settings(
    max_examples=2,  # per preset: four drawn runs in all (the five named cases have their own)
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def invoke(*args):
    """The CLI in-process, without --debug whatever the environment says."""
    return shared_invoke(app, args)


def one_line_error(res, code, *words):
    """Exit ``code``, exactly one ``error: ...`` line on stderr containing ``words``, and no
    traceback."""
    line = shared_one_line_error(res, code, *words)
    assert isinstance(res.exception, SystemExit), res.exception
    assert "Traceback" not in res.output
    return line


# ------------------------------------------------------------------------------------------------
# what a drawn figure must not be
def _distinct_points(line) -> int:
    x = np.asarray(line.get_xdata(), np.float64)
    y = np.asarray(line.get_ydata(), np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    return np.unique(x[ok]).size


def _shows_something(im) -> bool:
    a = np.ma.filled(np.ma.asarray(im.get_array(), np.float64), np.nan)
    ok = np.isfinite(a)
    return bool(ok.any()) and float(np.ptp(a[ok])) > 0


def panel_problems(fig, stem: str) -> list[str]:
    """What is wrong with a drawn figure, one string per panel: empty (no curve, no map that
    shows something, no note), a one-point curve, or the same time as another panel. Reference
    lines (``axhline``, ``axvline``: not in data coordinates; the diagonal labelled "equal") are
    not data."""
    out, seen = [], {}
    for i, ax in enumerate(fig.axes):
        if ax.get_label() == "<colorbar>" or not ax.get_visible():
            continue
        notes = [t.get_text() for t in ax.texts if t.get_text().strip()]
        if not ax.axison and not notes:  # a spare panel, switched off
            continue
        title = ax.get_title() or ax.get_title(loc="left")
        where = f"{stem}, panel {i} ({title!r}, {ax.get_ylabel()!r})"
        data = [ln for ln in ax.lines
                if ln.get_transform() == ax.transData and ln.get_label() != "equal"]  # fmt: skip
        points = [_distinct_points(ln) for ln in data]
        curve = any(n >= 2 for n in points)
        maps = [im for im in ax.images if _shows_something(im)]
        if any(n == 1 for n in points) and not curve:
            out.append(f"{where}: a one-point curve")
        elif not (curve or maps or notes):
            out.append(f"{where}: empty, and no note saying why")
        if "t = " in ax.get_title() and (curve or maps):
            key = (ax.get_title(), ax.get_xlabel(), ax.get_ylabel())
            if key in seen:
                out.append(f"{where}: the same time as panel {seen[key]}")
            seen[key] = i
    return out


def figures_checked(run: Path) -> tuple[object, list[str], dict[str, list[str]]]:
    """``grainfall figures RUN --formats png`` with every figure checked as it is saved: the
    result, the problems (:func:`panel_problems`) and the notes of each figure (by stem)."""
    problems: list[str] = []
    notes: dict[str, list[str]] = {}
    real = plotting._save

    def checked(fig, out, stem):
        problems.extend(panel_problems(fig, stem))
        notes[stem] = [" ".join(t.get_text().split()) for ax in fig.axes for t in ax.texts]
        return real(fig, out, stem)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plotting, "_save", checked)
        res = invoke("figures", run, "--formats", "png")
    return res, problems, notes


def all_commands(run: Path, kind: str) -> dict[str, list[str]]:
    """analyze, figures and export on ``run``: each exits 0 with its outputs (every figure
    clean), or all say in one line why not. Returns the notes of the figures (by stem)."""
    res = invoke("analyze", run)
    if res.exit_code != 0:  # then every command refuses the run, in one line
        one_line_error(res, res.exit_code, run)
        for cmd in (("figures", run), ("export", run)):
            one_line_error(invoke(*cmd), res.exit_code, run)
        return {}
    assert res.exception is None, res.output
    assert (run / "analysis" / "summary.nc").is_file(), sorted((run / "analysis").iterdir())
    res, problems, notes = figures_checked(run)
    assert res.exit_code == 0 and res.exception is None, (res.output, res.exception)
    names = plotting.figure_names([kind])
    missing = [n for n in names if not (run / "figures" / f"{n}.png").is_file()]
    assert not missing, missing
    assert not problems, "\n".join(problems)
    res = invoke("export", run)
    assert res.exit_code == 0 and res.exception is None, (res.output, res.exception)
    assert (run / "vtk" / "grains.pvd").is_file()
    assert list((run / "vtk").glob("*.vtu"))
    return notes


def make_run(path: Path, preset: str, scale: float, until: float, *sets: str) -> Path:
    args = ["run", "--preset", preset, "--scale", scale, "--until", until, "--out", path, *FAST]
    for s in sets:
        args += ["--set", s]
    res = invoke(*args)
    assert res.exit_code == 0, (res.output, res.exception)
    return path


# ------------------------------------------------------------------------------------------------
# the five runs of the issue
def test_one_snapshot(tmp_path):
    """A run shorter than its snapshot interval and its camera pair (air: 0.001 s): one
    snapshot (t = 0), then 0.8 ms of fall."""
    run = make_run(tmp_path / "one", "air", 0.04, 0.0008, "output.snapshot_interval=0.05")
    assert snapshots(run) == 1
    all_commands(run, "gas")


def test_nothing_moving(tmp_path):
    """The issue's run where nothing moves yet (water for 0.01 s: nothing moves below the
    surface; ``figures`` used to raise IndexError in fig_histograms)."""
    run = make_run(tmp_path / "still", "water", 0.04, 0.01, "output.snapshot_interval=0.005")
    assert snapshots(run) == 3
    all_commands(run, "liquid")


def test_deposition_only(tmp_path):
    """``--until`` shorter than one step: the deposition and the flip, then one snapshot of the
    packing at t = 0, no step of the fall (nothing moves at all)."""
    run = make_run(tmp_path / "dep", "water", 0.04, 1e-6)
    assert snapshots(run) == 1
    all_commands(run, "liquid")


def test_cell_a_few_grains_wide(tmp_path):
    """A cell 0.68 mm (about five grains) wide: too few points for the histograms, the
    autocorrelation and the velocity spectra, which the figures say."""
    run = make_run(tmp_path / "narrow", "air", 0.04, 0.006, "cell.width=0.017",
                   "output.snapshot_interval=0.002")  # fmt: skip
    notes = all_commands(run, "gas")
    # grains move, but too few points of the field grid lie below the surface (not "nothing")
    assert notes["fig13_histograms_air"] and all(
        "too few moving points below the surface" in n for n in notes["fig13_histograms_air"]
    ), notes["fig13_histograms_air"]
    # narrower than four grains: refused by the configuration, in one line, no directory left
    res = invoke("run", "--preset", "air", "--scale", 0.04, "--until", 0.01, "--set",
                 "cell.width=0.0008", "--out", tmp_path / "thin", *FAST)  # fmt: skip
    one_line_error(res, 2, "cell.width")
    assert not (tmp_path / "thin").exists()


SCRIPT = (
    "import sys; import grainfall; "
    "cfg = grainfall.preset('water', **{'cell.scale': 0.06, 'output.progress': False, "
    "'run.threads': 1}); grainfall.Simulation(cfg, out=sys.argv[1]).run(until=1.0)"
)


def test_killed_before_its_first_snapshot(tmp_path):
    """SIGKILL during the deposition: meta.json says "running", no snapshot, no checkpoint;
    every command says so in one line, and that the run must be started again (not resumed:
    there is nothing to resume)."""
    run = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(run)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    try:
        t0 = time.monotonic()
        while not (run / "meta.json").exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() - t0 < 60, "the run directory did not appear"
            time.sleep(0.01)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not (run / "particles.zarr").exists() and not (run / "checkpoint").exists()
    for cmd in ("analyze", "figures", "export"):
        line = one_line_error(invoke(cmd, run), 1, "no snapshot yet", "no checkpoint")
        assert "--resume" not in line and f"--out {run}" in line, line


def snapshots(run: Path) -> int:
    """The snapshots a run directory holds."""
    import grainfall

    return int(grainfall.open_run(run).particles.sizes["time"])


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("preset", ["air", "water"])  # two items: two workers share them
@DEGENERATE
@given(
    scale=st.sampled_from([0.03, 0.04, 0.05]),
    until=st.sampled_from([1e-6, 0.0008, 0.003, 0.008]),
    interval=st.sampled_from([0.001, 0.0025, 0.005, 0.02]),
)
def test_small_runs_analyze_figures_export(tmp_path_factory, preset, scale, until, interval):
    """Drawn small runs (scale, duration [s], snapshot interval [s]; one run shorter than a
    step is the deposition only): every command makes its outputs (every figure clean) or says
    in one line why not."""
    run = tmp_path_factory.mktemp("drawn") / "run"
    make_run(run, preset, scale, until, f"output.snapshot_interval={interval}")
    all_commands(run, "gas" if preset == "air" else "liquid")
