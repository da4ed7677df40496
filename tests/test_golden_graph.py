"""The event graph against the published code's recorded edges (shared/golden, graph and e2e).

Edges are structural: they must match exactly, order included (golden README "Tolerances").
"""

from __future__ import annotations

import numpy as np
import pytest

from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.graph.event_graph import GraphParams, build_event_graph
from eventad.runtime.incremental.event_graph import IncrementalEventGraph
from tests.golden import GOLDEN, layout, load_npz

pytestmark = pytest.mark.skipif(GOLDEN is None, reason="shared/golden fixtures not present")

W, H, T = 213, 160, 1_000_000


def _params() -> GraphParams:
    """DAGr-S at 213x160 as EV_TGN derives it: r = int(radius*W + 1), gate = int(radius*T)."""
    args = layout()["architecture"]["args"]
    radius = float(args["radius"])
    return GraphParams(W, H, int(radius * W + 1), int(radius * T), int(args["max_neighbors"]), 128)


def _denormalised(pos: np.ndarray) -> np.ndarray:
    """EV_TGN's kernel input: int(pos * [W, H, T] + 1e-3), in float32 as torch computes it."""
    scaled = np.array([W, H, T], np.float32) * pos.astype(np.float32) + np.float32(1e-3)
    return scaled.astype(np.int64)


def test_graph_npz_edges_exact():
    g = load_npz("graph")
    p = _params()
    assert (p.radius_px, p.time_gate_us) == (3, 10_000)  # the README's pinned values
    x, y, t = (g[k].astype(np.int64) for k in ("ev_x", "ev_y", "ev_t"))
    # the loader's integers are what the kernel sees (int(pos*[W,H,T] + 1e-3) is exact here)
    np.testing.assert_array_equal(_denormalised(g["batch.pos"]), np.stack([x, y, t], axis=1))
    src, dst = build_event_graph(x, y, t, p)
    ei = g["edge_index"]
    assert src.size == ei.shape[1] == 50_771  # the README's count for seed 0
    np.testing.assert_array_equal(src, ei[0])
    np.testing.assert_array_equal(dst, ei[1])


def test_graph_npz_probes_the_queue_depth():
    """The hot pixel (> 128 events) makes causal insertion differ: the fixture can tell them apart."""
    g = load_npz("graph")
    p = _params()
    x, y = g["ev_x"].astype(np.int64), g["ev_y"].astype(np.int64)
    assert np.bincount(y * W + x).max() > p.fifo_depth
    ev = np.zeros(x.size, dtype=EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"], ev["p"] = x, y, g["ev_t"], g["ev_p"]
    inc = IncrementalEventGraph(p, window_us=2 * T)
    inc.update(ev)
    s, d = inc.window_edges()
    ei = g["edge_index"]
    assert s.size > ei.shape[1]  # the causal queue still holds the hot pixel's older events
    # apart from the hot pixel, causal and batch insertion agree
    hot = np.flatnonzero(np.bincount(y * W + x) > p.fifo_depth)
    near = np.zeros(x.size, bool)
    for q in hot.tolist():
        near |= (np.abs(x - q % W) <= p.radius_px) & (np.abs(y - q // W) <= p.radius_px)
    far = ~near
    keep_b = far[ei[1]]
    keep_c = far[d]
    np.testing.assert_array_equal(s[keep_c], ei[0][keep_b])
    np.testing.assert_array_equal(d[keep_c], ei[1][keep_b])


def test_e2e_batch_edges_exact():
    """Each frame of the 3-frame batch is its own graph; indices are global over the batch."""
    e = load_npz("e2e")
    b = e["batch.batch"]
    xyt = _denormalised(e["batch.pos"])
    src, dst = [], []
    for f in np.unique(b).tolist():
        m = np.flatnonzero(b == f)
        assert np.all(np.diff(m) == 1)  # frames are contiguous in the collated batch
        s, d = build_event_graph(xyt[m, 0], xyt[m, 1], xyt[m, 2], _params())
        src.append(s + m[0])
        dst.append(d + m[0])
    ei = e["graph.edge_index"]
    np.testing.assert_array_equal(np.concatenate(src), ei[0])
    np.testing.assert_array_equal(np.concatenate(dst), ei[1])
