"""Shared fixtures: tiny configurations and hand-made grain states."""

from __future__ import annotations

import math

import numpy as np
import pytest

import grainfall
from grainfall.state import State


def make_state(pos, radius, density=2500.0, gap=1e-3, vel=None) -> State:
    """A State from positions (n,2) [m] and radii (n,) [m]."""
    pos = np.ascontiguousarray(np.asarray(pos, float))
    radius = np.ascontiguousarray(np.asarray(radius, float))
    n = radius.size
    vel = np.zeros((n, 2)) if vel is None else np.ascontiguousarray(np.asarray(vel, float))
    return State(
        pos=pos,
        vel=vel,
        radius=radius,
        mass=density * math.pi * radius**2 * gap,
        ids=np.arange(n, dtype=np.int64),
        layer=np.zeros(n, np.int16),
        tracer=np.zeros(n, bool),
    )


def dry_config(**over):
    """A small dry configuration (no fluid, no friction, no gravity unless overridden)."""
    base = {
        "fluid.model": "none",
        "friction.enabled": False,
        "time.gravity": 0.0,
        "contacts.stiffness": 100.0,
        "output.progress": False,
        "cell.scale": 0.1,
    }
    base.update(over)
    return grainfall.preset("air", **base)


@pytest.fixture
def tiny_air():
    """A tiny dry air-preset cell (a few hundred grains)."""
    return grainfall.preset(
        "air",
        **{"cell.scale": 0.05, "fluid.model": "none", "output.progress": False},
    )
