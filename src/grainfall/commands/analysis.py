"""``grainfall analyze`` and ``grainfall figures`` (``reproduce`` is in ``commands/reproduce.py``).

- ``analyze RUN...``: analyse each run into RUN/analysis/*.nc; with several runs also their
  ensemble (mean, std, sem over runs) into ``--out`` (default RUN1/analysis/ensemble).
- ``figures RUN...``: the paper's figures (PNG and PDF) into RUN/figures (analysing first where
  needed); with several runs also the ensemble's figures with error bands into ``--out``
  (default RUN1/figures/ensemble).
- ``analyze STUDY`` / ``figures STUDY`` for a study directory (one holding ``study.json``,
  :mod:`grainfall.analysis.study`): every finished member analysed, the scorecard over scales
  into STUDY/scorecard_scales.{nc,csv} (printed as a table); ``figures`` also draws one figure
  per claim family against scale into STUDY/figures and the paper's figures of each scale (air
  and water side by side, ensembles over seeds) into STUDY/figures/scale=S.

Heavy modules are imported inside the command functions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from grainfall.commands._checks import open_run_checked, run_data


def _analyze(paths: list[Path], force: bool = False, quiet: bool = False) -> list[tuple]:
    """``(run, results)`` of each run or experiment directory (``grainfall civ ... --t0``,
    :func:`grainfall.analysis.experiment.analyze_experiment`); read from RUN/analysis when up to
    date (:func:`grainfall.analysis.ensemble.analysis_current`) unless ``force``.

    Each path is checked first (a missing, foreign or damaged run directory is a one-line error
    naming it, :mod:`grainfall.commands._checks`).
    """
    from grainfall.analysis.ensemble import (
        analysis_current,
        analyze_run,
        load_results,
        save_results,
    )
    from grainfall.analysis.experiment import analyze_experiment
    from grainfall.io.experiment import is_experiment, open_experiment

    # every path checked before any work; an experiment directory reads like a run
    runs = [open_experiment(p) if is_experiment(p) else open_run_checked(p) for p in paths]
    out = []
    for p, run in zip(paths, runs, strict=True):
        with run_data(p, "analysing"):
            adir = run.path / "analysis"
            if not force and analysis_current(run):
                res = load_results(adir)
                if not quiet:
                    typer.echo(f"analysis of {p}: up to date ({adir})")
            else:
                exp = getattr(run, "kind", "run") == "experiment"
                res = analyze_experiment(run) if exp else analyze_run(run)
                save_results(res, run.analysis_dir)
                if not quiet:
                    typer.echo(f"analysed {p} -> {run.analysis_dir}")
            w = res["summary"].attrs.get("events_warning", "")
            if w and not quiet:
                typer.echo(f"  warning, {p}: events differ from meta.json: {w}")
        out.append((run, res))
    return out


def is_study(path: Path) -> bool:
    """True for a study directory (it holds ``study.json``)."""
    return (Path(path) / "study.json").is_file()


def _study(
    study: Path, force: bool = False, quiet: bool = False, figures: bool = True
) -> tuple[Any, list[Path]]:
    """Analyse a study directory and write its scorecard (and figures).

    Every finished member is analysed (or its current analysis reused); the scorecard over
    scales (:func:`grainfall.analysis.study.study_scorecard`) goes to
    STUDY/scorecard_scales.{nc,csv}; with ``figures``, one figure per claim family against
    scale into STUDY/figures and each scale's paper figures (air and water ensembles over
    seeds) into STUDY/figures/scale=S (:func:`grainfall.plotting_study.study_figures`).
    Returns (the scorecard dataset, the files written).
    """
    from grainfall.analysis.study import read_study, study_scorecard, write_study_scorecard

    st = read_study(study)
    done = [Path(m["abspath"]) for m in st["members"] if m.get("status") == "finished"]
    if not done:
        raise typer.BadParameter(f"{study}: no finished member in study.json")
    _analyze(done, force=force, quiet=quiet)
    sc = study_scorecard(study, analyze=False)
    files = write_study_scorecard(sc, study)
    if figures:
        from grainfall.plotting_study import study_figures

        files += study_figures(study, scorecard=sc, analyze=False)
    return sc, files


def _label(res: dict) -> str:
    s = res["summary"]
    name = s.attrs.get("name", "run")
    seed = s.attrs.get("seed", "")
    if s.attrs.get("source") == "civ":  # a recording has no seed
        return f"{name} (recording)"
    return f"{name} (seed {seed})" if seed != "" else str(name)


def register(app: typer.Typer) -> None:
    """Add ``analyze`` and ``figures`` to the CLI."""

    @app.command("analyze")
    def analyze_cmd(
        runs: list[Path] = typer.Argument(..., help="run directories, or one study directory"),
        out: Path | None = typer.Option(None, "--out", "-o", help="ensemble output directory"),
        force: bool = typer.Option(False, help="recompute even if RUN/analysis is up to date"),
    ) -> None:
        """Analyse runs: fields, histograms, autocorrelations, spectra, dynamics, mixing."""
        from grainfall.analysis.ensemble import combine, save_results

        if len(runs) == 1 and is_study(runs[0]):
            from grainfall.analysis.study import format_study_scorecard

            sc, files = _study(runs[0], force=force, figures=False)
            typer.echo(format_study_scorecard(sc, markdown=False))
            typer.echo(f"scorecard over scales -> {files[0]}, {files[1]}")
            return
        results = [res for _, res in _analyze(runs, force=force)]
        if len(results) > 1:
            ens = combine(results)
            d = out or (runs[0] / "analysis" / "ensemble")
            save_results(ens, d)
            typer.echo(f"ensemble of {len(results)} runs -> {d}")

    @app.command("figures")
    def figures_cmd(
        runs: list[Path] = typer.Argument(..., help="run directories, or one study directory"),
        out: Path | None = typer.Option(None, "--out", "-o", help="ensemble figure directory"),
        per_run: bool = typer.Option(True, help="also each run's own figures in RUN/figures"),
        formats: list[str] = typer.Option(
            ["png", "pdf"], "--formats", help="file formats of every figure (png, pdf, svg)"
        ),
    ) -> None:
        """Make the paper's figures (Figs. 7, 10-19, PNG and PDF); for a study also the claims
        against scale."""
        from grainfall.plotting import check_formats, figure_formats

        try:
            fmts = check_formats(formats)
        except ValueError as err:
            raise typer.BadParameter(str(err)) from None
        with figure_formats(fmts):
            _figures(runs, out, per_run)

    def _figures(runs: list[Path], out: Path | None, per_run: bool) -> None:
        from grainfall.analysis.ensemble import combine
        from grainfall.plotting import make_figures

        if len(runs) == 1 and is_study(runs[0]):
            _, files = _study(runs[0], quiet=True)
            typer.echo(f"wrote {len(files)} files (scorecard, figures) -> {runs[0] / 'figures'}")
            return
        analysed = _analyze(runs, quiet=True)
        results = [res for _, res in analysed]
        n = 0
        if per_run or len(results) == 1:
            for p, (run, res) in zip(runs, analysed, strict=True):
                with run_data(p, "writing the figures of"):
                    n += len(make_figures({_label(res): res}, run.figures_dir))
        if len(results) > 1:
            ens = combine(results)
            d = out or (runs[0] / "figures" / "ensemble")
            name = results[0]["summary"].attrs.get("name", "runs")
            n += len(make_figures({f"{name} (n={len(results)})": ens}, d))
            typer.echo(f"ensemble figures -> {d}")
        typer.echo(f"wrote {n} figure files")
