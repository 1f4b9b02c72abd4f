"""``grainfall calibrate EXP``: the value of a config key whose simulated statistic matches an
experiment's (docs/experiments.md; the paper's gamma*lambda, Sec. III D)."""

from __future__ import annotations

from pathlib import Path

import typer

from grainfall.commands._checks import positive


def _target_sigma(text: str) -> float | None:
    """``--target-sigma``: ``seeds`` (None) or a number >= 0 in the statistic's units."""
    if text.strip().lower() == "seeds":
        return None
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (v >= 0 and v < float("inf")):
        raise typer.BadParameter(
            f"{text!r}: give 'seeds' or a finite number >= 0 (the statistic's units)",
            param_hint="--target-sigma",
        )
    return v


def register(app: typer.Typer) -> None:
    """Add ``calibrate`` to the CLI."""

    @app.command("calibrate")
    def calibrate_cmd(
        experiment: Path = typer.Argument(..., help="experiment directory (grainfall civ --t0)"),
        param: str = typer.Option(
            "friction.gamma_lambda", help="the config key to calibrate (dotted)"
        ),
        value_range: tuple[float, float] = typer.Option(
            (0.01, 0.12), "--range", help="LOW HIGH: the values swept"
        ),
        points: int = typer.Option(4, min=2, help="values swept over the range"),
        seeds: int = typer.Option(2, min=1, help="seeds (runs) per value"),
        statistic: str = typer.Option(
            "front_speed",
            help="front_speed, interface_speed, top_speed or impact_time (from images)",
        ),
        preset_name: str | None = typer.Option(None, "--preset", help="air or water"),
        config: Path | None = typer.Option(None, help="a config TOML instead of --preset"),
        scale: float | None = typer.Option(
            None, callback=positive, help="cell.scale of the members (the filmed cell is 1)"
        ),
        sets: list[str] = typer.Option([], "--set", help="config overrides key=value"),
        until: float | None = typer.Option(
            None, callback=positive, help="members' duration [s] (default: the recording's)"
        ),
        fit: str = typer.Option("auto", help="curve: auto, linear or quadratic"),
        target_sigma: str = typer.Option(
            "seeds", help="scatter of the experiment's statistic: seeds (default) or a number"
        ),
        out: Path | None = typer.Option(None, "--out", "-o", help="default EXP/calibrate/KEY"),
        scheduler: str | None = typer.Option(None, help="a running Dask scheduler's address"),
        workers: int | None = typer.Option(None, min=1, help="local cluster: worker processes"),
        threads_per_worker: int | None = typer.Option(
            None, min=1, help="Numba threads of each member"
        ),
        figure: bool = typer.Option(True, help="write calibration.png/.pdf"),
        quiet: bool = typer.Option(False, help="no progress bar"),
    ) -> None:
        """Sweep KEY over a range on Dask and fit the value whose statistic matches EXP's."""
        from grainfall.commands.run import _load
        from grainfall.errors import GrainfallError
        from grainfall.io.experiment import open_experiment
        from grainfall.sweep.calibrate import STATISTICS, calibrate

        degrees = {"auto": None, "linear": 1, "quadratic": 2}
        if fit not in degrees:
            msg = f"{fit!r}: allowed: auto, linear, quadratic"
            raise typer.BadParameter(msg, param_hint="--fit")
        if statistic not in STATISTICS:
            allowed = ", ".join(STATISTICS)
            raise typer.BadParameter(f"{statistic!r}: allowed: {allowed}", param_hint="--statistic")
        lo, hi = value_range
        if not lo < hi:
            raise typer.BadParameter(f"{lo:g} {hi:g}: give LOW < HIGH", param_hint="--range")
        sigma = _target_sigma(target_sigma)
        exp = open_experiment(experiment)  # ExperimentError: one line naming the path
        base = _load(config, preset_name, None, sets)
        res = calibrate(
            exp, base, param, lo, hi, points=points, seeds=seeds, statistic=statistic,
            scale=scale, until=until, out=out, degree=degrees[fit], target_sigma=sigma,
            scheduler=scheduler, workers=workers, threads_per_worker=threads_per_worker,
            progress=not quiet, figure=figure,
        )  # fmt: skip
        f = res.fit
        unit = STATISTICS[statistic][0]
        typer.echo(
            f"{statistic}: experiment {f.target:.4g} {unit} (scatter {f.target_sigma:.2g}); "
            f"seeds' scatter {f.seed_std:.2g} {unit}"
        )
        typer.echo(
            f"{param} = {f.value:.4g} +- {f.sigma:.2g} (68 %: {f.interval68[0]:.4g} to "
            f"{f.interval68[1]:.4g}; 95 %: {f.interval95[0]:.4g} to {f.interval95[1]:.4g})"
        )
        typer.echo(f"written: {', '.join(str(p) for p in res.files)}")
        if res.failed_members:
            typer.secho(
                f"{len(res.failed_members)} member(s) failed and were left out (details in "
                f"{res.out / 'sweep' / 'sweep.json'})",
                fg="yellow",
                err=True,
            )
        if not res.ok:
            raise GrainfallError(
                f"{param}: {f.message}; widen --range, add --seeds, or calibrate another key "
                f"(details in {res.out / 'calibration.json'})"
            )
