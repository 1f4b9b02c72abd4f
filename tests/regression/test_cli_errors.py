"""Expected failures of every command: one line on stderr naming the path, a non-zero exit code,
and the traceback only with ``--debug`` or ``GRAINFALL_DEBUG=1`` (issue 15)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from grainfall.cli import app, describe_error, one_line
from grainfall.errors import GrainfallError, RunDirectoryError

runner = CliRunner()


def invoke(args, **kw):
    """Run the CLI without --debug, whatever the environment says."""
    env = {"GRAINFALL_DEBUG": ""} | kw.pop("env", {})
    return runner.invoke(app, [str(a) for a in args], env=env, **kw)


def assert_one_line_error(res, code, *words):
    """Exit ``code``, exactly one ``error: ...`` line on stderr containing ``words``."""
    assert res.exit_code == code, (res.exit_code, res.output, res.exception)
    assert isinstance(res.exception, SystemExit), res.exception  # no traceback
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error: "), lines
    for w in words:
        assert str(w) in lines[0], (w, lines[0])
    assert "Traceback" not in res.output
    return lines[0]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A small run directory with two snapshots (synthetic grains, no simulation)."""
    from grainfall.config import preset
    from grainfall.io import render
    from grainfall.io.rundir import RunWriter

    cfg = preset("air").with_overrides({"cell.scale": 0.1})
    snap = render.synthetic_snapshot(cfg.width, cfg.height, seed=3)
    path = tmp_path_factory.mktemp("runs") / "synthetic"
    writer = RunWriter(path, cfg)
    static = {k: snap[k].values for k in ("radius", "layer", "tracer")}
    for t in (0.0, 0.001):
        data = {k: snap[k].values for k in ("x", "y", "vx", "vy")}
        writer.write_particles(t, data, static)
    writer.set_status("finished")
    if hasattr(writer, "release"):
        writer.release()
    return path


def damaged(run_dir, tmp_path, how):
    """A copy of ``run_dir`` damaged in one way."""
    d = tmp_path / how
    shutil.copytree(run_dir, d)
    if how == "no-meta":
        (d / "meta.json").unlink()
    elif how == "bad-meta":
        (d / "meta.json").write_text("{not json")
    elif how == "bad-config":
        (d / "config.toml").write_text("cell = 3\n")
    elif how == "no-particles":
        shutil.rmtree(d / "particles.zarr")
    elif how == "empty-particles":
        shutil.rmtree(d / "particles.zarr")
        (d / "particles.zarr").mkdir()
    elif how == "lost-variable":
        shutil.rmtree(d / "particles.zarr" / "x")
    return d


RUN_COMMANDS = [
    ["analyze"],
    ["figures"],
    ["export"],
    ["render"],
    ["civ-test"],
]


@pytest.mark.parametrize("cmd", RUN_COMMANDS, ids=lambda c: c[0])
def test_not_a_run_directory(cmd, tmp_path):
    missing = tmp_path / "nope"
    assert_one_line_error(invoke([*cmd, missing]), 1, missing, "no such directory")
    a_file = tmp_path / "file.txt"
    a_file.write_text("hello")
    assert_one_line_error(invoke([*cmd, a_file]), 1, a_file, "not a run directory")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("x")
    line = assert_one_line_error(invoke([*cmd, foreign]), 1, foreign, "config.toml", "meta.json")
    assert "grainfall run" in line  # what to do
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]  # nothing written


def test_resume_of_a_foreign_directory(tmp_path):
    assert_one_line_error(invoke(["run", "--resume", tmp_path / "nope"]), 1, "--resume", "nope")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.toml").write_text("")
    assert_one_line_error(invoke(["run", "--resume", tmp_path / "half"]), 1, "meta.json")


@pytest.mark.parametrize(
    "how, words",
    [
        ("no-meta", ["meta.json"]),
        ("bad-meta", ["JSONDecodeError", "damaged"]),
        ("bad-config", ["config.toml", "cell"]),
        ("no-particles", ["particles.zarr", "run it again"]),  # no checkpoint to resume
        ("empty-particles", ["particles.zarr"]),
        ("lost-variable", ["particles.zarr", "lacks x"]),
    ],
)
@pytest.mark.parametrize("cmd", ["analyze", "export", "render", "civ-test"])
def test_damaged_run_directory(run_dir, tmp_path, how, words, cmd):
    d = damaged(run_dir, tmp_path, how)
    assert_one_line_error(invoke([cmd, d]), 1, d, *words)


def test_civ_test_needs_two_snapshots(run_dir, tmp_path):
    d = damaged(run_dir, tmp_path, "one-snapshot")
    meta = json.loads((d / "meta.json").read_text())
    meta["snapshots"] = 1
    (d / "meta.json").write_text(json.dumps(meta))
    assert_one_line_error(invoke(["civ-test", d]), 1, d, "at least 2", "--resume")


def test_debug_flag_and_environment_show_the_traceback(tmp_path):
    missing = tmp_path / "nope"
    res = invoke(["--debug", "analyze", missing])
    assert isinstance(res.exception, RunDirectoryError) and res.exit_code == 1
    res = invoke(["analyze", missing], env={"GRAINFALL_DEBUG": "1"})
    assert isinstance(res.exception, RunDirectoryError)
    res = invoke(["analyze", missing])  # the flag does not stick to the next invocation
    assert isinstance(res.exception, SystemExit)
    assert "--debug" in invoke(["--help"]).output


@pytest.mark.parametrize(
    "args, words",
    [
        (["civ", "--stride", "0", "x.png"], ["--stride"]),
        (["civ", "--fps", "nan", "x.png"], ["--fps"]),
        (["civ", "--fmt", "hdf", "x.png"], ["--fmt", "nc, zarr"]),
        (["render", "RUN", "--fmt", "jpg"], ["--fmt"]),
        (["render", "RUN", "--frame", "12by4"], ["--frame", "ROWSxCOLS"]),
        (["export", "RUN", "--format", "stl"], ["--format", "vtk"]),
        (["reproduce", "--scale", "0.1", "--seeds", "0"], ["--seeds"]),
        (["analyze"], ["Missing argument"]),
        (["frobnicate"], ["frobnicate"]),
        (["--bogus", "analyze", "RUN"], ["--bogus"]),
    ],
)
def test_bad_options_are_one_line_usage_errors(args, words, run_dir):
    args = [run_dir if a == "RUN" else a for a in args]
    assert_one_line_error(invoke(args), 2, *words, "--help")


def test_config_file_errors(tmp_path):
    assert_one_line_error(invoke(["config", tmp_path / "no.toml"]), 2, "no.toml", "does not exist")
    assert_one_line_error(invoke(["config", tmp_path]), 2, tmp_path, "is a directory")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00\x81")
    assert_one_line_error(invoke(["config", binary]), 2, binary, "UTF-8")
    broken = tmp_path / "broken.toml"
    broken.write_text("[cell\nwidth = 1")
    assert_one_line_error(invoke(["run", broken, "--out", tmp_path / "r"]), 2, broken, "TOML")
    assert not (tmp_path / "r").exists()
    multi = invoke(["config", "--set", "cell.scale=-1", "--set", "cell.gap=-1"])
    assert_one_line_error(multi, 2, "cell.scale", "cell.gap")  # several errors, one line
    assert_one_line_error(invoke(["sweep", tmp_path / "s.toml"]), 2, "s.toml")
    assert_one_line_error(invoke(["sweep", binary]), 2, binary, "UTF-8")


@pytest.mark.parametrize(
    "sets, key",
    [
        (["friction.gamma_lambda=-2"], "friction.gamma_lambda"),
        (["cell.colour=3"], "cell.colour"),
        (["contacts.stiffness=inf"], "contacts.stiffness"),  # schema-valid, not writable
        (["fluid.model=honey"], "fluid.model"),
        (["noequals"], "noequals"),
    ],
)
def test_bad_run_configuration_leaves_no_directory(tmp_path, sets, key):
    out = tmp_path / "run"
    args = ["run", "--preset", "air", "--scale", "0.05", "--out", out, "--quiet"]
    for s in sets:
        args += ["--set", s]
    assert_one_line_error(invoke(args), 2, key)
    assert not out.exists()


def test_run_refused_during_set_up_removes_its_new_directory(tmp_path):
    """time.dt passes the schema but the simulation refuses it after creating the directory."""
    out = tmp_path / "run"
    args = ["run", "--preset", "air", "--scale", "0.05", "--out", out, "--quiet"]
    res = invoke([*args, "--set", 'fluid.model="none"', "--set", "time.dt=0.5"])
    assert_one_line_error(res, 2, "time.dt")
    assert not out.exists()  # a re-run with the same --out is possible
    empty = tmp_path / "empty"
    empty.mkdir()
    res = invoke([*args[:-3], "--out", empty, "--set", "time.dt=0.5", "--quiet"])
    assert_one_line_error(res, 2, "time.dt")
    assert empty.is_dir() and not any(empty.iterdir())


def test_run_into_a_file_or_foreign_directory(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    assert_one_line_error(invoke(["run", "--scale", "0.05", "--out", f]), 1, f)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "precious.txt").write_text("data")
    res = invoke(["run", "--scale", "0.05", "--out", busy, "--quiet"])
    assert res.exit_code != 0 and len(res.stderr.strip().splitlines()) == 1
    assert str(busy) in res.stderr
    assert sorted(p.name for p in busy.iterdir()) == ["precious.txt"]


def test_reproduce_validates_before_writing(tmp_path):
    out = tmp_path / "repro"
    assert_one_line_error(invoke(["reproduce", "--scale", "-1", "--out", out]), 2, "cell.scale")
    assert not out.exists()


def write_frames(directory, n, shape=(40, 40), seed=0):
    from grainfall.io.images import write_image

    rng = np.random.default_rng(seed)
    return [
        write_image(directory / f"f{k}.png", rng.integers(0, 255, shape, dtype=np.uint8))
        for k in range(n)
    ]


def test_civ_where_every_pair_fails(tmp_path):
    frames = write_frames(tmp_path, 3)
    for f in frames[1:]:
        f.write_bytes(b"\x89PNG\r\n\x1a\n broken")  # frame 0 reads, 1 and 2 do not
    out = tmp_path / "civ"
    res = invoke(["civ", *frames, "--out", out, "--no-figures"])
    line = assert_one_line_error(res, 1, "all 2 pair(s)", "f1.png", out / "report.json")
    assert "None" not in line
    report = json.loads((out / "report.json").read_text())
    assert report["done"] == [] and len(report["failed"]) == 2
    again = invoke(["civ", *frames, "--out", out, "--no-figures"])  # a re-run: the same answer
    assert again.exit_code == 1 and again.stderr == res.stderr


def test_civ_some_pairs_fail_and_raise_mode(tmp_path):
    frames = write_frames(tmp_path, 3)
    frames[2].write_bytes(b"II*\x00broken")
    out = tmp_path / "civ"
    args = ["civ", *frames, "--out", out, "--no-figures", "--half-window", "2", "--search", "2"]
    res = invoke(args)
    assert_one_line_error(res, 1, "1 of 2 pair(s)", "f2.png", "report.json")
    assert (out / "civ.nc").exists()
    res = invoke([*args, "--on-error", "raise"])
    assert_one_line_error(res, 1, "f2.png", "report.json")


def test_civ_input_errors(tmp_path):
    out = tmp_path / "civ"
    frames = write_frames(tmp_path, 1)
    assert_one_line_error(invoke(["civ", *frames, "--out", out]), 2, "f0.png", "1 frame(s)")
    frames = write_frames(tmp_path, 2, shape=(12, 30))
    res = invoke(["civ", *frames, "--out", out])
    assert_one_line_error(res, 2, "f0.png", "too small", "--half-window")
    (tmp_path / "empty").mkdir()
    assert_one_line_error(invoke(["civ", tmp_path / "empty", "--out", out]), 2, "empty")
    assert_one_line_error(invoke(["civ", tmp_path / "x.png", "--out", out]), 2, "x.png")
    assert not out.exists()  # refused before any output


def test_describe_error_codes():
    from grainfall.config import ConfigError
    from grainfall.io.images import ImageError
    from grainfall.simulation import BlowUpError

    assert describe_error(ConfigError("a:\n  b: c"))[1] == 2
    assert describe_error(ImageError("f.png", "bad"))[1] == 2
    assert describe_error(RunDirectoryError("d: no"))[1] == 1
    assert describe_error(GrainfallError("x"))[1] == 1
    assert describe_error(BlowUpError("overlap"))[1] == 3
    msg, code = describe_error(PermissionError(13, "Permission denied", "/x/y"))
    assert code == 1 and "/x/y" in msg and "permission denied" in msg
    assert describe_error(ValueError("a bug")) is None  # not expected: a traceback
    assert one_line("invalid configuration:\n  a: b\n  c: d") == "invalid configuration: a: b; c: d"


def test_console_script_prints_one_line(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "GRAINFALL_DEBUG"}
    cmd = [sys.executable, "-c", "from grainfall.cli import main; main()", "export", "nope"]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 1
    assert res.stderr.strip().splitlines() == [
        "error: nope: no such directory; give a directory written by `grainfall run`"
    ]
    env["GRAINFALL_DEBUG"] = "1"
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and "Traceback" in res.stderr
