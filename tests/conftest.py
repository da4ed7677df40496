"""Shared fixtures: seeded random events and small helpers."""

from __future__ import annotations

import numpy as np
import pytest

from eventad.runtime.core.events import EVENT_DTYPE


def random_events(
    rng: np.random.Generator,
    n: int,
    width: int,
    height: int,
    duration_us: int = 50_000,
    clustered: bool = True,
) -> np.ndarray:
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


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory):
    """A tiny-config bundle exported from seeded random init (shared by the session)."""
    from eventad.export.exporter import export_bundle
    from eventad.runtime.core.config import load_config

    out = tmp_path_factory.mktemp("bundles") / "tiny"
    export_bundle(load_config("tiny"), out, seed=0)
    return out


def synthetic_clip(width: int = 320, height: int = 240, n_frames: int = 6, seed: int = 0):
    """An in-memory clip: textured moving rectangles as frames, clustered events, three tracks."""
    from eventad.runtime.io.run_inputs import ArrayClip

    rng = np.random.default_rng(seed)
    times = (np.arange(1, n_frames + 1) * 50_000).astype(np.int64)
    events = random_events(rng, 3000 * n_frames, width, height, duration_us=int(times[-1]))
    frames = []
    boxes = {}
    for i in range(n_frames):
        img = np.full((height, width, 3), 90, np.uint8)
        img[: height // 2] = 160
        ids, bx = [], []
        for k in range(3):
            x = int(30 + 80 * k + 6 * i)
            y = int(110 + 10 * k)
            img[y : y + 40, x : x + 30] = rng.integers(0, 255, (40, 30, 3), dtype=np.uint8)
            ids.append(k + 1)
            bx.append([x, y, 30, 40])
        frames.append(img)
        boxes[i] = (np.array(ids), np.array(bx, np.float32))
    clip = ArrayClip(width, height, events, times, None, boxes)
    clip.frame = lambda i: frames[i]  # type: ignore[method-assign]
    return clip
