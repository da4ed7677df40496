"""The event graph builder against a brute-force reading of DAGr's kernel (plain Python loops)."""

from __future__ import annotations

import numpy as np
import pytest

from eventad.runtime.core.errors import InputError
from eventad.runtime.graph.event_graph import GraphParams, build_event_graph, spiral_offsets


def spiral_walk(r: int) -> list[tuple[int, int]]:
    """The square spiral as unit steps: +x 1, +y 1, -x 2, -y 2, +x 3, +y 3, ...; (2r+1)^2 points."""
    pts = [(0, 0)]
    x = y = 0
    steps = 1
    dirs = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    d = 0
    while len(pts) < (2 * r + 1) ** 2:
        for _ in range(2):  # two legs per step length
            for _ in range(steps):
                x, y = x + dirs[d][0], y + dirs[d][1]
                pts.append((x, y))
            d = (d + 1) % 4
        steps += 1
    return pts[: (2 * r + 1) ** 2]


def reference_graph(x, y, t, p: GraphParams, causal: bool = False):
    """Edges as lists: the published kernel (causal=False) or causal insertion (causal=True).

    Per pixel the queue holds, newest first, its ``fifo_depth`` newest events of the whole
    window (batch) or of the events before i (causal). Event i: self edge, then spiral pixels,
    each queue newest first: skip j >= i, skip dt > gate, stop at max_neighbors edges.
    """
    n = len(x)
    per_pixel: dict[tuple[int, int], list[int]] = {}
    for j in range(n):
        per_pixel.setdefault((int(x[j]), int(y[j])), []).append(j)
    spiral = spiral_walk(p.radius_px)
    src, dst = [], []
    for i in range(n):
        src.append(i)
        dst.append(i)
        count = 1
        for dx, dy in spiral:
            if count >= p.max_neighbors:
                break
            px, py = int(x[i]) + dx, int(y[i]) + dy
            if not (0 <= px < p.width and 0 <= py < p.height):
                continue
            events = per_pixel.get((px, py), [])
            if causal:
                events = [j for j in events if j < i]
            queue = events[::-1][: p.fifo_depth]
            for j in queue:
                if j >= i:
                    continue
                if int(t[i]) - int(t[j]) > p.time_gate_us:
                    continue
                src.append(j)
                dst.append(i)
                count += 1
                if count >= p.max_neighbors:
                    break
    return np.array(src, np.int64), np.array(dst, np.int64)


def random_window(rng, n: int, w: int, h: int, fifo: int):
    """Events with timestamp ties, border pixels and one hot pixel with > fifo events."""
    x = rng.integers(0, w, n)
    y = rng.integers(0, h, n)
    hot = rng.permutation(n)[: min(n, fifo + 1 + n // 5)]  # > fifo events whenever n allows
    x[hot], y[hot] = rng.integers(0, w), rng.integers(0, h)
    edge = rng.random(n) < 0.1
    x[edge] = rng.choice([0, w - 1], int(edge.sum()))
    t = np.sort(rng.integers(0, int(rng.integers(50, 20_000)), n))
    return x, y, t


def test_spiral_is_dagr_order_and_covers_squares():
    for r in range(6):
        dx, dy = spiral_offsets(r)
        assert list(zip(dx.tolist(), dy.tolist(), strict=True)) == spiral_walk(r)
        for m in range(r + 1):  # the first (2m+1)^2 offsets are the square of radius m
            sq = {(int(a), int(b)) for a, b in zip(dx[: (2 * m + 1) ** 2], dy[: (2 * m + 1) ** 2])}
            assert sq == {(a, b) for a in range(-m, m + 1) for b in range(-m, m + 1)}
    # spiral.h's first steps: self, +x, then +y, -x, -x, -y, -y, +x, +x, +x (lap 2 starts)
    dx, dy = spiral_offsets(2)
    assert list(zip(dx[:10].tolist(), dy[:10].tolist(), strict=True)) == [
        (0, 0), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (2, -1),
    ]  # fmt: skip


@pytest.mark.parametrize("seed", range(16))
def test_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    w, h = 24, 18
    fifo = int(rng.integers(1, 8))
    n = int(rng.integers(1, 350))
    x, y, t = random_window(rng, n, w, h, fifo)
    p = GraphParams(
        w, h, int(rng.integers(0, 4)), int(rng.integers(0, 12_000)), int(rng.integers(1, 17)), fifo
    )
    src, dst = build_event_graph(x, y, t, p)
    bsrc, bdst = reference_graph(x, y, t, p)
    np.testing.assert_array_equal(src, bsrc)  # order included
    np.testing.assert_array_equal(dst, bdst)


def test_hot_pixel_queue_is_filled_before_the_search():
    """A pixel with more events than fifo_depth hides its oldest ones from every search."""
    p = GraphParams(8, 8, 1, 1_000_000, 16, 4)
    x = np.array([3] * 10 + [4])
    y = np.array([3] * 10 + [3])
    t = np.arange(11)
    src, dst = build_event_graph(x, y, t, p)
    # the queue of (3,3) keeps events 6..9: event 5 sees none of them (all newer); event 10
    # (next pixel) sees 9, 8, 7, 6 only; event 9 sees 8, 7, 6
    assert src[dst == 5].tolist() == [5]
    assert src[dst == 9].tolist() == [9, 8, 7, 6]
    assert src[dst == 10].tolist() == [10, 9, 8, 7, 6]
    s2, d2 = reference_graph(x, y, t, p, causal=True)  # causal insertion differs here
    assert s2[d2 == 5].tolist() == [5, 4, 3, 2, 1]


def test_ties_gate_and_border():
    p = GraphParams(5, 5, 2, 100, 16, 128)
    # same pixel, same timestamp: the later index connects to the earlier, not the reverse
    x = np.array([0, 0, 4, 1, 2])
    y = np.array([0, 0, 4, 0, 0])
    t = np.array([0, 0, 99, 100, 101])
    src, dst = build_event_graph(x, y, t, p)
    assert src[dst == 0].tolist() == [0]
    assert src[dst == 1].tolist() == [1, 0]
    assert src[dst == 3].tolist() == [3, 1, 0]  # dt = 100 is inside the gate (dt > gate drops)
    assert src[dst == 4].tolist() == [4, 3]  # dt = 101 to (0, 0): outside the gate
    assert src[dst == 2].tolist() == [2]  # the corner event: neighbours clipped at the border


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
    first = np.r_[0, np.flatnonzero(np.diff(dst)) + 1]
    assert np.all(src[first] == dst[first])  # self edge first


def test_empty_and_single():
    p = GraphParams(10, 10, 2, 1000)
    s, d = build_event_graph(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int), p)
    assert s.size == 0 and d.size == 0
    s, d = build_event_graph(np.array([3]), np.array([4]), np.array([7]), p)
    assert s.tolist() == [0] and d.tolist() == [0]


def test_bad_input_is_an_input_error():
    p = GraphParams(10, 8, 2, 1000)
    with pytest.raises(InputError, match="outside the sensor"):
        build_event_graph(np.array([10]), np.array([0]), np.array([0]), p)
    with pytest.raises(InputError, match="outside the sensor"):
        build_event_graph(np.array([0]), np.array([-1]), np.array([0]), p)
    with pytest.raises(InputError, match=r"backwards at index 1 \(t\[0\] = 5 us > t\[1\] = 4"):
        build_event_graph(np.array([0, 1]), np.array([0, 1]), np.array([5, 4]), p)
    with pytest.raises(InputError, match="one length"):
        build_event_graph(np.array([0, 1]), np.array([0]), np.array([5]), p)
