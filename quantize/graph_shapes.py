"""graph.onnx's dynamic input sizes on the calibration windows, and trtexec's shape profile.

Every dynamic dim of graph.onnx (runtime/graph/onnx_inputs.py) per level l: ``N{l}`` nodes,
``S{l}`` slots (the largest in-degree), ``R{l}`` / ``P{l}`` rows / runs of the pooling tables.
`ShapeRecorder` reads them off the feeds `graph_feeds` builds for a window's structure (what the
runtime would feed); `shape_stats` takes p50 / p99 / max over the calibration windows, and
`profile_shapes` writes TensorRT's optimization profile:

    min = 1 for every dim   (any window down to one node per level; an empty window never
                             reaches graph.onnx)
    opt = p50               (TensorRT picks its kernels for the typical window)
    max = max               (the largest calibration window; p99 is reported beside it: a
                             smaller engine, but the 1 % largest windows would not run)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import onnx

from eventad.runtime.graph.onnx_inputs import N_LEVELS, graph_feeds, level_specs

# dim name -> (input whose shape holds it, axis)
_DIM_SOURCES = {
    "N": ("pos", 0),
    "S": ("src", 1),
    "R": ("chunks", 0),
    "P": ("groups", 1),
}
STATS = ("p50", "p99", "max")


def feed_dims(feeds: Mapping[str, np.ndarray]) -> dict[str, int]:
    """The dynamic dims (``N0``, ``S0``, ``R0``, ``P0``, ``N1``, ...) of graph.onnx feeds."""
    out = {}
    for lv in range(N_LEVELS):
        for dim, (stem, axis) in _DIM_SOURCES.items():
            a = feeds.get(f"{stem}{lv}")
            if a is not None:
                out[f"{dim}{lv}"] = int(a.shape[axis])
    return out


class ShapeRecorder:
    """`feed_dims` of every non-empty window seen (``meta``: the bundle's ``graph`` section)."""

    def __init__(self, meta: Mapping[str, Any]) -> None:
        self.specs = level_specs(dict(meta))
        self.kernel_size = int(meta["kernel_size"])
        self.windows: list[dict[str, int]] = []

    def add(self, net, events: np.ndarray, fusion_maps, graphs) -> None:
        """Record one window (``graphs``: ``net.structure(events)``, a `GraphNetwork` ``net``)."""
        if events.shape[0] == 0:
            return
        p = net.params
        samples = net.image_samples(events, fusion_maps, graphs)
        feeds = graph_feeds(self.specs, graphs, samples, p.width, p.height, self.kernel_size)
        self.windows.append(feed_dims(feeds))


def shape_stats(windows: Sequence[Mapping[str, int]]) -> dict[str, Any]:
    """{"windows": n, "p50" | "p99" | "max": {dim: int}}; percentiles rounded up to an integer
    (numpy's linear interpolation, then ceil). No window: {"windows": 0}."""
    if not windows:
        return {"windows": 0}
    dims = list(windows[0])
    values = {d: np.array([w[d] for w in windows], np.float64) for d in dims}
    out: dict[str, Any] = {"windows": len(windows)}
    for stat in STATS:
        q = {"p50": 50.0, "p99": 99.0, "max": 100.0}[stat]
        out[stat] = {d: int(np.ceil(np.percentile(v, q))) for d, v in values.items()}
    return out


def input_shapes(model: onnx.ModelProto) -> dict[str, list[int | str]]:
    """Each graph input's declared shape: ints for fixed dims, names for dynamic ones."""
    out = {}
    for i in model.graph.input:
        dims = i.type.tensor_type.shape.dim
        out[i.name] = [d.dim_param if d.dim_param else int(d.dim_value) for d in dims]
    return out


def _shape_arg(shapes: Mapping[str, list[int | str]], dims: Mapping[str, int]) -> str:
    """trtexec's ``name:AxB,...`` with the dynamic dims filled from ``dims``."""
    parts = []
    for name, shape in shapes.items():
        vals = [str(dims[d]) if isinstance(d, str) else str(d) for d in shape]
        parts.append(f"{name}:{'x'.join(vals)}")
    return ",".join(parts)


def profile_shapes(model: onnx.ModelProto, stats: Mapping[str, Any]) -> dict[str, Any] | None:
    """{"min", "opt", "max": trtexec shape strings, "dims": {min, opt, max: {dim: int}}} from
    `shape_stats` (module docstring); None without calibration windows."""
    if not stats.get("windows"):
        return None
    shapes = input_shapes(model)
    declared = {d for s in shapes.values() for d in s if isinstance(d, str)}
    missing = sorted(declared - set(stats["max"]))
    names = [d for d in stats["max"] if d in declared]  # per level: N, S, R, P
    if missing:
        raise ValueError(f"no measured size for graph.onnx dims {missing}")
    dims = {
        "min": {d: 1 for d in names},
        "opt": {d: stats["p50"][d] for d in names},
        "max": {d: stats["max"][d] for d in names},
    }
    out: dict[str, Any] = {k: _shape_arg(shapes, v) for k, v in dims.items()}
    out["dims"] = dims
    return out
