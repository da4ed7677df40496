"""graph.onnx: the feature path of the event branch as an ONNX model TensorRT can build.

Built from a bundle's graph arrays (graph.npz) and the manifest's ``graph`` section, with
numpy and onnx only (no torch; `eventad quantize` builds its QDQ variant here too). The inputs
are the structure the CPU computes (runtime/graph/onnx_inputs.py names them); the math is
runtime/graph/network.py's, in the fixed-degree layout of runtime/graph/fixed_degree.py, so no
scatter is needed (docs/graph_onnx.md):

    S(x)_i = x_i R + b + sum_s valid_is m_is
    LUT conv, formulation "precompute" (R_lut = (2r+1)^2 small):
        Z = x [W_1 ... W_R] ([N, R_lut C_out]),      m_is = Z[src_is, offset_is]
    LUT conv, formulation "gather" (large R_lut, e.g. a 1-channel predictor):
        m_is = x[src_is] LUT[offset_is]               (a batched [1, C_in] x [C_in, C_out])
    kernel conv (K^2 folded kernels): Z = x [K_1 ... K_KK],  m_is = sum_b w_isb Z[src_is, k_isb]
    max / mean pooling: masked ReduceMax / ReduceSum over the two padded pooling tables.

Ops: MatMul, Add, Mul, Div, Relu, Concat, Gather, Reshape, Unsqueeze, Cast, Where, ReduceSum,
ReduceMax (`GRAPH_OPS`; all parsed by TensorRT 8.5+ without plugins), opset 17, int32 indices;
the int8 variant (quantize/graph_qdq.py) adds QuantizeLinear / DequantizeLinear (`GRAPH_QDQ_OPS`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from eventad.runtime.core.atomic import atomic_path
from eventad.runtime.graph.fixed_degree import CHUNK
from eventad.runtime.graph.onnx_inputs import (
    DET_LEVELS,
    DET_OUTPUTS,
    STAGE_OUTPUTS,
    LevelSpec,
    level_specs,
)

OPSET = 17
GRAPH_OPS = frozenset(
    {
        "MatMul",
        "Add",
        "Mul",
        "Div",
        "Relu",
        "Concat",
        "Gather",
        "Reshape",
        "Unsqueeze",
        "Cast",
        "Where",
        "ReduceSum",
        "ReduceMax",
    }
)
QDQ_OPS = frozenset({"QuantizeLinear", "DequantizeLinear"})  # the int8 graph.onnx adds these
GRAPH_QDQ_OPS = GRAPH_OPS | QDQ_OPS  # the whitelist of `eventad quantize`'s graph.onnx
MIN_TENSORRT = "8.5"  # every op above, dynamic shapes via optimization profiles
NEG_FILL = float(np.finfo(np.float32).min)  # masked slots of a max (every group has a member)
DET_PARTS = ("stem", "cls_conv", "cls_pred", "reg_conv", "reg_pred", "obj_pred")


def lut_formulation(radius: int, c_in: int, max_neighbors: int) -> str:
    """ "precompute" when Z = x [W_1 .. W_R] moves fewer bytes than gathering each slot's
    [C_in, C_out] LUT entry ((2r+1)^2 <= max_neighbors C_in), else "gather"."""
    return "precompute" if (2 * radius + 1) ** 2 <= max_neighbors * c_in else "gather"


@dataclass
class _Graph:
    """onnx.helper bookkeeping: nodes, initializers, unique names."""

    nodes: list = field(default_factory=list)
    inits: list = field(default_factory=list)
    counter: Counter = field(default_factory=Counter)

    def name(self, stem: str) -> str:
        self.counter[stem] += 1
        return f"{stem}_{self.counter[stem]}"

    def const(self, stem: str, value: np.ndarray) -> str:
        n = self.name(stem)
        self.inits.append(numpy_helper.from_array(np.asarray(value), n))
        return n

    def op(
        self, op: str, inputs: list[str], stem: str | None = None, out: str | None = None, **attrs
    ) -> str:
        o = out or self.name(stem or op.lower())
        self.nodes.append(helper.make_node(op, inputs, [o], name=self.name(f"n_{op}"), **attrs))
        return o


class GraphOnnxBuilder:
    """Writes the feature path; `matmul` is the one place a weight meets an activation (the QDQ
    builder of `eventad quantize` overrides it)."""

    def __init__(self, arrays: Mapping[str, np.ndarray], meta: dict) -> None:
        self.arrays = arrays
        self.meta = meta
        self.specs = level_specs(meta)
        self.kk = int(meta["kernel_size"]) ** 2
        self.max_neighbors = int(meta["max_neighbors"])
        self.g = _Graph()
        self.formulations: dict[str, str] = {}
        self._axes: dict[tuple[int, ...], str] = {}

    # --- building blocks -------------------------------------------------------------------
    def axes(self, *axes: int) -> str:
        if axes not in self._axes:
            self._axes[axes] = self.g.const("axes", np.array(axes, np.int64))
        return self._axes[axes]

    def matmul(self, x: str, weight: np.ndarray, key: str) -> str:
        """x @ weight (float32 initializer); ``key`` names the weight (``{conv}.root`` etc.)."""
        return self.g.op("MatMul", [x, self.g.const(key, weight.astype(np.float32))], "mm")

    def linear(self, x: str, weight: np.ndarray, bias: np.ndarray, key: str) -> str:
        return self.g.op(
            "Add",
            [self.matmul(x, weight, key), self.g.const(f"{key}.bias", bias.astype(np.float32))],
        )

    def reduce_sum(self, x: str, *axes: int) -> str:
        return self.g.op("ReduceSum", [x, self.axes(*axes)], keepdims=0)

    def spline(self, x: str, prefix: str, conv_meta: dict, lv: _Level) -> str:
        """S(x) of the conv ``prefix`` (graph.npz names) on level ``lv``'s slots: [N, C_out]."""
        a = self.arrays
        root, bias = a[f"{prefix}.root"], a[f"{prefix}.bias"]
        c_in, c_out = root.shape
        out = self.linear(x, root, bias, f"{prefix}.root")
        if conv_meta["mode"] == "lut":
            r = int(conv_meta["lut_radius"])
            table = a[f"{prefix}.lut"].reshape((2 * r + 1) ** 2, c_in, c_out)
            form = lut_formulation(r, c_in, self.max_neighbors)
            if form == "precompute":
                wcat = table.transpose(1, 0, 2).reshape(c_in, -1)
                z = self.g.op(
                    "Reshape",
                    [
                        self.matmul(x, wcat, f"{prefix}.lut"),
                        self.g.const("shape", np.array([-1, c_out], np.int64)),
                    ],
                )
                m = self.g.op("Gather", [z, lv.lut_flat()], axis=0)  # [N, S, C_out]
                msg = self.reduce_sum(self.g.op("Mul", [m, lv.valid3()]), 1)
            else:
                w = self.g.op(
                    "Gather",
                    [self.g.const(f"{prefix}.lut", table.astype(np.float32)), lv.offset],
                    axis=0,
                )
                xs = self.g.op(
                    "Unsqueeze", [self.g.op("Gather", [x, lv.src], axis=0), self.axes(2)]
                )
                m = self.g.op("MatMul", [xs, w])  # [N, S, 1, C_out]
                msg = self.reduce_sum(self.g.op("Mul", [m, lv.valid4()]), 1, 2)
        else:
            form = "kernel"
            kern = a[f"{prefix}.kernel"]  # [KK, C_in, C_out]
            kcat = kern.transpose(1, 0, 2).reshape(c_in, -1)
            z = self.g.op(
                "Reshape",
                [
                    self.matmul(x, kcat, f"{prefix}.kernel"),
                    self.g.const("shape", np.array([-1, c_out], np.int64)),
                ],
            )
            m = self.g.op("Gather", [z, lv.basis_flat()], axis=0)  # [N, S, 4, C_out]
            msg = self.reduce_sum(self.g.op("Mul", [m, lv.basis_weight4()]), 1, 2)
        self.formulations[prefix] = form
        return self.g.op("Add", [out, msg])

    def pool(self, x: str, spec: LevelSpec) -> str:
        """Reduce node features [N_l, C] onto the pooled nodes [N_{l+1}, C]."""
        lv = spec.level
        g = self.g
        if spec.pool == "max":
            fill = g.const("neg", np.array(NEG_FILL, np.float32))
            y = x
            for table, valid in (
                (f"chunks{lv}", f"chunk_valid{lv}"),
                (f"groups{lv}", f"group_valid{lv}"),
            ):
                cond = g.op("Cast", [g.op("Unsqueeze", [valid, self.axes(2)])], to=TensorProto.BOOL)
                gathered = g.op("Gather", [y, table], axis=0)
                y = g.op("ReduceMax", [g.op("Where", [cond, gathered, fill])], axes=[1], keepdims=0)
            return y
        if spec.pool == "mean":
            y = x
            for table, valid in (
                (f"chunks{lv}", f"chunk_valid{lv}"),
                (f"groups{lv}", f"group_valid{lv}"),
            ):
                w = g.op("Unsqueeze", [valid, self.axes(2)])
                y = self.reduce_sum(g.op("Mul", [g.op("Gather", [y, table], axis=0), w]), 1)
            return g.op("Div", [y, f"counts{lv}"])
        raise ValueError(f"pool reduce must be 'max' or 'mean', got {spec.pool!r}")

    # --- the model -------------------------------------------------------------------------
    def build(self) -> onnx.ModelProto:
        g = self.g
        a = self.arrays
        x = "image0"
        stage_out = []
        for spec, layer in zip(self.specs, self.meta["layers"], strict=True):
            lv = _Level(self, spec)
            name = layer["name"]
            xin = g.op("Concat", [x, f"pos{spec.level}"], axis=1)
            h = g.op("Relu", [self.spline(xin, f"{name}.conv_a", layer, lv)])
            b = self.spline(h, f"{name}.conv_b", layer, lv)
            skip = self.linear(
                xin, a[f"{name}.skip.weight"], a[f"{name}.skip.bias"], f"{name}.skip"
            )
            out = g.op("Relu", [g.op("Add", [b, skip])], out=STAGE_OUTPUTS[spec.level])
            stage_out.append(out)
            if spec.level in DET_LEVELS:
                s = DET_LEVELS.index(spec.level)
                self.det_head(out, s, lv)
            if spec.pool is None:
                break
            x = self.pool(g.op("Concat", [out, f"image{spec.level + 1}"], axis=1), spec)
        graph = helper.make_graph(
            g.nodes, "eventad_graph", self._inputs(), self._outputs(), g.inits
        )
        model = helper.make_model(
            graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="eventad-deploy"
        )
        model.ir_version = 8  # onnxruntime and TensorRT 8.5's parser read IR 8 (opset 17)
        for k, v in {
            "eventad.min_tensorrt": MIN_TENSORRT,
            "eventad.pool_chunk": str(CHUNK),
        }.items():
            model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
        onnx.checker.check_model(model)
        return model

    def det_head(self, feats: str, s: int, lv: _Level) -> None:
        g = self.g
        convs = self.meta["detection"][s]["convs"]

        def conv(x: str, part: str) -> str:
            return self.spline(x, f"det{s}.{part}", convs[part], lv)

        x = g.op("Relu", [conv(feats, "stem")])
        c = g.op("Relu", [conv(x, "cls_conv")])
        r = g.op("Relu", [conv(x, "reg_conv")])
        g.op(
            "Concat",
            [conv(r, "reg_pred"), conv(r, "obj_pred"), conv(c, "cls_pred")],
            out=DET_OUTPUTS[s],
            axis=1,
        )

    def _inputs(self) -> list:
        out = []
        layers = self.meta["layers"]
        for spec in self.specs:
            lv = spec.level
            n, sl = f"N{lv}", f"S{lv}"
            img_c = int(layers[0]["c_in"]) - 2 if lv == 0 else int(layers[lv]["image_channels"])
            prev_n = n if lv == 0 else f"N{lv - 1}"
            shapes = {
                f"image{lv}": (TensorProto.FLOAT, [prev_n, img_c]),
                f"pos{lv}": (TensorProto.FLOAT, [n, 2]),
                f"src{lv}": (TensorProto.INT32, [n, sl]),
                f"valid{lv}": (TensorProto.FLOAT, [n, sl]),
                f"offset{lv}": (TensorProto.INT32, [n, sl]),
                f"basis_index{lv}": (TensorProto.INT32, [n, sl, 4]),
                f"basis_weight{lv}": (TensorProto.FLOAT, [n, sl, 4]),
                f"chunks{lv}": (TensorProto.INT32, [f"R{lv}", CHUNK]),
                f"chunk_valid{lv}": (TensorProto.FLOAT, [f"R{lv}", CHUNK]),
                f"groups{lv}": (TensorProto.INT32, [f"N{lv + 1}", f"P{lv}"]),
                f"group_valid{lv}": (TensorProto.FLOAT, [f"N{lv + 1}", f"P{lv}"]),
                f"counts{lv}": (TensorProto.FLOAT, [f"N{lv + 1}", 1]),
            }
            for name in spec.input_names():
                dtype, shape = shapes[name]
                out.append(helper.make_tensor_value_info(name, dtype, shape))
        return out

    def _outputs(self) -> list:
        out = []
        for spec, layer in zip(self.specs, self.meta["layers"], strict=True):
            out.append(
                helper.make_tensor_value_info(
                    STAGE_OUTPUTS[spec.level],
                    TensorProto.FLOAT,
                    [f"N{spec.level}", int(layer["c_out"])],
                )
            )
        for s, lvl in enumerate(DET_LEVELS):
            ch = int(self.meta["detection"][s]["channels"])
            out.append(
                helper.make_tensor_value_info(DET_OUTPUTS[s], TensorProto.FLOAT, [f"N{lvl}", ch])
            )
        return out


class _Level:
    """A level's structure inputs and the index tensors derived from them (made once, shared
    by the level's convs)."""

    def __init__(self, b: GraphOnnxBuilder, spec: LevelSpec) -> None:
        self.b, self.spec = b, spec
        lv = spec.level
        self.src, self.valid, self.offset = f"src{lv}", f"valid{lv}", f"offset{lv}"
        self._cache: dict[str, str] = {}

    def _once(self, key: str, make) -> str:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def valid3(self) -> str:
        return self._once("v3", lambda: self.b.g.op("Unsqueeze", [self.valid, self.b.axes(2)]))

    def valid4(self) -> str:
        return self._once("v4", lambda: self.b.g.op("Unsqueeze", [self.valid, self.b.axes(2, 3)]))

    def lut_flat(self) -> str:
        """src * R_lut + offset, int32 [N, S] (rows of Z reshaped to [N R_lut, C_out])."""
        g = self.b.g
        rr = (2 * self.spec.radius + 1) ** 2
        return self._once(
            "lut",
            lambda: g.op(
                "Add", [g.op("Mul", [self.src, g.const("r", np.array(rr, np.int32))]), self.offset]
            ),
        )

    def basis_flat(self) -> str:
        """src * K^2 + basis_index, int32 [N, S, 4]."""
        g = self.b.g
        lv = self.spec.level
        return self._once(
            "basis",
            lambda: g.op(
                "Add",
                [
                    g.op(
                        "Mul",
                        [
                            g.op("Unsqueeze", [self.src, self.b.axes(2)]),
                            g.const("kk", np.array(self.b.kk, np.int32)),
                        ],
                    ),
                    f"basis_index{lv}",
                ],
            ),
        )

    def basis_weight4(self) -> str:
        lv = self.spec.level
        return self._once(
            "bw", lambda: self.b.g.op("Unsqueeze", [f"basis_weight{lv}", self.b.axes(3)])
        )


def build_graph_onnx(arrays: Mapping[str, np.ndarray], meta: dict) -> tuple[onnx.ModelProto, dict]:
    """(graph.onnx model, its manifest section: opset, formulation per conv, op types, minimum
    TensorRT, pooling chunk) of a bundle's float32 graph arrays and ``graph`` section."""
    b = GraphOnnxBuilder(arrays, meta)
    model = b.build()
    return model, graph_onnx_section(model, b.formulations)


def graph_onnx_section(model: onnx.ModelProto, formulations: dict[str, str]) -> dict:
    """The manifest's ``graph_onnx`` section of a built model."""
    return {
        "file": "graph.onnx",
        "opset": OPSET,
        "min_tensorrt": MIN_TENSORRT,
        "pool_chunk": CHUNK,
        "ops": sorted({n.op_type for n in model.graph.node}),
        "inputs": [i.name for i in model.graph.input],
        "outputs": [o.name for o in model.graph.output],
        "formulations": dict(formulations),
    }


def write_graph_onnx(model: onnx.ModelProto, path: str | Path) -> None:
    """Write ``model`` to ``path`` atomically (temporary file, then rename)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(model.SerializeToString())
