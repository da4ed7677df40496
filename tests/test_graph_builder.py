"""The vectorised event graph builder against a brute-force reading of its definition."""

from __future__ import annotations

import numpy as np
import pytest

from eventad.runtime.graph import GraphParams, build_event_graph


def brute_force_graph(x, y, t, p: GraphParams):
    """Per event, scan older events newest first; keep those in the square, the gate and the FIFO."""
    src, dst = [], []
    for i in range(len(x)):
        src.append(i)
        dst.append(i)
        found = 0
        for j in range(i - 1, -1, -1):
            if found >= p.max_neighbors - 1:
                break
            if abs(int(x[j]) - int(x[i])) > p.radius_px or abs(int(y[j]) - int(y[i])) > p.radius_px:
                continue
            if t[i] - t[j] > p.time_gate_us:
                continue
            later_same_pixel = np.sum((x[j + 1 : i] == x[j]) & (y[j + 1 : i] == y[j]))
            if later_same_pixel >= p.fifo_depth:  # pushed out of the pixel's FIFO
                continue
            src.append(j)
            dst.append(i)
            found += 1
    return np.array(src), np.array(dst)


@pytest.mark.parametrize("seed", range(12))
def test_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 300))
    w, h = 24, 18
    x = rng.integers(0, w, n)
    y = rng.integers(0, h, n)
    t = np.sort(rng.integers(0, 20_000, n))
    p = GraphParams(
        w,
        h,
        int(rng.integers(1, 4)),
        int(rng.integers(500, 12_000)),
        int(rng.integers(2, 17)),
        int(rng.integers(1, 6)),
    )
    src, dst = build_event_graph(x, y, t, p)
    bsrc, bdst = brute_force_graph(x, y, t, p)
    np.testing.assert_array_equal(src, bsrc)
    np.testing.assert_array_equal(dst, bdst)


def test_properties_on_dense_stream(rng):
    w, h = 64, 48
    n = 3000
    x = rng.integers(0, w, n)
    y = rng.integers(0, h, n)
    t = np.sort(rng.integers(0, 30_000, n))
    p = GraphParams(w, h, 4, 10_000, 16, 128)
    src, dst = build_event_graph(x, y, t, p)
    assert np.all(src <= dst)  # older -> newer
    deg = np.bincount(dst, minlength=n)
    assert deg.max() == 16 and deg.min() >= 1  # capped, self edge always present
    assert np.all(np.abs(x[src] - x[dst]) <= 4) and np.all(np.abs(y[src] - y[dst]) <= 4)
    assert np.all(t[dst] - t[src] <= 10_000)
    assert np.all(np.diff(dst) >= 0)


def test_empty_and_single():
    p = GraphParams(10, 10, 2, 1000)
    s, d = build_event_graph(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int), p)
    assert s.size == 0 and d.size == 0
    s, d = build_event_graph(np.array([3]), np.array([4]), np.array([7]), p)
    assert s.tolist() == [0] and d.tolist() == [0]
