"""In-memory rewrite of a symmetric int8 QDQ ONNX model into onnxruntime's fast CPU form.

A bundle's int8 ONNX files keep TensorRT's form: every activation ``QuantizeLinear`` /
``DequantizeLinear`` pair has an int8 zero point (0 for symmetric activations). onnxruntime's x86
integer kernels are uint8 x int8, so on the CPU provider that form is slow. The same
quantization grid, shifted by 128, is a uint8 grid:

    int8:   q  = sat_[-128, 127](round(x / s) + z),        x' = (q  - z)       * s
    uint8:  q' = sat_[0, 255]   (round(x / s) + z + 128),  x' = (q' - (z + 128)) * s
    q' = q + 128 exactly (the shift commutes with rounding and saturation), so x' is identical.

`rewrite_activation_qdq` (1) changes, for every ``QuantizeLinear`` with an int8 zero-point
initializer whose output feeds only ``DequantizeLinear`` nodes, the zero points of that Q and
of its DQs to uint8 ``z + 128`` (new initializers ``<name>_u8``) and the Q output's declared
type to uint8. Weights (DQ of an int8 initializer, no Q) are left int8. Scales are untouched.
(2) runs Relu and MaxPool on the uint8 codes where that is exact (`_fold_code_ops`), so that
onnxruntime's integer kernels are not interrupted by float round trips.

The runtime depends on onnxruntime, not on the ``onnx`` package, so the model is edited at the
protobuf wire level (field numbers from onnx.proto): ModelProto.graph 7; GraphProto node 1,
initializer 5, output 12, value_info 13; NodeProto input 1, output 2, name 3, op_type 4,
domain 7; TensorProto dims 1, data_type 2, int32_data 5, name 8, raw_data 9; ValueInfoProto
name 1, type 2; TypeProto tensor_type 1; TypeProto.Tensor elem_type 1. Element types: UINT8 2,
INT8 3.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

INT8, UINT8 = 3, 2
SHIFT = 128  # int8 code q  <->  uint8 code q + 128

_Field = tuple[int, int, object]  # (field number, wire type, int | memoryview)


# --------------------------------------------------------------------------- wire codec


def _readvarint(buf: memoryview, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, i
        shift += 7


def varint(n: int) -> bytes:
    """Protobuf base-128 varint of ``n`` (negative int64 as its 64-bit two's complement)."""
    if n < 0:
        n += 1 << 64
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def parse_message(buf: bytes | memoryview) -> list[_Field]:
    """A protobuf message as its fields in order: (number, wire type, value); value is an int
    (varint), or a memoryview of the payload (length-delimited, fixed32, fixed64)."""
    mv = memoryview(buf)
    out: list[_Field] = []
    i, n = 0, len(mv)
    while i < n:
        key, i = _readvarint(mv, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _readvarint(mv, i)
            out.append((num, wt, v))
        elif wt == 2:
            ln, i = _readvarint(mv, i)
            out.append((num, wt, mv[i : i + ln]))
            i += ln
        elif wt == 1:
            out.append((num, wt, mv[i : i + 8]))
            i += 8
        elif wt == 5:
            out.append((num, wt, mv[i : i + 4]))
            i += 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wt} (field {num})")
    return out


def encode_message(fields: list[_Field]) -> bytes:
    """Inverse of `parse_message` (byte-identical for an unmodified field list)."""
    parts: list[bytes] = []
    for num, wt, v in fields:
        parts.append(varint((num << 3) | wt))
        if wt == 0:
            parts.append(varint(int(v)))  # type: ignore[arg-type]
        elif wt == 2:
            data = bytes(v)  # type: ignore[arg-type]
            parts.append(varint(len(data)))
            parts.append(data)
        else:
            parts.append(bytes(v))  # type: ignore[arg-type]
    return b"".join(parts)


def _strings(fields: list[_Field], num: int) -> list[str]:
    return [bytes(v).decode() for n, wt, v in fields if n == num and wt == 2]


def _first_string(fields: list[_Field], num: int) -> str:
    s = _strings(fields, num)
    return s[0] if s else ""


# --------------------------------------------------------------------------- tensors


def _tensor_int_values(fields: list[_Field]) -> tuple[int, np.ndarray] | None:
    """(data_type, values as int64) of a small integer TensorProto; None if not int8/uint8."""
    dtype = next((int(v) for n, wt, v in fields if n == 2 and wt == 0), 0)
    if dtype not in (INT8, UINT8):
        return None
    raw = [bytes(v) for n, wt, v in fields if n == 9 and wt == 2]
    if raw:
        return dtype, np.frombuffer(raw[0], np.int8 if dtype == INT8 else np.uint8).astype(np.int64)
    vals: list[int] = []
    for n, wt, v in fields:
        if n == 5 and wt == 2:  # packed int32_data
            mv, i = v, 0  # type: ignore[assignment]
            while i < len(mv):
                x, i = _readvarint(mv, i)
                vals.append(x - (1 << 64) if x >= 1 << 63 else x)
        elif n == 5 and wt == 0:
            x = int(v)  # type: ignore[arg-type]
            vals.append(x - (1 << 64) if x >= 1 << 63 else x)
    return dtype, np.asarray(vals, np.int64)


def _uint8_tensor(fields: list[_Field], name: str, values: np.ndarray) -> bytes:
    """The TensorProto ``fields`` renamed to ``name``, with data type UINT8 and raw ``values``."""
    dims = [(n, wt, v) for n, wt, v in fields if n == 1]
    out = [*dims, (2, 0, UINT8), (8, 2, name.encode()), (9, 2, values.astype(np.uint8).tobytes())]
    return encode_message(out)


# --------------------------------------------------------------------------- rewrite


@dataclass
class RewriteReport:
    """What `rewrite_activation_qdq` changed: Q nodes moved to uint8 (and their DQs), Q nodes
    left alone with the reason, and the zero-point pairs checked (old int8, new uint8)."""

    quantize_nodes: int = 0
    rewritten: list[str] = field(default_factory=list)  # Q node names (or output names)
    dequantize_rewritten: int = 0
    skipped: dict[str, str] = field(default_factory=dict)
    checked_values: int = 0  # dequantized grid points compared (256 per zero point)
    relu_folded: int = 0  # DQ -> Relu -> Q chains run as Clip on the uint8 codes
    maxpool_on_codes: int = 0  # DQ -> MaxPool -> Q run as Cast -> float MaxPool -> Cast
    weights_rewritten: int = 0  # weight DQs moved to uint8 (w + 128, zero point + 128)
    weights_skipped: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {
            "quantize_nodes": self.quantize_nodes,
            "rewritten": len(self.rewritten),
            "dequantize_rewritten": self.dequantize_rewritten,
            "skipped": dict(self.skipped),
            "checked_values": self.checked_values,
            "relu_folded": self.relu_folded,
            "maxpool_on_codes": self.maxpool_on_codes,
            "weights_rewritten": self.weights_rewritten,
            "weights_skipped": dict(self.weights_skipped),
        }


def check_same_grid(z_int8: np.ndarray, z_uint8: np.ndarray, scale: float = 1.0) -> int:
    """Assert that every int8 code q dequantizes with zero point z to the same float32 value as
    the uint8 code q + 128 with zero point z': (q - z) s == ((q + 128) - z') s for all 256 codes.
    Returns the number of values compared; raises AssertionError (a bug, not input) otherwise."""
    q = np.arange(-128, 128, dtype=np.int64)[:, None]
    z8 = np.asarray(z_int8, np.int64).reshape(1, -1)
    zu = np.asarray(z_uint8, np.int64).reshape(1, -1)
    if zu.min(initial=0) < 0 or zu.max(initial=0) > 255:
        raise AssertionError("uint8 zero point out of range")
    s = np.float32(scale)
    a = (q - z8).astype(np.float32) * s
    b = ((q + SHIFT).astype(np.uint8).astype(np.int64) - zu).astype(np.float32) * s
    if not np.array_equal(a, b):
        raise AssertionError("the uint8 grid differs from the int8 grid")
    return int(a.size)


def _is_op(node: list[_Field], op: str) -> bool:
    return _first_string(node, 4) == op and _first_string(node, 7) in ("", "ai.onnx")


def rewrite_activation_qdq(
    model: bytes, fold: bool = True, weights_uint8: bool = False
) -> tuple[bytes, RewriteReport]:
    """``model`` (ModelProto bytes) with its activation Q/DQ pairs moved from int8 to uint8
    (zero point + 128; see the module doc). Returns the input object itself when nothing
    changes. Q nodes are left alone (``report.skipped``) when their zero point is absent, not an
    int8 initializer, or when their output feeds anything but DequantizeLinear or is a graph
    output. ``fold``: also run DQ -> Relu -> Q and DQ -> MaxPool -> Q chains whose Q and DQ
    share scale and zero point on the uint8 codes, and Relu -> Q as Q -> Clip
    (`_fold_code_ops`: Clip(q, z', 255), Cast -> float MaxPool -> Cast), all exact.
    ``weights_uint8``: also move every weight (DequantizeLinear of an int8 initializer with an
    int8 zero-point initializer) to uint8, w + 128 with zero point z + 128 (`_rewrite_weights`):
    the same values, and onnxruntime then runs its U8U8 integer kernels (runtime/core/host.py says
    on which hosts that is the exact form)."""
    report = RewriteReport()
    if b"QuantizeLinear" not in model:
        return model, report
    top = parse_message(model)
    gi = next((k for k, (n, wt, _) in enumerate(top) if n == 7 and wt == 2), None)
    if gi is None:
        return model, report
    graph = parse_message(top[gi][2])  # type: ignore[arg-type]
    nodes = {k: parse_message(v) for k, (n, wt, v) in enumerate(graph) if n == 1 and wt == 2}
    inits: dict[str, tuple[int, list[_Field]]] = {}
    for k, (n, wt, v) in enumerate(graph):
        if n == 5 and wt == 2:
            f = parse_message(v)  # type: ignore[arg-type]
            inits[_first_string(f, 8)] = (k, f)
    outputs = {_first_string(parse_message(v), 1) for n, wt, v in graph if n == 12 and wt == 2}
    consumers: dict[str, list[int]] = {}
    for k, nd in nodes.items():
        for name in _strings(nd, 1):
            consumers.setdefault(name, []).append(k)

    def int8_zero_point(nd: list[_Field]) -> tuple[str, np.ndarray] | None:
        ins = _strings(nd, 1)
        if len(ins) < 3 or ins[2] not in inits:
            return None
        tv = _tensor_int_values(inits[ins[2]][1])
        return (ins[2], tv[1]) if tv is not None and tv[0] == INT8 else None

    new_inits: dict[str, bytes] = {}  # new name -> TensorProto bytes
    replaced: set[str] = set()  # int8 zero-point initializers given a uint8 twin
    retyped: set[str] = set()  # Q outputs now uint8
    changed_nodes: dict[int, list[_Field]] = {}
    for k, nd in nodes.items():
        if not _is_op(nd, "QuantizeLinear"):
            continue
        report.quantize_nodes += 1
        label = _first_string(nd, 3) or _first_string(nd, 2)
        zq = int8_zero_point(nd)
        if zq is None:
            report.skipped[label] = "zero point absent or not an int8 initializer"
            continue
        y = _first_string(nd, 2)
        users = consumers.get(y, [])
        dqs = [u for u in users if _is_op(nodes[u], "DequantizeLinear")]
        zdq = [int8_zero_point(nodes[u]) for u in dqs]
        if y in outputs or not users or len(dqs) != len(users) or any(z is None for z in zdq):
            report.skipped[label] = "output not consumed only by int8 DequantizeLinear nodes"
            continue
        for node_k, (zname, zval) in [(k, zq), *zip(dqs, zdq, strict=True)]:  # type: ignore[misc]
            replaced.add(zname)
            new_name = f"{zname}_u8"
            if new_name not in new_inits:
                zu = zval + SHIFT
                report.checked_values += check_same_grid(zval, zu)
                new_inits[new_name] = _uint8_tensor(inits[zname][1], new_name, zu)
            fields = changed_nodes.get(node_k, nodes[node_k])
            ins = [i for i, (n, wt, _) in enumerate(fields) if n == 1 and wt == 2]
            fields = list(fields)
            fields[ins[2]] = (1, 2, new_name.encode())
            changed_nodes[node_k] = fields
        report.dequantize_rewritten += len(dqs)
        report.rewritten.append(label)
        retyped.add(y)
    if not report.rewritten and not weights_uint8:
        return model, report
    removed: set[int] = set()
    gone: set[str] = set()  # tensors that no longer exist (their value_info is dropped)
    if fold and report.rewritten:
        removed, gone, pooled, relu_q = _fold_code_ops(
            nodes, changed_nodes, inits, retyped, consumers, new_inits
        )
        report.relu_folded = len(removed) // 2 + len(relu_q)
        report.maxpool_on_codes = len(pooled)
    if weights_uint8:
        _rewrite_weights(nodes, changed_nodes, inits, new_inits, replaced, report)
    if not report.rewritten and not report.weights_rewritten:
        return model, report
    # replaced zero points still referenced by a node that was not rewritten are kept
    still_used = {
        name
        for k, nd in nodes.items()
        if k not in removed
        for name in _strings(changed_nodes.get(k, nd), 1)
        if name in inits
    } | {_first_string(parse_message(v), 1) for n, wt, v in graph if n == 11 and wt == 2}
    init_at = {k: f for k, f in inits.values()}
    new_graph: list[_Field] = []
    for k, (n, wt, v) in enumerate(graph):
        name = _first_string(init_at[k], 8) if n == 5 and wt == 2 else None
        if k in removed:
            continue
        if k in changed_nodes:
            new_graph.append((n, wt, encode_message(changed_nodes[k])))
        elif (name is not None and name in replaced and name not in still_used) or (
            n == 13 and wt == 2 and _first_string(parse_message(v), 1) in gone
        ):
            continue
        elif n == 13 and wt == 2:
            new_graph.append((n, wt, _retype_value_info(v, retyped)))  # type: ignore[arg-type]
        else:
            new_graph.append((n, wt, v))
    first_init = next((i for i, (n, _, _) in enumerate(new_graph) if n == 5), len(new_graph))
    new_graph[first_init:first_init] = [(5, 2, b) for b in new_inits.values()]
    top[gi] = (7, 2, encode_message(new_graph))
    return encode_message(top), report


def _rewrite_weights(nodes, changed_nodes, inits, new_inits, replaced, report) -> None:
    """Point every weight DequantizeLinear (input 0 an int8 initializer, input 2 an int8 zero
    point initializer) at uint8 twins ``<w>_u8`` = w + 128 and ``<z>_u8`` = z + 128.

    Exact: (w + 128) - (z + 128) = w - z for every code, and the zero-point pair is checked
    over all 256 codes (`check_same_grid`). A weight shared by several DQs gets one twin; the
    int8 original goes when nothing else reads it. Edits ``changed_nodes``, ``new_inits``,
    ``replaced`` and ``report``.
    """
    for k, nd in nodes.items():
        fields = changed_nodes.get(k, nd)
        if not _is_op(fields, "DequantizeLinear"):
            continue
        ins = _strings(fields, 1)
        if ins[0] not in inits:
            continue  # an activation
        label = _first_string(fields, 3) or _first_string(fields, 2)
        w = _tensor_int_values(inits[ins[0]][1])
        if w is None or w[0] != INT8:
            continue  # float or already uint8
        z = _tensor_int_values(inits[ins[2]][1]) if len(ins) > 2 and ins[2] in inits else None
        if z is None or z[0] != INT8:
            report.weights_skipped[label] = "zero point absent or not an int8 initializer"
            continue
        names = []
        for name, values in ((ins[0], w[1]), (ins[2], z[1])):
            twin = f"{name}_u8"
            if twin not in new_inits:
                if name == ins[2]:
                    report.checked_values += check_same_grid(values, values + SHIFT)
                new_inits[twin] = _uint8_tensor(inits[name][1], twin, values + SHIFT)
            replaced.add(name)
            names.append(twin)
        at = [i for i, (n, wt, _) in enumerate(fields) if n == 1 and wt == 2]
        fields = list(fields)
        fields[at[0]] = (1, 2, names[0].encode())
        fields[at[2]] = (1, 2, names[1].encode())
        changed_nodes[k] = fields
        report.weights_rewritten += 1


def _float_values(fields: list[_Field]) -> np.ndarray | None:
    """The values of a float32 TensorProto (raw_data or float_data), None for another type."""
    dtype = next((int(v) for n, wt, v in fields if n == 2 and wt == 0), 0)
    if dtype != 1:
        return None
    raw = [bytes(v) for n, wt, v in fields if n == 9 and wt == 2]
    if raw:
        return np.frombuffer(raw[0], "<f4")
    packed = b"".join(bytes(v) for n, wt, v in fields if n == 4 and wt in (2, 5))
    return np.frombuffer(packed, "<f4")


def _new_zero_point(new_inits: dict[str, bytes], name: str) -> np.ndarray | None:
    """The values of a uint8 zero point made by the rewrite (None if ``name`` is not one)."""
    if name not in new_inits:
        return None
    tv = _tensor_int_values(parse_message(new_inits[name]))
    return None if tv is None else tv[1]


def _fold_code_ops(nodes, changed_nodes, inits, retyped, consumers, new_inits):
    """Replace ``q1 -> DQ(s, z') -> Relu -> Q(s, z') -> q2`` (uint8 codes, one scale s and zero
    point z' on both sides, each intermediate used once) by ``q2 = Clip(q1, z', 255)``.

    Exact: for a code q, DQ gives (q - z') s; Relu gives max((q - z') s, 0); Q gives
    sat(round(max((q - z') s, 0) / s) + z'). For q >= z' the float round trip (k s) / s of an
    integer k <= 255 lies within a few ulps of k, so it rounds back to k: the code is q; for
    q < z' it is round(0) + z' = z'. That is max(q, z') = Clip(q, z', 255).
    Likewise ``DQ -> MaxPool -> Q`` becomes ``Cast(float) -> MaxPool -> Cast(uint8)`` on the
    codes: DQ is increasing (s > 0), so the max commutes with it, and Q(DQ(q)) = q as above;
    the codes 0..255 are exact in float32. (onnxruntime's own uint8 MaxPool is ~10x slower
    than its float one on x86.)
    A Relu whose input is not such a DQ but whose output feeds only a rewritten Q becomes
    ``x -> Q -> Clip(z', 255)``: sat(round(max(x, 0) / s) + z') = max(sat(round(x / s) + z'), z')
    because round and saturation are monotone and round(0) = 0 (this lets onnxruntime fuse a
    Gemm + Relu into its integer QGemm).
    Returns (removed node indices, tensor names that no longer exist, MaxPool node indices,
    Relu-before-Q node indices); edits ``changed_nodes``.
    """
    producer = {}
    for k, nd in nodes.items():
        for o in _strings(changed_nodes.get(k, nd), 2):
            producer[o] = k
    removed: set[int] = set()
    gone: set[str] = set()
    pooled: set[int] = set()
    relu_before_q: set[int] = set()
    max_name = "eventad_u8_max"
    for k, nd in nodes.items():
        op = "Relu" if _is_op(nd, "Relu") else "MaxPool" if _is_op(nd, "MaxPool") else None
        if op is None or len(_strings(nd, 2)) != 1:  # (MaxPool's optional indices: left alone)
            continue
        (d,), (r,) = _strings(nd, 1)[:1], _strings(nd, 2)[:1]
        kq = consumers.get(r, [])
        if len(kq) != 1 or not _is_op(changed_nodes.get(kq[0], nodes[kq[0]]), "QuantizeLinear"):
            continue
        kq = kq[0]
        q = changed_nodes.get(kq, nodes[kq])
        q_in, y = _strings(q, 1), _strings(q, 2)[0]
        zb = _new_zero_point(new_inits, q_in[2])
        if y not in retyped or zb is None or zb.size != 1:
            continue
        label = _first_string(nd, 3) or r
        kd = producer.get(d)
        dq = changed_nodes.get(kd, nodes[kd]) if kd is not None else None
        if _same_grid_dq(dq, q, consumers.get(d, []), retyped, inits, new_inits):
            dq_in = _strings(dq, 1)
            gone.update((d, r))
            if op == "MaxPool":  # codes -> float -> MaxPool -> codes, in place of DQ, op, Q
                cf, mf = f"{d}_codes_f32", f"{r}_codes_f32"
                changed_nodes[kd] = _cast(dq_in[0], cf, 1, f"{label}_to_f32")
                changed_nodes[k] = [
                    (n, wt, cf.encode() if n == 1 else mf.encode() if n == 2 else v)
                    for n, wt, v in nd
                ]
                changed_nodes[kq] = _cast(mf, y, UINT8, f"{label}_to_u8")
                pooled.add(k)
            else:  # q2 = Clip(q1, z', 255): DQ and Relu go
                changed_nodes[kq] = _clip(dq_in[0], q_in[2], max_name, y, f"{label}_clip_u8")
                removed.update((kd, k))
            continue
        if op == "Relu":  # x -> Relu -> Q  ==  x -> Q -> Clip(z', 255): Q at Relu's place
            pre = f"{y}_pre_relu"
            changed_nodes[k] = [
                (n, wt, (d.encode() if i == 0 else v) if n == 1 else pre.encode() if n == 2 else v)
                for i, (n, wt, v) in _numbered_inputs(q)
            ]
            changed_nodes[kq] = _clip(pre, q_in[2], max_name, y, f"{label}_clip_u8")
            gone.add(r)
            relu_before_q.add(k)
    if removed or relu_before_q:
        new_inits[max_name] = encode_message(
            [(2, 0, UINT8), (8, 2, max_name.encode()), (9, 2, bytes([255]))]
        )
    return removed, gone, pooled, relu_before_q


def _numbered_inputs(node: list[_Field]) -> list[tuple[int, _Field]]:
    """The node's fields, each input numbered by its position (other fields: -1)."""
    out, i = [], 0
    for f in node:
        if f[0] == 1:
            out.append((i, f))
            i += 1
        else:
            out.append((-1, f))
    return out


def _same_grid_dq(dq, q, d_users, retyped, inits, new_inits) -> bool:
    """``dq`` is a DequantizeLinear of a rewritten uint8 tensor, used only by the op between it
    and ``q``, with the same scalar scale (> 0) and zero point as ``q``."""
    if dq is None or len(d_users) != 1 or not _is_op(dq, "DequantizeLinear"):
        return False
    dq_in, q_in = _strings(dq, 1), _strings(q, 1)
    if dq_in[0] not in retyped:
        return False
    za, zb = (_new_zero_point(new_inits, n) for n in (dq_in[2], q_in[2]))
    if za is None or zb is None or za.size != 1 or zb.size != 1 or za[0] != zb[0]:
        return False
    sa = _float_values(inits[dq_in[1]][1]) if dq_in[1] in inits else None
    sb = _float_values(inits[q_in[1]][1]) if q_in[1] in inits else None
    if sa is None or sb is None or sa.size != 1 or sa.tobytes() != sb.tobytes():
        return False
    return bool(sa[0] > 0)


def _clip(src: str, lo: str, hi: str, dst: str, name: str) -> list[_Field]:
    """A Clip NodeProto: dst = min(max(src, lo), hi)."""
    return [
        (1, 2, src.encode()),
        (1, 2, lo.encode()),
        (1, 2, hi.encode()),
        (2, 2, dst.encode()),
        (3, 2, name.encode()),
        (4, 2, b"Clip"),
    ]


def _cast(src: str, dst: str, to: int, name: str) -> list[_Field]:
    """A Cast NodeProto (attribute ``to``: AttributeProto name 1, i 3, type 20 = INT 2)."""
    attr = encode_message([(1, 2, b"to"), (3, 0, to), (20, 0, 2)])
    return [
        (1, 2, src.encode()),
        (2, 2, dst.encode()),
        (3, 2, name.encode()),
        (4, 2, b"Cast"),
        (5, 2, attr),
    ]


def _retype_value_info(buf: memoryview, retyped: set[str]) -> bytes | memoryview:
    """A ValueInfoProto with elem_type UINT8 when its name is in ``retyped``."""
    vi = parse_message(buf)
    if _first_string(vi, 1) not in retyped:
        return buf
    out = []
    for n, wt, v in vi:
        if n == 2 and wt == 2:
            tp = parse_message(v)  # type: ignore[arg-type]
            tp2 = []
            for tn, twt, tv in tp:
                if tn == 1 and twt == 2:
                    tt = [
                        (a, b, UINT8 if (a, b) == (1, 0) else c)
                        for a, b, c in parse_message(tv)  # type: ignore[arg-type]
                    ]
                    tp2.append((tn, twt, encode_message(tt)))
                else:
                    tp2.append((tn, twt, tv))
            out.append((n, wt, encode_message(tp2)))
        else:
            out.append((n, wt, v))
    return encode_message(out)
