"""The neighbour search of the asynchronous graph split into spatial tiles, exactly.

A new event's search reads the rings of the pixels at most ``radius_px`` columns away and then
pushes itself into its own pixel's ring; a pixel's ring depends only on the events at that
pixel. So the sensor's columns are cut into ``T`` tiles [x0, x1), and tile k keeps its own
rings for the columns [x0 - r, x1 + r) (clipped to the sensor): it walks every new event in
stream order, searches for the events of its own columns (they read only columns inside its
halo) and pushes the events of its halo columns without searching. Every ring a search reads
then holds exactly what the one global ring of that pixel would hold, so each event finds the
same sources in the same order as `event_graph.search_insert_t`, whatever the tile count and
whatever thread runs a tile (each event's row is written by the one tile that owns its column).

The tiles run in parallel on the graph threads (`run_tiles`); the halo costs each tile a pass
over the batch's x and the pushes of at most ``2 r`` extra columns.

Shapes: N new events, T tiles, H sensor rows, ``tw`` the widest tile with its halo, D the ring
depth; the rings are [T, H tw, D] int64 (about (W + 2 r T) / W times one global ring).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from eventad.runtime.core import threads
from eventad.runtime.graph.event_graph import T_NONE, _search


@dataclass(frozen=True)
class TileGeometry:
    """Column tiles of a W-pixel-wide sensor: tile k owns [x0[k], x1[k]) and keeps rings for
    [lo[k], hi[k]) = its columns widened by ``halo`` (clipped to the sensor)."""

    x0: np.ndarray  # int64 [T]
    x1: np.ndarray  # int64 [T]
    lo: np.ndarray  # int64 [T]
    hi: np.ndarray  # int64 [T]

    @property
    def count(self) -> int:
        return int(self.x0.shape[0])

    @property
    def ring_width(self) -> int:
        """Columns of the widest tile with its halo (``tw``)."""
        return int((self.hi - self.lo).max())


def tile_geometry(width: int, tiles: int, halo: int) -> TileGeometry:
    """``tiles`` column tiles of equal width (+-1) over ``width`` pixels with a ``halo``-column
    halo each; at most one tile per column."""
    if tiles < 1:
        raise ValueError(f"tiles {tiles!r}; expected >= 1")
    n = min(int(tiles), int(width))
    edges = (np.arange(n + 1, dtype=np.int64) * int(width)) // n
    x0, x1 = edges[:-1], edges[1:]
    lo = np.maximum(x0 - int(halo), 0)
    hi = np.minimum(x1 + int(halo), int(width))
    return TileGeometry(x0, x1, lo, hi)


def empty_rings(geom: TileGeometry, height: int, depth: int):
    """(ring [T, H tw, D] = -1, head [T, H tw] = 0, ring_t [T, H tw] = T_NONE) for `run_tiles`."""
    npix = int(height) * geom.ring_width
    t = geom.count
    return (
        np.full((t, npix, max(int(depth), 1)), -1, np.int64),
        np.zeros((t, npix), np.int64),
        np.full((t, npix), T_NONE, np.int64),
    )


@numba.njit(cache=True, nogil=True)
def _search_tile(
    k,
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
    x0,
    x1,
    xlo,
    xhi,
    height,
    dxs,
    dys,
    gate,
    k_max,
    buf,
    p,
):  # pragma: no cover - compiled
    """Tile k over the batch: search its own events (their rows go to ``buf[p], buf[p + 1],
    ...`` in stream order), push every event of its halo columns."""
    depth = ring.shape[2]
    tw = xhi - xlo
    rk, hk, tk = ring[k], head[k], ring_t[k]
    for i in range(x.shape[0]):
        xi = x[i]
        if xi < xlo or xi >= xhi:
            continue
        xl = xi - xlo
        if xi >= x0 and xi < x1:
            _search(
                xl, y[i], t[i], tcol, base, lo, pix_lo, rk, hk, tk, tw, height, dxs, dys, gate,
                k_max, buf[p],
            )  # fmt: skip
            p += 1
        q = y[i] * tw + xl
        rk[q, hk[q] % depth] = seq0 + i
        hk[q] += 1
        tk[q] = t[i]


@numba.njit(cache=True, nogil=True)
def _by_tile(x, x1):  # pragma: no cover - compiled
    """(order [N]: events sorted by owner tile, stream order within a tile; start [T + 1] of
    each tile's run); ``x1`` [T] the tiles' right edges (ascending)."""
    n_t = x1.shape[0]
    owner = np.empty(x.shape[0], np.int64)
    start = np.zeros(n_t + 1, np.int64)
    for i in range(x.shape[0]):
        k = np.searchsorted(x1, x[i], side="right")
        owner[i] = k
        start[k + 1] += 1
    for k in range(n_t):
        start[k + 1] += start[k]
    order = np.empty(x.shape[0], np.int64)
    fill = start[:-1].copy()
    for i in range(x.shape[0]):
        k = owner[i]
        order[fill[k]] = i
        fill[k] += 1
    return order, start


@numba.njit(cache=True, nogil=True)
def scatter_rows(order, buf, nbr, k_max):  # pragma: no cover - compiled
    """nbr[order[p], :k_max] = buf[p, :k_max]."""
    for p in range(order.shape[0]):
        i = order[p]
        for j in range(k_max):
            nbr[i, j] = buf[p, j]


@numba.njit(cache=True, nogil=True)
def search_tiles_serial(
    x,
    y,
    t,
    seq0,
    tcol,
    base,
    lo,
    ring,
    head,
    ring_t,
    x0,
    x1,
    xlo,
    xhi,
    height,
    dxs,
    dys,
    gate,
    k_max,
    nbr,
):  # pragma: no cover - compiled
    """`event_graph.search_insert_t` (causal insertion, no per-pixel cut) over column tiles,
    tile after tile: nbr[i, :k_max] = the sources of new event i (seq ``seq0 + i``), -1 padded.

    ``ring``/``head``/``ring_t``: `empty_rings` of the tiles, kept across calls; ``x0``..``xhi``
    the `TileGeometry` arrays. The tiles' pixels are local: q = y tw + (x - xlo[k]); a search
    near a tile edge that is not the sensor's never reaches past the halo, so the local bounds
    check is the sensor's. Each tile writes its rows into its own run of a buffer (in parallel
    no two threads write one cache line), copied to ``nbr`` afterwards."""
    no_cut = np.zeros(0, np.int64)
    order, start = _by_tile(x, x1)
    buf = np.empty((x.shape[0], nbr.shape[1]), np.int64)
    for k in range(x0.shape[0]):
        _search_tile(
            k, x, y, t, seq0, tcol, base, lo, no_cut, ring, head, ring_t, x0[k], x1[k], xlo[k],
            xhi[k], height, dxs, dys, gate, k_max, buf, start[k],
        )  # fmt: skip
    scatter_rows(order, buf, nbr, k_max)


@numba.njit(cache=True, nogil=True)
def search_one_tile(
    k,
    x,
    y,
    t,
    seq0,
    tcol,
    base,
    lo,
    ring,
    head,
    ring_t,
    x0,
    x1,
    xlo,
    xhi,
    height,
    dxs,
    dys,
    gate,
    k_max,
    buf,
    start,
):  # pragma: no cover - compiled
    """Tile k of `search_tiles_serial` alone (its rows into ``buf`` from ``start[k]``), without the
    GIL: tiles on separate Python threads run in parallel."""
    no_cut = np.zeros(0, np.int64)
    _search_tile(
        k, x, y, t, seq0, tcol, base, lo, no_cut, ring, head, ring_t, x0[k], x1[k], xlo[k],
        xhi[k], height, dxs, dys, gate, k_max, buf, start[k],
    )  # fmt: skip


def run_tiles(
    parallel: bool, x, y, t, seq0, tcol, base, lo, ring, head, ring_t, x0, x1, xlo, xhi, height,
    dxs, dys, gate, k_max, nbr,
) -> None:  # fmt: skip
    """The tiled search of one batch (arguments of `search_tiles_serial`): with ``parallel`` each tile
    is one `search_one_tile` call on the graph threads (runtime/core/threads.py `run_each`:
    Python threads, the kernel without the GIL; measured faster here than numba's prange over
    the tiles, which ran 2x slower than one thread on this 2-core host), else
    `search_tiles_serial`. The same rows either way."""
    if not parallel:
        search_tiles_serial(
            x, y, t, seq0, tcol, base, lo, ring, head, ring_t, x0, x1, xlo, xhi, height, dxs,
            dys, gate, k_max, nbr,
        )  # fmt: skip
        return
    order, start = _by_tile(x, x1)
    buf = np.empty((x.shape[0], nbr.shape[1]), np.int64)

    def one(k: int) -> None:
        search_one_tile(
            k, x, y, t, seq0, tcol, base, lo, ring, head, ring_t, x0, x1, xlo, xhi, height, dxs,
            dys, gate, k_max, buf, start,
        )  # fmt: skip

    threads.run_each(one, int(x0.shape[0]))
    scatter_rows(order, buf, nbr, k_max)
