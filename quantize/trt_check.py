"""TensorRT readiness of int8 ONNX files, and the ``trtexec`` command line per chip profile.

TensorRT's ONNX parser (shared/reference/deployment.md) runs explicit quantization (QDQ) but not
``DynamicQuantizeLinear``, ``MatMulInteger``, ``QLinearConv`` or ``ConvInteger``, and requires
zero zero-points in ``DequantizeLinear``; its Q/DQ nodes are signed int8 (a uint8 zero point,
onnxruntime's asymmetric activations, is not accepted either). `check_onnx` lists every
violation; a file is ready when there is none.

For graph.onnx (``allowed_ops``: its whitelist, export/graph_onnx.py `GRAPH_QDQ_OPS`) it also
lists ops outside the whitelist and weight DequantizeLinear nodes whose per-channel axis is not
the output column of the MatMul they feed (axis 1 of a [K, N] weight, one scale per column).

`trtexec_commands` writes one build line per profile and ONNX file: ``--int8`` (plus ``--fp16``
for head.onnx, whose gate nonlinearities stay float), and for head.onnx the object axis N as
``--minShapes/--optShapes/--maxShapes`` (1, min(8, max_objects), max_objects). graph.onnx gets
``--int8 --fp16`` (pooling, biases and the detection heads stay float) with the shapes of the
manifest's ``graph_onnx.shapes`` (measured on the calibration windows by `eventad quantize`,
quantize/graph_shapes.py). Profiles whose hardware lists DLA cores get a second cnn.onnx line
on DLA core 0 with GPU fallback.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import numpy_helper

FORBIDDEN_OPS = ("DynamicQuantizeLinear", "MatMulInteger", "QLinearConv", "ConvInteger")
HEAD_INPUTS = ("object_features", "boxes", "h_event", "h_box")


@dataclass(frozen=True)
class TrtCheck:
    """Result of `check_onnx` for one file."""

    file: str
    forbidden_ops: dict[str, int] = field(default_factory=dict)
    nonzero_zero_points: tuple[str, ...] = ()  # DequantizeLinear nodes
    unsigned_zero_points: tuple[str, ...] = ()  # Q/DQ nodes with uint8 zero points
    quantize_nodes: int = 0
    dequantize_nodes: int = 0
    unlisted_ops: dict[str, int] = field(default_factory=dict)  # outside ``allowed_ops``
    bad_weight_axes: tuple[str, ...] = ()  # weight DQs not per output column of their MatMul
    per_channel_weights: int = 0  # weight DQs with one scale per output column
    per_tensor_weights: int = 0

    @property
    def ok(self) -> bool:
        return not (
            self.forbidden_ops
            or self.nonzero_zero_points
            or self.unsigned_zero_points
            or self.unlisted_ops
            or self.bad_weight_axes
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "ok": self.ok,
            "forbidden_ops": dict(self.forbidden_ops),
            "nonzero_zero_points": list(self.nonzero_zero_points),
            "unsigned_zero_points": list(self.unsigned_zero_points),
            "quantize_nodes": self.quantize_nodes,
            "dequantize_nodes": self.dequantize_nodes,
            "unlisted_ops": dict(self.unlisted_ops),
            "bad_weight_axes": list(self.bad_weight_axes),
            "per_channel_weights": self.per_channel_weights,
            "per_tensor_weights": self.per_tensor_weights,
        }

    def problems(self) -> list[str]:
        out = [f"{n} x {op} (not supported by TensorRT)" for op, n in self.forbidden_ops.items()]
        if self.nonzero_zero_points:
            out.append(
                f"{len(self.nonzero_zero_points)} DequantizeLinear with a non-zero zero "
                f"point (first: {self.nonzero_zero_points[0]})"
            )
        if self.unsigned_zero_points:
            out.append(
                f"{len(self.unsigned_zero_points)} Q/DQ nodes with uint8 zero points "
                f"(TensorRT needs int8; first: {self.unsigned_zero_points[0]})"
            )
        out += [
            f"{n} x {op} (outside the file's op whitelist)" for op, n in self.unlisted_ops.items()
        ]
        if self.bad_weight_axes:
            out.append(
                f"{len(self.bad_weight_axes)} weight DequantizeLinear not per output column of "
                f"its MatMul (first: {self.bad_weight_axes[0]})"
            )
        return out


def _constants(graph: onnx.GraphProto) -> dict[str, np.ndarray]:
    values = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant":
            for at in node.attribute:
                if at.name == "value":
                    values[node.output[0]] = numpy_helper.to_array(at.t)
    return values


def _weight_axes(
    graph: onnx.GraphProto, consts: dict[str, np.ndarray]
) -> tuple[list[str], int, int]:
    """(weight DQs feeding a MatMul whose scales are not one per output column, per-channel
    count, per-tensor count); a weight DQ reads an initializer (its codes)."""
    users: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            users.setdefault(name, []).append(node)
    bad: list[str] = []
    per_channel = per_tensor = 0
    for node in graph.node:
        if node.op_type != "DequantizeLinear" or node.input[0] not in consts:
            continue
        w, scale = consts[node.input[0]], consts.get(node.input[1])
        if scale is None or scale.size == 1:
            per_tensor += 1
            continue
        per_channel += 1
        axis = next((a.i for a in node.attribute if a.name == "axis"), 1)
        for user in users.get(node.output[0], []):
            is_weight = user.op_type == "MatMul" and user.input[1] == node.output[0]
            if is_weight and (axis % w.ndim != w.ndim - 1 or scale.size != w.shape[-1]):
                bad.append(node.name or node.output[0])
    return bad, per_channel, per_tensor


def check_onnx(path: str | Path, allowed_ops: Iterable[str] | None = None) -> TrtCheck:
    """Check one ONNX file (see the module docstring); ``allowed_ops``: its op whitelist."""
    proto = onnx.load(str(path))
    consts = _constants(proto.graph)
    forbidden: dict[str, int] = {}
    unlisted: dict[str, int] = {}
    allowed = None if allowed_ops is None else frozenset(allowed_ops)
    nonzero: list[str] = []
    unsigned: list[str] = []
    n_q = n_dq = 0
    for node in proto.graph.node:
        if node.op_type in FORBIDDEN_OPS:
            forbidden[node.op_type] = forbidden.get(node.op_type, 0) + 1
        if allowed is not None and node.op_type not in allowed:
            unlisted[node.op_type] = unlisted.get(node.op_type, 0) + 1
        if node.op_type not in ("QuantizeLinear", "DequantizeLinear"):
            continue
        if node.op_type == "QuantizeLinear":
            n_q += 1
        else:
            n_dq += 1
        zp = consts.get(node.input[2]) if len(node.input) > 2 and node.input[2] else None
        if zp is None:
            continue  # absent zero point = 0 (uint8 by default only without one for Q)
        if zp.dtype == np.uint8:
            unsigned.append(node.name or node.output[0])
        if node.op_type == "DequantizeLinear" and np.any(zp.astype(np.int64) != 0):
            nonzero.append(node.name or node.output[0])
    bad, n_channel, n_tensor = _weight_axes(proto.graph, consts)
    return TrtCheck(
        Path(path).name,
        dict(sorted(forbidden.items())),
        tuple(nonzero),
        tuple(unsigned),
        n_q,
        n_dq,
        dict(sorted(unlisted.items())),
        tuple(bad),
        n_channel,
        n_tensor,
    )


def head_shapes(manifest: Mapping[str, Any]) -> dict[str, str]:
    """``--minShapes/--optShapes/--maxShapes`` values for head.onnx from the manifest."""
    cfg = manifest["config"]
    a = cfg["anomaly"]
    c = cfg["graph"]["widths"][-1]
    n_max = int(a["max_objects"])
    out = {}
    for key, n in (("min", 1), ("opt", min(8, n_max)), ("max", n_max)):
        dims = {
            "object_features": [n, c],
            "boxes": [n, 4],
            "h_event": [a["event_layers"], n, a["event_hidden"]],
            "h_box": [1, n, a["box_hidden"]],
        }
        out[key] = ",".join(f"{k}:{'x'.join(str(d) for d in dims[k])}" for k in HEAD_INPUTS)
    return out


def _has_dla(profile: Any) -> bool:
    hw = dict(getattr(profile, "hardware", ()) or ())
    dla = str(hw.get("dla", "")).strip().lower()
    if dla and dla not in ("none", "no", "0"):
        return True
    return any(c.engine == "dla" for c in profile.compute)


def _has_int8(profile: Any) -> bool:
    """An int8 figure for an engine TensorRT builds for (the CPU cores' figure does not count)."""
    return any(c.precision == "int8" and c.engine != "cpu" for c in profile.compute)


def trtexec_commands(
    manifest: Mapping[str, Any], profiles: Iterable[Any], bundle: str = "BUNDLE"
) -> list[dict[str, Any]]:
    """One entry per (profile, file): ``profile``, ``file``, ``device``, ``command``, ``note``
    (graph.onnx when the manifest's ``graph_onnx`` section has measured ``shapes``)."""
    shapes = head_shapes(manifest)
    graph = manifest.get("graph_onnx")
    if graph is not None and not graph.get("shapes"):
        graph = None  # no measured window sizes (an fp32 export): no line
    out: list[dict[str, Any]] = []
    for p in profiles:
        note = (
            None
            if _has_int8(p)
            else (
                "the profile lists no int8 figure for this chip; the QDQ network needs INT8 support "
                "in TensorRT (else build the fp32 bundle with --fp16)"
            )
        )
        cnn = (
            f"trtexec --onnx={bundle}/cnn.onnx --int8 "
            f"--saveEngine={bundle}/cnn.{p.name}.int8.engine"
        )
        out.append(
            {"profile": p.name, "file": "cnn.onnx", "device": "gpu", "command": cnn, "note": note}
        )
        if _has_dla(p):
            out.append(
                {
                    "profile": p.name,
                    "file": "cnn.onnx",
                    "device": "dla",
                    "command": (
                        f"trtexec --onnx={bundle}/cnn.onnx --int8 --useDLACore=0 "
                        f"--allowGPUFallback "
                        f"--saveEngine={bundle}/cnn.{p.name}.dla0.int8.engine"
                    ),
                    "note": note,
                }
            )
        head = (
            f"trtexec --onnx={bundle}/head.onnx --int8 --fp16 "
            f"--minShapes={shapes['min']} --optShapes={shapes['opt']} "
            f"--maxShapes={shapes['max']} --saveEngine={bundle}/head.{p.name}.int8.engine"
        )
        out.append(
            {"profile": p.name, "file": "head.onnx", "device": "gpu", "command": head, "note": note}
        )
        if graph is not None:
            out.append(
                {
                    "profile": p.name,
                    "file": "graph.onnx",
                    "device": "gpu",
                    "command": graph_trtexec(graph, bundle, p.name),
                    "note": note,
                }
            )
    return out


def graph_trtexec(graph_onnx: Mapping[str, Any], bundle: str, profile: str) -> str:
    """The trtexec line of graph.onnx from the manifest's ``graph_onnx`` section (its
    ``shapes``: min/opt/max from the calibration windows; ``precision`` int8 or fp32)."""
    shapes = graph_onnx["shapes"]
    int8 = graph_onnx.get("precision") == "int8"
    flags = "--int8 --fp16" if int8 else "--fp16"
    tag = "int8" if int8 else "fp16"
    return (
        f"trtexec --onnx={bundle}/graph.onnx {flags} "
        f"--minShapes={shapes['min']} --optShapes={shapes['opt']} --maxShapes={shapes['max']} "
        f"--saveEngine={bundle}/graph.{profile}.{tag}.engine"
    )


def all_profiles() -> list[Any]:
    """Every shipped chip profile (eventad.runtime.capacity.chip_profiles)."""
    from eventad.runtime.capacity.chip_profiles import list_profiles, load_profile

    return [load_profile(n) for n in list_profiles()]
