"""The int8 bundle's graph.onnx: the feature path in QDQ form, TensorRT's explicit quantization.

`QdqGraphBuilder` is `GraphOnnxBuilder` (export/graph_onnx.py) with its one weight x activation
product, ``matmul``, overridden for the int8 parts of the bundle's ``graph`` section (written by
`graph_int8.quantize_graph`); everything else (LUT gathers, slot sums, pooling, the skips'
biases, the graph detection heads) is the fp32 model's. For an int8 part ``{stage}.{part}``:

    x  -> QuantizeLinear(s_x, z) -> DequantizeLinear(s_x, z)      per tensor (the part's input)
    W_q [C_in, C] int8 -> DequantizeLinear(s_w [C], 0, axis=1)     per output column
    MatMul(DQ(x), DQ(W_q))

with s_x, z the part's calibrated ``quant.act_scale`` / ``act_zero_point`` (the scale the int8
kernels' `ActQuant` uses) and W_q, s_w the very integers and scales of graph.npz (root_q,
lut_q / kernel_q laid out as the fp32 builder lays out its float tables, weight_q): so
onnxruntime or TensorRT multiply the same integers as runtime/graph/int8_layers.py. A part that
the bundle keeps float (``precision: fp32``, `--max-float-layers` fallback) stays a float MatMul.

Symmetric int8 (the default, TensorRT's form): zero points 0. The int8 kernels clip codes to
[-127, 127], QuantizeLinear saturates at [-128, 127]: they differ only for x < -127.5 s_x, i.e.
outside the calibrated range. ``--no-symmetric`` writes uint8 activations with their zero point
(onnxruntime's form; `trt_check` reports them as not TensorRT-ready, as for cnn/head).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import onnx

from eventad.export.graph_onnx import GraphOnnxBuilder, graph_onnx_section
from eventad.runtime.graph.int8_layers import PARTS, ActQuant, act_quant, is_int8

# float array of the fp32 layout -> (int8 array, scale array) of graph.npz in an int8 part
_INT8_NAMES = {
    "root": ("root_q", "root_scale"),
    "lut": ("lut_q", "table_scale"),
    "kernel": ("kernel_q", "table_scale"),
    "weight": ("weight_q", "weight_scale"),
}


class DequantizedArrays(Mapping):
    """graph.npz arrays of an int8 bundle, where each int8 weight is also readable under its
    fp32 name as float32(W_q * s) (the float tables the base builder lays out)."""

    def __init__(self, arrays: Mapping[str, np.ndarray]) -> None:
        self.arrays = arrays

    def _int8_pair(self, key: str) -> tuple[str, str] | None:
        stem, _, leaf = key.rpartition(".")
        if leaf not in _INT8_NAMES:
            return None
        q, s = (f"{stem}.{n}" for n in _INT8_NAMES[leaf])
        return (q, s) if q in self.arrays else None

    def __getitem__(self, key: str) -> np.ndarray:
        if key in self.arrays:
            return self.arrays[key]
        pair = self._int8_pair(key)
        if pair is None:
            raise KeyError(key)
        q, s = (np.asarray(self.arrays[k]) for k in pair)
        return q.astype(np.float32) * s.astype(np.float32)  # scale on the last axis

    def __iter__(self) -> Iterator[str]:
        return iter(self.arrays)

    def __len__(self) -> int:
        return len(self.arrays)


class QdqGraphBuilder(GraphOnnxBuilder):
    """graph.onnx with the int8 parts of ``meta`` (an int8 bundle's ``graph`` section) in QDQ."""

    def __init__(self, arrays: Mapping[str, np.ndarray], meta: dict) -> None:
        super().__init__(DequantizedArrays(arrays), meta)
        self.q_arrays = arrays
        self.int8_parts: dict[str, ActQuant] = {
            f"{layer['name']}.{part}": act_quant(layer, part)
            for layer in meta["layers"]
            for part in PARTS
            if is_int8(layer, part)
        }
        self._act: dict[tuple, str] = {}
        self.int8_matmuls: dict[str, str] = {}  # key -> the MatMul's output

    @staticmethod
    def part_of(key: str) -> tuple[str, str]:
        """(part ``{stage}.{part}``, weight leaf) of a `matmul` key: ``{stage}.skip`` (the skip
        weight) or ``{stage}.{conv}.root|lut|kernel``."""
        if key.endswith(".skip"):
            return key, "weight"
        part, _, leaf = key.rpartition(".")
        return part, leaf

    def matmul(self, x: str, weight: np.ndarray, key: str) -> str:
        part, leaf = self.part_of(key)
        act = self.int8_parts.get(part)
        if act is None:  # a float part or a detection head
            return super().matmul(x, weight, key)
        scale = np.asarray(self.q_arrays[f"{part}.{_INT8_NAMES[leaf][1]}"], np.float32).ravel()
        wq, s_col = _weight_codes(weight, scale, key)
        g = self.g
        per_tensor = scale.size == 1
        w = g.op(
            "DequantizeLinear",
            [
                g.const(f"{key}.w_q", wq),
                g.const(f"{key}.w_scale", s_col[0] if per_tensor else s_col),
                g.const(f"{key}.w_zero", np.zeros((() if per_tensor else s_col.size), np.int8)),
            ],
            **({} if per_tensor else {"axis": 1}),  # per output column
        )
        out = g.op("MatMul", [self.quantized(x, act), w], "mm")
        self.int8_matmuls[key] = out
        return out

    def quantized(self, x: str, act: ActQuant) -> str:
        """DQ(Q(x)) on ``act``'s grid, one pair per (tensor, grid): conv_a's input feeds the
        root, the LUT / kernel product and the skip through the same pair."""
        zero = np.int8(0) if act.dtype == "int8" else np.uint8(act.zero_point)
        k = (x, np.float32(act.scale).item(), act.dtype, int(act.zero_point))
        if k not in self._act:
            g = self.g
            s = g.const("x_scale", np.float32(act.scale))
            z = g.const("x_zero", zero)
            q = g.op("QuantizeLinear", [x, s, z], "x_q")
            self._act[k] = g.op("DequantizeLinear", [q, s, z], "x_dq")
        return self._act[k]


def _weight_codes(weight: np.ndarray, scale: np.ndarray, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(W_q int8 [K, C], per-column scale float32 [C]) back from the dequantized float table
    ``weight`` = float32(W_q s) in the base builder's layout, whose column j holds output
    channel j mod C_out (root and skip: [C_in, C_out]; LUT / kernel: [C_in, R C_out])."""
    n_col = weight.shape[1]
    s_col = np.tile(scale, n_col // scale.size) if scale.size > 1 else np.repeat(scale, n_col)
    wq = np.rint(weight / s_col)
    if np.abs(wq).max(initial=0) > 127 or not np.array_equal(wq.astype(np.float32) * s_col, weight):
        raise ValueError(f"{key}: the weight is not int8 codes times its scales")
    return wq.astype(np.int8), s_col.astype(np.float32)


def build_qdq_graph_onnx(
    arrays: Mapping[str, np.ndarray], meta: dict
) -> tuple[onnx.ModelProto, dict[str, Any], QdqGraphBuilder]:
    """(model, manifest ``graph_onnx`` section, builder) of an int8 bundle's graph arrays and
    ``graph`` section; the section adds ``precision`` and ``int8_parts`` (their names)."""
    b = QdqGraphBuilder(arrays, meta)
    model = b.build()
    gathered = [p for p in b.int8_parts if b.formulations.get(p) == "gather"]
    if gathered:  # its LUT would be a float gather (not through `matmul`): not int8
        raise ValueError(f"int8 parts in the gather formulation: {gathered}")
    section = graph_onnx_section(model, b.formulations)
    section["precision"] = "int8" if b.int8_parts else "fp32"
    section["int8_parts"] = sorted(b.int8_parts)
    return model, section, b
