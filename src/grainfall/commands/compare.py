"""``grainfall compare EXP [EXP ...] RUN [RUN ...] --out CMP``: recordings and simulations side by
side (issue 12, docs/experiments.md section 2).

The arguments that are experiment directories (``grainfall civ ... --t0 T0 --out EXP``) are the
experiment's recordings, the run directories the simulation's runs. Both sides are analysed by
the same field statistics (:mod:`grainfall.analysis.pipeline`); the simulation side

- ``--via grains`` (default): from the grains' velocities (:func:`grainfall.analysis.ensemble.
  analyze_run`) on the experiment's CIV grid, windows and rest speed
  (:func:`grainfall.analysis.compare.matched_options`), cached in CMP/grains/<run>;
- ``--via civ``: each run rendered with the realistic camera at the experiment's pixel size and
  frame rate, made an experiment directory with the experiment's CIV, density and front options
  (CMP/via_civ/<run>, reused when present and current) and analysed like the recording
  (:func:`grainfall.analysis.experiment.analyze_experiment`, at the recording's sample times,
  cached in CMP/via_civ_analysis/<run>): both sides went through the same CIV.

Writes CMP/comparison.{csv,nc,md} (:func:`grainfall.analysis.compare.comparison_table`), the
figures (:func:`grainfall.plotting_compare.compare_figures`) and CMP/compare.json.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import typer

from grainfall.commands._checks import open_run_checked, run_data
from grainfall.errors import GrainfallError

_HINT = ("give experiment directories (`grainfall civ FRAMES --pixel-size P --fps F --t0 T0 --out "
         "EXP`) and run directories (`grainfall run`)")  # fmt: skip
SIGNATURE_FILE = "via_civ.json"


def _classify(paths: list[Path]) -> tuple[list[Path], list[Path]]:
    """(experiment directories, run directories) of the arguments; a missing path, one that is
    neither, or a side without any is a usage error (exit 2) naming it."""
    from grainfall.io.experiment import is_experiment

    exps, runs = [], []
    for p in paths:
        if not p.exists():
            raise typer.BadParameter(f"{p}: no such file or directory; {_HINT}",
                                     param_hint="EXP/RUN")  # fmt: skip
        if is_experiment(p):
            exps.append(p)
        elif p.is_dir() and (p / "config.toml").is_file() and (p / "meta.json").is_file():
            runs.append(p)
        else:
            raise typer.BadParameter(
                f"{p}: neither an experiment directory (no experiment.json) nor a run directory "
                f"(no config.toml and meta.json); {_HINT}",
                param_hint="EXP/RUN",
            )
    if not exps:
        raise typer.BadParameter(
            f"no experiment directory among the {len(paths)} argument(s), only runs; give at "
            "least one recording made by `grainfall civ FRAMES --pixel-size P --fps F --t0 T0 "
            "--out EXP`",
            param_hint="EXP",
        )
    if not runs:
        raise typer.BadParameter(
            f"no run directory among the {len(paths)} argument(s), only experiments; give at "
            "least one simulation made by `grainfall run`",
            param_hint="RUN",
        )
    return exps, runs


def _check_out(out: Path, paths: list[Path]) -> None:
    from grainfall.io.experiment import is_experiment

    if out.exists() and not out.is_dir():
        raise typer.BadParameter(f"{out}: is a file; give a directory", param_hint="--out")
    if is_experiment(out) or (out / "config.toml").is_file():
        raise typer.BadParameter(f"{out}: is an experiment or run directory; give another one",
                                 param_hint="--out")  # fmt: skip
    res = out.resolve()
    for p in paths:
        if res == p.resolve():
            raise typer.BadParameter(f"{out}: is one of the inputs; give another directory",
                                     param_hint="--out")  # fmt: skip


def _names(runs: list[Any]) -> list[str]:
    """A distinct directory name per run (its own, suffixed _2, _3 ... when repeated)."""
    out: list[str] = []
    for r in runs:
        name, k = r.path.name, 1
        while (name if k == 1 else f"{name}_{k}") in out:
            k += 1
        out.append(name if k == 1 else f"{name}_{k}")
    return out


def _system_warnings(exp: Any, runs: list[Any]) -> list[str]:
    """One line per run whose system differs from the experiment's: the fluid model, the cell
    (width, height beyond one pixel or 1 %)."""
    ec = exp.config
    tol = max(float(exp.camera.pixel_size), 0.01 * max(float(ec.width), float(ec.height)))
    out = []
    for r in runs:
        c = r.config
        what = []
        if c.fluid.model != ec.fluid.model:
            what.append(f"fluid {c.fluid.model!r}, the experiment's {ec.fluid.model!r}")
        if abs(c.width - ec.width) > tol or abs(c.height - ec.height) > tol:
            what.append(f"cell {c.width * 1e3:.4g} x {c.height * 1e3:.4g} mm, the experiment's "
                        f"{ec.width * 1e3:.4g} x {ec.height * 1e3:.4g} mm")  # fmt: skip
        if what:
            out.append(f"{r.path}: another system than {exp.path}: {'; '.join(what)}")
    return out


def _at_times(opt: Any, exp_res: dict | None) -> Any:
    """``opt`` with the maps and histograms at the recording's sample times ``exp_res`` (as the
    paper's Figs. 11-14 put experiment and simulation at the same times)."""
    from dataclasses import replace

    if exp_res is None:
        return opt
    t_map = [float(t) for t in exp_res["fields"]["sample_time"].values]
    t_hist = [float(t) for t in exp_res["histograms"]["sample_time"].values]
    return replace(opt, map_times=t_map or None, hist_times=t_hist or None)


def _cached(cache: Path, source: Path, data: list[Path], opt: Any, force: bool, what: str,
            analyse: Any) -> dict:  # fmt: skip
    """The results of ``analyse()`` for ``source``, kept in ``cache``: reused while its summary is
    current (:func:`grainfall.io.rundir.summary_is_current` against ``data``), of this analysis
    layout and of the same options and source, else computed and written; ``what`` names the
    analysis in the line printed."""
    from dataclasses import asdict

    import xarray as xr

    from grainfall.analysis.ensemble import ANALYSIS_FORMAT, load_results, save_results
    from grainfall.io.rundir import summary_is_current

    summ = cache / "summary.nc"
    current = False
    if not force and summary_is_current(summ, data):
        with xr.open_dataset(summ, engine="h5netcdf") as s:
            a = dict(s.attrs)
        current = (a.get("options") == str(asdict(opt)) and a.get("run") == str(source)
                   and int(a.get("analysis_format", 0)) == ANALYSIS_FORMAT)  # fmt: skip
    if current:
        typer.echo(f"analysis of {source} {what}: up to date ({cache})")
        return load_results(cache)
    res = analyse()
    save_results(res, cache)
    typer.echo(f"analysed {source} {what} -> {cache}")
    return res


def _grains(runs: list[Any], names: list[str], exp: Any, out: Path, force: bool,
            exp_res: dict | None = None) -> list[dict]:  # fmt: skip
    """``--via grains``: each run analysed on the experiment's grid (cached in out/grains/NAME,
    :func:`_cached`), its maps and histograms at the experiment's sample times ``exp_res``."""
    from grainfall.analysis.compare import matched_options
    from grainfall.analysis.ensemble import analyze_run

    opt = _at_times(matched_options(exp), exp_res)
    results = []
    for run, name in zip(runs, names, strict=True):
        data = [run.path / "meta.json", run.path / "particles.zarr"]
        with run_data(run.path, "analysing"):
            results.append(_cached(out / "grains" / name, run.path, data, opt, force,
                                   "on the experiment's grid",
                                   lambda run=run: analyze_run(run, opt)))  # fmt: skip
    return results


def _civ_setup(exp: Any) -> dict[str, Any]:
    """The experiment's camera and CIV, density and front options, as make_experiment takes
    them (the region mask of a cell box left out: a rendered frame is the cell)."""
    from grainfall.civ import CivOptions
    from grainfall.civ.experiment import FrontOptions

    m = exp.meta
    civ = {k: v for k, v in (m.get("civ") or {}).items()
           if k not in ("pixel_size", "fps", "origin", "region_mask")}  # fmt: skip
    if isinstance(civ.get("half_window"), list):
        civ["half_window"] = tuple(civ["half_window"])
    pairs = m.get("pairs") or {}
    return {
        "pixel_size": float(exp.camera.pixel_size),
        "fps": float(exp.camera.fps),
        "options": CivOptions(**civ),
        "stride": int(pairs.get("stride", 1)),
        "gap": int(pairs.get("gap", 1)),
        "density_bin": int((m.get("density") or {}).get("bin", 4)),
        "front": FrontOptions(**(m.get("front") or {})),
    }


def _frame_times(run: Any, fps: float) -> list[float]:
    """The run's snapshot times [s] one frame (1/fps) apart from its first snapshot on; a
    :class:`GrainfallError` when the snapshots are not at the frame times."""
    import numpy as np

    t = np.asarray(run.particles["time"].values, np.float64)
    want = t[0] + np.arange(int(np.floor((t[-1] - t[0]) * fps + 1e-6)) + 1) / fps
    idx = np.abs(t[None, :] - want[:, None]).argmin(axis=1)
    off = np.abs(t[idx] - want)
    if want.size < 3 or np.any(off > 0.05 / fps):
        dt = float(np.median(np.diff(t))) if t.size > 1 else float("nan")
        raise GrainfallError(
            f"{run.path}: its snapshots (every {dt:.4g} s, {t.size} of them) cannot be filmed at "
            f"the experiment's {fps:g} frames/s; --via civ needs output.snapshot_interval = "
            f"1/fps = {1 / fps:.4g} s (or a divisor of it) and at least 3 frames"
        )
    return [float(x) for x in t[idx]]


def _filmed(
    dirs: list[Path], names: list[str], out: Path, force: bool, exp_res: dict
) -> list[dict]:
    """``--via civ``: each filmed run (an experiment directory) analysed like the recording, its
    maps and histograms at the recording's sample times (cached in out/via_civ_analysis/NAME,
    :func:`_cached`)."""
    from grainfall.analysis.ensemble import AnalysisOptions
    from grainfall.analysis.experiment import analyze_experiment
    from grainfall.io.experiment import open_experiment

    opt = _at_times(AnalysisOptions(), exp_res)

    def analyse(d: Path) -> dict:
        with open_experiment(d) as filmed:
            return analyze_experiment(filmed, opt)

    results = []
    for d, name in zip(dirs, names, strict=True):
        inputs = open_experiment(d).inputs
        results.append(_cached(out / "via_civ_analysis" / name, d, inputs, opt, force,
                               "at the recording's times", lambda d=d: analyse(d)))  # fmt: skip
    return results


def _via_civ(runs: list[Any], names: list[str], exp: Any, out: Path, force: bool) -> list[Path]:
    """``--via civ``: each run's experiment directory out/via_civ/NAME (made, or reused when its
    via_civ.json matches the run and the experiment's settings and it is finished)."""
    import shutil

    from grainfall.civ.experiment import make_experiment
    from grainfall.io.experiment import is_experiment, json_ready
    from grainfall.io.images import open_frames
    from grainfall.io.render import render_run

    setup = _civ_setup(exp)
    dirs = []
    for run, name in zip(runs, names, strict=True):
        d = out / "via_civ" / name
        times = _frame_times(run, setup["fps"])
        sig = json_ready({
            "run": str(run.path.resolve()), "frames": [times[0], times[-1], len(times)],
            "pixel_size": setup["pixel_size"], "fps": setup["fps"],
            "civ": setup["options"].fingerprint(setup["pixel_size"], setup["fps"]),
            "stride": setup["stride"], "gap": setup["gap"], "density_bin": setup["density_bin"],
            "front": repr(setup["front"]), "camera": "realistic",
            "run_mtime": (run.path / "meta.json").stat().st_mtime,
        })  # fmt: skip
        sig_file = d / SIGNATURE_FILE
        old = json.loads(sig_file.read_text()) if sig_file.is_file() else None
        if d.exists() and old is None and any(d.iterdir()):
            raise GrainfallError(f"{d}: exists and was not made by `grainfall compare --via "
                                 "civ`; give another --out")  # fmt: skip
        if old == {**sig, "complete": True} and not force and is_experiment(d):
            status = json.loads((d / "experiment.json").read_text()).get("status")
            if status == "finished":
                typer.echo(f"{run.path} filmed and through CIV: up to date ({d})")
                dirs.append(d)
                continue
        if d.exists():
            shutil.rmtree(d)  # ours (via_civ.json) and stale, or left unfinished
        d.mkdir(parents=True)
        sig_file.write_text(json.dumps({**sig, "complete": False}, indent=2))  # ours from now on
        frames = d / "frames"
        with run_data(run.path, "rendering"):
            render_run(run, frames, times=times, pixel_size=setup["pixel_size"],
                       defects="realistic")  # fmt: skip
        typer.echo(f"rendered {len(times)} frames of {run.path} at {setup['pixel_size']:g} m "
                   f"per pixel (realistic camera) -> {frames}")  # fmt: skip
        with open_frames(frames) as seq:
            rep = make_experiment(
                seq, d, pixel_size=setup["pixel_size"], fps=setup["fps"], t0=-times[0],
                options=setup["options"], stride=setup["stride"], gap=setup["gap"],
                system=run.config, density_bin=setup["density_bin"], front=setup["front"],
                command=f"grainfall compare --via civ: {run.path} filmed as {exp.path}",
            )  # fmt: skip
        if not rep.ok:
            raise GrainfallError(f"{d}: the CIV of the rendered {run.path} is {rep.status} "
                                 f"({len(rep.pairs_failed)} pair(s) failed); see "
                                 f"{d / 'experiment.json'}")  # fmt: skip
        sig_file.write_text(json.dumps({**sig, "complete": True}, indent=2))
        typer.echo(f"CIV of {len(rep.pairs_done)} pairs -> {d}")
        dirs.append(d)
    return dirs


def _camera(exp: Any) -> tuple[float, float, Any]:
    """Pixel size [m], frame rate [1/s] and CIV grid stride of an experiment directory."""
    return (exp.camera.pixel_size, exp.camera.fps, (exp.meta.get("civ") or {}).get("grid_stride"))


def _label(n: int, side: str, first: Any, via: str = "") -> str:
    """The legend label of a side: the experiment directory's name or the run's name and seed
    (``first``: the first experiment or run), or the count of recordings / runs."""
    tail = f", {via}" if via else ""
    if n > 1:
        return f"{side} ({n} {'recordings' if side == 'experiment' else 'runs'}{tail})"
    if side == "experiment":
        return str(first.path.name)
    return f"{first.config.name} (seed {first.config.run.seed}{tail})"


def register(app: typer.Typer) -> None:
    """Add ``compare`` to the CLI."""

    @app.command("compare")
    def compare_cmd(
        paths: list[Path] = typer.Argument(
            ...,
            metavar="EXP|RUN",
            help="experiment directories (grainfall civ --t0) and run directories",
        ),
        out: Path = typer.Option(..., "--out", "-o", help="output directory CMP"),
        via: str = typer.Option(
            "grains",
            help="the simulation side: grains (the grains' velocities on the experiment's grid) "
            "or civ (rendered and through the experiment's CIV)",
        ),
        force: bool = typer.Option(False, help="analyse again (and film again with --via civ)"),
        figures: bool = typer.Option(True, help="write the figures (Figs. 11-17, the front)"),
    ) -> None:
        """An experiment and simulations side by side: Figs. 11-17 together and a table of the
        same statistics for both and their differences."""
        from grainfall.analysis.compare import (
            common_front_speed,
            comparison_table,
            format_comparison,
            write_comparison,
        )
        from grainfall.analysis.ensemble import combine
        from grainfall.commands.analysis import _analyze
        from grainfall.io.experiment import json_ready, open_experiment, provenance

        if via not in ("grains", "civ"):
            raise typer.BadParameter(f"{via!r}: allowed: grains, civ", param_hint="--via")
        exp_paths, run_paths = _classify(list(paths))
        _check_out(out, list(paths))
        exps = [open_experiment(p) for p in exp_paths]
        runs = [open_run_checked(p) for p in run_paths]  # every input checked before any work
        exp = exps[0]
        warnings = _system_warnings(exp, runs)
        for e in exps[1:]:
            if _camera(e) != _camera(exp):
                warnings.append(f"{e.path}: another camera or CIV grid than {exp.path} (the "
                                f"simulation side is matched to {exp.path})")  # fmt: skip
        for w in warnings:
            typer.secho(f"warning: {w}", fg="yellow", err=True)
        exp_res = [res for _, res in _analyze(exp_paths, force=force)]
        names = _names(runs)
        if via == "civ":
            dirs = _via_civ(runs, names, exp, out, force)
            sim_res = _filmed(dirs, names, out, force, exp_res[0])
        else:
            dirs = []
            sim_res = _grains(runs, names, exp, out, force, exp_res[0])
        y_stop = common_front_speed(exp_res + sim_res)
        table = comparison_table([r["summary"] for r in exp_res], [r["summary"] for r in sim_res])
        table.attrs.update(via=via, front_speed_common_height=y_stop)
        files = write_comparison(table, out)
        how = "via civ" if via == "civ" else ""
        exp_label = _label(len(exps), "experiment", exp)
        sim_label = _label(len(runs), "simulation", runs[0], how)
        if figures:
            from grainfall.plotting_compare import compare_figures

            files += compare_figures(combine(exp_res), combine(sim_res), out, exp_label,
                                     sim_label)  # fmt: skip
        record = {
            "kind": "comparison", **provenance(), "command": " ".join(sys.argv),
            "experiments": [str(p) for p in exp_paths], "runs": [str(p) for p in run_paths],
            "via": via, "via_civ": [str(d) for d in dirs], "force": force,
            "labels": {"experiment": exp_label, "simulation": sim_label},
            "analysis_options": {
                "experiment": str(exp_res[0]["summary"].attrs.get("options", "")),
                "simulation": str(sim_res[0]["summary"].attrs.get("options", "")),
            },
            "warnings": warnings, "files": [str(f) for f in files],
        }  # fmt: skip
        (out / "compare.json").write_text(json.dumps(json_ready(record), indent=2, default=str))
        typer.echo(f"{exp_label} against {sim_label}:")
        typer.echo(format_comparison(table))
        typer.echo(f"table -> {files[0]}, {files[1]}, {files[2]}")
        if figures:
            typer.echo(f"figures ({len(files) - 3} files) -> {out}")
        typer.echo(f"record -> {out / 'compare.json'}")
