"""Int8 graph layers on CPU: int8 weights and activations, int32 accumulation, dequantise.

Written by `eventad quantize` (docs/quantize.md); dispatched to by `eventad.runtime.graph.network` when a
layer of the manifest's ``graph`` section says ``precision: {part: "int8"}``.

Quantisation (all scales float32):
    activations  x ~ s_x (q - z),  q uint8 codes;  symmetric int8: q = clip(rint(x / s_x), -127,
                 127) + 128 and z = 128 (so the zero point of the int8 value is 0); asymmetric
                 uint8: q = clip(rint(x / s_x) + z, 0, 255)
    weights      W[..., c] ~ s_w[c] W_q[..., c],  W_q int8 in [-127, 127] (symmetric, per output
                 channel c, or one scale for the tensor)
A product x W is computed as ``s_x s_w[c] * sum_k (q_k - z) W_q[k, c]`` with the sum in int32.

Spline convolution S(x)_i = x_i R + b + sum_{j -> i} x_j W(e_ji) (runtime/graph/network.py), int8:
- mode "lut":    root r_i = (q_i - z) R_q and per edge m_e = (q_src - z) LUT_q[row_e], both in
                 int32, summed over the edges into each node in int32 (exact, order-free) and
                 dequantised once per node: out = (float32(r_i) s_x s_R + b) + float32(sum_e m_e)
                 s_x s_lut (numpy's operation order). One pass of runtime/graph/int8_kernels.py's
                 destination-row kernel (vpdpbusd on VNNI hosts, else int16 pairs; parallel over
                 row chunks, the same bits for any thread count); the edges in dst order with their
                 LUT rows are computed once per graph and shared by the two convs of a stage.
- mode "kernel": z = (q - z) [K_0 | ... | K_24 | R] in one int32 product (R last, so the kernel
                 terms are rows of a reshape, no copy), then the four basis weights per edge and
                 the edge sum in float32 (kernels.basis_messages, int32 terms converted there).
The root term is dequantised with its own scales; the bias stays float32. ``x @ Int8Linear``
(the skip) is the same kernel with no edges and no bias: float32(int32 product) s_x s_w.

Mode "kernel"'s product is int8_kernels.integer_product on VNNI hosts (when (kk + 1) C_out is a
multiple of 16), else onnxruntime's ``MatMulInteger`` through one tiny model encoded here without
the ``onnx`` package (the runtime does not depend on it), in the host's integer form
(runtime/core/host.py): uint8 x int8 on VNNI and non-x86 hosts, uint8 x uint8 (weights + 128, zero
point 128) on x86 without VNNI, where onnxruntime's u8 x s8 kernel saturates 16-bit pair sums.
At first use a probe with extreme codes checks the product is exact; if not, an exact
float32/float64 BLAS product is used.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from eventad.runtime.core import host
from eventad.runtime.core import threads as thread_setting
from eventad.runtime.graph import int8_kernels
from eventad.runtime.graph.message_kernels import basis_messages, dst_csr
from eventad.runtime.graph.spline import edge_attributes, spline_basis
from eventad.runtime.onnx.qdq_cpu_rewrite import varint

PARTS = ("conv_a", "conv_b", "skip")
ACT_DTYPES = ("int8", "uint8")
SYMMETRIC_ZERO_POINT = 128  # uint8 code of the int8 value 0


# --------------------------------------------------------------------------------------------
# quantisation parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ActQuant:
    """Activation quantiser: real = scale (code - zero_point), codes uint8.

    ``dtype`` "int8": symmetric, value zero point 0 (code zero point 128, values -127..127);
    "uint8": asymmetric, zero point 0..255.
    """

    scale: float
    zero_point: int  # of the stored dtype: 0 for int8, 0..255 for uint8
    dtype: str = "int8"

    def __post_init__(self) -> None:
        if self.dtype not in ACT_DTYPES:
            raise ValueError(f"activation dtype {self.dtype!r}; expected one of {ACT_DTYPES}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"activation scale {self.scale!r}; expected a finite number > 0")
        if self.dtype == "int8" and self.zero_point != 0:
            raise ValueError(f"int8 activations are symmetric: zero point 0, got {self.zero_point}")
        if self.dtype == "uint8" and not 0 <= self.zero_point <= 255:
            raise ValueError(f"uint8 zero point {self.zero_point}; expected 0..255")

    @property
    def code_zero_point(self) -> int:
        """Zero point in the uint8 code domain fed to the integer product."""
        return SYMMETRIC_ZERO_POINT if self.dtype == "int8" else int(self.zero_point)

    def codes(self, x: np.ndarray) -> np.ndarray:
        """Quantise float x (any shape) to uint8 codes (round half to even, saturate)."""
        v = np.rint(np.asarray(x, dtype=np.float32) * np.float32(1.0 / self.scale))
        if self.dtype == "int8":
            return (np.clip(v, -127, 127) + SYMMETRIC_ZERO_POINT).astype(np.uint8)
        return np.clip(v + self.zero_point, 0, 255).astype(np.uint8)

    def _clip_args(self) -> tuple[np.float32, np.float32, np.float32, np.float32]:
        """(1 / scale, offset, lo, hi): codes = clip(rint(x / scale) + offset, lo, hi)."""
        if self.dtype == "int8":
            offset, lo = SYMMETRIC_ZERO_POINT, 1  # clip(v, -127, 127) + 128
        else:
            offset, lo = self.zero_point, 0
        return np.float32(1.0 / self.scale), np.float32(offset), np.float32(lo), np.float32(255)

    def codes_and_pairs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(`codes` of x [N, C_in], the int16 pairs of codes - code_zero_point as int32
        [N * ceil(C_in / 2)]) in one pass (runtime/graph/int8_kernels.py `quantize_pairs`)."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        return int8_kernels.quantize_pairs(x, *self._clip_args(), np.int32(self.code_zero_point))

    def kernel_codes(self, x: np.ndarray, quads: bool) -> np.ndarray:
        """The int32 activations `int8_kernels.conv_rows` takes: code quads (``quads``, the VNNI
        layout) or the pairs of `codes_and_pairs`."""
        if not quads:
            return self.codes_and_pairs(x)[1]
        x = np.ascontiguousarray(x, dtype=np.float32)
        return int8_kernels.quantize_quads(x, *self._clip_args()).view(np.int32).reshape(-1)

    def dequantize(self, codes: np.ndarray) -> np.ndarray:
        return (codes.astype(np.float32) - self.code_zero_point) * np.float32(self.scale)


def quantize_weight(w: np.ndarray, per_channel: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric int8 weights, one scale per output channel (last axis) or per tensor.

    Returns (w_q int8 same shape, scale float32 [C_out] or [1]); s = max |w| / 127 (1 where the
    channel is all zero), w_q = clip(rint(w / s), -127, 127).
    """
    w = np.asarray(w, dtype=np.float32)
    flat = np.abs(w.reshape(-1, w.shape[-1]))
    amax = flat.max(axis=0) if per_channel else np.array([flat.max(initial=0.0)], np.float32)
    scale = np.where(amax > 0, amax / 127.0, 1.0).astype(np.float32)
    wq = np.clip(np.rint(w / scale), -127, 127).astype(np.int8)
    return wq, scale


# --------------------------------------------------------------------------------------------
# integer matrix product: onnxruntime MatMulInteger, exact BLAS fallback
# --------------------------------------------------------------------------------------------


def _len_field(num: int, payload: bytes) -> bytes:
    return varint(num << 3 | 2) + varint(len(payload)) + payload


def _int_field(num: int, value: int) -> bytes:
    return varint(num << 3) + varint(value)


def _str_field(num: int, text: str) -> bytes:
    return _len_field(num, text.encode())


def _value_info(name: str, elem_type: int, dims: tuple[int | str, ...]) -> bytes:
    """ValueInfoProto: name 1, type 2 {tensor_type 1 {elem_type 1, shape 2 {dim 1 {value 1 |
    param 2}}}} (onnx.proto field numbers)."""
    shape = b"".join(
        _len_field(1, _str_field(2, d) if isinstance(d, str) else _int_field(1, d)) for d in dims
    )
    tensor = _int_field(1, elem_type) + _len_field(2, shape)
    return _str_field(1, name) + _len_field(2, _len_field(1, tensor))


def matmul_integer_model(form: str = "u8s8") -> bytes:
    """ONNX ModelProto bytes: Y int32 [M, N] = MatMulInteger(A uint8 [M, K], B [K, N], a_zp[, b_zp]).

    ``form`` "u8s8": B int8, no b zero point (3 inputs); "u8u8": B uint8 with a uint8 scalar
    input ``b_zero_point`` (runtime/core/host.py says which form is exact on which host).
    Field numbers from onnx.proto (ModelProto: ir_version 1, graph 7, opset_import 8;
    GraphProto: node 1, name 2, input 11, output 12; NodeProto: input 1, output 2, name 3,
    op_type 4). Element types: UINT8 2, INT8 3, INT32 6. Opset 13, IR version 7.
    """
    if form not in ("u8s8", "u8u8"):
        raise ValueError(f"integer form {form!r}; expected u8s8 or u8u8")
    names = ("A", "B", "a_zero_point", "b_zero_point")[: 3 if form == "u8s8" else 4]
    b_type = 3 if form == "u8s8" else 2
    node = b"".join(_str_field(1, s) for s in names)
    node += _str_field(2, "Y") + _str_field(3, "mmi") + _str_field(4, "MatMulInteger")
    graph = _len_field(1, node) + _str_field(2, "eventad_int8_matmul")
    graph += _len_field(11, _value_info("A", 2, ("M", "K")))
    graph += _len_field(11, _value_info("B", b_type, ("K", "N")))
    graph += _len_field(11, _value_info("a_zero_point", 2, ()))
    if form == "u8u8":
        graph += _len_field(11, _value_info("b_zero_point", 2, ()))
    graph += _len_field(12, _value_info("Y", 6, ("M", "N")))
    opset = _str_field(1, "") + _int_field(2, 13)
    return _int_field(1, 7) + _str_field(2, "eventad") + _len_field(7, graph) + _len_field(8, opset)


def matmul_reference(a_codes: np.ndarray, b: np.ndarray, zero_point: int) -> np.ndarray:
    """Exact (a - zero_point) @ b in int32 by BLAS on integer-valued floats.

    float32 is exact while K * 255 * 127 < 2^24 (K < 518: every partial sum is an integer
    below 2^24); float64 beyond.
    """
    k = a_codes.shape[-1]
    ftype = np.float32 if k * 255 * 127 < 2**24 else np.float64
    prod = (a_codes.astype(ftype) - ftype(zero_point)) @ b.astype(ftype)
    return prod.astype(np.int32)


class IntegerMatmul:
    """(codes - zero_point) @ w_q in int32: onnxruntime MatMulInteger if exact here, else BLAS.

    ``engine``: "auto" (onnxruntime in the host's integer form if a probe with extreme codes
    is exact, else numpy), "onnxruntime" (forced, no probe) or "numpy" (`matmul_reference`).
    ``form``: "u8s8" (int8 weights as they are) or "u8u8" (weights + 128 as uint8 with zero
    point 128: the same integers, onnxruntime's U8U8 kernels); None: `host.integer_form()`.
    """

    def __init__(
        self, engine: str = "auto", threads: int | None = None, form: str | None = None
    ) -> None:
        if engine not in ("auto", "onnxruntime", "numpy"):
            raise ValueError(f"engine {engine!r}; expected auto, onnxruntime or numpy")
        self._session = None
        self.engine = "numpy"
        self.form = host.integer_form(form)
        if engine != "numpy":
            self._session = self._make_session(threads, self.form)
            if engine == "onnxruntime" or self._probe_exact():
                self.engine = "onnxruntime"
            else:
                self._session = None

    @staticmethod
    def _make_session(threads: int | None, form: str):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.log_severity_level = 3
        if threads:
            so.intra_op_num_threads = threads
        # No spin-waiting after a run: the products alternate with numba's parallel kernels on
        # the same cores, and spinning onnxruntime workers steal their time (measured:
        # docs/quantize.md, "CPU int8 graph kernel").
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        model = matmul_integer_model(form)
        return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])

    def _run(self, a: np.ndarray, b: np.ndarray, zero_point: int) -> np.ndarray:
        feeds = {"A": a, "B": b, "a_zero_point": np.array(zero_point, np.uint8)}
        if self.form == "u8u8":  # the same integers: (b + 128) - 128
            feeds["B"] = b.view(np.uint8) ^ np.uint8(SYMMETRIC_ZERO_POINT)  # a new array
            feeds["b_zero_point"] = np.array(SYMMETRIC_ZERO_POINT, np.uint8)
        return self._session.run(None, feeds)[0]

    def _probe_exact(self) -> bool:
        """Extreme codes (0 and 255 against -127 and 127) must give the exact product."""
        rng = np.random.default_rng(0)
        a = rng.choice(np.array([0, 1, 254, 255], np.uint8), size=(64, 160))
        b = rng.choice(np.array([-127, -126, 126, 127], np.int8), size=(160, 48))
        for zp in (0, SYMMETRIC_ZERO_POINT):
            if not np.array_equal(self._run(a, b, zp), matmul_reference(a, b, zp)):
                return False
        return True

    def __call__(self, a_codes: np.ndarray, b: np.ndarray, zero_point: int) -> np.ndarray:
        """a_codes uint8 [M, K], b int8 [K, N] -> int32 [M, N]."""
        if a_codes.shape[0] == 0:
            return np.zeros((0, b.shape[1]), np.int32)
        if self._session is None:
            return matmul_reference(a_codes, b, zero_point)
        return self._run(np.ascontiguousarray(a_codes), b, zero_point)


_ENGINE: IntegerMatmul | None = None
_ENGINE_LOCK = threading.Lock()


_ENGINE_THREADS: int | None = None


def integer_matmul() -> IntegerMatmul:
    """The process-wide integer product (created, and probed, at first use)."""
    global _ENGINE
    with _ENGINE_LOCK:
        if _ENGINE is None:
            _ENGINE = IntegerMatmul(threads=_ENGINE_THREADS)
        return _ENGINE


def set_integer_matmul_threads(threads: int | None) -> None:
    """onnxruntime intra-op threads of the process-wide integer product (None: its default)."""
    global _ENGINE, _ENGINE_THREADS
    with _ENGINE_LOCK:
        _ENGINE_THREADS, _ENGINE = threads, None


thread_setting.on_count_change(set_integer_matmul_threads)  # follows the graph kernels' count


# --------------------------------------------------------------------------------------------
# int8 layers
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Int8SplineWeights:
    """One int8 spline convolution (the int8 counterpart of gnn.SplineWeights).

    root_q [C_in, C_out], table_q: mode "lut" [(2r+1)^2, C_in, C_out], mode "kernel"
    [K*K, C_in, C_out] (int8); root_scale, table_scale [C_out] or [1]; bias [C_out] float32.
    """

    root_q: np.ndarray
    root_scale: np.ndarray
    bias: np.ndarray
    mode: str
    table_q: np.ndarray
    table_scale: np.ndarray
    radius: int
    max_offset: float
    kernel_size: int
    act: ActQuant

    def __post_init__(self) -> None:
        c_in, c_out = self.root_q.shape
        if self.mode == "kernel":  # the K*K kernels and the root in one integer product
            kk = self.table_q.shape[0]
            fused = np.concatenate(
                [self.table_q.transpose(1, 0, 2).reshape(c_in, kk * c_out), self.root_q], axis=1
            )
            root_deq = np.broadcast_to(self.root_scale, (c_out,)) * np.float32(self.act.scale)
            object.__setattr__(self, "_fused", np.ascontiguousarray(fused, dtype=np.int8))
            object.__setattr__(self, "_root_deq", root_deq.astype(np.float32))
            quads = None  # the product by runtime/graph/int8_kernels.py where VNNI and 16 | columns
            if int8_kernels.HAS_VNNI and fused.shape[1] % int8_kernels.LANES == 0:
                quads = int8_kernels.quad_table(
                    np.zeros((0, c_in, fused.shape[1]), np.int8), fused, self.act.code_zero_point
                )
            object.__setattr__(self, "_fused_quads", quads)
        else:  # the LUT and the root in runtime/graph/int8_kernels.py's layout
            object.__setattr__(
                self, "_packed", _pack(self.table_q, self.root_q, self.act.code_zero_point)
            )

    @property
    def c_out(self) -> int:
        return int(self.root_q.shape[1])

    def apply(
        self,
        x: np.ndarray,
        pos: np.ndarray,
        src: np.ndarray,
        dst: np.ndarray,
        width: int,
        height: int,
    ) -> np.ndarray:
        """S(x) for x [N, C_in] float32 on edges src -> dst; returns [N, C_out] float32."""
        zp = self.act.code_zero_point
        s_x = np.float32(self.act.scale)
        n, c_out = x.shape[0], self.c_out
        if self.mode == "kernel":
            kk = self.table_q.shape[0]
            if self._fused_quads is None:  # [N, (kk + 1) C_out]: K_0..K_24, R
                y = integer_matmul()(self.act.codes(x), self._fused, zp)
            else:
                a = self.act.kernel_codes(x, True)
                y = int8_kernels.integer_product(a, *self._fused_quads, n)
            out = y[:, kk * c_out :].astype(np.float32) * self._root_deq + self.bias
            if src.shape[0] == 0:
                return out.astype(np.float32)
            ptr, src_d, index, weight = _edge_basis(
                pos, src, dst, width, height, self.max_offset, self.kernel_size
            )
            # node j's kernel k is row j (kk + 1) + k of this view (no copy; row kk is the root)
            z = y.reshape(n * (kk + 1), c_out)
            agg = np.zeros((n, c_out), dtype=np.float32)
            basis_messages(z, src_d, index, weight, ptr, kk + 1, agg)
            return (out + agg * (s_x * self.table_scale)).astype(np.float32)
        t, corr = self._packed
        a = self.act.kernel_codes(x, corr is not None)
        if src.shape[0] == 0:
            ptr, src_sorted, rows = np.zeros(n + 1, np.int64), src, src
        else:
            ptr, src_sorted, rows = _lut_csr(pos, src, dst, self.radius)
        return int8_kernels.conv_rows(
            a,
            t,
            np.asarray(src_sorted, np.int64),
            np.asarray(rows, np.int64),
            ptr,
            s_x * self.root_scale,
            self.bias,
            s_x * self.table_scale,
            corr,
        )


def _pack(table_q: np.ndarray, root_q: np.ndarray, zp: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(t, corr) of `int8_kernels.conv_rows`: the VNNI quad layout on hosts with avx512vnni,
    else the int16 pairs (corr None). table_q int8 [R, C_in, C_out] (R may be 0), root_q
    [C_in, C_out]."""
    table_q, root_q = np.asarray(table_q, np.int8), np.asarray(root_q, np.int8)
    if int8_kernels.HAS_VNNI:
        return int8_kernels.quad_table(table_q, root_q, zp)
    return int8_kernels.pair_table(table_q, root_q), None


# ---- per-graph edge terms, shared by the two convs of a stage -----------------------------


class _EdgeCache:
    """The last graph's edge terms, keyed by the identity of (pos, src, dst) and parameters.

    Holding references to the arrays keeps their ids from being reused while cached.
    """

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._arrays: tuple = ()
        self._value = None
        self._lock = threading.Lock()

    def get(self, pos, src, dst, params: tuple, compute):
        with self._lock:
            if (
                self._key == params
                and len(self._arrays) == 3
                and all(a is b for a, b in zip(self._arrays, (pos, src, dst), strict=True))
            ):
                return self._value
        value = compute()
        with self._lock:
            self._key, self._arrays, self._value = params, (pos, src, dst), value
        return value

    def clear(self) -> None:
        with self._lock:
            self._key, self._arrays, self._value = None, (), None


_LUT_CACHE = _EdgeCache()
_BASIS_CACHE = _EdgeCache()


def clear_edge_caches() -> None:
    """Forget the cached edge terms (benchmarks: make the next conv pay for them)."""
    _LUT_CACHE.clear()
    _BASIS_CACHE.clear()


def _lut_csr(pos: np.ndarray, src: np.ndarray, dst: np.ndarray, radius: int):
    """(ptr int64 [N + 1], src int64 [E], rows int64 [E]): the edges sorted stably by
    destination with each sorted edge's LUT row (int8_kernels.lut_terms); cached per graph."""
    return _LUT_CACHE.get(
        pos, src, dst, ("lut", radius), lambda: int8_kernels.lut_terms(pos, src, dst, radius)
    )


def _edge_basis(pos, src, dst, width: int, height: int, max_offset: float, kernel_size: int):
    def compute():
        dx = pos[src, 0] - pos[dst, 0]
        dy = pos[src, 1] - pos[dst, 1]
        index, weight = spline_basis(
            edge_attributes(dx, dy, width, height, max_offset), kernel_size
        )
        order, ptr = dst_csr(dst, int(pos.shape[0]))
        return (
            ptr,
            np.ascontiguousarray(np.asarray(src, np.int64)[order]),
            np.ascontiguousarray(index[order]),
            np.ascontiguousarray(weight[order], dtype=np.float32),
        )

    return _BASIS_CACHE.get(
        pos, src, dst, ("kernel", width, height, max_offset, kernel_size), compute
    )


class Int8Linear:
    """x @ W with int8 x and W (int32 accumulation), dequantised; used as ``xin @ skip``.

    ``ndarray @ Int8Linear`` calls ``__rmatmul__`` (``__array_ufunc__ = None`` makes numpy
    defer), so gnn.GraphNetwork.run's ``xin @ st.skip_weight`` needs no change.
    weight_q int8 [C_in, C_out], weight_scale [C_out] or [1].
    """

    __array_ufunc__ = None

    def __init__(self, weight_q: np.ndarray, weight_scale: np.ndarray, act: ActQuant) -> None:
        self.weight_q = np.ascontiguousarray(weight_q, dtype=np.int8)
        self.weight_scale = np.asarray(weight_scale, dtype=np.float32)
        self.act = act
        self._scale = (self.weight_scale * np.float32(act.scale)).astype(np.float32)
        c_in, c_out = self.weight_q.shape
        self._packed = _pack(
            np.zeros((0, c_in, c_out), np.int8), self.weight_q, act.code_zero_point
        )
        self._zero = np.zeros(c_out, np.float32)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.weight_q.shape)  # type: ignore[return-value]

    def __rmatmul__(self, x: np.ndarray) -> np.ndarray:
        """float32(int32 (codes - zp) @ weight_q) * s_x s_w [N, C_out] by the int8 kernel
        (runtime/graph/int8_kernels.py, a conv with no edges and no bias)."""
        t, corr = self._packed
        a = self.act.kernel_codes(x, corr is not None)
        n = int(np.shape(x)[0])
        none = np.zeros(0, np.int64)
        return int8_kernels.conv_rows(
            a, t, none, none, np.zeros(n + 1, np.int64), self._scale, self._zero, self._zero,
            corr,
        )  # fmt: skip


# --------------------------------------------------------------------------------------------
# reading int8 layers from graph.npz (called by gnn.GraphNetwork.from_arrays)
# --------------------------------------------------------------------------------------------


def is_int8(layer: Mapping, part: str) -> bool:
    """True when the manifest layer entry marks ``part`` (conv_a, conv_b, skip) as int8."""
    return (layer.get("precision") or {}).get(part) == "int8"


def act_quant(layer: Mapping, part: str) -> ActQuant:
    """The activation quantiser of ``part`` from the layer's ``quant`` entry."""
    q = layer["quant"][part]
    return ActQuant(float(q["act_scale"]), int(q["act_zero_point"]), str(q["act_dtype"]))


def spline_weights(
    arrays: Mapping[str, np.ndarray], layer: Mapping, part: str, kernel_size: int
) -> Int8SplineWeights:
    """Int8SplineWeights of ``{name}.{part}`` from graph.npz arrays (docs/quantize.md)."""
    name, mode = layer["name"], layer["mode"]
    key = f"{name}.{part}"
    table = arrays[f"{key}.{'lut_q' if mode == 'lut' else 'kernel_q'}"]
    if mode == "lut":
        table = table.reshape(-1, table.shape[-2], table.shape[-1])
    return Int8SplineWeights(
        root_q=arrays[f"{key}.root_q"],
        root_scale=arrays[f"{key}.root_scale"],
        bias=arrays[f"{key}.bias"].astype(np.float32),
        mode=mode,
        table_q=table,
        table_scale=arrays[f"{key}.table_scale"],
        radius=int(layer["lut_radius"]),
        max_offset=float(layer["max_offset"]),
        kernel_size=int(kernel_size),
        act=act_quant(layer, part),
    )


def linear(arrays: Mapping[str, np.ndarray], layer: Mapping, part: str = "skip") -> Int8Linear:
    """Int8Linear of ``{name}.{part}`` (``weight_q``, ``weight_scale``) from graph.npz arrays."""
    key = f"{layer['name']}.{part}"
    return Int8Linear(
        arrays[f"{key}.weight_q"], arrays[f"{key}.weight_scale"], act_quant(layer, part)
    )
