"""Typed, validated configuration (TOML in, TOML out).

Every quantity is in SI units. Unknown keys and out-of-range values are errors that name the
key and the allowed range. Defaults live here; the presets in ``grainfall/presets`` only set the
paper's values for the two standard cases (Niebling et al. 2010, Sec. II and III, SPEC §1).

The resolved configuration (every default written out) is stored in each run directory as
``config.toml``.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from grainfall.errors import ConfigError

__all__ = [
    "Config",
    "ConfigError",
    "load_config",
    "preset",
    "preset_names",
    "parse_overrides",
    "dump_toml",
    "apply_overrides",
]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class CellConfig(_Section):
    """The Hele-Shaw cell. Width and height are multiplied by ``scale``; grain size is not."""

    width: float = Field(0.05, gt=0.0, le=10.0, description="cell width W at scale 1 [m]")
    height: float = Field(0.08, gt=0.0, le=10.0, description="cell height H at scale 1 [m]")
    gap: float = Field(1e-3, gt=0.0, le=0.1, description="plate spacing h [m]")
    scale: float = Field(1.0, gt=0.0, le=10.0, description="factor on width and height [-]")
    fill_fraction: float = Field(
        0.75, gt=0.05, lt=0.98, description="fraction of the height filled by the packing [-]"
    )


class GrainConfig(_Section):
    """Grains: disks of the plate spacing's height (cylinders, Sec. III A)."""

    diameter: float = Field(140e-6, gt=0.0, le=0.01, description="mean grain diameter 2a [m]")
    polydispersity: float = Field(
        0.1,
        ge=0.0,
        lt=0.5,
        description="relative diameter spread: half-width ('uniform') or standard deviation "
        "('normal', truncated at 2 sigma) [-]",
    )
    size_distribution: Literal["uniform", "normal"] = Field(
        "normal", description="reading of '140 um +- 10 %' (docs/model.md, Initial state)"
    )
    density: float = Field(1050.0, gt=0.0, le=30000.0, description="grain density rho_m [kg/m^3]")
    count: int | None = Field(
        None, gt=0, le=50_000_000, description="number of grains; default fills fill_fraction"
    )
    layers: int = Field(6, ge=1, le=1000, description="number of horizontal colour layers [-]")

    def diameter_range(self) -> tuple[float, float]:
        """Smallest and largest grain diameter [m]."""
        p = self.polydispersity * (2.0 if self.size_distribution == "normal" else 1.0)
        return self.diameter * (1.0 - p), self.diameter * (1.0 + p)

    def mean_square_diameter(self) -> float:
        """``<d^2>`` of the distribution [m^2] (the truncated normal's variance is ~0.774 s^2)."""
        p = self.polydispersity
        var = p * p / 3.0 if self.size_distribution == "uniform" else 0.7737 * p * p
        return self.diameter**2 * (1.0 + var)

    tracer_fraction: float = Field(0.1, ge=0.0, le=1.0, description="fraction of dark tracers [-]")


class ContactConfig(_Section):
    """Linear spring (Eq. 26) and normal dashpot (Eq. 31) contacts, grain-grain and grain-wall."""

    stiffness: float | None = Field(
        None, gt=0.0, description="spring constant k [N/m]; default from target_overlap"
    )
    target_overlap: float = Field(
        0.01,
        gt=0.0,
        le=0.2,
        description="largest overlap under the full column's weight, relative to a [-]",
    )
    restitution: float = Field(0.55, gt=0.0, le=1.0, description="normal restitution e [-]")
    max_overlap: float = Field(
        0.5, gt=0.0, le=1.0, description="overlap/a that stops the run as a blow-up [-]"
    )
    grain_friction: float = Field(
        0.0,
        ge=0.0,
        le=10.0,
        description="Coulomb coefficient mu of a tangential friction between grains, with "
        "rotation (an option beyond the paper's frictionless grains; docs/model.md) [-]",
    )
    wall_friction: float = Field(
        0.0, ge=0.0, le=10.0, description="the same at the side, bottom and top walls [-]"
    )
    tangential_stiffness: float = Field(
        2.0 / 7.0,
        gt=0.0,
        le=1.0,
        description="tangential spring k_t / k [-] (<= 1: with rotation a disk's tangential "
        "period is pi sqrt(m*/(3 k_t)), and the time step follows the normal one)",
    )


class FrictionConfig(_Section):
    """Coulomb friction with the two plates (Eqs. 27-30)."""

    enabled: bool = Field(True, description="plate friction on (off: no F_gamma)")
    gamma_lambda: float = Field(0.042, ge=0.0, le=10.0, description="gamma*lambda of Eq. (30) [-]")


class FluidForces(_Section):
    """Switches for the fluid terms of Eq. (25) (the paper's Fig. 7 compares runs without them)."""

    pressure: bool = Field(True, description="the pressure-gradient force -grad P / rho_n")
    plate_stress: bool = Field(True, description="the fluid-plate stress term sigma_t S_a / rho_s")
    added_mass: bool = Field(True, description="the added fluid mass rho_f phi / rho_n")
    buoyancy: bool = Field(
        True, description="weight with buoyancy, (rho_m - rho_f) V_a g (off: rho_m V_a g)"
    )


class FluidConfig(_Section):
    """The interstitial fluid and its Darcy description (Sec. III A)."""

    model: Literal["none", "gas", "liquid"] = Field("gas", description="fluid equation")
    density: float = Field(1.2, ge=0.0, le=30000.0, description="fluid density rho_f [kg/m^3]")
    viscosity: float = Field(1.8e-5, gt=0.0, le=1e3, description="viscosity mu [Pa s]")
    pressure0: float = Field(1.013e5, gt=0.0, le=1e9, description="initial gas pressure P0 [Pa]")
    carman_kozeny_K: float = Field(5.0, gt=0.0, le=100.0, description="K of Eq. (9) [-]")
    rho_s_cutoff: float = Field(
        0.15, gt=0.0, lt=1.0, description="lower bound of rho_s in kappa, Eq. (9) [-]"
    )
    cell_diameters: float = Field(
        2.5, ge=1.0, le=20.0, description="fluid grid spacing in mean grain diameters [-]"
    )
    coupling_interval: int = Field(
        0, ge=0, le=100000, description="grain steps per fluid solve; 0 = from stability [-]"
    )
    travel_fraction: float = Field(
        0.1,
        ge=0.0,
        le=1.0,
        description="largest grain travel between fluid updates, in fluid cells; 0 = no bound [-]",
    )
    coupling_safety: float | None = Field(
        None,
        gt=0.0,
        le=1.0,
        description="coupling interval / grain response time to the fluid; default 0.25 for "
        "the gas, 1.0 for the liquid [-]",
    )
    tolerance: float = Field(
        1e-6, gt=0.0, lt=1e-1, description="relative residual of the pressure solve [-]"
    )
    plate_stress_share: Literal["paper", "momentum"] = Field(
        "paper",
        description="plate-stress term of Eq. (25): 'paper' = sigma_t S_a / rho_s as printed "
        "(3D rho_s); 'momentum' = sigma_t S_a / rho_s2d, the pressure force's volume share",
    )
    forces: FluidForces = Field(default_factory=FluidForces)

    def safety(self) -> float:
        """``coupling_safety``, or its default for the model: 0.25 for the gas (the grains are
        never at terminal velocity in air, and holding the force for a whole response time lags
        them, docs/fluid.md), 1.0 for the liquid (the largest interval without overshoot)."""
        if self.coupling_safety is not None:
            return float(self.coupling_safety)
        return 0.25 if self.model == "gas" else 1.0


class TimeConfig(_Section):
    """Time stepping (velocity Verlet)."""

    dt: float | None = Field(None, gt=0.0, le=1.0, description="grain time step [s]")
    safety: float = Field(
        0.05, gt=0.0, le=0.3, description="dt as a fraction of the binary contact time [-]"
    )
    until: float = Field(0.5, gt=0.0, le=1e4, description="simulated time to reach [s]")
    gravity: float = Field(
        9.81, ge=0.0, le=1000.0, description="gravitational acceleration [m/s^2]"
    )


class DepositionConfig(_Section):
    """The dry deposition against the top wall that makes the initial packing (docs/model.md).

    Grains are placed at random (random sequential addition, radii shrunk), grown to size under
    gravity towards the top wall, settled with viscous damping, levelled to ``cell.fill_fraction``
    and settled again; the packing is then flipped.
    """

    damping: float = Field(
        0.01, ge=0.0, le=10.0, description="settling: viscous damping rate x contact time [-]"
    )
    rain_damping: float = Field(
        0.001,
        ge=0.0,
        le=10.0,
        description="growth and fall to the wall: viscous damping rate x contact time [-]",
    )
    max_time: float = Field(1.0, gt=0.0, le=100.0, description="deposition time limit [s]")
    settle_velocity: float = Field(
        5e-4, gt=0.0, le=1.0, description="deposition ends when the rms speed is below this [m/s]"
    )
    initial_fraction: float = Field(
        0.45,
        gt=0.05,
        le=0.54,
        description="area fraction of the random placement, below random sequential "
        "addition's jamming limit 0.547 [-]",
    )
    growth_time: float = Field(
        200.0, gt=0.0, le=1e5, description="time to grow the radii to size, in contact times [-]"
    )
    overfill: float = Field(
        0.04,
        ge=0.0,
        le=0.5,
        description="extra grains deposited and then removed by the levelling, relative [-]",
    )
    level: bool = Field(
        True, description="level the free surface to cell.fill_fraction by removing grains"
    )
    gamma_lambda: float = Field(
        1.5,
        ge=0.0,
        le=100.0,
        description="plate friction gamma*lambda during the deposition, a stand-in for the "
        "friction between grains that makes the experiment's packing loose [-]",
    )
    compaction: bool = Field(
        False,
        description="end with a frictionless settling, so the contacts carry the packing's "
        "weight (docs/model.md: the top section)",
    )


class FlipConfig(_Section):
    """The flip that starts the fall (SPEC §2: instant by default; docs/model.md, "The top
    section")."""

    duration: float = Field(
        0.0,
        ge=0.0,
        le=10.0,
        description="time to turn the cell upside down [s]; 0 = the instant flip (the "
        "experiment: about 0.2 s)",
    )
    through: Literal["+x", "-x"] = Field(
        "+x", description="side the gravity passes through while the cell turns"
    )
    gravity_updates: int = Field(
        100, ge=2, le=100000, description="steps of the gravity direction during the turn [-]"
    )


class OutputConfig(_Section):
    """What the writers write and when (simulated time for snapshots, wall time for checkpoints)."""

    snapshot_interval: float = Field(0.05, gt=0.0, le=1e4, description="snapshot interval [s]")
    checkpoint_wall: float = Field(
        60.0, gt=0.0, le=1e5, description="wall-clock seconds between checkpoints [s]"
    )
    pair_interval: float | None = Field(
        None,
        gt=0.0,
        le=10.0,
        description="also snapshot this long after each snapshot (a camera frame pair) [s]",
    )
    fluid: bool = Field(True, description="write the fluid fields (fluid.zarr)")
    fluid_force: bool = Field(
        True, description="write the grains' fluid force and grad P (fx_fluid ... dpdy)"
    )
    progress: bool = Field(True, description="show the progress bar")


class StopConfig(_Section):
    """The events of the fall and the end of a run at the end of the fall (docs/reproduction.md).

    Events, from t = 0 at the flip: the **first impact** is the first time a falling grain (one
    not resting on the bottom at the flip) comes within ``impact_gap`` mean radii of the bottom
    wall; the **end of the fall** is the first check after the first impact at which fewer than
    ``rest_fraction`` of the grains move faster than ``rest_speed``. Both are recorded in
    meta.json (``event_first_impact``, ``event_end_of_fall`` [s]); with ``at_rest`` the run stops
    at the end of the fall, with ``at_impact`` at the first impact (``stop_reason`` in meta.json;
    the early-time studies of docs/validation.md), else at ``time.until``.
    """

    at_rest: bool = Field(False, description="stop the run at the detected end of the fall")
    at_impact: bool = Field(
        False, description="stop the run at the first impact (early-time studies)"
    )
    rest_speed: float = Field(
        2e-3, gt=0.0, le=10.0, description="a grain faster than this moves [m/s]"
    )
    rest_fraction: float = Field(
        0.01, gt=0.0, lt=1.0, description="the fall has ended when fewer grains move [-]"
    )
    impact_gap: float = Field(
        0.1, ge=0.0, le=10.0, description="first impact: gap to the bottom wall / mean radius [-]"
    )
    check_interval: float | None = Field(
        None, gt=0.0, le=1e4,
        description="simulated time between event checks [s] (default output.snapshot_interval)",
    )  # fmt: skip


class RunConfig(_Section):
    """Everything else about one run."""

    seed: int = Field(1, ge=0, le=2**63 - 1, description="random seed of the packing")
    backend: Literal["cpu", "cuda"] = Field("cpu", description="grain engine (docs/gpu.md)")
    threads: int = Field(0, ge=0, le=4096, description="Numba threads; 0 = all cores")
    neighbour_skin: float = Field(
        0.3, gt=0.0, le=2.0, description="neighbour-list skin relative to the mean diameter [-]"
    )
    reorder_interval: int = Field(
        50, ge=0, le=100000, description="neighbour rebuilds between spatial re-sorts; 0 = never"
    )
    device_fluid: bool = Field(
        True,
        description="with backend 'cuda': the fluid update on the device (false: on the host, "
        "bitwise the CPU's)",
    )


class Config(_Section):
    """The full configuration of a grainfall run."""

    name: str = Field("grainfall", description="a name for the run")
    cell: CellConfig = Field(default_factory=CellConfig)
    grains: GrainConfig = Field(default_factory=GrainConfig)
    contacts: ContactConfig = Field(default_factory=ContactConfig)
    friction: FrictionConfig = Field(default_factory=FrictionConfig)
    fluid: FluidConfig = Field(default_factory=FluidConfig)
    time: TimeConfig = Field(default_factory=TimeConfig)
    deposition: DepositionConfig = Field(default_factory=DepositionConfig)
    flip: FlipConfig = Field(default_factory=FlipConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)
    stop: StopConfig = Field(default_factory=StopConfig)
    run: RunConfig = Field(default_factory=RunConfig)

    @model_validator(mode="after")
    def _check_geometry(self) -> Config:
        w, h = self.width, self.height
        d = self.grains.diameter_range()[1]
        if w < 4 * d or h < 4 * d:
            raise ValueError(
                f"cell.width*cell.scale = {w:.3g} m and cell.height*cell.scale = {h:.3g} m must "
                f"each hold at least 4 of the largest grains (diameter {d:.3g} m); "
                "raise cell.scale or lower grains.diameter"
            )
        if self.run.backend == "cuda" and tangential_friction(self):
            raise ValueError(
                "contacts.grain_friction and contacts.wall_friction run on the CPU only: use "
                "run.backend = 'cpu' with them (allowed with 'cuda': 0)"
            )
        return self

    # Derived geometry ------------------------------------------------------------------------
    @property
    def width(self) -> float:
        """Cell width after scaling [m]."""
        return self.cell.width * self.cell.scale

    @property
    def height(self) -> float:
        """Cell height after scaling [m]."""
        return self.cell.height * self.cell.scale

    @property
    def mean_radius(self) -> float:
        """Mean grain radius a [m]."""
        return 0.5 * self.grains.diameter

    def to_dict(self) -> dict[str, Any]:
        """The resolved configuration as plain data (``None`` entries dropped, as in TOML)."""
        return _drop_none(self.model_dump(mode="python"))

    def to_toml(self) -> str:
        """The resolved configuration as TOML text."""
        return dump_toml(self.to_dict())

    def with_overrides(self, overrides: dict[str, Any] | list[str]) -> Config:
        """A copy with dotted-key overrides applied (``{"friction.gamma_lambda": 0.07}``)."""
        return apply_overrides(self, overrides)


def _drop_none(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _drop_none(v) for k, v in d.items() if v is not None}
    return d


def _format_error(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "(config)"
        msg = e["msg"]
        ctx = e.get("ctx") or {}
        bounds = []
        for name, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            if name in ctx:
                bounds.append(f"{sym} {ctx[name]}")
        if e["type"] == "extra_forbidden":
            msg = "unknown key (check the spelling; see `grainfall config --show` for all keys)"
        if bounds:
            msg += f" (allowed: {' and '.join(bounds)})"
        got = e.get("input")
        if e["type"] != "extra_forbidden" and not isinstance(got, dict):
            msg += f"; got {got!r}"
        lines.append(f"  {key}: {msg}")
    return "invalid configuration:\n" + "\n".join(lines)


def _validate(data: dict[str, Any]) -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_error(err)) from None


def _deep_update(base: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_update(out[k], v)
        else:
            out[k] = v
    return out


def preset_names() -> list[str]:
    """Names of the bundled presets (``air``, ``water``)."""
    files = resources.files("grainfall.presets").iterdir()
    return sorted(p.name[:-5] for p in files if p.name.endswith(".toml"))


def _preset_dict(name: str) -> dict[str, Any]:
    names = preset_names()
    if name not in names:
        raise ConfigError(f"preset: unknown preset {name!r} (allowed: {', '.join(names)})")
    text = resources.files("grainfall.presets").joinpath(f"{name}.toml").read_text()
    return tomllib.loads(text)


def preset(name: str, /, **overrides: Any) -> Config:
    """A bundled preset (``"air"`` or ``"water"``), with optional dotted-key overrides.

    Example: ``preset("water", **{"cell.scale": 0.1})``.
    """
    cfg = _validate(_preset_dict(name))
    return apply_overrides(cfg, overrides) if overrides else cfg


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML configuration file.

    A top-level ``preset = "air"`` key starts from that preset and applies the file on top.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {p} does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"config file {p} is not valid TOML: {err}") from None
    base = data.pop("preset", None)
    if base is not None:
        data = _deep_update(_preset_dict(str(base)), data)
    return _validate(data)


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare string


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``"key=value"`` strings (``--set``) as ``{key: value}``, values parsed as TOML."""
    pairs: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(
                f"--set {item!r}: expected key=value, e.g. friction.gamma_lambda=0.07"
            )
        k, v = item.split("=", 1)
        pairs[k.strip()] = _parse_value(v.strip())
    return pairs


def apply_overrides(cfg: Config, overrides: dict[str, Any] | list[str]) -> Config:
    """Apply dotted-key overrides; a list holds ``"key=value"`` strings (values parsed as TOML)."""
    if isinstance(overrides, list):
        overrides = parse_overrides(overrides)
    data = cfg.to_dict()
    for key, value in overrides.items():
        parts = key.split(".")
        node = data
        for p in parts[:-1]:
            if not isinstance(node.get(p, {}), dict):
                raise ConfigError(f"{key}: {p} is not a section")
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return _validate(data)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v) or math.isnan(v):
            raise ConfigError(f"cannot write non-finite value {v} to TOML")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(data: dict[str, Any]) -> str:
    """Minimal TOML writer for nested dicts of scalars and lists."""
    out: list[str] = []

    def emit(d: dict[str, Any], prefix: str) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix and scalars:
            out.append(f"[{prefix}]")
        for k, v in scalars.items():
            out.append(f"{k} = {_toml_value(v)}")
        if scalars:
            out.append("")
        for k, v in tables.items():
            emit(v, f"{prefix}.{k}" if prefix else k)

    emit(data, "")
    return "\n".join(out).rstrip() + "\n"


def tangential_friction(cfg: Config) -> bool:
    """True when the run has the tangential-friction option on (``contacts.grain_friction`` or
    ``contacts.wall_friction`` above zero): rotation and contact springs are stepped."""
    return cfg.contacts.grain_friction > 0.0 or cfg.contacts.wall_friction > 0.0
