"""``grainfall run``, ``grainfall config`` and ``grainfall export``."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import typer

from grainfall.commands._checks import (
    check_input_file,
    check_run_dir,
    open_run_checked,
    positive,
    read_error,
    run_data,
)
from grainfall.errors import GrainfallError, RunDirectoryError, RunLockedError


def _check_out(out: Path) -> bool:
    """Refuse an ``--out`` that is a file; True if the directory is new or empty (so a run that
    fails while it is being set up, before any checkpoint, can be removed again)."""
    try:
        if not out.exists():
            return True
        if not out.is_dir():
            raise RunDirectoryError(f"--out {out}: is a file; give a new directory for the run")
        return not any(out.iterdir())
    except OSError as err:
        raise RunDirectoryError(f"--out {out}: cannot be used ({err.strerror or err})") from err


def _remove_new_run(out: Path) -> None:
    """Remove what a failed set-up wrote into a new (or empty) run directory."""
    if not out.is_dir():
        return
    for child in out.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child, ignore_errors=True)
        else:
            child.unlink(missing_ok=True)


def _load(config: Path | None, preset_name: str | None, scale: float | None, sets: list[str]):
    from grainfall.config import ConfigError, load_config, preset

    if config is not None and preset_name is not None:
        raise ConfigError("give either a CONFIG file or --preset, not both")
    if config is not None:
        check_input_file(config, "config file")
        try:
            cfg = load_config(config)
        except (OSError, UnicodeDecodeError) as err:
            raise read_error(config, "config file", err) from err
    else:
        cfg = preset(preset_name or "air")
    over = list(sets)
    if scale is not None:
        over.append(f"cell.scale={scale!r}")
    cfg = cfg.with_overrides(over) if over else cfg
    bad = _non_finite(cfg.to_dict())
    if bad:  # the schema lets these through, but config.toml cannot hold them
        raise ConfigError(
            "invalid configuration: "
            + "; ".join(f"{k}: must be a finite number; got {v!r}" for k, v in bad)
        )
    return cfg


def _non_finite(data: dict, prefix: str = "") -> list[tuple[str, float]]:
    """Dotted keys of the non-finite floats (inf, NaN) in a configuration's plain data."""
    out: list[tuple[str, float]] = []
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.extend(_non_finite(v, key + "."))
        elif isinstance(v, float) and not math.isfinite(v):
            out.append((key, v))
    return out


def register(app: typer.Typer) -> None:
    """Add ``run``, ``config`` and ``export`` to the CLI."""

    @app.command("run")
    def run_cmd(
        config: Path | None = typer.Argument(None, help="TOML configuration file"),
        preset: str | None = typer.Option(None, "--preset", "-p", help="air or water"),
        scale: float | None = typer.Option(None, help="cell.scale: shrink width and height"),
        until: float | None = typer.Option(
            None, callback=positive, help="simulated time to reach [s]"
        ),
        out: Path | None = typer.Option(None, "--out", "-o", help="run directory"),
        sets: list[str] = typer.Option([], "--set", "-s", help="override, e.g. run.seed=3"),
        resume: Path | None = typer.Option(None, help="continue this run directory"),
        threads: int | None = typer.Option(None, min=0, help="Numba threads (run.threads)"),
        backend: str | None = typer.Option(None, help="cpu or cuda (run.backend)"),
        quiet: bool = typer.Option(False, help="no progress bar"),
    ) -> None:
        """Run a simulation (deposition, flip, fall) into a run directory."""
        from grainfall.simulation import Simulation

        if resume is not None:
            try:
                check_run_dir(resume)
            except RunDirectoryError as err:
                raise RunDirectoryError(f"--resume {err}") from None
            sim = Simulation.resume(resume, progress=not quiet)
            if threads:
                from grainfall import parallel

                sim.threads = parallel.set_threads(threads)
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
            typer.echo(
                f"grainfall: {cfg.name}, {cfg.width * 1e3:.3g} x {cfg.height * 1e3:.3g} mm, "
                f"output {out}"
            )
            created = not out.exists()
            fresh = _check_out(out)
            try:
                sim = Simulation(cfg, out=out, progress=not quiet)
            except GrainfallError as err:
                # refused during the set-up (before any checkpoint): nothing to resume; a lock
                # means that another process owns the directory now
                if fresh and not isinstance(err, RunLockedError):
                    _remove_new_run(out)
                    if created:
                        out.rmdir()
                raise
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
        # a blow-up (BlowUpError) is reported by grainfall.cli: one line, exit status 3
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
            raise typer.BadParameter(f"{format!r}: allowed: vtk", param_hint="--format")
        open_run_checked(run)
        with run_data(run, "exporting"):
            files = export_vtk(run, out)
        typer.echo(f"wrote {len(files)} files; open {files[-1].parent / 'grains.pvd'} in ParaView")
