"""The graph branch in numpy: LUT spline convolutions, skip layers, pooling, graph detection head.

Each of the five stages (conv1, layer2..layer5) is a DAGr ``Layer`` with batch norm folded:
    h   = relu(S_a(x))                      S(x)_i = x_i R + b + sum_{j -> i} x_j W(e_ji)
    out = relu(S_b(h) + x W_skip + b_skip)
where W(e) comes from the layer's lookup table (mode "lut": one gather + one matrix product per
edge) or from its 25 folded kernels and the per-offset basis (mode "kernel", used where a dense
LUT would exceed the bundle's size cap). Both are exact per integer offset (runtime/graph/spline.py).

Data flow (DAGr order): the image map of stage l is sampled at stage l-1's output nodes *before*
pooling and max-pooled with the node features; then (x/W, y/H) is concatenated.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.graph import int8_layers as int8
from eventad.runtime.graph.detection_maps import dense_cells, dense_map
from eventad.runtime.graph.event_graph import GraphParams, build_event_graph
from eventad.runtime.graph.message_kernels import (
    basis_messages,
    csr_lut_terms,
    csr_messages,
    dst_csr,
    linear_rows,
)
from eventad.runtime.graph.sampling import sample_nodes
from eventad.runtime.graph.spline import edge_attributes, spline_basis
from eventad.runtime.graph.voxel_pooling import (
    PoolResult,
    event_positions,
    grid_pool,
    reduce_features,
)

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


DET_PARTS = ("stem", "cls_conv", "cls_pred", "reg_conv", "reg_pred", "obj_pred")


@dataclass(frozen=True)
class DetHead:
    """Graph detection head of one scale (DAGr ``GNNHead``), BN folded into the ConvBlocks.

    On the stage's output graph (its edges and LUT parameters), node features f [N, C]:
        x = relu(S_stem(f));  c = relu(S_cls_conv(x));  r = relu(S_reg_conv(x))
        y = [S_reg_pred(r) (4), S_obj_pred(r) (1), S_cls_pred(c) (K)]  -> [N, 5 + K]
    written into the dense map of the scale (`eventad.runtime.graph.detection_maps.dense_map`).
    """

    stem: SplineWeights
    cls_conv: SplineWeights
    cls_pred: SplineWeights
    reg_conv: SplineWeights
    reg_pred: SplineWeights
    obj_pred: SplineWeights

    @property
    def channels(self) -> int:
        """5 + K: reg 4, obj 1, cls K."""
        return 5 + int(self.cls_pred.root.shape[1])


@dataclass(frozen=True)
class StageGraph:
    """Structure of one stage (N nodes), and its pooling into the next stage.

    pos: int64 [N, 2] whole pixels (the LUT offsets dx, dy); pos_norm: float32 [N, 3] DAGr's
    positions [x/W, y/H, t/T] (voxels; pos_norm[:, :2] is the layers' position feature);
    batch: int64 [N] frame window of each node; edges src -> dst never cross frames.
    """

    pos: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    pool: PoolResult | None
    pos_norm: np.ndarray
    batch: np.ndarray


def build_structure(
    events: np.ndarray,
    params: GraphParams,
    pool_grids: list[tuple[int, int] | None],
    *,
    time_window_us: int = 1_000_000,
    batch: np.ndarray | None = None,
    edges: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[StageGraph]:
    """The graph of every stage for a window of events: event graph, then pooled graphs.

    Depends on events only (not on features), so the torch reference and the numpy runtime share
    it. ``pool_grids[i]`` is the pooling after stage i (None for the last stage). ``batch``:
    frame index per event (non-decreasing; events time-sorted within a frame; None = one
    window): each frame gets its own event graph and time shift, and the frames are pooled
    together as DAGr pools a batch (runtime/graph/voxel_pooling.py: a frame's t/T = 1 voxel merges with the
    next frame's t/T < 1 voxel). ``edges``: stage-0 (src, dst) to use instead of building them.
    """
    n = int(events.shape[0])
    b = np.zeros(n, np.int64) if batch is None else np.asarray(batch, np.int64)
    if b.shape != (n,) or (n and np.any(np.diff(b) < 0)):
        raise InputError(
            "batch", "", expected=f"{n} non-decreasing frame indices", got=f"shape {b.shape}"
        )
    pos = np.stack([events["x"], events["y"]], axis=1).astype(np.int64)
    pos_norm = event_positions(
        events["x"], events["y"], events["t"], params.width, params.height, time_window_us, b
    )
    if edges is not None:
        src, dst = (np.asarray(e, np.int64) for e in edges)
    elif batch is None:
        src, dst = build_event_graph(events["x"], events["y"], events["t"], params)
    else:
        parts = []
        bounds = np.flatnonzero(np.concatenate([[True], b[1:] != b[:-1], [True]])) if n else []
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            e = events[lo:hi]
            s_, d_ = build_event_graph(e["x"], e["y"], e["t"], params)
            parts.append((s_ + lo, d_ + lo))
        src = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, np.int64)
        dst = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, np.int64)
    stages = []
    for grid in pool_grids:
        pool = (
            None
            if grid is None
            else grid_pool(pos_norm, b, src, dst, grid, params.width, params.height)
        )
        stages.append(StageGraph(pos, src, dst, pool, pos_norm, b))
        if pool is None:
            break
        pos, pos_norm, b, src, dst = pool.pos, pool.pos_norm, pool.batch, pool.src, pool.dst
    return stages


@dataclass
class GraphState:
    """Nodes of one stage's output: integer pixel positions, features and edges.

    pos_norm (float32 [N, 3], DAGr's positions) and batch (int64 [N]) are set by the runtimes
    that know them (None otherwise).
    """

    pos: np.ndarray  # [N, 2] int64
    feats: np.ndarray  # [N, C] float32
    src: np.ndarray
    dst: np.ndarray
    pos_norm: np.ndarray | None = None
    batch: np.ndarray | None = None


@dataclass
class GraphOutput:
    """Outputs of a window: stage-4 and stage-5 nodes, graph detection maps, counts, and every
    stage's output (conv_block1 .. layer5; `eventad verify` compares them)."""

    scale1: GraphState
    scale2: GraphState
    det: list[np.ndarray]  # per scale [5 + nc, h, w] (zeros where no node)
    counts: dict[str, int] = field(default_factory=dict)
    stages: list[GraphState] = field(default_factory=list)


@dataclass(frozen=True, eq=False)
class EdgeTerms:
    """A stage graph's edges sorted by destination, with what its convs need per edge.

    order: int64 [E] stable argsort of dst; ptr: int64 [N + 1] row pointers (node i's in-edges
    are order[ptr[i]:ptr[i+1]]); src: int64 [E] = src[order]. Mode "lut": rows int64 [E] (LUT
    row of each sorted edge); mode "kernel": index int64 [E, 4], weight float32 [E, 4] (basis).
    """

    order: np.ndarray
    ptr: np.ndarray
    src: np.ndarray
    rows: np.ndarray | None = None
    index: np.ndarray | None = None
    weight: np.ndarray | None = None


def edge_terms(
    pos: np.ndarray, src: np.ndarray, dst: np.ndarray, w: SplineWeights, width: int, height: int
) -> EdgeTerms:
    """What a stage's convs need: the dst-sorted CSR and per edge the LUT row (mode "lut") or
    (basis index, weight) (mode "kernel"); computed once per graph, shared by its convs."""
    if w.mode == "lut":
        order, ptr, s_sorted, rows = csr_lut_terms(pos, src, dst, w.radius)
        return EdgeTerms(order, ptr, s_sorted, rows=rows)
    order, ptr = dst_csr(dst, int(pos.shape[0]))
    s_sorted = np.ascontiguousarray(np.asarray(src, np.int64)[order])
    d_sorted = np.asarray(dst, np.int64)[order]
    dx = pos[s_sorted, 0] - pos[d_sorted, 0]
    dy = pos[s_sorted, 1] - pos[d_sorted, 1]
    index, weight = spline_basis(
        edge_attributes(dx, dy, width, height, w.max_offset), w.kernel_size
    )
    return EdgeTerms(
        order,
        ptr,
        s_sorted,
        index=np.ascontiguousarray(index, np.int64),
        weight=np.ascontiguousarray(weight, np.float32),
    )


def spline_conv(
    x: np.ndarray,
    pos: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
    w: SplineWeights,
    width: int,
    height: int,
    terms: EdgeTerms | None = None,
) -> np.ndarray:
    """S(x) for node features x [N, C_in] on edges src -> dst; returns [N, C_out] float32.

    ``terms``: `edge_terms` of this graph, shared by the convs of a stage (computed if None).
    out = (x R + b) + sum over node i's in-edges, in dst-sorted (stable) order, by the
    dst-row kernels of runtime/graph/message_kernels.py (parallel over rows; same bits for any thread count).
    """
    if not isinstance(
        w, SplineWeights
    ):  # int8 layer (runtime/graph/int8_layers.py) computes itself
        return w.apply(x, pos, src, dst, width, height)
    n = x.shape[0]
    out = linear_rows(x, w.root, w.bias)
    if src.shape[0] == 0:
        return out
    if terms is None:
        terms = edge_terms(pos, src, dst, w, width, height)
    if w.mode == "lut":
        csr_messages(
            np.ascontiguousarray(x, dtype=np.float32),
            terms.src,
            terms.rows,
            terms.ptr,
            np.ascontiguousarray(w.table, dtype=np.float32),
            out,
        )
    else:
        c_out = w.root.shape[1]
        kk = w.table.shape[0]
        table = w.table.transpose(1, 0, 2).reshape(x.shape[1], kk * c_out)
        z = linear_rows(x, table).reshape(n * kk, c_out)
        basis_messages(z, terms.src, terms.index, terms.weight, terms.ptr, kk, out)
    return out


def linear(x: np.ndarray, weight) -> np.ndarray:
    """x @ weight: float32 weights by `kernels.linear_rows` (the same bits for any thread count),
    an int8 layer (runtime/graph/int8_layers.py ``Int8Linear``) by its own kernel."""
    if isinstance(weight, np.ndarray):
        return linear_rows(x, weight)
    return x @ weight


def _relu(a: np.ndarray) -> np.ndarray:
    return np.maximum(a, 0.0)


def spline_from_arrays(
    arrays: Mapping[str, np.ndarray], prefix: str, meta: Mapping, kernel_size: int
) -> SplineWeights:
    """A folded fp32 spline conv from graph.npz: ``{prefix}.root``, ``.bias`` and ``.lut``
    ([2r+1, 2r+1, C_in, C_out], mode "lut") or ``.kernel`` ([K*K, C_in, C_out], mode "kernel");
    ``meta`` holds ``mode``, ``lut_radius`` and ``max_offset``."""
    mode = meta["mode"]
    r = int(meta["lut_radius"])
    table = arrays[f"{prefix}.{'lut' if mode == 'lut' else 'kernel'}"]
    if mode == "lut":
        table = table.reshape((2 * r + 1) ** 2, table.shape[-2], table.shape[-1])
    return SplineWeights(
        arrays[f"{prefix}.root"],
        arrays[f"{prefix}.bias"],
        mode,
        table,
        r,
        float(meta["max_offset"]),
        kernel_size,
    )


class GraphNetwork:
    """The numpy graph branch of a bundle."""

    def __init__(
        self,
        stages: list[Stage],
        det_heads: list[DetHead],
        params: GraphParams,
        det_maps: list[tuple[int, int]],
        time_window_us: int = 1_000_000,
    ) -> None:
        self.stages = stages
        self.det_heads = det_heads
        self.params = params
        self.det_maps = det_maps  # (h, w) of each detection scale (the CNN head's map size)
        self.time_window_us = int(time_window_us)  # T of the positions' t/T (DAGr: 1 s)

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
                return spline_from_arrays(arrays, f"{name}.{part}", layer, k)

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
                *(
                    spline_from_arrays(arrays, f"det{s}.{part}", d["convs"][part], k)
                    for part in DET_PARTS
                )
            )
            for s, d in enumerate(meta["detection"])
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
        return cls(stages, heads, params, maps, int(meta.get("time_window_us", 1_000_000)))

    @property
    def pool_grids(self) -> list[tuple[int, int] | None]:
        return [st.pool_grid for st in self.stages]

    def structure(self, events: np.ndarray, batch: np.ndarray | None = None) -> list[StageGraph]:
        """The per-stage graphs of a window, or of a batch of windows (see `build_structure`)."""
        return build_structure(
            events, self.params, self.pool_grids, time_window_us=self.time_window_us, batch=batch
        )

    def image_samples(
        self, events: np.ndarray, fusion_maps: list[np.ndarray], graphs: list[StageGraph]
    ) -> list[np.ndarray]:
        """What each stage reads from the image (structure only, no graph features):
        [0] = [polarity, fusion map 0 at the events] [N_0, 1 + c_0]; [i + 1] = fusion map i + 1
        sampled at stage i's nodes, before pooling [N_i, c_{i+1}] (DAGr's order)."""
        w_, h_ = self.params.width, self.params.height
        g0 = graphs[0]
        out = [
            np.concatenate(
                [
                    events["p"].astype(np.float32)[:, None],
                    sample_nodes(fusion_maps[0], g0.pos_norm, w_, h_, g0.batch),
                ],
                axis=1,
            )
        ]
        for i, g in enumerate(graphs[: len(self.stages)]):
            if g.pool is None:
                break
            out.append(sample_nodes(fusion_maps[i + 1], g.pos_norm, w_, h_, g.batch))
        return out

    def run(
        self,
        events: np.ndarray,
        fusion_maps: list[np.ndarray],
        structure: list[StageGraph] | None = None,
    ) -> GraphOutput:
        """Process one window of events (EVENT_DTYPE) with the 5 fusion maps [C_l, h_l, w_l].

        With a batched ``structure`` (`structure(events, batch)`) the maps are [B, C_l, h_l, w_l]
        and node i samples frame ``batch[i]``'s map (DAGr's ``sample_features``).
        """
        p = self.params
        w_, h_ = p.width, p.height
        graphs = self.structure(events) if structure is None else structure
        counts = structure_counts(events, self.stages, graphs)
        samples = self.image_samples(events, fusion_maps, graphs)
        x = samples[0]
        outputs: list[GraphState] = []
        for i, (st, g) in enumerate(zip(self.stages, graphs)):
            pos, src, dst = g.pos, g.src, g.dst
            xin = np.concatenate([x, g.pos_norm[:, :2]], axis=1)
            terms = (
                edge_terms(pos, src, dst, st.conv_a, w_, h_)
                if isinstance(st.conv_a, SplineWeights)
                else None
            )
            h = _relu(spline_conv(xin, pos, src, dst, st.conv_a, w_, h_, terms))
            out = _relu(
                spline_conv(h, pos, src, dst, st.conv_b, w_, h_, terms)
                + linear(xin, st.skip_weight)
                + st.skip_bias
            ).astype(np.float32)
            outputs.append(GraphState(pos, out, src, dst, g.pos_norm, g.batch))
            if g.pool is None:
                break
            x = reduce_features(
                np.concatenate([out, samples[i + 1]], axis=1), g.pool, st.pool_reduce
            )
        scale1, scale2 = outputs[3], outputs[4]
        det = [
            self._det_map(s, head, hw)
            for s, head, hw in zip((scale1, scale2), self.det_heads, self.det_maps)
        ]
        return GraphOutput(scale1, scale2, det, counts, outputs)

    def dense_det(self, state: GraphState, y: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
        """Per-node head outputs y [N, 5 + K] written into the dense map of a scale [5 + K, h, w]
        (or [B, 5 + K, h, w] for a batched state; zeros where no node)."""
        hh, ww = hw
        batch = state.batch
        if batch is not None and (batch.size == 0 or int(batch.max()) == 0):
            batch = None
        n_frames = 1 if batch is None else int(batch.max()) + 1
        if state.pos.shape[0] == 0:
            shape = (y.shape[1], hh, ww) if batch is None else (n_frames, y.shape[1], hh, ww)
            return np.zeros(shape, np.float32)
        cells = dense_cells(state.pos, (ww, hh), self.params.width, self.params.height)
        return dense_map(y.astype(np.float32), cells, hw, batch, n_frames)

    def _det_map(self, state: GraphState, head: DetHead, hw: tuple[int, int]) -> np.ndarray:
        """Dense detection map of one scale: float32 [5 + K, h, w] (DetHead, `dense_det`)."""
        if state.pos.shape[0] == 0:
            return self.dense_det(state, np.zeros((0, head.channels), np.float32), hw)
        p = self.params
        pos, src, dst = state.pos, state.src, state.dst
        cache: dict[tuple, object] = {}

        def conv(x: np.ndarray, w: SplineWeights) -> np.ndarray:
            terms = None
            if isinstance(w, SplineWeights):  # the convs of one mode share their edge terms
                key = (w.mode, w.radius, w.max_offset)
                if key not in cache:
                    cache[key] = edge_terms(pos, src, dst, w, p.width, p.height)
                terms = cache[key]
            return spline_conv(x, pos, src, dst, w, p.width, p.height, terms)

        x = _relu(conv(state.feats, head.stem))
        c = _relu(conv(x, head.cls_conv))
        r = _relu(conv(x, head.reg_conv))
        y = np.concatenate(
            [conv(r, head.reg_pred), conv(r, head.obj_pred), conv(c, head.cls_pred)], 1
        )
        return self.dense_det(state, y, hw)


def structure_counts(events: np.ndarray, stages: list[Stage], graphs: list[StageGraph]) -> dict:
    """Events, and nodes and edges per stage, of a window's structure."""
    counts = {"events": int(events.shape[0])}
    for st, g in zip(stages, graphs):
        counts[f"nodes.{st.name}"] = int(g.pos.shape[0])
        counts[f"edges.{st.name}"] = int(g.src.shape[0])
    return counts
