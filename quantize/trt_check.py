"""TensorRT readiness of int8 ONNX files, and the ``trtexec`` command line per chip profile.

TensorRT's ONNX parser (shared/reference/deployment.md) runs explicit quantization (QDQ) but not
``DynamicQuantizeLinear``, ``MatMulInteger``, ``QLinearConv`` or ``ConvInteger``, and requires
zero zero-points in ``DequantizeLinear``; its Q/DQ nodes are signed int8 (a uint8 zero point,
onnxruntime's asymmetric activations, is not accepted either). `check_onnx` lists every
violation; a file is ready when there is none.

`trtexec_commands` writes one build line per profile and ONNX file: ``--int8`` (plus ``--fp16``
for head.onnx, whose gate nonlinearities stay float), and for head.onnx the object axis N as
``--minShapes/--optShapes/--maxShapes`` (1, min(8, max_objects), max_objects). Profiles whose
hardware lists DLA cores get a second cnn.onnx line on DLA core 0 with GPU fallback.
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

    @property
    def ok(self) -> bool:
        return not (self.forbidden_ops or self.nonzero_zero_points or self.unsigned_zero_points)

    def as_dict(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "ok": self.ok,
            "forbidden_ops": dict(self.forbidden_ops),
            "nonzero_zero_points": list(self.nonzero_zero_points),
            "unsigned_zero_points": list(self.unsigned_zero_points),
            "quantize_nodes": self.quantize_nodes,
            "dequantize_nodes": self.dequantize_nodes,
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
        return out


def _constants(graph: onnx.GraphProto) -> dict[str, np.ndarray]:
    values = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant":
            for at in node.attribute:
                if at.name == "value":
                    values[node.output[0]] = numpy_helper.to_array(at.t)
    return values


def check_onnx(path: str | Path) -> TrtCheck:
    """Check one ONNX file (see the module docstring)."""
    proto = onnx.load(str(path))
    consts = _constants(proto.graph)
    forbidden: dict[str, int] = {}
    nonzero: list[str] = []
    unsigned: list[str] = []
    n_q = n_dq = 0
    for node in proto.graph.node:
        if node.op_type in FORBIDDEN_OPS:
            forbidden[node.op_type] = forbidden.get(node.op_type, 0) + 1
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
    return TrtCheck(
        Path(path).name, dict(sorted(forbidden.items())), tuple(nonzero), tuple(unsigned), n_q, n_dq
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
    """One entry per (profile, file): ``profile``, ``file``, ``device``, ``command``, ``note``."""
    shapes = head_shapes(manifest)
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
    return out


def all_profiles() -> list[Any]:
    """Every shipped chip profile (eventad.runtime.capacity.chip_profiles)."""
    from eventad.runtime.capacity.chip_profiles import list_profiles, load_profile

    return [load_profile(n) for n in list_profiles()]
