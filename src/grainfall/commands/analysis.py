"""``grainfall analyze``, ``grainfall figures`` and ``grainfall reproduce``.

- ``analyze RUN...``: analyse each run into RUN/analysis/*.nc; with several runs also their
  ensemble (mean, std, sem over runs) into ``--out`` (default RUN1/analysis/ensemble).
- ``figures RUN...``: the paper's figures (PNG and PDF) into RUN/figures (analysing first where
  needed); with several runs also the ensemble's figures with error bars into ``--out`` (default
  RUN1/figures/ensemble).
- ``reproduce --scale S``: run both presets (``--seeds`` seeds each) at that scale, analyse them,
  make every figure comparing air and water, and print the scorecard of the paper's claims
  (also written as scorecard.csv / scorecard.nc).

Heavy modules are imported inside the command functions.
"""

from __future__ import annotations

from pathlib import Path

import typer

from grainfall.commands._checks import open_run_checked, positive, run_data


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
    """Add ``analyze``, ``figures`` and ``reproduce`` to the CLI."""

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

    @app.command("reproduce")
    def reproduce_cmd(
        scale: float = typer.Option(..., help="cell.scale of both presets (1 = the paper's cell)"),
        seeds: int = typer.Option(3, min=1, help="seeds per case (the paper averages three)"),
        out: Path = typer.Option(Path("runs/reproduce"), "--out", "-o", help="output directory"),
        until_air: float | None = typer.Option(
            None, callback=positive, help="simulated time of the air runs [s]"
        ),
        until_water: float | None = typer.Option(
            None, callback=positive, help="simulated time of the water runs [s]"
        ),
        snapshots: float | None = typer.Option(
            None,
            callback=positive,
            help="snapshot interval as a fraction of the preset's (default sqrt(scale), <= 1: a "
            "smaller cell reaches the first impact sooner, and Fig. 18 needs several snapshots)",
        ),
        quiet: bool = typer.Option(False, help="no progress bars"),
    ) -> None:
        """Run air and water, analyse, make every figure and print the paper's scorecard."""
        import grainfall
        from grainfall.analysis.ensemble import (
            combine,
            format_scorecard,
            save_results,
            scorecard,
            write_scorecard,
        )
        from grainfall.plotting import make_figures

        def case_config(case: str, seed: int) -> grainfall.Config:
            cfg = grainfall.preset(case, **{"cell.scale": scale, "run.seed": seed})
            frac = min(1.0, scale**0.5) if snapshots is None else snapshots
            pair = cfg.output.pair_interval or 0.0
            dt_snap = max(cfg.output.snapshot_interval * frac, 2.0 * pair)
            return cfg.with_overrides({"output.snapshot_interval": dt_snap})

        for case in ("air", "water"):  # a bad --scale or --snapshots fails before any output
            case_config(case, 1)
        out.mkdir(parents=True, exist_ok=True)
        ens = {}
        for case, until in (("air", until_air), ("water", until_water)):
            paths = []
            for s in range(1, seeds + 1):
                cfg = case_config(case, s)
                d = out / f"{case}-s{s}"
                if (d / "meta.json").exists() and "finished" in (d / "meta.json").read_text():
                    typer.echo(f"{d}: finished earlier, reused")
                else:
                    if d.exists():
                        import shutil

                        shutil.rmtree(d)
                    typer.echo(f"running {case} seed {s} at scale {scale} -> {d}")
                    grainfall.Simulation(cfg, out=d, progress=not quiet).run(until=until)
                paths.append(d)
            results = [res for _, res in _analyze(paths)]
            ens[case] = combine(results)
            save_results(ens[case], out / f"ensemble-{case}")
        figs = make_figures(ens, out / "figures")
        typer.echo(f"{len(figs)} figure files -> {out / 'figures'}")
        rows = scorecard(ens["air"]["summary"], ens["water"]["summary"])
        write_scorecard(rows, out)
        typer.echo(format_scorecard(rows))
        typer.echo(f"scorecard -> {out / 'scorecard.csv'}")
