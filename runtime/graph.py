"""The event graph builder (the one implementation; the torch model uses it too).

Definition (DAGr, shared/reference/model.md):
- each event i connects to older events j (lower index; events are sorted by time) whose pixel
  lies in the (2r+1)^2 square around i's pixel and with ``t_i - t_j <= time_gate_us``;
- only the newest ``fifo_depth`` events of each pixel are visible (per-pixel FIFO);
- neighbours are taken newest first, at most ``max_neighbors`` counting the self edge i -> i;
- edges point from the older event (source) to the newer one (destination).

Vectorised: events are sorted by (pixel, index) once; for every offset of the square two
binary searches find, per event, the run of candidate events at that neighbouring pixel. A pixel
can contribute at most ``max_neighbors - 1`` candidates, so the global newest-first selection is
exact after taking at most that many per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
        """From a ModelConfig (eventad.runtime.config)."""
        g = cfg.graph
        return cls(cfg.sensor.width, cfg.sensor.height, cfg.radius_px, g.time_gate_us,
                   g.max_neighbors, g.fifo_depth)


def build_event_graph(
    x: np.ndarray, y: np.ndarray, t: np.ndarray, params: GraphParams
) -> tuple[np.ndarray, np.ndarray]:
    """Edges (src, dst) of the event graph over N time-sorted events.

    x, y: integer pixel coordinates [N]; t: microseconds [N], non-decreasing.
    Returns int64 arrays [E] sorted by dst, then newest source first; every event has its self
    edge first (src == dst), then up to ``max_neighbors - 1`` older neighbours.
    """
    n = int(x.shape[0])
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    x = x.astype(np.int64)
    y = y.astype(np.int64)
    t = t.astype(np.int64)
    k_max = params.max_neighbors - 1
    per_pixel = min(k_max, params.fifo_depth)
    idx = np.arange(n, dtype=np.int64)
    if per_pixel <= 0:
        return idx.copy(), idx.copy()

    w = params.width
    pix = y * w + x
    order = np.lexsort((idx, pix))  # by pixel, then by age
    pix_sorted = pix[order]
    t_rel = t - t.min()
    span = int(t_rel.max()) + 2
    key_idx = pix_sorted * n + order  # monotone within the sorted array
    key_t = pix_sorted * span + t_rel[order]
    t_lo = np.maximum(t_rel - params.time_gate_us, 0)

    r = params.radius_px
    # Queries walk the events in (pixel, age) order, so both key sequences below are increasing
    # and numpy's searchsorted runs much faster than on unsorted queries.
    xs, ys = x[order], y[order]
    t_lo_sorted = t_lo[order]
    src_parts: list[np.ndarray] = []
    dst_parts: list[np.ndarray] = []
    for dy in range(-r, r + 1):
        yy = ys + dy
        for dx in range(-r, r + 1):
            xx = xs + dx
            inside = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < params.height)
            if not inside.any():
                continue
            dst = order[inside]
            q = pix_sorted[inside] + (dy * w + dx)
            hi = np.searchsorted(key_idx, q * n + dst, side="left")  # older than dst
            lo = np.searchsorted(key_t, q * span + t_lo_sorted[inside], side="left")  # in the gate
            lo = np.maximum(lo, hi - per_pixel)
            count = hi - lo
            keep = count > 0
            if not keep.any():
                continue
            count = count[keep]
            dst = dst[keep]
            hi = hi[keep]
            # positions hi-1, hi-2, ..., hi-count for each dst
            total = int(count.sum())
            step = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(count) - count, count)
            src_parts.append(order[np.repeat(hi, count) - 1 - step])
            dst_parts.append(np.repeat(dst, count))

    if src_parts:
        src = np.concatenate(src_parts)
        dst = np.concatenate(dst_parts)
        # newest first per destination: sort by (dst, -src), keep the first k_max of each dst
        o = np.argsort(dst * n + (n - 1 - src), kind="stable")  # one int64 key: (dst, -src)
        src, dst = src[o], dst[o]
        starts = np.searchsorted(dst, dst, side="left")
        rank = np.arange(dst.shape[0]) - starts
        keep = rank < k_max
        src, dst = src[keep], dst[keep]
    else:
        src = dst = np.zeros(0, dtype=np.int64)
    # prepend self edges and order by dst (stable: self edge first)
    all_src = np.concatenate([idx, src])
    all_dst = np.concatenate([idx, dst])
    o = np.argsort(all_dst, kind="stable")
    return all_src[o], all_dst[o]
