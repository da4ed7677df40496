"""The graph branch with its features on graph.onnx (``--graph-engine onnx``).

The structure (event graph, pooling, slots, image samples) is the numpy/numba code of
runtime/graph/network.py, computed on the CPU; the feature path runs in an onnxruntime session
of the bundle's graph.onnx on the ``--providers`` list (on a Jetson: TensorRT). The result has
the form of `GraphNetwork.run` (same `GraphOutput`), so every loop and `eventad verify` take
either engine.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eventad.runtime.graph.network import (
    GraphNetwork,
    GraphOutput,
    GraphState,
    StageGraph,
    structure_counts,
)
from eventad.runtime.graph.onnx_inputs import DET_OUTPUTS, STAGE_OUTPUTS, graph_feeds, level_specs

GRAPH_ENGINES = ("numba", "onnx")


class OnnxGraphNetwork:
    """`GraphNetwork`'s ``structure`` and ``run`` with the features computed by graph.onnx."""

    def __init__(
        self,
        net: GraphNetwork,
        meta: dict,
        path: str | Path,
        *,
        threads: int | None = None,
        providers=None,
    ) -> None:
        """``net``: the bundle's numpy graph branch (its structure code and parameters);
        ``meta``: the manifest's ``graph`` section; ``path``: graph.onnx."""
        from eventad.runtime.onnx.sessions import create_session

        self.net = net
        self.params = net.params
        self.stages = net.stages
        self.det_maps = net.det_maps
        self.specs = level_specs(meta)
        self.kernel_size = int(meta["kernel_size"])
        self.path = Path(path)
        self.session = create_session(self.path, threads=threads, providers=providers)
        self._outputs = [o.name for o in self.session.get_outputs()]

    @property
    def pool_grids(self) -> list[tuple[int, int] | None]:
        return self.net.pool_grids

    def structure(self, events: np.ndarray, batch: np.ndarray | None = None) -> list[StageGraph]:
        return self.net.structure(events, batch)

    def features(
        self, events: np.ndarray, fusion_maps: list[np.ndarray], graphs: list[StageGraph]
    ) -> dict[str, np.ndarray]:
        """graph.onnx's outputs by name for a window's structure (``stage{l}``, ``det{s}``)."""
        p = self.params
        samples = self.net.image_samples(events, fusion_maps, graphs)
        feeds = graph_feeds(self.specs, graphs, samples, p.width, p.height, self.kernel_size)
        return dict(zip(self._outputs, self.session.run(None, feeds), strict=True))

    def run(
        self,
        events: np.ndarray,
        fusion_maps: list[np.ndarray],
        structure: list[StageGraph] | None = None,
    ) -> GraphOutput:
        """`GraphNetwork.run` with the features on graph.onnx (an empty window computes
        nothing: every level has no node)."""
        graphs = self.structure(events) if structure is None else structure
        counts = structure_counts(events, self.stages, graphs)
        if events.shape[0] == 0:
            return self.net.run(events, fusion_maps, graphs)
        outs = self.features(events, fusion_maps, graphs)
        states = [
            GraphState(g.pos, outs[name], g.src, g.dst, g.pos_norm, g.batch)
            for name, g in zip(STAGE_OUTPUTS, graphs)
        ]
        scale1, scale2 = states[3], states[4]
        det = [
            self.net.dense_det(state, outs[name], hw)
            for state, name, hw in zip((scale1, scale2), DET_OUTPUTS, self.det_maps)
        ]
        return GraphOutput(scale1, scale2, det, counts, states)
