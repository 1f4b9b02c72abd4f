"""``grainfall reproduce``: the paper's two cases at one or several scales, analysed and scored.

Heavy modules are imported inside the command function.
"""

from __future__ import annotations

from pathlib import Path

import typer

from grainfall.commands._checks import positive
from grainfall.commands.analysis import _analyze


def register(app: typer.Typer) -> None:
    """Add ``reproduce`` to the CLI."""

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
