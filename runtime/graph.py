"""The event graph builder (the one implementation; the torch model and the async runtime use it).

Definition (DAGr, shared/reference/model.md):
- each event i connects to older events j (lower index; events are sorted by time) whose pixel
  lies in the (2r+1)^2 square around i's pixel and with ``t_i - t_j <= time_gate_us``;
- only the newest ``fifo_depth`` events of each pixel are visible (per-pixel FIFO);
- neighbours are taken newest first, at most ``max_neighbors`` counting the self edge i -> i;
- edges point from the older event (source) to the newer one (destination).

Implementation: one pass over the events in time order (numba). Each pixel keeps a ring of its
newest ``min(max_neighbors - 1, fifo_depth)`` events (no deeper entry can ever be selected);
an event reads the rings of the (2r+1)^2 pixels around it newest first into a sorted top-k
list, leaving a pixel at the time gate or as soon as its entries are older than the current
k-th newest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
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


@numba.njit(cache=True, nogil=True)
def _build(x, y, t, width, height, r, gate, k_max, per_pixel):  # pragma: no cover - compiled
    n = x.shape[0]
    ring = np.empty((width * height, per_pixel), np.int64)
    head = np.zeros(width * height, np.int64)  # number of events pushed per pixel
    src = np.empty(n * (k_max + 1), np.int64)
    dst = np.empty(n * (k_max + 1), np.int64)
    top = np.empty(k_max + 1, np.int64)  # selected neighbours, newest (largest index) first
    m = 0
    for i in range(n):
        xi, yi, ti = x[i], y[i], t[i]
        found = 0
        for yy in range(max(yi - r, 0), min(yi + r + 1, height)):
            for xx in range(max(xi - r, 0), min(xi + r + 1, width)):
                q = yy * width + xx
                c = min(head[q], per_pixel)
                slot = (head[q] - 1) % per_pixel if c > 0 else 0
                for _ in range(c):  # this pixel's ring, newest first
                    j = ring[q, slot]
                    slot = slot - 1 if slot > 0 else per_pixel - 1
                    if ti - t[j] > gate:
                        break  # older entries of this pixel are outside the gate too
                    if found == k_max and j < top[k_max - 1]:
                        break  # older entries of this pixel cannot enter the top k either
                    # insert j into the descending top list
                    p = found if found < k_max else k_max - 1
                    while p > 0 and top[p - 1] < j:
                        top[p] = top[p - 1]
                        p -= 1
                    top[p] = j
                    if found < k_max:
                        found += 1
        src[m] = i
        dst[m] = i
        m += 1
        for k in range(found):
            src[m] = top[k]
            dst[m] = i
            m += 1
        if k_max > 0:
            q = yi * width + xi
            ring[q, head[q] % per_pixel] = i
            head[q] += 1
    return src[:m], dst[:m]


def build_event_graph(
    x: np.ndarray, y: np.ndarray, t: np.ndarray, params: GraphParams
) -> tuple[np.ndarray, np.ndarray]:
    """Edges (src, dst) of the event graph over N time-sorted events.

    x, y: integer pixel coordinates [N]; t: microseconds [N], non-decreasing.
    Returns int64 arrays [E] sorted by dst, then newest source first; every event has its self
    edge first (src == dst), then up to ``max_neighbors - 1`` older neighbours.
    """
    k_max = params.max_neighbors - 1
    per_pixel = max(0, min(k_max, params.fifo_depth))
    return _build(np.ascontiguousarray(x, dtype=np.int64), np.ascontiguousarray(y, dtype=np.int64),
                  np.ascontiguousarray(t, dtype=np.int64), int(params.width), int(params.height),
                  int(params.radius_px), int(params.time_gate_us), int(k_max) if per_pixel else 0,
                  int(max(per_pixel, 1)))
