"""The ``grainfall`` command line (typer).

Sub-commands live in ``grainfall/commands/*.py``; each module exposes ``register(app)`` and is
discovered here, so features can be added without touching this file.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

import typer

import grainfall.commands as _commands

app = typer.Typer(
    name="grainfall",
    help="Granular Rayleigh-Taylor instability: simulate, analyse, CIV, reproduce.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register_all() -> None:
    for mod in sorted(pkgutil.iter_modules(_commands.__path__), key=lambda m: m.name):
        if mod.name.startswith("_"):
            continue
        module = importlib.import_module(f"grainfall.commands.{mod.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(app)


_register_all()


def main() -> None:
    """Console-script entry point."""
    from grainfall.config import ConfigError

    try:
        app()
    except ConfigError as err:
        typer.secho(f"error: {err}", fg="red", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
