"""grainfall: the granular Rayleigh-Taylor instability in a Hele-Shaw cell.

Niebling, Flekkøy, Måløy & Toussaint, "Mixing of a granular layer falling through a fluid",
Phys. Rev. E 82, 011301 (2010).
"""

from __future__ import annotations

from grainfall._version import __version__
from grainfall.config import Config, ConfigError, load_config, preset

__all__ = [
    "Config",
    "ConfigError",
    "load_config",
    "preset",
    "Simulation",
    "open_run",
    "open_dataset",
    "open_experiment",
    "__version__",
]


def __getattr__(name: str):
    # Lazy imports keep `import grainfall` light (no Numba compilation on import).
    if name == "Simulation":
        from grainfall.simulation import Simulation

        return Simulation
    if name == "open_run":
        from grainfall.io.rundir import open_run

        return open_run
    if name in ("open_dataset", "open_experiment"):
        from grainfall.io import experiment

        return getattr(experiment, name)
    raise AttributeError(name)
