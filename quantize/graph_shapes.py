"""graph.onnx's dynamic input sizes on the calibration windows, and trtexec's shape profile.

Every dynamic dim of graph.onnx (runtime/graph/onnx_inputs.py) per level l: ``N{l}`` nodes,
``S{l}`` slots (the largest in-degree), ``R{l}`` / ``P{l}`` rows / runs of the pooling tables.
`ShapeRecorder` reads them off a window's structure (`structure_dims`: the sizes of the inputs
`graph_feeds` builds, what the runtime would feed); `shape_stats` takes p50 / p99 / max over
the calibration windows, and `profile_shapes` writes TensorRT's optimization profile:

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

from eventad.runtime.graph.onnx_inputs import structure_dims

STATS = ("p50", "p99", "max")


class ShapeRecorder:
    """graph.onnx's dynamic dims (`onnx_inputs.structure_dims`) of every non-empty window seen."""

    def __init__(self) -> None:
        self.windows: list[dict[str, int]] = []

    def add(self, graphs: list | None) -> None:
        """Record one window's structure (``net.structure(events)``; None or no event: skipped)."""
        if not graphs or graphs[0].pos.shape[0] == 0:
            return
        self.windows.append(structure_dims(graphs))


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
