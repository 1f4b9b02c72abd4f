"""``grainfall sweep SWEEP.toml``: seeds x parameter points on a Dask cluster (docs/sweep.md)."""

from __future__ import annotations

from pathlib import Path

import typer

from grainfall.commands._checks import check_input_file, read_error


def register(app: typer.Typer) -> None:
    """Add ``sweep`` to the CLI."""

    @app.command("sweep")
    def sweep_cmd(
        sweep_file: Path = typer.Argument(..., help="SWEEP.toml (see docs/sweep.md)"),
        scheduler: str | None = typer.Option(
            None, help="address of a running Dask scheduler, e.g. tcp://HOST:8786"
        ),
        workers: int | None = typer.Option(
            None, min=1, help="local cluster: worker processes (default from the cores)"
        ),
        threads_per_worker: int | None = typer.Option(
            None, min=1, help="Numba threads of each member (workers x threads <= cores)"
        ),
        out: Path | None = typer.Option(None, "--out", "-o", help="output root (overrides out)"),
        dry_run: bool = typer.Option(False, help="list the members and what would be done"),
        summary: bool = typer.Option(True, help="analyse and write the summary table afterwards"),
        quiet: bool = typer.Option(False, help="no progress bar"),
    ) -> None:
        """Run an ensemble / parameter sweep: every (point, seed) is a run directory."""
        from grainfall.sweep import Sweep, choose_layout

        check_input_file(sweep_file, "sweep file")
        try:
            sw = Sweep.from_toml(sweep_file, out=out)
        except (OSError, UnicodeDecodeError) as err:
            if isinstance(err, OSError) and err.filename not in (None, str(sweep_file)):
                raise  # another file (e.g. base.config): reported by grainfall.cli with its name
            raise read_error(sweep_file, "sweep file", err) from err
        members = sw.members()
        typer.echo(
            f"sweep {sw.name}: {len(sw.point_names())} points x {len(sw.seeds)} seeds = "
            f"{len(members)} members, until {sw.until:g} s, output {sw.out}"
        )
        if dry_run:
            plan = sw.plan()
            w = max(len(r["name"]) for r in plan)
            for r in plan:
                detail = f"  ({r['detail']})" if r["detail"] else ""
                typer.echo(f"  {r['name']:<{w}}  {r['state']:<8}{detail}".rstrip())
            counts: dict[str, int] = {}
            for r in plan:
                counts[r["state"]] = counts.get(r["state"], 0) + 1
            typer.echo("  " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items())))
            if not scheduler:
                nw, nt = choose_layout(len(members), workers, threads_per_worker)
                typer.echo(f"  local cluster: {nw} workers x {nt} Numba threads")
            return
        res = sw.run(
            scheduler=scheduler,
            workers=workers,
            threads_per_worker=threads_per_worker,
            summarize=summary,
            progress=not quiet,
        )
        typer.echo(str(res))
        if res.summary is not None:
            typer.echo(f"summary: {sw.out / 'summary.nc'}, {sw.out / 'summary.csv'}")
        if res.summary_error:
            typer.secho(f"summary failed: {res.summary_error}", fg="yellow", err=True)
        if res.failed:
            typer.secho(
                f"{len(res.failed)} member(s) failed (details in {sw.out / 'sweep.json'}); "
                "fix and run the sweep again: finished members are skipped",
                fg="red",
                err=True,
            )
            raise typer.Exit(1)
