"""Shared fixtures: seeded random events and small helpers."""

from __future__ import annotations

import numpy as np
import pytest

from eventad.runtime.events import EVENT_DTYPE


def random_events(rng: np.random.Generator, n: int, width: int, height: int,
                  duration_us: int = 50_000, clustered: bool = True) -> np.ndarray:
    """Time-sorted events; clustered ones mimic moving edges (dense neighbourhoods)."""
    ev = np.empty(n, dtype=EVENT_DTYPE)
    if clustered:
        centres = rng.uniform([0, 0], [width, height], size=(max(1, n // 200), 2))
        c = centres[rng.integers(0, centres.shape[0], n)]
        xy = np.rint(c + rng.normal(0, 6, size=(n, 2)))
        ev["x"] = np.clip(xy[:, 0], 0, width - 1)
        ev["y"] = np.clip(xy[:, 1], 0, height - 1)
    else:
        ev["x"] = rng.integers(0, width, n)
        ev["y"] = rng.integers(0, height, n)
    ev["t"] = np.sort(rng.integers(0, duration_us, n))
    ev["p"] = rng.choice(np.array([-1, 1], dtype=np.int8), n)
    return ev


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
