"""The incremental event graph against the batch builder on the window, after any update sequence.

After any updates with expiry the edges equal a causal rebuild of the live window (brute force,
edge order included) and `build_event_graph` unless a pixel holds more than fifo_depth live
events: causal insertion is the one documented difference (runtime/incremental/event_graph.py).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.graph.event_graph import (
    GraphParams,
    build_event_graph,
    search_insert,
    spiral_offsets,
)
from eventad.runtime.incremental.event_graph import IncrementalEventGraph, RowStore
from tests.conftest import random_events
from tests.golden import GOLDEN, layout, load_npz
from tests.test_graph_builder import random_window, reference_graph


def _per_dst(src: np.ndarray, dst: np.ndarray, n: int) -> list[list[int]]:
    """In-edge lists (self edge dropped), in the given order, per destination 0..n-1."""
    out: list[list[int]] = [[] for _ in range(n)]
    for s_, d_ in zip(src.tolist(), dst.tolist(), strict=True):
        if s_ != d_:
            out[d_].append(s_)
    return out


def _causal_rebuild(x, y, t, p: GraphParams) -> tuple[np.ndarray, np.ndarray]:
    """A from-scratch causal build of a window with the batch kernel (no whole-window queue)."""
    n, k = x.size, p.max_neighbors - 1
    idx = np.arange(n, dtype=np.int64)
    if n == 0 or k == 0 or p.ring_depth == 0:
        return idx, idx.copy()
    npix = p.width * p.height
    nbr = np.empty((n, k), np.int64)
    dxs, dys = spiral_offsets(p.radius_px)
    search_insert(
        x, y, t, 0, t, 0, 0, np.zeros(0, np.int64), np.empty((npix, p.ring_depth), np.int64),
        np.zeros(npix, np.int64), p.width, p.height, dxs, dys, p.time_gate_us, k, nbr,
    )  # fmt: skip
    full = np.concatenate([idx[:, None], nbr], axis=1)
    keep = full >= 0
    return full[keep], np.repeat(idx, keep.sum(axis=1))


def _compare_with_batch(g: IncrementalEventGraph, brute: bool = True) -> tuple[int, bool]:
    """Check the live window's edges exactly; returns (events checked, batch builder compared).

    Always: ``window_edges`` equals the causal rebuild (the brute force with ``brute``, and the
    batch kernel from scratch) and ``edges_of`` the same edge set. Whenever no pixel holds more
    than fifo_depth live events, also `build_event_graph`, edge order included.
    """
    ev = g.window_events()
    n = ev.size
    p = g.params
    x, y, t = (ev[f].astype(np.int64) for f in ("x", "y", "t"))
    ws, wd = g.window_edges()
    for rs, rd in [_causal_rebuild(x, y, t, p)] + (
        [reference_graph(x, y, t, p, causal=True)] if brute else []
    ):
        np.testing.assert_array_equal(ws, rs)
        np.testing.assert_array_equal(wd, rd)
    s, d = g.edges_of(g.lo, g.hi)
    inc = _per_dst(ws, wd, n)
    assert sorted(zip(s.tolist(), d.tolist(), strict=True)) == sorted(
        (a + g.lo, i + g.lo) for i in range(n) for a in inc[i]
    )
    if n and np.bincount(y * p.width + x).max() > p.fifo_depth:
        return n, False
    bs, bd = build_event_graph(x, y, t, p)
    np.testing.assert_array_equal(ws, bs)
    np.testing.assert_array_equal(wd, bd)
    return n, True


def _stream_check(
    seed: int,
    n: int,
    w: int,
    h: int,
    p: GraphParams,
    window: int,
    max_batch: int,
    clustered: bool,
    capacity: int,
    brute: bool = True,
) -> tuple[int, int]:
    """Random micro-batches (and time passing without events); checks after every update.
    Returns (updates compared with the batch builder, events searched again after expiry)."""
    rng = np.random.default_rng(seed)
    ev = random_events(
        rng, n, w, h, duration_us=int(rng.integers(5_000, 80_000)), clustered=clustered
    )
    g = IncrementalEventGraph(p, window, capacity=capacity)
    i = 0
    checks = 0
    kept = []  # inserted events in seq order (a batch longer than the window drops its oldest)
    while i < n:
        b = int(rng.integers(0, max_batch + 1))
        t_now = None
        if rng.random() < 0.3:  # time passes without events
            t_last = int(ev["t"][min(i + b, n) - 1]) if i + b > 0 else 0
            t_next = int(ev["t"][i + b]) if i + b < n else t_last + 10_000
            t_now = max(t_last, g.t_now or 0) + int(rng.integers(0, max(1, t_next - t_last)))
            t_now = min(max(t_now, g.t_now or 0), t_next) if i + b < n else t_now
        delta = g.update(ev[i : i + b], t_now)
        batch = ev[i : i + b]
        kept.append(batch[batch["t"] > g.t_now - window])
        assert delta.dropped_late == batch.size - kept[-1].size
        i += b
        inserted = np.concatenate(kept)
        win = g.window_events()
        np.testing.assert_array_equal(win, inserted[g.lo : g.hi])
        assert np.all(win["t"] > g.t_now - window)
        assert g.lo == 0 or inserted["t"][g.lo - 1] <= g.t_now - window
        checks += _compare_with_batch(g, brute)[1]
    return checks, g.researched_total


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 400),
    radius=st.integers(0, 3),
    gate=st.integers(200, 8_000),
    k=st.integers(1, 16),
    fifo=st.sampled_from([1, 3, 8, 20, 128]),
    window=st.integers(1_000, 40_000),
    max_batch=st.sampled_from([1, 7, 60, 500]),
    clustered=st.booleans(),
    capacity=st.sampled_from([8, 64, 4096]),
)
def test_matches_batch_builder_after_any_updates(
    seed, n, radius, gate, k, fifo, window, max_batch, clustered, capacity
):
    p = GraphParams(24, 18, radius, gate, k, fifo)
    _stream_check(seed, n, 24, 18, p, window, max_batch, clustered, capacity)


def test_dense_stream_default_params():
    """The DAGr parameters on a dense 64x48 stream with expiry and small updates: many full
    lists lose sources and are searched again; the graph stays the batch builder's."""
    p = GraphParams(64, 48, 4, 10_000, 16, 128)
    checks, researched = _stream_check(3, 3000, 64, 48, p, 15_000, 40, True, 256, brute=False)
    assert checks > 50 and researched > 100


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 300),
    radius=st.integers(0, 3),
    k=st.integers(1, 16),
    fifo=st.integers(1, 8),
    max_batch=st.sampled_from([1, 5, 50, 300]),
)
def test_causal_insertion_is_the_only_difference_without_expiry(
    seed, n, radius, k, fifo, max_batch
):
    """No expiry: exactly causal insertion (brute force), and the batch builder unless a pixel
    receives more than fifo_depth events."""
    rng = np.random.default_rng(seed)
    w, h = 24, 18
    x, y, t = random_window(rng, n, w, h, fifo)
    p = GraphParams(w, h, radius, int(rng.integers(0, 12_000)), k, fifo)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"], ev["p"] = x, y, t, 1
    g = IncrementalEventGraph(p, window_us=10**9)
    i = 0
    while i < n:
        b = int(rng.integers(1, max_batch + 1))
        g.update(ev[i : i + b])
        i += b
    s, d = g.window_edges()
    rs, rd = reference_graph(x, y, t, p, causal=True)
    np.testing.assert_array_equal(s, rs)  # order included
    np.testing.assert_array_equal(d, rd)
    bs, bd = build_event_graph(x, y, t, p)
    if np.bincount(y * w + x).max() <= fifo:
        np.testing.assert_array_equal(s, bs)
        np.testing.assert_array_equal(d, bd)


def test_expiry_re_searches_a_full_list_that_lost_a_source():
    """A full in-edge list that loses a source to expiry continues the spiral (docstring)."""
    p = GraphParams(12, 12, 1, 100, 2, 128)  # one neighbour besides the self edge
    ev = np.zeros(3, EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"], ev["p"] = [5, 6, 5], [5, 5, 5], [0, 1, 2], 1
    g = IncrementalEventGraph(p, window_us=10)
    g.update(ev)
    assert g.window_edges()[0].tolist() == [0, 1, 0, 2, 0]  # event 2 took event 0 (own pixel)
    delta = g.update(np.zeros(0, EVENT_DTYPE), t_now=10)  # event 0 expires
    assert delta.researched.tolist() == [1, 2]  # both full (1 source) and lost it
    assert delta.old_nbr.tolist() == [[0], [0]]
    s, d = g.window_edges()
    assert (s.tolist(), d.tolist()) == ([0, 1, 0], [0, 1, 1])  # seq 2 now takes seq 1 (+x)
    win = g.window_events()
    bs, bd = build_event_graph(win["x"], win["y"], win["t"], p)
    assert (bs.tolist(), bd.tolist()) == (s.tolist(), d.tolist())
    assert _compare_with_batch(g) == (2, True)


def test_re_search_sees_entries_the_rings_dropped():
    """The re-search replays the window: entries pushed out of the persistent rings (depth
    min(max_neighbors - 1, fifo_depth)) by newer events are still found."""
    p = GraphParams(8, 8, 1, 1_000, 3, 128)  # two neighbours: rings of depth 2
    ev = np.zeros(8, EVENT_DTYPE)
    # seqs 0, 1, 2 at (3, 3); seq 3 at (4, 3); seqs 4..7 at (3, 3) refill its ring
    ev["x"], ev["y"] = [3, 3, 3, 4, 3, 3, 3, 3], 3
    ev["t"], ev["p"] = [0, 5, 15, 25, 35, 45, 55, 65], 1
    g = IncrementalEventGraph(p, window_us=100)
    g.update(ev)
    assert g.col("nbr", 2, 5).tolist() == [[1, 0], [2, 1], [2, 1]]  # full lists
    delta = g.update(np.zeros(0, EVENT_DTYPE), t_now=100)  # seq 0 expires
    assert delta.researched.tolist() == [2] and g.col("nbr", 2, 3).tolist() == [[1, -1]]
    delta = g.update(np.zeros(0, EVENT_DTYPE), t_now=105)  # seq 1 expires
    assert delta.researched.tolist() == [3, 4]  # full lists holding seq 1 (seq 2's is not full)
    # event 3 needs seq 2, which the live ring of (3, 3) (seqs 7, 6) no longer holds
    assert g.col("nbr", 3, 5).tolist() == [[2, -1], [2, 3]]  # event 4: own pixel, then +x
    assert _compare_with_batch(g) == (6, True)


def test_fifo_overflow_is_the_one_difference():
    """A pixel over fifo_depth: the batch queue holds only its newest events, the causal search
    saw the older one (the documented difference; the brute force agrees with both)."""
    p = GraphParams(8, 8, 1, 1_000, 16, 1)  # queues of one event
    ev = np.zeros(3, EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"], ev["p"] = [3, 4, 3], [3, 3, 3], [0, 10, 20], 1
    g = IncrementalEventGraph(p, window_us=1_000)
    g.update(ev)
    s, d = g.window_edges()
    assert (s.tolist(), d.tolist()) == ([0, 1, 0, 2, 0, 1], [0, 1, 1, 2, 2, 2])
    bs, bd = build_event_graph(ev["x"], ev["y"], ev["t"], p)
    # the whole-window queue of (3, 3) holds seq 2 only: seq 1 finds nothing, seq 2 finds seq 1
    assert (bs.tolist(), bd.tolist()) == ([0, 1, 2, 1], [0, 1, 2, 2])
    for causal, (rs, rd) in ((True, (s, d)), (False, (bs, bd))):
        es, ed = reference_graph(ev["x"], ev["y"], ev["t"], p, causal=causal)
        assert (es.tolist(), ed.tolist()) == (rs.tolist(), rd.tolist())
    assert _compare_with_batch(g) == (3, False)


def test_out_neighbors_brute_force(rng):
    p = GraphParams(32, 24, 2, 5_000, 8, 4)
    ev = random_events(rng, 800, 32, 24, duration_us=30_000)
    g = IncrementalEventGraph(p, 10_000)
    g.update(ev)
    s, d = g.edges_of(g.lo, g.hi)
    live = np.arange(g.lo, g.hi)
    pick = np.sort(rng.choice(live, 40, replace=False))
    expect = np.unique(d[np.isin(s, pick)])
    np.testing.assert_array_equal(g.out_neighbors(pick), expect)
    assert expect.size > 0


def test_row_store_moves_and_grows():
    s = RowStore(4)
    s.add("v", (2,), np.int64)
    seq = 0
    lo = 0
    for step in range(50):
        n = step % 7
        s.reserve(seq + n, keep_from=lo)
        rows = np.arange(seq, seq + n)
        s.cols["v"][rows - s.base] = np.stack([rows, -rows], 1)
        seq += n
        lo = max(lo, seq - 9)
        live = np.arange(lo, seq)
        np.testing.assert_array_equal(s.cols["v"][live - s.base, 0], live)
    assert s.capacity < 64  # a sliding window of <= 9 + 6 rows never needs a large buffer


def test_row_store_move_leaves_the_kept_rows_old_place_unwritten():
    """A reader holding the store's arrays and base from before a move (the pipelined runtime's
    worker) reads unchanged rows for every seq >= keep_from, however the rows are written after
    the move, until the next move: a move writes only below the kept rows' old place."""
    rng = np.random.default_rng(3)
    s = RowStore(16)
    s.add("v", (), np.int64, fill=-1)
    seq, lo, checked = 0, 0, 0
    for _ in range(400):
        n = int(rng.integers(0, 12))
        keep = max(0, lo - int(rng.integers(0, 8)))  # a reader's rows start before the live ones
        old_cols, old_base = s.cols["v"], s.base
        old_rows = {q: int(old_cols[q - old_base]) for q in range(max(keep, old_base), seq)}
        s.reserve(seq + n, keep_from=keep, written_until=seq)
        s.cols["v"][seq - s.base : seq + n - s.base] = np.arange(seq, seq + n)
        if s.base != old_base:  # moved (in place, or into new arrays)
            checked += 1
            got = {q: int(old_cols[q - old_base]) for q in old_rows}
            assert got == old_rows
        seq += n
        lo = max(lo, seq - int(rng.integers(5, 30)))
    assert checked >= 10


def test_update_keeps_a_readers_rows_in_place():
    """``update(keep_from=s)``: the rows from seq s on stay where a reader holding the arrays
    from before finds them (the pipelined runtime's worker reads the update before's expired and
    live rows), also when an update expires more events than it inserts. Without it a move may
    write over those expired rows: the stream (dense, then sparse 5 ms at a time, the window
    about half the buffer) has such moves, so the parameter is what keeps them."""
    rng = np.random.default_rng(1)
    p = GraphParams(24, 18, 3, 5_000, 8)
    ev = random_events(rng, 14_000, 24, 18, duration_us=60_000)
    sparse = (ev["t"] - ev["t"][0]) // 5_000 % 2 == 1
    ev = ev[~sparse | (rng.random(ev.shape[0]) < 0.05)]
    t0 = int(ev["t"][0])
    overwritten = {}
    for keep in (True, False):
        g = IncrementalEventGraph(p, 6_000, capacity=2048)
        reads_from, overwritten[keep], moves = None, 0, 0  # moves while a reader reads
        for t_end in range(t0 + 2_000, t0 + 60_001, 2_000):
            batch = ev[(ev["t"] > t_end - 2_000) & (ev["t"] <= t_end)]
            cols, base = dict(g.store.cols), g.store.base
            before = {}
            if reads_from is not None:
                # not "nbr": the update's re-search rewrites old rows' lists before any move
                before = {f: cols[f][reads_from - base : g.hi - base].copy() for f in "xytp"}
            lo_before = g.lo
            g.update(batch, t_end, keep_from=reads_from if keep else None)
            if g.store.base == base:  # not moved: the update writes its rows in place
                reads_from = lo_before
                continue
            moves += 1
            same = all(
                np.array_equal(cols[name][reads_from - base : reads_from - base + len(v)], v)
                for name, v in before.items()
            )
            assert same or not keep, t_end
            overwritten[keep] += not same
            reads_from = lo_before
        assert moves >= 2
    assert overwritten[False] > 0  # the case exists in this stream


def test_bad_input_is_an_input_error():
    g = IncrementalEventGraph(GraphParams(8, 8, 1, 1000), 5_000)
    ev = np.zeros(3, EVENT_DTYPE)
    ev["t"] = [5, 3, 9]
    ev["p"] = 1
    with pytest.raises(InputError, match=r"backwards at index 1 \(t\[0\] = 5 us > t\[1\] = 3"):
        g.update(ev)
    ev["t"] = [5, 6, 9]
    g.update(ev)
    with pytest.raises(InputError, match=r"backwards at index 3 \(t\[2\] = 9 us > t\[3\] = 5"):
        g.update(ev[:1])
    with pytest.raises(InputError, match="t_now"):
        g.update(np.zeros(0, EVENT_DTYPE), 2)
    bad = np.zeros(1, EVENT_DTYPE)
    bad["x"], bad["t"] = 8, 10
    with pytest.raises(InputError, match="outside the sensor"):
        g.update(bad)
    assert g.num_live == 3 and g.t_now == 9  # state untouched by the rejected batch
    with pytest.raises(InputError, match="window_us"):
        IncrementalEventGraph(GraphParams(8, 8, 1, 1000), 0)


@pytest.mark.skipif(GOLDEN is None, reason="shared/golden fixtures not present")
def test_golden_events_sliding_window():
    """The recorded DAGr-S window (213x160, r = 3, 10 ms gate, a pixel over 128 events) streamed
    in 1 ms updates through a 10 ms window: a causal rebuild after every update, the batch
    builder whenever no pixel is over fifo_depth, the brute force at a few updates."""
    g = load_npz("graph")
    args = layout()["architecture"]["args"]
    w, h, t_win = 213, 160, 1_000_000
    radius = float(args["radius"])
    p = GraphParams(w, h, int(radius * w + 1), int(radius * t_win), int(args["max_neighbors"]))
    ev = np.zeros(g["ev_x"].size, EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"], ev["p"] = g["ev_x"], g["ev_y"], g["ev_t"], g["ev_p"]
    inc = IncrementalEventGraph(p, window_us=10_000)
    steps = np.arange(int(ev["t"][0]), int(ev["t"][-1]) + 1_000, 1_000)
    cut = np.searchsorted(ev["t"], steps, side="right")
    batch_checks = 0
    for k in range(1, steps.size):
        inc.update(ev[cut[k - 1] : cut[k]], int(steps[k]))
        batch_checks += _compare_with_batch(inc, brute=k % 10 == 0)[1]
    assert inc.researched_total > 50 and batch_checks > 10
