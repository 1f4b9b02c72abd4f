"""``grainfall reproduce``: the paper's two cases at one or several scales, analysed and scored.

``grainfall reproduce --scales 0.12 0.25 0.5 --seeds 3 --out STUDY`` runs the study of
:func:`grainfall.sweep.study.run_study` (both presets, every scale and seed, on the Dask sweep
runner; ``--scheduler`` for a cluster), analyses every member, writes the scorecard of the paper's
claims at every scale (mean and standard error over seeds, verdict, trend with scale) and the
figures. Killed, the same command resumes. Heavy modules are imported inside the command.
"""

from __future__ import annotations

from pathlib import Path

import typer

from grainfall.commands._checks import positive


def _scales(scale: float | None, scales: str | None, extra: list[str]) -> list[float]:
    """The scales of ``--scale S`` and ``--scales S1 S2 ...`` (space or comma separated)."""
    from grainfall.config import ConfigError

    words = ([] if scales is None else scales.replace(",", " ").split()) + list(extra)
    words = ([] if scale is None else [str(scale)]) + words
    out = []
    for w in words:
        try:
            v = float(w)
        except ValueError:
            raise ConfigError(
                f"--scales: {w!r} is not a number (allowed: cell.scale values, 0 < cell.scale <= 5)"
            ) from None
        if not 0.0 < v <= 5.0:
            raise ConfigError(f"--scale(s): {v} is out of range (allowed: 0 < cell.scale <= 5)")
        out.append(v)
    if not out:
        raise ConfigError("give --scale S or --scales S1 S2 ... (cell.scale, 1 = the paper's cell)")
    return sorted(dict.fromkeys(out))


def _seeds_at(items: list[str]) -> dict[float, int]:
    """``--seeds-at SCALE:N`` values as ``{scale: n}``."""
    from grainfall.config import ConfigError

    out = {}
    for it in items:
        try:
            s, n = it.split(":")
            out[float(s)] = int(n)
        except ValueError:
            raise ConfigError(f"--seeds-at {it!r}: expected SCALE:N, e.g. 0.5:1") from None
        if out[float(s)] < 1:
            raise ConfigError(f"--seeds-at {it!r}: N must be >= 1")
    return out


def register(app: typer.Typer) -> None:
    """Add ``reproduce`` to the CLI."""

    @app.command(
        "reproduce",
        context_settings={"allow_extra_args": True, "ignore_unknown_options": False},
    )
    def reproduce_cmd(
        ctx: typer.Context,
        scale: float | None = typer.Option(None, help="one cell.scale (1 = the paper's cell)"),
        scales: str | None = typer.Option(
            None, help="several cell.scale values: --scales 0.12 0.25 0.5"
        ),
        seeds: int = typer.Option(3, min=1, help="seeds per case and scale (the paper: three)"),
        seeds_at: list[str] = typer.Option(
            [], help="other seed counts at some scales, SCALE:N (repeatable), e.g. 0.5:1"
        ),
        out: Path = typer.Option(Path("runs/reproduce"), "--out", "-o", help="study directory"),
        until_air: float | None = typer.Option(
            None,
            callback=positive,
            help="fixed simulated time of the air runs [s] (default: "
            "to the end of the fall, at most 0.6 s x sqrt(scale) x 1.25)",
        ),  # fmt: skip
        until_water: float | None = typer.Option(
            None,
            callback=positive,
            help="fixed simulated time of the water runs [s] (default: "
            "to the end of the fall, at most 16.8 s x scale x 1.25)",
        ),  # fmt: skip
        cases: str = typer.Option("air,water", help="cases to run (presets), comma separated"),
        scheduler: str | None = typer.Option(None, help="Dask scheduler, tcp://HOST:8786"),
        workers: int | None = typer.Option(None, min=1, help="local Dask workers"),
        threads: int | None = typer.Option(None, min=1, help="Numba threads per member"),
        sets: list[str] = typer.Option(
            [],
            "--set",
            "-s",
            help="config override for every member, key=value (repeatable), e.g. the paper's "
            "width at a reduced height: --scale 1 --set cell.width=0.05 --set cell.height=0.02",
        ),  # fmt: skip
        quiet: bool = typer.Option(False, help="no progress bars"),
    ) -> None:
        """Run air and water at one or several scales, analyse, score the paper's claims."""
        from grainfall.config import parse_overrides
        from grainfall.sweep.study import run_study

        scale_list = _scales(scale, scales, list(ctx.args))
        at = _seeds_at(seeds_at)
        case_list = [c.strip() for c in cases.split(",") if c.strip()]
        study = run_study(
            out, scale_list, seeds, case_list, {"air": until_air, "water": until_water},
            seeds_at=at, overrides=parse_overrides(sets), scheduler=scheduler, workers=workers,
            threads_per_worker=threads,
            progress=not quiet,
        )  # fmt: skip
        _score_and_figures(out, study)


def _score_and_figures(out: Path, study: dict) -> None:
    """The scorecard at every scale and the figures of the study (the paper's figures per scale,
    air and water side by side; the claims against scale)."""
    import grainfall.analysis.study as st

    table = st.study_scorecard(out)
    st.write_study_scorecard(table, out)
    typer.echo(st.format_study_scorecard(table))
    from grainfall.plotting_study import study_figures

    figs = study_figures(out)
    typer.echo(f"{len(figs)} figure files -> {out / 'figures'}")
