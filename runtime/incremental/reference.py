"""From-scratch references for the asynchronous runtime, and the batch MAC count.

``reference_forward`` is the batch computation of a window (``build_structure``, spline
convolutions, pooling, exactly as ``GraphNetwork.run``) with one generalisation: every event
carries the index of the frame whose fusion maps it samples (its stamp), and a pooled node uses
the frame of its newest member (the maximum stamp of its members). With one stamp for every
event it is ``GraphNetwork.run`` (tested). The incremental state (runtime/incremental/network.py)
must equal it after any sequence of micro-batches.

``batch_macs`` counts the multiply-accumulates of a from-scratch pass with the same
convention as the incremental counter (runtime/incremental/network.py module docstring).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from eventad.runtime.graph.network import GraphNetwork, StageGraph, linear, spline_conv
from eventad.runtime.graph.sampling import sample_nodes
from eventad.runtime.graph.voxel_pooling import reduce_features
from eventad.runtime.incremental.event_graph import IncrementalEventGraph
from eventad.runtime.incremental.network import NO_FRAME, IncrementalGNN, MacCounter, UpdateStats

__all__ = [
    "IncrementalEventGraph",
    "IncrementalGNN",
    "MacCounter",
    "StageResult",
    "UpdateStats",
    "batch_macs",
    "reference_forward",
]


@dataclass(frozen=True)
class StageResult:
    """One stage of a from-scratch pass: positions, edges, h = relu(S_a(xin)) and output."""

    pos: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    h: np.ndarray
    out: np.ndarray


def _sample(
    frames: Mapping[int, Sequence[np.ndarray]],
    level: int,
    pos_norm: np.ndarray,
    stamps: np.ndarray,
    channels: int,
    width: int,
    height: int,
) -> np.ndarray:
    out = np.zeros((pos_norm.shape[0], channels), np.float32)
    for s in np.unique(stamps).tolist():
        if s == NO_FRAME:
            continue
        m = stamps == s
        out[m] = sample_nodes(frames[s][level], pos_norm[m], width, height)
    return out


def reference_forward(
    net: GraphNetwork,
    events: np.ndarray,
    stamps: np.ndarray,
    frames: Mapping[int, Sequence[np.ndarray]],
    structure: list[StageGraph] | None = None,
) -> list[StageResult]:
    """Every stage of the window ``events`` from scratch; event i samples ``frames[stamps[i]]``.

    ``frames[k]`` holds the 5 fusion maps [C_l, h_l, w_l] of frame k; stamp -1 means "no frame
    yet" (zero image features).
    """
    p = net.params
    w_, h_ = p.width, p.height
    graphs = net.structure(events) if structure is None else structure
    pos_norm = graphs[0].pos_norm
    stamps = np.asarray(stamps, np.int64)
    c_img0 = net.stages[0].skip_weight.shape[0] - 3
    x = np.concatenate(
        [
            events["p"].astype(np.float32)[:, None],
            _sample(frames, 0, pos_norm, stamps, c_img0, w_, h_),
        ],
        axis=1,
    )
    results = []
    for i, (st, g) in enumerate(zip(net.stages, graphs, strict=False)):
        pos, src, dst = g.pos, g.src, g.dst
        xin = np.concatenate([x, g.pos_norm[:, :2]], axis=1)
        h = np.maximum(spline_conv(xin, pos, src, dst, st.conv_a, w_, h_), 0.0)
        out = np.maximum(
            spline_conv(h, pos, src, dst, st.conv_b, w_, h_)
            + linear(xin, st.skip_weight)
            + st.skip_bias,
            0.0,
        ).astype(np.float32)
        results.append(StageResult(pos, src, dst, h, out))
        if g.pool is None:
            break
        c_img = net.stages[i + 1].skip_weight.shape[0] - 2 - out.shape[1]
        img = _sample(frames, i + 1, g.pos_norm, stamps, c_img, w_, h_)
        x = np.concatenate([out, img], axis=1)
        x = reduce_features(x, g.pool, st.pool_reduce)
        if g.pool.num_nodes:
            stamps = np.maximum.reduceat(stamps[g.pool.order], g.pool.starts)
        else:
            stamps = np.zeros(0, np.int64)
    return results


def batch_macs(net: GraphNetwork, structure: list[StageGraph]) -> MacCounter:
    """MACs of one from-scratch pass over a window's structure (the incremental convention)."""
    macs = MacCounter()
    for st, g in zip(net.stages, structure, strict=False):
        n = g.pos.shape[0]
        e = g.src.shape[0]  # stage 0: self edges included, as build_event_graph returns them
        for part, w in (("conv_a", st.conv_a), ("conv_b", st.conv_b)):
            ci, co = w.root.shape
            key = f"{st.name}.{part}"
            macs.add(f"{key}.root", n * ci * co)
            macs.add(f"{key}.msg", e * ci * co)  # one C_in x C_out matrix per edge, both modes
        ci, co = st.skip_weight.shape
        macs.add(f"{st.name}.skip", n * ci * co)
    return macs
