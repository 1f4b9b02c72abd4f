"""The definition of a sweep (SWEEP.toml, docs/sweep.md) as a pydantic model, and the checks of
its parts.

:class:`SweepSpec` is the file's shape (like :class:`grainfall.config.Config`: frozen, unknown
keys forbidden). It is parsed from TOML or a dict with errors that name the key and the allowed
values (:class:`SweepError`). The checks that need the base configuration (that a swept key
names a config field) are :func:`check_grid` and :func:`check_points` with ``base``; the
:class:`~grainfall.sweep.Sweep` constructor runs them.

SI units: ``until`` [s].
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from grainfall.config import Config, ConfigError, load_config, preset

__all__ = [
    "SweepError",
    "SweepSpec",
    "BaseSpec",
    "TOP_KEYS",
    "BASE_KEYS",
    "flatten",
    "fmt_value",
    "check_key",
    "check_seeds",
    "check_until",
    "check_grid",
    "check_points",
    "read_toml",
]

#: the keys of a SWEEP.toml and of its [base] table
TOP_KEYS = ("base", "grid", "name", "out", "points", "seeds", "until")
BASE_KEYS = ("config", "preset", "set")


class SweepError(ConfigError):
    """A sweep definition that cannot be run; the message names the key."""


# =============================================================================================
# Helpers
# =============================================================================================
def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"friction": {"gamma_lambda": 1}}`` -> ``{"friction.gamma_lambda": 1}`` (TOML's bare
    dotted keys make nested tables; quoted dotted keys are kept as they are)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def fmt_value(v: Any) -> str:
    """A config value as written in a member's directory name (floats as ``repr``, booleans as
    ``true``/``false``, lists as ``[a,b]``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ",".join(fmt_value(x) for x in v) + "]"
    return str(v)


def _unknown(where: str, data: Mapping[str, Any], allowed: Sequence[str]) -> None:
    unknown = set(data) - set(allowed)
    if unknown:
        raise SweepError(
            f"{where}: unknown key(s) {', '.join(sorted(map(str, unknown)))} "
            f"(allowed: {', '.join(sorted(allowed))})"
        )


# =============================================================================================
# Checks (shared by SweepSpec and the Sweep constructor)
# =============================================================================================
def check_key(base: Config, key: str, where: str) -> None:
    """``key`` must name a value (not a section) of the configuration, and not ``run.seed``."""
    if not isinstance(key, str) or not key:
        raise SweepError(f"{where}: keys must be dotted config keys, got {key!r}")
    node: Any = base
    parts = key.split(".")
    for i, part in enumerate(parts):
        fields = type(node).model_fields if hasattr(type(node), "model_fields") else None
        if fields is None or part not in fields:
            known = ", ".join(sorted(fields)) if fields else "(not a section)"
            raise SweepError(
                f"{where}.{key}: unknown config key {'.'.join(parts[: i + 1])!r} "
                f"(allowed here: {known})"
            )
        node = getattr(node, part)
    if hasattr(type(node), "model_fields"):
        raise SweepError(f"{where}.{key}: is a section, not a value; name one of its keys")
    if key == "run.seed":
        raise SweepError(f"{where}.{key}: set the seeds with the top-level `seeds` list")


def check_seeds(seeds: Any) -> list[int]:
    """The seeds as a list: a count ``n`` is ``[1, ..., n]``; a list must hold distinct integers
    >= 0."""
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds < 1:
            raise SweepError(f"seeds: a count must be >= 1, got {seeds}")
        return list(range(1, seeds + 1))
    if isinstance(seeds, str | bytes) or not isinstance(seeds, Sequence) or not seeds:
        raise SweepError(f"seeds: expected a non-empty list of integers, got {seeds!r}")
    out = []
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int | np.integer) or s < 0:
            raise SweepError(f"seeds: each seed must be an integer >= 0, got {s!r}")
        out.append(int(s))
    if len(set(out)) != len(out):
        raise SweepError(f"seeds: duplicate seeds in {out}")
    return out


def check_until(until: Any) -> float:
    """``until`` [s] must be a positive, finite number."""
    if isinstance(until, bool) or not isinstance(until, int | float) or not until > 0:
        raise SweepError(f"until: must be a positive time in s, got {until!r}")
    if not math.isfinite(float(until)):
        raise SweepError(f"until: must be finite, got {until!r}")
    return float(until)


def check_grid(grid: Any, base: Config | None = None) -> dict[str, list[Any]]:
    """The grid as ``{dotted key: [values]}``: non-empty lists of distinct values; with ``base``
    every key must name a config value (:func:`check_key`)."""
    if not isinstance(grid, Mapping):
        raise SweepError(f"grid: expected a table of key = [values], got {grid!r}")
    out = {}
    for key, values in flatten(grid).items():
        if base is not None:
            check_key(base, key, "grid")
        if isinstance(values, str | bytes) or not isinstance(values, Sequence) or not values:
            raise SweepError(f"grid.{key}: expected a non-empty list of values, got {values!r}")
        vals = list(values)
        if len({json.dumps(v, default=str) for v in vals}) != len(vals):
            raise SweepError(f"grid.{key}: duplicate values in {vals}")
        out[key] = vals
    return out


def check_points(points: Any, base: Config | None = None,
                 grid: Sequence[str] = ()) -> list[dict[str, Any]]:  # fmt: skip
    """The explicit points as flat override tables; with ``base`` every key must name a config
    value, and no key may also be in ``grid``."""
    if isinstance(points, Mapping) or not isinstance(points, Sequence):
        raise SweepError("points: expected a list of tables ([[points]] in TOML)")
    out = []
    for i, p in enumerate(points):
        if not isinstance(p, Mapping):
            raise SweepError(f"points[{i}]: expected a table of overrides, got {p!r}")
        flat = flatten(p)
        for key in flat:
            if base is not None:
                check_key(base, key, f"points[{i}]")
            if key in grid:
                raise SweepError(f"points[{i}].{key}: also swept in [grid]; keep one")
        out.append(flat)
    return out


# =============================================================================================
# The model
# =============================================================================================
class _Spec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)


class BaseSpec(_Spec):
    """The ``[base]`` table: exactly one of ``preset`` (a preset name) and ``config`` (a path to
    a config TOML, relative to the sweep file), and ``set``, dotted-key overrides."""

    preset: str | None = None
    config: str | None = None
    overrides: dict[str, Any] = Field(default_factory=dict, alias="set")

    @model_validator(mode="before")
    @classmethod
    def _shape(cls, data: Any) -> Any:
        if isinstance(data, Mapping):
            _unknown("base", data, BASE_KEYS)
            if ("preset" in data) == ("config" in data):
                raise SweepError(
                    'base: give exactly one of preset = "air" and config = "path.toml"'
                )
        return data

    @field_validator("preset", mode="before")
    @classmethod
    def _preset(cls, v: Any) -> Any:
        if v is not None and not isinstance(v, str):
            raise SweepError(f"base.preset: expected a preset name, got {v!r}")
        return v

    @field_validator("config", mode="before")
    @classmethod
    def _config(cls, v: Any) -> Any:
        if v is not None and not isinstance(v, str):
            raise SweepError(f"base.config: expected a path, got {v!r}")
        return v

    @field_validator("overrides", mode="before")
    @classmethod
    def _overrides(cls, v: Any) -> Any:
        if not isinstance(v, Mapping):
            raise SweepError("base.set: expected a table of dotted-key overrides")
        return flatten(v)

    def resolve(self, root: str | Path = ".") -> Config:
        """The base configuration: the preset or the config file (relative to ``root``) with
        the ``set`` overrides (each key checked; a bad value is a :class:`SweepError` here)."""
        if self.preset is not None:
            cfg = preset(self.preset)
        else:
            cpath = Path(str(self.config))
            cfg = load_config(cpath if cpath.is_absolute() else Path(root) / cpath)
        if self.overrides:
            for key in self.overrides:
                check_key(cfg, key, "base.set")
            try:
                cfg = cfg.with_overrides(dict(self.overrides))
            except ConfigError as err:
                raise SweepError(f"base.set: {err}") from None
        return cfg


class SweepSpec(_Spec):
    """A SWEEP.toml: ``name``, ``[base]``, ``seeds`` (a list or a count), ``[grid]`` (dotted
    keys -> lists), ``[[points]]`` (override tables), ``until`` [s] (None: the base's) and
    ``out`` (the output root, relative to the file)."""

    name: str | None = None
    base: BaseSpec
    seeds: list[int] = Field(default_factory=lambda: [1])
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    points: list[dict[str, Any]] = Field(default_factory=list)
    until: float | None = None
    out: Path

    @model_validator(mode="before")
    @classmethod
    def _shape(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            raise SweepError(f"expected a table of {', '.join(TOP_KEYS)}, got {data!r}")
        _unknown("(sweep)", data, TOP_KEYS)
        return data

    @field_validator("name", mode="before")
    @classmethod
    def _name(cls, v: Any) -> Any:
        if v is not None and not isinstance(v, str):
            raise SweepError(f"name: expected a string, got {v!r}")
        return v

    @field_validator("base", mode="before")
    @classmethod
    def _base(cls, v: Any) -> Any:
        if not isinstance(v, Mapping | BaseSpec):
            raise SweepError('[base] is missing; give preset = "air" or config = "..."')
        return v

    @field_validator("seeds", mode="before")
    @classmethod
    def _seeds(cls, v: Any) -> list[int]:
        return check_seeds(v)

    @field_validator("grid", mode="before")
    @classmethod
    def _grid(cls, v: Any) -> dict[str, list[Any]]:
        if not isinstance(v, Mapping):
            raise SweepError("grid: expected a table ([grid] in TOML)")
        return check_grid(v)

    @field_validator("points", mode="before")
    @classmethod
    def _points(cls, v: Any) -> list[dict[str, Any]]:
        return check_points(v)

    @field_validator("until", mode="before")
    @classmethod
    def _until(cls, v: Any) -> float | None:
        return None if v is None else check_until(v)

    @field_validator("out", mode="before")
    @classmethod
    def _out(cls, v: Any) -> Any:
        if not isinstance(v, str | Path):
            raise SweepError(f"out: expected a path, got {v!r}")
        return v

    # parsing -----------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "sweep") -> SweepSpec:
        """Validate a parsed TOML table; the first problem is raised as a :class:`SweepError`
        that names the key (prefixed with ``source`` where the key alone would be unclear)."""
        try:
            return cls.model_validate(data)
        except ValidationError as err:
            raise _spec_error(err, source) from None

    @classmethod
    def from_toml(cls, path: str | Path) -> SweepSpec:
        """Read and validate a SWEEP.toml (:func:`read_toml`, then :meth:`from_dict`)."""
        return cls.from_dict(read_toml(path), source=str(path))

    def out_path(self, root: str | Path = ".") -> Path:
        """The output root: ``out`` relative to ``root`` (the sweep file's directory)."""
        return self.out if self.out.is_absolute() else Path(os.path.normpath(Path(root) / self.out))


def read_toml(path: str | Path) -> dict[str, Any]:
    """The table of a TOML file; a missing file or invalid TOML is a :class:`SweepError` (other
    ``OSError``/``UnicodeDecodeError`` pass through, for the CLI to report with the name)."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise SweepError(f"sweep file {p} does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise SweepError(f"sweep file {p} is not valid TOML: {err}") from None


def _spec_error(err: ValidationError, source: str) -> SweepError:
    e = err.errors()[0]
    exc = (e.get("ctx") or {}).get("error")
    loc = ".".join(str(p) for p in e["loc"])
    if isinstance(exc, SweepError):
        msg = str(exc)
        if msg.startswith(("(sweep):", "[base]")):
            msg = f"{source}: " + msg.removeprefix("(sweep): ")
        return SweepError(msg)
    if e["type"] == "missing" and loc == "base":
        return SweepError(f'{source}: [base] is missing; give preset = "air" or config = "..."')
    if e["type"] == "missing" and loc == "out":
        return SweepError(f'{source}: out is missing; give the output root, e.g. out = "runs/s"')
    got = e.get("input")
    return SweepError(f"{source}: {loc or '(sweep)'}: {e['msg']}; got {got!r}")
