"""The graph branch in numpy: LUT spline convolutions, skip layers, pooling, graph detection head.

Each of the five stages (conv1, layer2..layer5) is a DAGr ``Layer`` with batch norm folded:
    h   = relu(S_a(x))                      S(x)_i = x_i R + b + sum_{j -> i} x_j W(e_ji)
    out = relu(S_b(h) + x W_skip + b_skip)
where W(e) comes from the layer's lookup table (mode "lut": one gather + one matrix product per
edge) or from its 25 folded kernels and the per-offset basis (mode "kernel", used where a dense
LUT would exceed the bundle's size cap). Both are exact per integer offset (runtime/spline.py).

Data flow (DAGr order): the image map of stage l is sampled at stage l-1's output nodes *before*
pooling and max-pooled with the node features; then (x/W, y/H) is concatenated.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numba
import numpy as np

from eventad.runtime import int8
from eventad.runtime.graph import GraphParams, build_event_graph
from eventad.runtime.pooling import PoolResult, reduce_features, voxel_pool
from eventad.runtime.sampling import bilinear_sample, normalised_positions
from eventad.runtime.spline import edge_attributes, lut_index, spline_basis

STAGES = ("conv1", "layer2", "layer3", "layer4", "layer5")


@dataclass(frozen=True)
class SplineWeights:
    """One folded spline convolution. lut: [(2r+1)^2, C_in, C_out]; kernel: [K*K, C_in, C_out]."""

    root: np.ndarray  # [C_in, C_out]
    bias: np.ndarray  # [C_out]
    mode: str  # "lut" | "kernel"
    table: np.ndarray
    radius: int  # LUT radius r (mode "lut")
    max_offset: float  # normalised M of this stage
    kernel_size: int


@dataclass(frozen=True)
class Stage:
    name: str
    conv_a: SplineWeights
    conv_b: SplineWeights
    skip_weight: np.ndarray  # [C_in, C_out]
    skip_bias: np.ndarray  # [C_out]
    pool_grid: tuple[int, int] | None  # pooling after this stage
    pool_reduce: str | None


@dataclass(frozen=True)
class DetHead:
    """Per-node YOLOX-style head of one output scale: SiLU(x W1 + b1) W2 + b2 -> [reg4, obj1, cls]."""

    stem_weight: np.ndarray
    stem_bias: np.ndarray
    pred_weight: np.ndarray
    pred_bias: np.ndarray


@dataclass(frozen=True)
class StageGraph:
    """Structure of one stage: integer pixel positions [N, 2], edges, pooling to the next stage."""

    pos: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    pool: PoolResult | None


def build_structure(
    events: np.ndarray, params: GraphParams, pool_grids: list[tuple[int, int] | None]
) -> list[StageGraph]:
    """The graph of every stage for a window of events: event graph, then pooled graphs.

    Depends on events only (not on features), so the torch reference and the numpy runtime share
    it. ``pool_grids[i]`` is the pooling after stage i (None for the last stage).
    """
    pos = np.stack([events["x"], events["y"]], axis=1).astype(np.int64)
    src, dst = build_event_graph(events["x"], events["y"], events["t"], params)
    stages = []
    for grid in pool_grids:
        pool = (
            None if grid is None else voxel_pool(pos, src, dst, grid, params.width, params.height)
        )
        stages.append(StageGraph(pos, src, dst, pool))
        if pool is None:
            break
        pos, src, dst = pool.pos, pool.src, pool.dst
    return stages


@dataclass
class GraphState:
    """Nodes of one stage's output: integer pixel positions, features and edges."""

    pos: np.ndarray  # [N, 2] int64
    feats: np.ndarray  # [N, C] float32
    src: np.ndarray
    dst: np.ndarray


@dataclass
class GraphOutput:
    """Outputs of a window: stage-4 and stage-5 nodes, graph detection maps, and counts."""

    scale1: GraphState
    scale2: GraphState
    det: list[np.ndarray]  # per scale [5 + nc, h, w] (zeros where no node)
    counts: dict[str, int] = field(default_factory=dict)


def edge_terms(
    pos: np.ndarray, src: np.ndarray, dst: np.ndarray, w: SplineWeights, width: int, height: int
):
    """What a stage's convs need per edge: LUT rows (mode "lut") or (basis index, weight)."""
    dx = pos[src, 0] - pos[dst, 0]
    dy = pos[src, 1] - pos[dst, 1]
    if w.mode == "lut":
        return lut_index(dx, dy, w.radius)
    index, weight = spline_basis(
        edge_attributes(dx, dy, width, height, w.max_offset), w.kernel_size
    )
    return index, weight.astype(np.float32)


def spline_conv(
    x: np.ndarray,
    pos: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
    w: SplineWeights,
    width: int,
    height: int,
    terms=None,
) -> np.ndarray:
    """S(x) for node features x [N, C_in] on edges src -> dst; returns [N, C_out] float32.

    ``terms``: `edge_terms` of this graph, shared by the convs of a stage (computed if None).
    """
    if not isinstance(w, SplineWeights):  # int8 layer (runtime/int8.py) computes itself
        return w.apply(x, pos, src, dst, width, height)
    n = x.shape[0]
    out = x @ w.root + w.bias
    if src.shape[0] == 0:
        return out.astype(np.float32)
    if terms is None:
        terms = edge_terms(pos, src, dst, w, width, height)
    c_out = w.root.shape[1]
    agg = np.zeros((n, c_out), dtype=np.float32)
    if w.mode == "lut":
        _lut_messages(np.ascontiguousarray(x, dtype=np.float32), src, dst, terms, w.table, agg)
    else:
        index, weight = terms
        kk = w.table.shape[0]
        z = (x @ w.table.transpose(1, 0, 2).reshape(x.shape[1], kk * c_out)).reshape(n * kk, c_out)
        gathered = z[src[:, None] * kk + index]  # [E, 4, C_out]
        np.add.at(agg, dst, np.einsum("ek,eko->eo", weight, gathered))
    out += agg
    return out.astype(np.float32, copy=False)


@numba.njit(cache=True, nogil=True)
def _lut_messages(x, src, dst, rows, table, agg):  # pragma: no cover - compiled
    """agg[dst_e] += x[src_e] @ table[rows_e] for every edge e (one gather + one mat-vec)."""
    c_in = x.shape[1]
    c_out = table.shape[2]
    for e in range(src.shape[0]):
        s, d, r = src[e], dst[e], rows[e]
        for c in range(c_in):
            v = x[s, c]
            if v != 0.0:
                for o in range(c_out):
                    agg[d, o] += v * table[r, c, o]


def _relu(a: np.ndarray) -> np.ndarray:
    return np.maximum(a, 0.0)


def _silu(a: np.ndarray) -> np.ndarray:
    return a / (1.0 + np.exp(-a))


class GraphNetwork:
    """The numpy graph branch of a bundle."""

    def __init__(
        self,
        stages: list[Stage],
        det_heads: list[DetHead],
        params: GraphParams,
        det_maps: list[tuple[int, int]],
    ) -> None:
        self.stages = stages
        self.det_heads = det_heads
        self.params = params
        self.det_maps = det_maps  # (h, w) of each detection scale (the CNN head's map size)

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], meta: dict) -> GraphNetwork:
        """Build from graph.npz arrays and the manifest's ``graph`` section (docs/bundle.md)."""
        k = int(meta["kernel_size"])
        stages = []
        for layer in meta["layers"]:
            name = layer["name"]

            def conv(part: str, layer=layer, name=name) -> SplineWeights:
                if int8.is_int8(layer, part):  # written by `eventad quantize`
                    return int8.spline_weights(arrays, layer, part, k)
                mode = layer["mode"]
                table = arrays[f"{name}.{part}.{'lut' if mode == 'lut' else 'kernel'}"]
                if mode == "lut":
                    r = int(layer["lut_radius"])
                    table = table.reshape((2 * r + 1) ** 2, table.shape[-2], table.shape[-1])
                return SplineWeights(
                    arrays[f"{name}.{part}.root"],
                    arrays[f"{name}.{part}.bias"],
                    mode,
                    table,
                    int(layer["lut_radius"]),
                    float(layer["max_offset"]),
                    k,
                )

            pool = layer.get("pool")
            skip = (
                int8.linear(arrays, layer, "skip")
                if int8.is_int8(layer, "skip")
                else arrays[f"{name}.skip.weight"]
            )
            stages.append(
                Stage(
                    name,
                    conv("conv_a"),
                    conv("conv_b"),
                    skip,
                    arrays[f"{name}.skip.bias"],
                    tuple(pool["grid"]) if pool else None,
                    pool["reduce"] if pool else None,
                )
            )
        heads = [
            DetHead(
                arrays[f"det{s}.stem.weight"],
                arrays[f"det{s}.stem.bias"],
                arrays[f"det{s}.pred.weight"],
                arrays[f"det{s}.pred.bias"],
            )
            for s in range(len(meta["detection"]))
        ]
        params = GraphParams(
            int(meta["width"]),
            int(meta["height"]),
            int(meta["radius_px"]),
            int(meta["time_gate_us"]),
            int(meta["max_neighbors"]),
            int(meta["fifo_depth"]),
        )
        maps = [tuple(d["map"]) for d in meta["detection"]]
        return cls(stages, heads, params, maps)

    @property
    def pool_grids(self) -> list[tuple[int, int] | None]:
        return [st.pool_grid for st in self.stages]

    def structure(self, events: np.ndarray) -> list[StageGraph]:
        """The per-stage graphs of a window (see `build_structure`)."""
        return build_structure(events, self.params, self.pool_grids)

    def run(
        self,
        events: np.ndarray,
        fusion_maps: list[np.ndarray],
        structure: list[StageGraph] | None = None,
    ) -> GraphOutput:
        """Process one window of events (EVENT_DTYPE) with the 5 fusion maps [C_l, h_l, w_l]."""
        p = self.params
        w_, h_ = p.width, p.height
        graphs = self.structure(events) if structure is None else structure
        counts = {"events": int(events.shape[0])}
        pos = graphs[0].pos
        x = np.concatenate(
            [
                events["p"].astype(np.float32)[:, None],
                bilinear_sample(fusion_maps[0], pos[:, 0], pos[:, 1], w_, h_),
            ],
            axis=1,
        )
        outputs: list[GraphState] = []
        for i, (st, g) in enumerate(zip(self.stages, graphs)):
            pos, src, dst = g.pos, g.src, g.dst
            counts[f"nodes.{st.name}"] = int(pos.shape[0])
            counts[f"edges.{st.name}"] = int(src.shape[0])
            xin = np.concatenate([x, normalised_positions(pos[:, 0], pos[:, 1], w_, h_)], axis=1)
            terms = (
                edge_terms(pos, src, dst, st.conv_a, w_, h_)
                if isinstance(st.conv_a, SplineWeights)
                else None
            )
            h = _relu(spline_conv(xin, pos, src, dst, st.conv_a, w_, h_, terms))
            out = _relu(
                spline_conv(h, pos, src, dst, st.conv_b, w_, h_, terms)
                + xin @ st.skip_weight
                + st.skip_bias
            ).astype(np.float32)
            outputs.append(GraphState(pos, out, src, dst))
            if g.pool is None:
                break
            x = np.concatenate(
                [out, bilinear_sample(fusion_maps[i + 1], pos[:, 0], pos[:, 1], w_, h_)], axis=1
            )
            x = reduce_features(x, g.pool, st.pool_reduce)
        scale1, scale2 = outputs[3], outputs[4]
        det = [
            self._det_map(s, head, hw)
            for s, head, hw in zip((scale1, scale2), self.det_heads, self.det_maps)
        ]
        return GraphOutput(scale1, scale2, det, counts)

    def _det_map(self, state: GraphState, head: DetHead, hw: tuple[int, int]) -> np.ndarray:
        """Scatter-mean of the per-node head outputs into an h x w map (cell = floor(x w / W))."""
        hh, ww = hw
        c = head.pred_weight.shape[1]
        out = np.zeros((c, hh * ww), dtype=np.float64)
        if state.pos.shape[0] == 0:
            return out.reshape(c, hh, ww).astype(np.float32)
        y = (
            _silu(state.feats @ head.stem_weight + head.stem_bias) @ head.pred_weight
            + head.pred_bias
        )
        cell = (state.pos[:, 1] * hh // self.params.height) * ww + state.pos[
            :, 0
        ] * ww // self.params.width
        np.add.at(out.T, cell, y)
        n = np.bincount(cell, minlength=hh * ww)
        out /= np.maximum(n, 1)[None, :]
        return out.reshape(c, hh, ww).astype(np.float32)
