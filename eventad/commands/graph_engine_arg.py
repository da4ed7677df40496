"""`--graph-engine numba|onnx`: where run, eval and verify compute the graph features.

The structure (event graph, pooling, slots) is the numpy/numba CPU code either way; "onnx" runs
the feature path as the bundle's graph.onnx in onnxruntime on the ``--providers`` list (on a
Jetson: TensorRT; docs/graph_onnx.md, docs/jetson.md).
"""

from __future__ import annotations

import argparse

ENGINES = ("numba", "onnx")


def add_graph_engine_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--graph-engine",
        choices=ENGINES,
        default="numba",
        help="graph features on our numba CPU kernels (default) or as graph.onnx in "
        "onnxruntime on the --providers list (the TensorRT path of a Jetson)",
    )
