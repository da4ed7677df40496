"""The event graph, kept up to date as events arrive and expire (asynchronous runtime).

Same definition and the same kernel as the batch builder (runtime/graph/event_graph.py `search_insert_t`):
event i gets its self edge, then up to ``max_neighbors - 1`` older events of the window in
SpiralOut order around its pixel (newest first within a pixel, ``t_i - t_j <= time_gate_us``);
edges point older -> newer. ``nbr[i]`` holds the sources in visit order.

Incremental form. Events get a global sequence number (``seq``, stream order). The window is
``(t_now - window_us, t_now]``. Each new event, in stream order, searches the per-pixel rings
(the newest ``min(max_neighbors - 1, fifo_depth)`` events of every pixel, kept across
micro-batches) and is then pushed into its own pixel's ring. A new event's neighbours are all
older, so inserting events never changes an existing event's in-edges; expiry removes a prefix
of the stream and the in-edges it fed (as DAGr's ``SlidingWindowGraph.delete_nodes`` does).

Re-search after expiry. Expiry removes the oldest events, so in every pixel's newest-first
queue the expired entries are the deepest ones. An event whose list was not full had visited
every candidate completely: dropping its expired sources leaves exactly what a search of the
live window gives. An event whose list was full (``max_neighbors - 1`` sources) and lost a
source stopped early: a search of the live window continues the spiral and may add sources
further out. Those events (all within one time gate after the expiry cut-off) are searched
again over the live window: the live events from ``lo`` up to the last of them are replayed,
in order, into empty rings of the same depth (`replay_search` in runtime/graph/event_graph.py, the same
search), which is what a causal rebuild of the window does; the persistent rings cannot serve,
newer events may have pushed the needed entries out. Their old and new lists are reported in
`GraphDelta` (``researched``, ``old_nbr``): sources may be added to a surviving event.

One difference from `build_event_graph` on the live window, tested:

* **Causal insertion.** The published batch builder inserts the whole window into the
  ``fifo_depth``-deep queues before any search, so newer events can push an older event out of
  its pixel's queue before that event's newer neighbours search it. Here an event is inserted
  after its own search (DAGr's asynchronous mode with one-event micro-batches). This can only
  matter when a pixel receives more than ``fifo_depth`` events in the window. After any
  sequence of updates the edges equal a causal rebuild of the live window (each event searching
  the events before it, `build_event_graph` without the whole-window queue insertion), edge
  order included.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from eventad.runtime.core import threads
from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE, check_time_order
from eventad.runtime.graph.event_graph import (
    T_NONE,
    GraphParams,
    check_events,
    replay_search,
    spiral_offsets,
)
from eventad.runtime.graph.tiled_search import empty_rings, run_tiles, tile_geometry
from eventad.runtime.incremental.update_kernels import rows_citing_flagged

#: new events below which the tiled search runs on the calling thread (same rows either way)
PARALLEL_MIN_EVENTS = 2048
#: column tiles of the search when none are given (results do not depend on the count)
DEFAULT_TILES = 8


class RowStore:
    """Named columns addressed by a global sequence number: row = seq - base.

    Rows are appended at the end and dropped from the front (a sliding window). When the
    buffer is full the kept rows are moved to the front, or the buffer doubles.
    """

    def __init__(self, capacity: int = 4096) -> None:
        self.base = 0
        self.capacity = int(capacity)
        self.cols: dict[str, np.ndarray] = {}
        self._fill: dict[str, object] = {}

    def add(self, name: str, tail: tuple[int, ...], dtype, fill=0) -> None:
        """Register a column of shape [capacity, *tail]."""
        self.cols[name] = np.full((self.capacity, *tail), fill, dtype=dtype)
        self._fill[name] = fill

    def reserve(self, end_seq: int, keep_from: int, written_until: int | None = None) -> None:
        """Make rows up to ``end_seq`` (exclusive) addressable; rows before ``keep_from`` may go.

        Only the rows before ``written_until`` (default: every row) hold data: a move copies
        the rows [keep_from, written_until), not the unused tail of the buffer.

        A move never writes where the kept rows were, nor after them: it happens when the buffer
        is full and leaves at least half of it free, so the kept rows' old place starts past
        ``end_seq - keep_from``, the last row the new addressing can reach before the next move;
        growth writes new arrays. A reader holding the old arrays and ``base`` (the pipelined
        runtime's worker) therefore reads unchanged rows for every seq >= ``keep_from``."""
        if end_seq - self.base <= self.capacity:
            return
        keep_from = max(keep_from, self.base)
        live = end_seq - keep_from
        cap = self.capacity
        while live > cap // 2:  # keep at least half free after the move
            cap *= 2
        shift = keep_from - self.base
        stop = self.capacity if written_until is None else written_until - self.base
        n_old = max(0, min(self.capacity, stop) - shift)
        for name, arr in self.cols.items():
            if cap != self.capacity:
                new = np.empty((cap, *arr.shape[1:]), dtype=arr.dtype)
                new[n_old:] = self._fill[name]
            else:
                new = arr
            new[:n_old] = arr[shift : shift + n_old]
            self.cols[name] = new
        self.capacity = cap
        self.base = keep_from

    def rows(self, seq: np.ndarray | int) -> np.ndarray | int:
        """Row index of sequence number(s)."""
        return seq - self.base

    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.cols.values()))


@dataclass(frozen=True)
class GraphDelta:
    """What one update changed. Sequence ranges are half-open [start, stop).

    ``researched``: live events (seqs, sorted) whose full list lost a source to this expiry and
    was searched again; ``old_nbr`` [R, K]: their lists before (``store`` holds the new ones).
    """

    expired: tuple[int, int]  # events that left the window
    inserted: tuple[int, int]  # events that entered it
    dropped_late: int  # new events already outside the window at t_now (never inserted)
    t_now: int
    researched: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    old_nbr: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int64))


class IncrementalEventGraph:
    """Events of the sliding window, their in-edges, and a per-pixel FIFO for the search.

    Columns in ``store``: x, y (int64), t (int64), p (int8), nbr [K] (seq of the older
    neighbours in spiral visit order, -1 padded; K = max_neighbors - 1; expired seqs stay in
    the row and are filtered by the queries). The GNN state registers its own
    per-event columns in the same store so that they move together.
    """

    def __init__(
        self, params: GraphParams, window_us: int, capacity: int = 4096, tiles: int | None = None
    ) -> None:
        if window_us <= 0:
            raise InputError("window_us", "", expected="> 0", got=window_us)
        if tiles is not None and int(tiles) < 1:
            raise InputError("tiles", "", expected=">= 1", got=tiles)
        self.params = params
        self.window_us = int(window_us)
        self.k = params.max_neighbors - 1
        self.per_pixel = params.ring_depth
        self._dxs, self._dys = spiral_offsets(params.radius_px)
        self.store = RowStore(capacity)
        s = self.store
        s.add("x", (), np.int64)
        s.add("y", (), np.int64)
        s.add("t", (), np.int64)
        s.add("p", (), np.int8)
        s.add("nbr", (max(self.k, 1),), np.int64, fill=-1)
        npix = params.width * params.height
        # per-pixel rings of the search, one set per column tile with its halo of radius_px
        # columns (runtime/graph/tiled_search.py); fifo_t: t of each pixel's newest event
        self.tiles = tile_geometry(
            params.width, DEFAULT_TILES if tiles is None else int(tiles), params.radius_px
        )
        self.fifo, self.fifo_ptr, self.fifo_t = empty_rings(
            self.tiles, params.height, self.per_pixel
        )
        # empty rings for the re-search after expiry (`replay_search` leaves them empty)
        self._replay_ring = np.empty((npix, max(self.per_pixel, 1)), dtype=np.int64)
        self._replay_head = np.zeros(npix, dtype=np.int64)
        self._replay_t = np.full(npix, T_NONE, dtype=np.int64)
        self.researched_total = 0  # events searched again after expiry, since construction
        self.search_seconds = 0.0  # wall time of the tiled search (benchmarks: stage_ms)
        self.lo = 0  # first live seq
        self.hi = 0  # next seq
        self.t_now: int | None = None

    # ------------------------------------------------------------------ views
    def col(self, name: str, start: int | None = None, stop: int | None = None) -> np.ndarray:
        """Column ``name`` for seqs [start, stop) (default: the live window)."""
        start = self.lo if start is None else start
        stop = self.hi if stop is None else stop
        b = self.store.base
        return self.store.cols[name][start - b : stop - b]

    @property
    def num_live(self) -> int:
        return self.hi - self.lo

    def window_events(self) -> np.ndarray:
        """The live window as an EVENT_DTYPE array (time order)."""
        ev = np.empty(self.num_live, dtype=EVENT_DTYPE)
        for f in ("x", "y", "t", "p"):
            ev[f] = self.col(f)
        return ev

    # ------------------------------------------------------------------ update
    def update(
        self, events: np.ndarray, t_now: int | None = None, keep_from: int | None = None
    ) -> GraphDelta:
        """Expire events with ``t <= t_now - window_us``, then insert ``events`` (time-sorted).

        ``t_now`` defaults to the last event's time (or the previous t_now with no events).
        ``keep_from``: a seq whose rows, and every later one's, a reader of the store as it was
        still reads (the pipelined runtime's worker: the update before's expired and live
        events); a move of the rows leaves them where they were (`RowStore.reserve`).
        """
        p = self.params
        if events.dtype != EVENT_DTYPE:
            raise InputError("events", "", expected=f"dtype {EVENT_DTYPE}", got=events.dtype)
        t_new = events["t"].astype(np.int64)
        t_last = int(self.col("t", self.hi - 1, self.hi)[0]) if self.hi > self.lo else None
        # before any state changes; indices count every event this graph was given
        check_time_order(t_new, "events", first_index=self.hi, t_previous=t_last, hint=None)
        check_events(events["x"], events["y"], t_new, p, "events")
        if t_now is None:
            t_now = int(t_new[-1]) if t_new.size else (self.t_now if self.t_now is not None else 0)
        if self.t_now is not None and t_now < self.t_now:
            raise InputError("t_now", "time goes backwards", expected=f">= {self.t_now}", got=t_now)
        if t_new.size and t_new[-1] > t_now:
            raise InputError(
                "t_now", "events after t_now", expected=f">= {int(t_new[-1])}", got=t_now
            )
        self.t_now = int(t_now)
        cut = t_now - self.window_us  # events with t <= cut leave
        # expiry: a prefix of the live range
        lo_old = self.lo
        t_live = self.col("t")
        self.lo = lo_old + int(np.searchsorted(t_live, cut, side="right"))
        researched, old_nbr = self._research(lo_old)
        keep = t_new > cut
        dropped = int(t_new.size - np.count_nonzero(keep))
        events = events[keep]
        n = int(events.shape[0])
        start = self.hi
        keep = lo_old if keep_from is None else min(lo_old, int(keep_from))
        self.store.reserve(start + n, keep_from=keep, written_until=start)
        if n == 0:
            return GraphDelta(
                (lo_old, self.lo), (start, start), dropped, self.t_now, researched, old_nbr
            )
        b = self.store.base
        rows = slice(start - b, start + n - b)
        cols = self.store.cols
        x = events["x"].astype(np.int64)
        y = events["y"].astype(np.int64)
        t = events["t"].astype(np.int64)
        cols["x"][rows] = x
        cols["y"][rows] = y
        cols["t"][rows] = t
        cols["p"][rows] = events["p"]
        cols["nbr"][rows] = -1
        if self.per_pixel > 0 and self.k > 0:
            tg = self.tiles
            parallel = (
                n >= PARALLEL_MIN_EVENTS
                and tg.count > 1
                and (threads.apply() > 1 or threads.lanes_share())
            )
            t0 = time.perf_counter()
            run_tiles(
                parallel, x, y, t, start, cols["t"], b, self.lo, self.fifo, self.fifo_ptr, self.fifo_t,
                tg.x0, tg.x1, tg.lo, tg.hi, p.height, self._dxs, self._dys, p.time_gate_us,
                self.k, cols["nbr"][rows],
            )  # fmt: skip
            self.search_seconds += time.perf_counter() - t0
        self.hi = start + n
        return GraphDelta(
            (lo_old, self.lo), (start, self.hi), dropped, self.t_now, researched, old_nbr
        )

    def _research(self, lo_old: int) -> tuple[np.ndarray, np.ndarray]:
        """Search again the live events whose full list lost a source to the expiry of
        [lo_old, lo) (module docstring); returns (their seqs, their lists before)."""
        k = self.k
        none = np.zeros(0, np.int64), np.zeros((0, max(k, 1)), np.int64)
        if self.lo == lo_old or self.lo == self.hi or k == 0 or self.per_pixel == 0:
            return none
        p = self.params
        b = self.store.base
        t_cut = int(self.store.cols["t"][self.lo - 1 - b])  # newest expired event
        t = self.col("t")
        stop = self.lo + int(np.searchsorted(t, t_cut + p.time_gate_us, side="right"))
        nbr = self.col("nbr", self.lo, stop)
        want = (nbr[:, k - 1] >= 0) & np.any(nbr < self.lo, axis=1)  # full, lost a source
        if not want.any():
            return none
        last = self.lo + int(np.flatnonzero(want)[-1])
        want = want[: last + 1 - self.lo]
        seqs = np.flatnonzero(want).astype(np.int64) + self.lo
        old = self.store.cols["nbr"][seqs - b].copy()
        new = np.empty((seqs.size, k), np.int64)
        replay_search(
            self.col("x", self.lo, last + 1), self.col("y", self.lo, last + 1),
            self.col("t", self.lo, last + 1), self.lo, want, self._replay_ring,
            self._replay_head, self._replay_t, p.width, p.height, self._dxs, self._dys,
            p.time_gate_us, k, new,
        )  # fmt: skip
        self.store.cols["nbr"][seqs - b, :k] = new
        self.researched_total += int(seqs.size)
        return seqs, old

    # ------------------------------------------------------------------ queries
    def edges_of(
        self, start: int, stop: int, valid_from: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """In-edges (src seq, dst seq) of events [start, stop) without self edges.

        Only sources with seq >= ``valid_from`` (default: the live window) are returned.
        """
        valid_from = self.lo if valid_from is None else valid_from
        nbr = self.col("nbr", start, stop)
        ok = nbr >= valid_from
        dst = np.broadcast_to(np.arange(start, stop, dtype=np.int64)[:, None], nbr.shape)
        return nbr[ok], dst[ok]

    def out_neighbors(self, seqs: np.ndarray) -> np.ndarray:
        """Live events with an in-edge from one of ``seqs`` (sorted, live), sorted, unique."""
        if seqs.size == 0:
            return seqs
        s0 = int(seqs[0])
        t = self.col("t", s0, self.hi)
        t_max = int(self.store.cols["t"][int(seqs[-1]) - self.store.base])
        stop = s0 + int(np.searchsorted(t, t_max + self.params.time_gate_us, side="right"))
        flag = np.zeros(stop - s0, dtype=bool)
        flag[seqs - s0] = True
        b = self.store.base
        return rows_citing_flagged(self.store.cols["nbr"], s0 - b, stop - b, s0, flag) + b

    def nbytes(self) -> int:
        """Memory held by the window and the FIFOs (bytes)."""
        return self.store.nbytes() + self.fixed_nbytes()

    def fixed_nbytes(self) -> int:
        """Bytes that do not depend on the window: the rings, live and for the re-search."""
        return int(
            self.fifo.nbytes + self.fifo_ptr.nbytes + self.fifo_t.nbytes
            + self._replay_ring.nbytes + self._replay_head.nbytes + self._replay_t.nbytes
        )  # fmt: skip

    def window_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Edges of the live window as `build_event_graph` orders them, in window indices.

        (src, dst) int64 [E] with index = seq - lo: dst-major, self edge first, then the live
        sources in visit order.
        """
        n = self.num_live
        nbr = self.col("nbr")[:, : self.k] if self.k > 0 else np.zeros((n, 0), np.int64)
        full = np.concatenate([np.arange(self.lo, self.hi, dtype=np.int64)[:, None], nbr], axis=1)
        keep = full >= self.lo
        return full[keep] - self.lo, np.repeat(np.arange(n, dtype=np.int64), keep.sum(axis=1))
