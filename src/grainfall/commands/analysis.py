"""``grainfall analyze`` and ``grainfall figures`` (``reproduce`` is in ``commands/reproduce.py``).

- ``analyze RUN...``: analyse each run into RUN/analysis/*.nc; with several runs also their
  ensemble (mean, std, sem over runs) into ``--out`` (default RUN1/analysis/ensemble).
- ``figures RUN...``: the paper's figures (PNG and PDF) into RUN/figures (analysing first where
  needed); with several runs also the ensemble's figures with error bars into ``--out`` (default
  RUN1/figures/ensemble).

Heavy modules are imported inside the command functions.
"""

from __future__ import annotations

from pathlib import Path

import typer

from grainfall.commands._checks import open_run_checked, run_data


def _analyze(paths: list[Path], force: bool = False, quiet: bool = False) -> list[tuple]:
    """``(run, results)`` of each run (read from RUN/analysis when up to date,
    :meth:`grainfall.io.rundir.Run.analysis_is_current`, unless ``force``).

    Each path is checked first (a missing, foreign or damaged run directory is a one-line error
    naming it, :mod:`grainfall.commands._checks`).
    """
    from grainfall.analysis.ensemble import analyze_run, load_results, save_results

    runs = [open_run_checked(p) for p in paths]  # every path checked before any work
    out = []
    for p, run in zip(paths, runs, strict=True):
        with run_data(p, "analysing"):
            adir = run.path / "analysis"
            if not force and run.analysis_is_current():
                res = load_results(adir)
                if not quiet:
                    typer.echo(f"analysis of {p}: up to date ({adir})")
            else:
                res = analyze_run(run)
                save_results(res, run.analysis_dir)
                if not quiet:
                    typer.echo(f"analysed {p} -> {run.analysis_dir}")
        out.append((run, res))
    return out


def _label(res: dict) -> str:
    s = res["summary"]
    name = s.attrs.get("name", "run")
    seed = s.attrs.get("seed", "")
    return f"{name} (seed {seed})" if seed != "" else str(name)


def register(app: typer.Typer) -> None:
    """Add ``analyze`` and ``figures`` to the CLI."""

    @app.command("analyze")
    def analyze_cmd(
        runs: list[Path] = typer.Argument(..., help="one or more run directories"),
        out: Path | None = typer.Option(None, "--out", "-o", help="ensemble output directory"),
        force: bool = typer.Option(False, help="recompute even if RUN/analysis is up to date"),
    ) -> None:
        """Analyse runs: fields, histograms, autocorrelations, spectra, dynamics, mixing."""
        from grainfall.analysis.ensemble import combine, save_results

        results = [res for _, res in _analyze(runs, force=force)]
        if len(results) > 1:
            ens = combine(results)
            d = out or (runs[0] / "analysis" / "ensemble")
            save_results(ens, d)
            typer.echo(f"ensemble of {len(results)} runs -> {d}")

    @app.command("figures")
    def figures_cmd(
        runs: list[Path] = typer.Argument(..., help="one or more run directories"),
        out: Path | None = typer.Option(None, "--out", "-o", help="ensemble figure directory"),
        per_run: bool = typer.Option(True, help="also each run's own figures in RUN/figures"),
    ) -> None:
        """Make the paper's figures (Figs. 7, 10-19, PNG and PDF)."""
        from grainfall.analysis.ensemble import combine
        from grainfall.plotting import make_figures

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
