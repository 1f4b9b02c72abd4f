"""``grainfall run``, ``grainfall config`` and ``grainfall export``."""

from __future__ import annotations

from pathlib import Path

import typer


def _load(config: Path | None, preset_name: str | None, scale: float | None, sets: list[str]):
    from grainfall.config import ConfigError, load_config, preset

    if config is not None and preset_name is not None:
        raise ConfigError("give either a CONFIG file or --preset, not both")
    if config is not None:
        cfg = load_config(config)
    else:
        cfg = preset(preset_name or "air")
    over = list(sets)
    if scale is not None:
        over.append(f"cell.scale={scale!r}")
    return cfg.with_overrides(over) if over else cfg


def register(app: typer.Typer) -> None:
    """Add ``run``, ``config`` and ``export`` to the CLI."""

    @app.command("run")
    def run_cmd(
        config: Path | None = typer.Argument(None, help="TOML configuration file"),
        preset: str | None = typer.Option(None, "--preset", "-p", help="air or water"),
        scale: float | None = typer.Option(None, help="cell.scale: shrink width and height"),
        until: float | None = typer.Option(None, help="simulated time to reach [s]"),
        out: Path | None = typer.Option(None, "--out", "-o", help="run directory"),
        sets: list[str] = typer.Option([], "--set", "-s", help="override, e.g. run.seed=3"),
        resume: Path | None = typer.Option(None, help="continue this run directory"),
        threads: int | None = typer.Option(None, help="Numba threads (run.threads)"),
        backend: str | None = typer.Option(None, help="cpu or cuda (run.backend)"),
        quiet: bool = typer.Option(False, help="no progress bar"),
    ) -> None:
        """Run a simulation (deposition, flip, fall) into a run directory."""
        from grainfall.simulation import BlowUpError, Simulation

        try:
            if resume is not None:
                sim = Simulation.resume(resume, progress=not quiet)
                if threads:
                    import numba

                    numba.set_num_threads(threads)
                path = sim.run(until=until)
            else:
                if threads is not None:
                    sets = [*sets, f"run.threads={threads}"]
                if backend is not None:
                    sets = [*sets, f'run.backend="{backend}"']
                if until is not None:  # recorded in config.toml, so --resume knows the target
                    sets = [*sets, f"time.until={until!r}"]
                cfg = _load(config, preset, scale, sets)
                if out is None:
                    out = Path("runs") / f"{cfg.name}-s{cfg.run.seed}"
                typer.echo(f"grainfall: {cfg.name}, {cfg.width * 1e3:.3g} x "
                           f"{cfg.height * 1e3:.3g} mm, output {out}")  # fmt: skip
                sim = Simulation(cfg, out=out, progress=not quiet)
                typer.echo(
                    f"  {sim.state.n} grains, dt = {sim.dt:.3g} s, k = {sim.k:.3g} N/m, "
                    f"fluid every {sim.n_tau or '-'} steps at most"
                )
                pk = getattr(sim, "packing", None)
                if pk is not None:
                    typer.echo(
                        f"  packing: rho_s2D = {pk.rho_s2d_bulk:.3f}, |psi6| = {pk.psi6_mean:.3f}, "
                        f"fill {pk.fill_fraction:.3f} (target {cfg.cell.fill_fraction}), "
                        f"surface roughness {pk.surface_roughness_d:.2f} d"
                    )
                path = sim.run(until=until)
        except BlowUpError as err:
            typer.secho(f"error: the run blew up: {err}", fg="red", err=True)
            raise typer.Exit(3) from None
        typer.echo(f"finished: {path}  ({sim.last_rate:.3g} grain-steps/s)")

    @app.command("config")
    def config_cmd(
        config: Path | None = typer.Argument(None, help="TOML configuration file"),
        preset: str | None = typer.Option(None, "--preset", "-p"),
        scale: float | None = typer.Option(None),
        sets: list[str] = typer.Option([], "--set", "-s"),
        show: bool = typer.Option(True, help="print the resolved configuration"),
    ) -> None:
        """Validate a configuration and print it with every default resolved."""
        cfg = _load(config, preset, scale, sets)
        if show:
            typer.echo(cfg.to_toml())

    @app.command("export")
    def export_cmd(
        run: Path = typer.Argument(..., help="run directory"),
        format: str = typer.Option("vtk", "--format", help="vtk (ParaView .vtu series)"),
        out: Path | None = typer.Option(None, help="output folder (default RUN/vtk)"),
    ) -> None:
        """Export snapshots for ParaView: grains as points, the fluid grid as cells."""
        from grainfall.io.vtk import export_vtk

        if format != "vtk":
            raise typer.BadParameter(f"--format {format!r}: allowed: vtk")
        files = export_vtk(run, out)
        typer.echo(f"wrote {len(files)} files; open {files[-1].parent / 'grains.pvd'} in ParaView")
