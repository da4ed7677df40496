"""The asynchronous runtime gives the same bits at 1, 2 and 4 threads and any search tile count.

The neighbour search runs over column tiles with halos (runtime/graph/tiled_search.py), the
kernels over rows; every output row is written by one thread in one order. Checked here:

* the tiled search against the causal brute force (tests/test_graph_builder.py) and against the
  one-tile search, with expiry, for tile counts 1..W and 1, 2, 4 threads (parallel path forced);
* the whole incremental state (every stage's positions, edges, features and hidden features)
  after a stream of micro-batches, at every thread count and tile count, against 1 thread and
  1 tile, bit for bit, and against the batch pass (tests/test_incremental_gnn.py `_replay`,
  which runs the equality-to-batch property at these counts).

4 threads need numba to allow them (``NUMBA_NUM_THREADS >= 4``, tests/test_numba_targets.py's
child run sets it): below that the 4-thread cases run at the most numba allows.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from contextlib import contextmanager

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eventad.runtime.core import threads
from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.graph.event_graph import GraphParams
from eventad.runtime.graph.tiled_search import tile_geometry
from eventad.runtime.incremental import event_graph as inc_graph
from eventad.runtime.incremental.event_graph import IncrementalEventGraph
from eventad.runtime.incremental.reference import IncrementalGNN
from eventad.runtime.model.bundle import load_bundle
from tests.conftest import random_events
from tests.test_graph_builder import random_window, reference_graph

THREADS = (1, 2, 4)


@contextmanager
def at_threads(n: int) -> Iterator[int]:
    """The graph kernels at ``n`` threads (at most what numba allows in this process), the
    process-wide setting restored afterwards; yields the count in effect."""
    n = min(n, int(numba.config.NUMBA_NUM_THREADS))
    saved, saved_numba = threads._THREADS, numba.get_num_threads()
    try:
        threads._THREADS = n  # above os.cpu_count() too: graph_threads would cap it
        numba.set_num_threads(n)
        yield n
    finally:
        threads._THREADS = saved
        numba.set_num_threads(saved_numba)


@pytest.fixture
def parallel_always(monkeypatch):
    """The parallel tiled search for every batch, however small (the default keeps small
    batches on the calling thread)."""
    monkeypatch.setattr(inc_graph, "PARALLEL_MIN_EVENTS", 0)


def test_tile_geometry_covers_the_columns_once():
    for width, tiles, halo in ((24, 1, 3), (24, 5, 2), (7, 20, 1), (320, 8, 4)):
        g = tile_geometry(width, tiles, halo)
        assert g.count == min(tiles, width)
        assert g.x0[0] == 0 and g.x1[-1] == width
        np.testing.assert_array_equal(g.x0[1:], g.x1[:-1])
        assert np.all(g.x1 > g.x0)
        np.testing.assert_array_equal(g.lo, np.maximum(g.x0 - halo, 0))
        np.testing.assert_array_equal(g.hi, np.minimum(g.x1 + halo, width))
    with pytest.raises(ValueError):
        tile_geometry(10, 0, 1)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 400),
    radius=st.integers(0, 3),
    k=st.integers(1, 16),
    fifo=st.integers(1, 8),
    max_batch=st.sampled_from([1, 7, 60, 400]),
    tiles=st.sampled_from([1, 2, 3, 5, 24]),
    n_threads=st.sampled_from(THREADS),
)
def test_tiled_search_is_the_causal_search(seed, n, radius, k, fifo, max_batch, tiles, n_threads):
    """No expiry: the edges of any tile count at any thread count are the causal brute force's
    (order included)."""
    rng = np.random.default_rng(seed)
    w, h = 24, 18
    x, y, t = random_window(rng, n, w, h, fifo)
    p = GraphParams(w, h, radius, int(rng.integers(0, 12_000)), k, fifo)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"], ev["p"] = x, y, t, 1
    saved = inc_graph.PARALLEL_MIN_EVENTS
    inc_graph.PARALLEL_MIN_EVENTS = 0
    try:
        with at_threads(n_threads):
            g = IncrementalEventGraph(p, window_us=10**9, tiles=tiles)
            i = 0
            while i < n:
                b = int(rng.integers(1, max_batch + 1))
                g.update(ev[i : i + b])
                i += b
    finally:
        inc_graph.PARALLEL_MIN_EVENTS = saved
    s, d = g.window_edges()
    rs, rd = reference_graph(x, y, t, p, causal=True)
    np.testing.assert_array_equal(s, rs)
    np.testing.assert_array_equal(d, rd)


def _lists(g: IncrementalEventGraph) -> np.ndarray:
    return g.col("nbr").copy()


def test_tiled_search_with_expiry_any_tiles_and_threads(parallel_always):
    """A dense stream with expiry and re-search: the neighbour lists after every update are the
    one-tile serial search's, for every tile count and thread count."""
    rng = np.random.default_rng(3)
    p = GraphParams(64, 48, 4, 10_000, 16, 128)
    ev = random_events(rng, 3000, 64, 48, duration_us=60_000, clustered=True)
    cuts = np.cumsum(rng.integers(1, 120, 80))
    cuts = cuts[cuts < ev.size]

    def run(tiles: int, n_threads: int) -> list[np.ndarray]:
        out = []
        with at_threads(n_threads):
            g = IncrementalEventGraph(p, 15_000, capacity=256, tiles=tiles)
            for a, b in zip(np.r_[0, cuts], np.r_[cuts, ev.size], strict=True):
                g.update(ev[a:b])
                out.append(_lists(g))
        return out

    ref = run(1, 1)
    for tiles in (2, 3, 8, 64):
        for n_threads in THREADS:
            got = run(tiles, n_threads)
            for a, b in zip(ref, got, strict=True):
                np.testing.assert_array_equal(a, b)


@pytest.fixture(scope="module")
def net(tiny_bundle):
    return load_bundle(tiny_bundle).graph_network()


def _maps(net, rng: np.random.Generator) -> list[np.ndarray]:
    chans = [net.stages[0].skip_weight.shape[0] - 3] + [
        st_.skip_weight.shape[0] - 2 - net.stages[i].skip_weight.shape[1]
        for i, st_ in enumerate(net.stages[1:])
    ]
    sizes = [(32, 40), (16, 20), (8, 10), (4, 5), (2, 3)]
    return [
        rng.standard_normal((c, hh, ww)).astype(np.float32)
        for c, (hh, ww) in zip(chans, sizes, strict=True)
    ]


def _state_digests(
    net,
    ev: np.ndarray,
    tiles: int,
    n_threads: int,
    lazy: bool,
    pipeline: bool = False,
    read_every: int = 1,
    seen: dict | None = None,
) -> list[str]:
    """SHA-256 of every stage's positions, edges, features and hidden features after each
    ``read_every``-th micro-batch (5 ms steps into a 20 ms window, a new frame every 4 steps;
    "" for the steps not read). ``seen``: filled with the MAC total, the sum of what the updates
    and the last flush reported, and how many updates left stages 1..4 running (pipelined)."""
    rng = np.random.default_rng(11)
    out = []
    reports = []
    running = 0
    with at_threads(n_threads):
        gnn = IncrementalGNN(net, 20_000, capacity=64, lazy=lazy, tiles=tiles, pipeline=pipeline)
        t = ev["t"]
        for step, t_end in enumerate(range(int(t[0]) + 5_000, int(t[-1]) + 5_001, 5_000)):
            if step % 4 == 0:
                gnn.set_frame(_maps(net, rng))
            lo, hi = np.searchsorted(t, [t_end - 5_000, t_end], side="right")
            reports.append(gnn.update(ev[lo:hi], t_end))
            running += gnn._background is not None
            if step % read_every:
                out.append("")
                continue
            h = hashlib.sha256()
            for s in range(len(net.stages)):
                g = gnn.stage(s)
                for a in (g.pos, g.src, g.dst, g.feats, gnn.stage_hidden(s)):
                    h.update(np.ascontiguousarray(a).tobytes())
            out.append(h.hexdigest())
        last = gnn.flush()  # pipelined: completes the last update's stats, returns None
        reports += [last] if last is not None else []
        if seen is not None:
            reported = [r.macs.total() for r in reports]
            seen.update(macs=gnn.macs.total(), reported=sum(reported), per_update=reported)
            seen.update(running=running)
    return out


def test_incremental_state_same_bits_any_threads_and_tiles(net, parallel_always, monkeypatch):
    """Every stage after every micro-batch, eager and lazy: 1, 2, 4 threads x 1, 3, 8 tiles
    give the 1-thread, 1-tile bits (the parallel bookkeeping kernels forced on too)."""
    from eventad.runtime.incremental import update_kernels

    monkeypatch.setattr(update_kernels, "PARALLEL_MIN_ROWS", 1)
    rng = np.random.default_rng(5)
    ev = random_events(rng, 6000, 320, 240, duration_us=60_000, clustered=True)
    ref = _state_digests(net, ev, 1, 1, lazy=False)
    assert len(ref) >= 10
    for n_threads in THREADS:
        for tiles in (1, 3, 8):
            assert _state_digests(net, ev, tiles, n_threads, lazy=False) == ref, (
                n_threads,
                tiles,
            )
    assert _state_digests(net, ev, 8, 2, lazy=True) == ref


def test_pipelined_state_same_bits_any_threads(net, parallel_always, monkeypatch):
    """Pipelined (stages 1..4 of an update beside the next one, read every third update so the
    worker really runs beside the updates between reads): the eager bits at every read, the
    same MAC total and per-update MACs (an update's stats complete once its stages 1..4 are
    waited for); at 1 thread it runs as the eager runtime."""
    from eventad.runtime.incremental import update_kernels

    monkeypatch.setattr(update_kernels, "PARALLEL_MIN_ROWS", 1)
    rng = np.random.default_rng(5)
    ev = random_events(rng, 6000, 320, 240, duration_us=60_000, clustered=True)
    eager: dict = {}
    ref = _state_digests(net, ev, 1, 1, lazy=False, read_every=3, seen=eager)
    assert sum(bool(d) for d in ref) >= 4
    assert eager["running"] == 0 and eager["reported"] == eager["macs"]
    for n_threads in THREADS:
        seen: dict = {}
        got = _state_digests(net, ev, 3, n_threads, False, pipeline=True, read_every=3, seen=seen)
        assert got == ref, n_threads
        assert seen["macs"] == seen["reported"] == eager["macs"], (n_threads, seen, eager)
        assert seen["per_update"] == eager["per_update"]  # each update's own work, complete
        in_effect = min(n_threads, int(numba.config.NUMBA_NUM_THREADS))
        # every update but those with nothing to pool left its stages on the worker
        assert (seen["running"] >= len(ref) // 2) if in_effect > 1 else seen["running"] == 0


def _levels_digest(gnn) -> str:
    """SHA-256 of every pooled level's dense state (alive, positions, stamps, inputs, features)."""
    h = hashlib.sha256()
    for lvl in gnn.levels:
        for a in (lvl.alive, lvl.pos, lvl.stamp, lvl.count, lvl.x, lvl.xin, lvl.h, lvl.out):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("stream", ["steady", "bursts"])
def test_pipelined_worker_as_late_as_it_can_same_bits(net, monkeypatch, stream):
    """The worker held back until the next update waits for it, so it reads the event rows
    after that update's search, row insertion and stage 0 (whose new outputs of old rows are held
    back until the worker is done). The pooled levels it leaves are the eager state after its
    update, every update, and so is the final state. The store is sized to compact (move rows
    without growing) during the run, while a worker reads the rows as they were: a move keeps
    the running worker's rows in place, its update's expired ones included (``keep_from``;
    tests/test_incremental_graph.py checks the store's side). "bursts" alternates dense and
    sparse 10 ms, so updates expire more events than they insert."""
    import threading

    from eventad.runtime.incremental import network

    rng = np.random.default_rng(8)
    ev = random_events(rng, 16_000, 320, 240, duration_us=160_000, clustered=True)
    if stream == "bursts":
        sparse = (ev["t"] - ev["t"][0]) // 10_000 % 2 == 1
        ev = ev[~sparse | (rng.random(ev.shape[0]) < 0.1)]
    t = ev["t"]
    steps = list(range(int(t[0]) + 5_000, int(t[-1]) + 5_001, 5_000))
    maps = _maps(net, rng)

    def run(pipeline: bool, after_update) -> IncrementalGNN:
        gnn = IncrementalGNN(net, 20_000, capacity=8192, pipeline=pipeline)
        gnn.set_frame(maps)
        for t_end in steps:
            lo, hi = np.searchsorted(t, [t_end - 5_000, t_end], side="right")
            gnn.update(ev[lo:hi], t_end)
            after_update(gnn)
        gnn.wait()
        return gnn

    eager_levels: list[str] = []
    with at_threads(1):
        ref = run(False, lambda g: eager_levels.append(_levels_digest(g)))
    waited = threading.Event()
    wait_stages = network.IncrementalGNN._wait_stages
    features = network.IncrementalGNN._pool1_features
    held: list[bool] = []
    joined: list[str] = []
    moves: list[int] = []

    def wait_then_join(self):
        running = self._background is not None
        if running:  # what the worker waits for: a wait for it
            moves.append(self.graph.store.base)
            waited.set()
        out = wait_stages(self)
        if running:
            joined.append(_levels_digest(self))
        return out

    def late_features(self, work):
        if threading.current_thread() is not threading.main_thread():
            held.append(waited.wait(timeout=30))
            waited.clear()
        return features(self, work)

    monkeypatch.setattr(network.IncrementalGNN, "_wait_stages", wait_then_join)
    monkeypatch.setattr(network.IncrementalGNN, "_pool1_features", late_features)
    with at_threads(2) as n:
        if n < 2:
            pytest.skip("numba allows one thread here: nothing runs on the worker")
        got = run(True, lambda g: None)
    assert len(held) == len(steps) and all(held)  # every update's worker waited
    assert len(set(moves)) >= (3 if stream == "steady" else 2)  # moves while a worker ran
    assert joined == eager_levels
    np.testing.assert_array_equal(got.graph.col("out"), ref.graph.col("out"))
    assert _levels_digest(got) == _levels_digest(ref)


def test_pipelined_worker_errors_raise_at_the_next_call(net, monkeypatch):
    """An error in the worker's stages 1..4 is raised by the next call that waits for them, and
    pipelined and lazy modes exclude each other."""
    from eventad.runtime.core.errors import InputError
    from eventad.runtime.incremental import network

    rng = np.random.default_rng(2)
    ev = random_events(rng, 400, 320, 240, duration_us=20_000)
    with pytest.raises(InputError, match="pipeline"):
        IncrementalGNN(net, 20_000, lazy=True, pipeline=True)
    with at_threads(2) as n:
        if n < 2:
            pytest.skip("numba allows one thread here")
        gnn = IncrementalGNN(net, 20_000, pipeline=True)
        gnn.set_frame(_maps(net, rng))

        def broken(self, *args):
            raise RuntimeError("stages 1..4 failed")

        monkeypatch.setattr(network.IncrementalGNN, "_compute_levels", broken)
        gnn.update(ev[:200], int(ev["t"][199]))
        gnn._deferred_out = (np.array([0]), gnn.graph.col("out")[:1] + 1.0)  # as if held back
        with pytest.raises(RuntimeError, match="stages 1..4 failed"):
            gnn.stage(4)
        assert gnn._deferred_out is None  # the held-back stage-0 outputs were written anyway


@pytest.mark.parametrize(
    ("seed", "window", "max_batch", "tiles", "n_threads"),
    [(0, 20_000, 400, 8, 2), (1, 5_000, 30, 3, 4), (2, 40_000, 2000, 5, 1), (3, 12_000, 400, 2, 4)],
)
def test_incremental_equals_batch_any_threads_and_tiles(
    net, parallel_always, seed, window, max_batch, tiles, n_threads
):
    """The equality-to-batch property of tests/test_incremental_gnn.py at these counts."""
    from tests.test_incremental_gnn import _replay

    rng = np.random.default_rng(seed)
    ev = random_events(rng, 1200, 320, 240, duration_us=60_000, clustered=True)
    with at_threads(n_threads):
        assert _replay(net, ev, rng, window, max_batch, 0.2, check_every=2, tiles=tiles) > 0


@pytest.mark.slow
def test_four_threads_in_a_child_process(tmp_path):
    """This module again with numba allowed 4 threads (``NUMBA_NUM_THREADS=4``, more than this
    host's cores if need be), so the 4-thread cases above really run at 4."""
    import os

    from tests.child_pytest import run_child_pytest

    if int(numba.config.NUMBA_NUM_THREADS) >= 4:
        pytest.skip("numba already allows 4 threads here: the cases above ran at 4")
    env = dict(os.environ, NUMBA_NUM_THREADS="4")
    args = [__file__, "-k", "not four_threads"]
    counts = run_child_pytest(args, env, tmp_path / "junit.xml", timeout=1800)
    assert counts["tests"] >= 8 and counts["failures"] == counts["errors"] == 0, counts
    assert counts["skipped"] == 0, counts  # every case ran, at 4 threads where it asks for 4
