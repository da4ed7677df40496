"""The event graph builder (the one implementation; the torch model and the async runtime use it).

Definition: DAGr's CUDA graph kernel as the published code runs it (shared/reference/model.md;
shared/golden/README.md "Graph kernel port" and "Kernel semantics pinned"). Events are indexed
0..N-1 in time order (t non-decreasing); "older" means a lower index, so of two events with the
same timestamp the later one in the stream is the newer.

1. Queues. Every pixel keeps a queue of its newest ``fifo_depth`` events (newest first). The
   batch builder inserts the WHOLE window before any search, so pixel q's queue holds the
   ``fifo_depth`` newest events of q in the window, newer ones than the searching event included.
2. Search, per event i at pixel (x, y): the self edge i -> i first; then the candidate pixels in
   SpiralOut order, ``(x + dx_k, y + dy_k)`` for k = 0 .. (2r+1)^2 - 1 (`spiral_offsets`: the
   pixel itself, then a square spiral +x, +y, -x, -y, so ring 1, ring 2, ... in turn); pixels
   outside the sensor are skipped; in a pixel's queue, newest first, entries j >= i are passed
   over, an older j with ``t_i - t_j > time_gate_us`` gives no edge (and, t being sorted, neither
   does any older entry); the search stops at ``max_neighbors`` edges counting the self edge.
3. Output: edges (src j, dst i), dst-major, each event's self edge first, then in visit order.
   Radius ``r = int(radius * W + 1)`` px, gate ``int(radius * time_window_us)`` us (config).

Equivalent form (the one kernel, `search_insert`): events are processed in index order, each
searches first and is then pushed into its own pixel's ring of ``min(max_neighbors - 1,
fifo_depth)`` entries (no deeper entry can be selected: at most max_neighbors - 1 come from one
pixel, newest first). The batch queue's content is reproduced by a per-pixel lower bound
``pix_lo[q]`` = index of q's ``fifo_depth``-th newest event of the window (`fifo_cutoff`): an entry
j of q is visible iff ``j >= pix_lo[q]``. The asynchronous runtime (runtime/incremental/event_graph.py)
runs the same kernel causally, without ``pix_lo``: it differs only when a pixel receives more
than ``fifo_depth`` events in the window. `search_insert_t` is the kernel with the time of each
pixel's newest pushed event kept beside the rings (``ring_t``): a candidate pixel whose newest
event is outside the gate is passed over without reading its ring (its walk would stop at that
first entry), the same neighbours with fewer memory reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from eventad.runtime.core import threads
from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import check_time_order


@dataclass(frozen=True)
class GraphParams:
    """Parameters of the event graph, in pixels and microseconds."""

    width: int
    height: int
    radius_px: int
    time_gate_us: int
    max_neighbors: int = 16
    fifo_depth: int = 128

    @classmethod
    def from_config(cls, cfg) -> GraphParams:
        """From a ModelConfig (eventad.runtime.core.config)."""
        g = cfg.graph
        return cls(
            cfg.sensor.width,
            cfg.sensor.height,
            cfg.radius_px,
            g.time_gate_us,
            g.max_neighbors,
            g.fifo_depth,
        )

    @property
    def ring_depth(self) -> int:
        """Entries a pixel's ring needs: ``min(max_neighbors - 1, fifo_depth)`` (>= 0)."""
        return max(0, min(self.max_neighbors - 1, self.fifo_depth))


@lru_cache(maxsize=16)
def _spiral(radius_px: int) -> tuple[np.ndarray, np.ndarray]:
    n = (2 * radius_px + 1) ** 2
    dx = np.zeros(n, np.int64)
    dy = np.zeros(n, np.int64)
    x = y = 0
    lap, leg = 1, 0  # leg: 0 = +x, 1 = +y, 2 = -x, 3 = -y; lap k ends at (-k, -k)
    for k in range(1, n):
        if leg == 0:
            x += 1
            leg += x == lap
        elif leg == 1:
            y += 1
            leg += y == lap
        elif leg == 2:
            x -= 1
            leg += -x == lap
        else:
            y -= 1
            if -y == lap:
                leg, lap = 0, lap + 1
        dx[k], dy[k] = x, y
    dx.flags.writeable = False
    dy.flags.writeable = False
    return dx, dy


def spiral_offsets(radius_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(dx, dy) int64 [(2r+1)^2]: DAGr's SpiralOut visiting order around a pixel.

    Starts at (0, 0); lap k (k = 1, 2, ...) walks +x until dx = k, +y until dy = k, -x until
    dx = -k, -y until dy = -k. The first (2m+1)^2 offsets are exactly the square |dx|, |dy| <= m.
    Read-only arrays (cached).
    """
    if radius_px < 0:
        raise InputError("graph", "negative radius", field="radius_px", expected=">= 0")
    return _spiral(int(radius_px))


@numba.njit(cache=True, nogil=True)
def fifo_cutoff(x, y, width, depth, pix_lo):  # pragma: no cover - compiled
    """pix_lo[q] = index of pixel q's ``depth``-th newest event (0 if it has fewer; 0 <= q < W*H).

    ``pix_lo`` must be zero on entry and sized W*H. One backward pass over the events.
    """
    cnt = np.zeros(pix_lo.shape[0], np.int64)
    for i in range(x.shape[0] - 1, -1, -1):
        q = y[i] * width + x[i]
        cnt[q] += 1
        if cnt[q] == depth:
            pix_lo[q] = i


T_NONE = np.iinfo(np.int64).min  # ``ring_t`` of a pixel that holds no event


@numba.njit(cache=True, nogil=True)
def _search(
    xi,
    yi,
    ti,
    tcol,
    base,
    floor0,
    pix_lo,
    ring,
    head,
    ring_t,
    width,
    height,
    dxs,
    dys,
    gate,
    k_max,
    row,
):  # pragma: no cover - compiled
    """One event's search (see `search_insert`): row[:k_max] = seqs found, -1 padded.

    A pixel whose newest entry is outside the gate (``ring_t[q] < ti - gate``, or no entry) is
    passed over without reading its ring: the ring walk would stop at that first entry.
    """
    depth = ring.shape[1]
    cut = pix_lo.shape[0] > 0
    n_off = dxs.shape[0]
    t_min = ti - gate
    found = 0
    for k in range(n_off):
        if found == k_max:
            break
        xx = xi + dxs[k]
        yy = yi + dys[k]
        if xx < 0 or yy < 0 or xx >= width or yy >= height:
            continue
        q = yy * width + xx
        if ring_t[q] < t_min:
            continue
        hq = head[q]
        c = min(hq, depth)
        slot = (hq - 1) % depth
        floor = max(floor0, pix_lo[q]) if cut else floor0
        for _ in range(c):  # newest first
            j = ring[q, slot]
            slot = slot - 1 if slot > 0 else depth - 1
            if j < floor or ti - tcol[j - base] > gate:
                break  # older entries are invisible / outside the gate too
            row[found] = j
            found += 1
            if found == k_max:
                break
    for k in range(found, k_max):
        row[k] = -1


@numba.njit(cache=True, nogil=True)
def search_insert_t(
    x,
    y,
    t,
    seq0,
    tcol,
    base,
    lo,
    pix_lo,
    ring,
    head,
    ring_t,
    width,
    height,
    dxs,
    dys,
    gate,
    k_max,
    nbr,
):  # pragma: no cover - compiled
    """`search_insert` with the rings' newest times kept in ``ring_t`` [W*H] (int64, the time of
    pixel q's newest pushed event, `T_NONE` for an empty pixel; updated by each push), which
    lets the search skip stale pixels (`_search`). Same results as `search_insert`."""
    depth = ring.shape[1]
    for i in range(x.shape[0]):
        _search(
            x[i], y[i], t[i], tcol, base, lo, pix_lo, ring, head, ring_t, width, height, dxs, dys,
            gate, k_max, nbr[i],
        )  # fmt: skip
        q = y[i] * width + x[i]
        ring[q, head[q] % depth] = seq0 + i
        head[q] += 1
        ring_t[q] = t[i]


@numba.njit(cache=True, nogil=True)
def search_insert(
    x, y, t, seq0, tcol, base, lo, pix_lo, ring, head, width, height, dxs, dys, gate, k_max, nbr
):  # pragma: no cover - compiled
    """Neighbours of new events, then their insertion into the per-pixel rings (the one kernel).

    New event i has sequence number ``seq0 + i``; ``tcol[seq - base]`` is the time of a stored
    event; entries with seq < ``lo`` have expired, and with ``pix_lo.shape[0] > 0`` an entry of
    pixel q is visible only if seq >= ``pix_lo[q]`` (the batch queue, see the module docstring).
    ``ring[q, :]`` holds pixel q's newest ``ring.shape[1]`` seqs (``head[q]`` = events pushed).
    For each i: nbr[i, :k_max] = seqs found in spiral order (``dxs``, ``dys``), newest first
    within a pixel, at most k_max, -1 padded; then i is pushed. Requires k_max >= 1 and
    ring.shape[1] >= 1. (`search_insert_t` is this kernel with the newest times kept across
    calls; here they are read from the rings, O(W H).)
    """
    depth = ring.shape[1]
    ring_t = np.full(head.shape[0], T_NONE, np.int64)
    for q in range(head.shape[0]):
        if head[q] > 0:
            j = ring[q, (head[q] - 1) % depth]
            if j >= lo:  # an expired newest entry stops the walk at once: as if empty
                ring_t[q] = tcol[j - base]
    search_insert_t(
        x, y, t, seq0, tcol, base, lo, pix_lo, ring, head, ring_t, width, height, dxs, dys, gate,
        k_max, nbr,
    )  # fmt: skip


@numba.njit(cache=True, nogil=True)
def replay_search(
    x, y, t, seq0, want, ring, head, ring_t, width, height, dxs, dys, gate, k_max, nbr
):  # pragma: no cover - compiled
    """Causal searches of some events of a stored stretch, from empty rings (the same search).

    Events i = 0..N-1 (seq ``seq0 + i``, time-sorted) are pushed in order into ``ring`` /
    ``head`` / ``ring_t``, which must be empty on entry (``head`` all zero, ``ring_t`` all
    `T_NONE`; so they are again on return). Before its push, every event with ``want[i]``
    searches exactly as `search_insert` with ``lo = seq0`` (no ``pix_lo``): its row r (r-th
    wanted event) of ``nbr`` gets the seqs found. Gives the asynchronous graph's in-edges of old
    events over the live window ``seq0..`` (runtime/incremental/event_graph.py, re-search after
    expiry).
    """
    depth = ring.shape[1]
    no_cut = np.zeros(0, np.int64)
    r = 0
    for i in range(x.shape[0]):
        if want[i]:
            _search(
                x[i], y[i], t[i], t, seq0, seq0, no_cut, ring, head, ring_t, width, height, dxs,
                dys, gate, k_max, nbr[r],
            )  # fmt: skip
            r += 1
        q = y[i] * width + x[i]
        ring[q, head[q] % depth] = seq0 + i
        head[q] += 1
        ring_t[q] = t[i]
    for i in range(x.shape[0]):
        q = y[i] * width + x[i]
        head[q] = 0
        ring_t[q] = T_NONE


PARALLEL_MIN_EVENTS = 20_000  # batch windows below: the serial `search_insert`
# The parallel search does ~3.3x the serial one's work (a binary search per visited pixel, the
# pixel lists): measured 1.02 s at 2 threads vs 0.61 s serial on a 700 k-event window
# (bench/bench_kernels.py "build_event_graph", 2-core Xeon, load 1.1-1.4), so it can only pay
# from about 4 threads.
PARALLEL_SEARCH_MIN_THREADS = 4


@numba.njit(cache=True, nogil=True)
def pixel_lists(x, y, width, npix):  # pragma: no cover - compiled
    """Events by pixel (stable counting sort): pixel q's events, oldest first, are
    ``plist[pstart[q]:pstart[q + 1]]``. Returns (pstart int64 [npix + 1], plist int64 [N])."""
    pstart = np.zeros(npix + 1, np.int64)
    for i in range(x.shape[0]):
        pstart[y[i] * width + x[i] + 1] += 1
    for q in range(npix):
        pstart[q + 1] += pstart[q]
    fill = pstart[:-1].copy()
    plist = np.empty(x.shape[0], np.int64)
    for i in range(x.shape[0]):
        q = y[i] * width + x[i]
        plist[fill[q]] = i
        fill[q] += 1
    return pstart, plist


@numba.njit(inline="always")
def _search_window(
    i, x, y, t, pstart, plist, pix_lo, width, height, dxs, dys, gate, k_max, depth, row
):  # pragma: no cover - compiled
    """`_search` of event i in the batch builder, read from the window's per-pixel lists.

    The ring `search_insert` would hold for pixel q when i searches is q's newest ``depth``
    events older than i: found by a binary search for i in q's list. Nothing is written but
    ``row``, so events can search in parallel.
    """
    found = 0
    for k in range(dxs.shape[0]):
        if found == k_max:
            break
        xx = x[i] + dxs[k]
        yy = y[i] + dys[k]
        if xx < 0 or yy < 0 or xx >= width or yy >= height:
            continue
        q = yy * width + xx
        a = pstart[q]
        lo = a
        hi = pstart[q + 1]
        while lo < hi:  # first entry >= i
            mid = (lo + hi) >> 1
            if plist[mid] < i:
                lo = mid + 1
            else:
                hi = mid
        c = min(lo - a, depth)
        floor = pix_lo[q]
        for m in range(lo - 1, lo - 1 - c, -1):  # newest first
            j = plist[m]
            if j < floor or t[i] - t[j] > gate:
                break
            row[found] = j
            found += 1
            if found == k_max:
                break
    for k in range(found, k_max):
        row[k] = -1


@numba.njit(cache=True, nogil=True, parallel=True)
def search_batch_parallel(
    x, y, t, pstart, plist, pix_lo, width, height, dxs, dys, gate, k_max, depth, nbr
):  # pragma: no cover - compiled
    """nbr[i] of every event of a batch window, as `search_insert` from empty rings with
    ``pix_lo`` gives it, in parallel over events (each reads the fixed lists, writes its row)."""
    for i in numba.prange(x.shape[0]):
        _search_window(
            i, x, y, t, pstart, plist, pix_lo, width, height, dxs, dys, gate, k_max, depth,
            nbr[i],
        )  # fmt: skip


def check_events(x: np.ndarray, y: np.ndarray, t: np.ndarray, params: GraphParams, source: str):
    """InputError unless x in [0, W), y in [0, H), t non-decreasing, equal lengths."""
    if not (x.shape == y.shape == t.shape) or x.ndim != 1:
        raise InputError(
            source,
            "x, y, t must be 1-D arrays of one length",
            field="x/y/t",
            got=f"{x.shape}, {y.shape}, {t.shape}",
        )
    if x.size == 0:
        return
    for name, v, n in (("x", x, params.width), ("y", y, params.height)):
        lo, hi = int(v.min()), int(v.max())
        if lo < 0 or hi >= n:
            raise InputError(
                source, "event outside the sensor", field=name, expected=f"0..{n - 1}",
                got=f"{lo}..{hi}",
            )  # fmt: skip
    check_time_order(t, source, hint=None)


def build_event_graph(
    x: np.ndarray, y: np.ndarray, t: np.ndarray, params: GraphParams
) -> tuple[np.ndarray, np.ndarray]:
    """Edges (src, dst) of the event graph over N time-sorted events (the module's definition).

    x, y: integer pixel coordinates [N] inside the sensor; t: microseconds [N], non-decreasing.
    Returns int64 arrays [E], dst-major; every event has its self edge first (src == dst), then
    up to ``max_neighbors - 1`` older neighbours in spiral visit order. Bad input: InputError.
    """
    x = np.ascontiguousarray(x, dtype=np.int64)
    y = np.ascontiguousarray(y, dtype=np.int64)
    t = np.ascontiguousarray(t, dtype=np.int64)
    check_events(x, y, t, params, "events")
    k_max = params.max_neighbors - 1
    depth = params.ring_depth
    n = int(x.shape[0])
    idx = np.arange(n, dtype=np.int64)
    if n == 0 or depth <= 0:
        return idx, idx.copy()
    npix = params.width * params.height
    pix_lo = np.zeros(npix, np.int64)
    fifo_cutoff(x, y, int(params.width), int(params.fifo_depth), pix_lo)
    nbr = np.empty((n, k_max), np.int64)
    dxs, dys = spiral_offsets(params.radius_px)
    if n >= PARALLEL_MIN_EVENTS and threads.apply() >= PARALLEL_SEARCH_MIN_THREADS:
        pstart, plist = pixel_lists(x, y, int(params.width), npix)
        search_batch_parallel(
            x, y, t, pstart, plist, pix_lo, int(params.width), int(params.height), dxs, dys,
            int(params.time_gate_us), int(k_max), int(depth), nbr,
        )  # fmt: skip
    else:
        ring = np.empty((npix, depth), np.int64)
        head = np.zeros(npix, np.int64)
        ring_t = np.full(npix, T_NONE, np.int64)
        search_insert_t(
            x, y, t, 0, t, 0, 0, pix_lo, ring, head, ring_t, int(params.width),
            int(params.height), dxs, dys, int(params.time_gate_us), int(k_max), nbr,
        )  # fmt: skip
    full = np.concatenate([idx[:, None], nbr], axis=1)  # self edge first, then visit order
    keep = full >= 0
    return full[keep], np.repeat(idx, keep.sum(axis=1))
