"""Bundled presets: ``air.toml`` and ``water.toml`` (the paper's two experiments, SPEC §1)."""
