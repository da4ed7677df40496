"""Int8 graph kernels of the int8 layers (runtime/graph/int8_layers.py): destination-row CSR, int32 sums.

`conv_rows`, per node i (the LUT conv; with no edges an int8 linear layer, the skip):

    out[i] = (float32(R_i) * root_scale + bias) + float32(M_i) * table_scale
    R_i = (q_i - zp) @ Root,   M_i = sum over e in [ptr[i], ptr[i+1]) of (q[src_e] - zp) @ T[row_e]

(q uint8 codes [N, C_in], T int8 [R, C_in, C_out] the LUT, zp the code zero point; float32
operations in numpy's order, no FMA contraction). `integer_product`: (q - zp) @ W in int32 (mode
"kernel"'s fused product). Integer sums are exact in any order, so the result is the same bits
for any split over threads, either layout, and the old grouped-by-LUT-row path.

Two layouts of the same integers:
- VNNI (``HAS_VNNI``: avx512vnni, numba compiling for the host): activations are the uint8
  codes in quads (int32 words), the table int8 [R + 1, G, C16, 4] (G = ceil(C_in / 4), C16 =
  C_out rounded up to 16, zero padding; the root is row R); one ``vpdpbusd`` adds 64 u8 x s8
  products to a 16-lane int32 vector. (q - zp) T = q T - zp sum_c T: the second term is
  precomputed per table row (`quad_table` corr) and subtracted once per edge.
- pairs (any CPU): activations int16 (q - zp) in pairs (int32 words, channel 2p low), the table
  int16 [R + 1, P, C16, 2]; the generic LLVM IR (sext, mul, even/odd shuffles, add) becomes
  ``vpmaddwd`` (``vpdpwssd`` with VNNI) on x86.
The accumulators are a numba type of their own (``I32x16``, an LLVM ``<16 x i32>``), so they
stay in registers; several per row (input group g mod 4 or pair p mod 8) keep chains short. The
shapes (P or G, C16 / 16) enter as tuples whose length is part of the numba type, so loops
unroll at compile time (one specialisation per shape, cached).

Bounds: |q - zp| <= 255, |w| <= 127; a node's sum has at most (in-edges + 1) C_in terms, each
<= 255 * 127 in magnitude, so int32 holds it while in-edges + 1 <= `max_row_edges`(C_in)
(3315 at C_in 20); more raise ValueError. Rows are split over numba's threads in chunks of
about equal edge counts (kernels.row_chunks); each row is computed by one thread.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic, models, register_model

from eventad.runtime.core import threads
from eventad.runtime.core.host import host_cpu
from eventad.runtime.graph import message_kernels as kernels

LANES = 16  # int32 lanes of one accumulator (a 512-bit vector)
_V = ir.VectorType(ir.IntType(32), LANES)
_INT32_MAX = 2**31 - 1


class I32x16Type(types.Type):
    """Numba type of an LLVM <16 x i32> value (the accumulator registers)."""

    def __init__(self) -> None:
        super().__init__(name="I32x16")


i32x16 = I32x16Type()


@register_model(I32x16Type)
class _I32x16Model(models.PrimitiveModel):
    def __init__(self, dmm, fe_type) -> None:
        super().__init__(dmm, fe_type, _V)


@intrinsic
def _vzero(typingctx):
    """A <16 x i32> of zeros."""

    def codegen(context, builder, sig, args):
        return ir.Constant(_V, [0] * LANES)

    return i32x16(), codegen


@intrinsic
def _vadd(typingctx, a, b):
    """Lane-wise int32 a + b."""

    def codegen(context, builder, sig, args):
        return builder.add(args[0], args[1])

    return i32x16(i32x16, i32x16), codegen


@intrinsic
def _vdot2(typingctx, acc, pair, table, offset):
    """acc + (a0 t[off + 2k] + a1 t[off + 2k + 1])_{k < 16}: pair int32 = a0 | a1 << 16 (int16
    halves), table a C-contiguous int16 array, offset a flat element index (int64)."""
    if not (isinstance(table, types.Array) and table.dtype == types.int16 and table.layout == "C"):
        return None
    sig = i32x16(i32x16, types.int32, table, types.int64)

    def codegen(context, builder, sig, args):
        acc, pair, tab, off = args
        ary = context.make_array(sig.args[2])(context, builder, tab)
        i16, i32 = ir.IntType(16), ir.IntType(32)
        v2 = builder.bitcast(pair, ir.VectorType(i16, 2))
        wide = ir.VectorType(i16, 2 * LANES)
        bcast = builder.shuffle_vector(
            v2,
            ir.Constant(ir.VectorType(i16, 2), None),
            ir.Constant(ir.VectorType(i32, 2 * LANES), [k % 2 for k in range(2 * LANES)]),
        )
        ptr = builder.bitcast(builder.gep(ary.data, [off]), wide.as_pointer())
        tv = builder.load(ptr, align=2)
        w32 = ir.VectorType(i32, 2 * LANES)
        prod = builder.mul(builder.sext(bcast, w32), builder.sext(tv, w32))
        undef = ir.Constant(w32, None)
        even = builder.shuffle_vector(
            prod, undef, ir.Constant(ir.VectorType(i32, LANES), list(range(0, 2 * LANES, 2)))
        )
        odd = builder.shuffle_vector(
            prod, undef, ir.Constant(ir.VectorType(i32, LANES), list(range(1, 2 * LANES, 2)))
        )
        return builder.add(acc, builder.add(even, odd))

    return sig, codegen


@intrinsic
def _vstore(typingctx, out, offset, v):
    """out.flat[offset : offset + 16] = v (out a C-contiguous int32 array)."""
    if not (isinstance(out, types.Array) and out.dtype == types.int32 and out.layout == "C"):
        return None
    sig = types.void(out, types.int64, i32x16)

    def codegen(context, builder, sig, args):
        arr, off, v = args
        ary = context.make_array(sig.args[0])(context, builder, arr)
        ptr = builder.bitcast(builder.gep(ary.data, [off]), _V.as_pointer())
        builder.store(v, ptr, align=4)
        return context.get_dummy_value()

    return sig, codegen


_V64I8 = ir.VectorType(ir.IntType(8), 4 * LANES)


@intrinsic
def _vdot4(typingctx, acc, quad, table, offset):
    """AVX512-VNNI ``vpdpbusd``: acc + (sum_k u[k] t[off + 4j + k])_{j < 16}, u the four uint8
    bytes of ``quad`` (int32), t a C-contiguous int8 array (signed bytes), offset a flat index.
    Only for hosts with avx512vnni (`HAS_VNNI`)."""
    if not (isinstance(table, types.Array) and table.dtype == types.int8 and table.layout == "C"):
        return None
    sig = i32x16(i32x16, types.int32, table, types.int64)

    def codegen(context, builder, sig, args):
        acc, quad, tab, off = args
        ary = context.make_array(sig.args[2])(context, builder, tab)
        i8, i32 = ir.IntType(8), ir.IntType(32)
        v4 = builder.bitcast(quad, ir.VectorType(i8, 4))
        mask = ir.Constant(ir.VectorType(i32, 4 * LANES), [k % 4 for k in range(4 * LANES)])
        bcast = builder.shuffle_vector(v4, ir.Constant(ir.VectorType(i8, 4), None), mask)
        ptr = builder.bitcast(builder.gep(ary.data, [off]), _V64I8.as_pointer())
        tv = builder.load(ptr, align=1)
        fnty = ir.FunctionType(_V, [_V, _V64I8, _V64I8])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.x86.avx512.vpdpbusd.512")
        return builder.call(fn, [acc, bcast, tv])

    return sig, codegen


@intrinsic
def _vsubload(typingctx, acc, arr, offset):
    """acc - arr.flat[offset : offset + 16] (arr a C-contiguous int32 array)."""
    if not (isinstance(arr, types.Array) and arr.dtype == types.int32 and arr.layout == "C"):
        return None
    sig = i32x16(i32x16, arr, types.int64)

    def codegen(context, builder, sig, args):
        acc, a, off = args
        ary = context.make_array(sig.args[1])(context, builder, a)
        ptr = builder.bitcast(builder.gep(ary.data, [off]), _V.as_pointer())
        return builder.sub(acc, builder.load(ptr, align=4))

    return sig, codegen


def _host_has_vnni() -> bool:
    """avx512vnni on this host (`host.host_cpu`), and numba compiling for this host (no
    NUMBA_CPU_NAME / NUMBA_CPU_FEATURES)."""
    if numba.config.CPU_NAME or numba.config.CPU_FEATURES:
        return False
    return host_cpu().avx512vnni


HAS_VNNI = _host_has_vnni()


@numba.njit(inline="always")
def _dot(a, t, sa, base, acc, n_pairs, c16):  # pragma: no cover - compiled
    """acc (a tuple of 8 accumulators) + the pair products of a[sa : sa + n_pairs] with the table
    block at flat offset ``base``, pair p into accumulator p mod 8: each accumulator's chain of
    dependent multiply-adds per edge is ceil(P / 8) long (latency), 8 chains in flight."""
    a0, a1, a2, a3, a4, a5, a6, a7 = acc
    step = c16 * 2
    p8 = n_pairs - n_pairs % 8
    for p in range(0, p8, 8):
        off = base + p * step
        a0 = _vdot2(a0, a[sa + p], t, off)
        a1 = _vdot2(a1, a[sa + p + 1], t, off + step)
        a2 = _vdot2(a2, a[sa + p + 2], t, off + 2 * step)
        a3 = _vdot2(a3, a[sa + p + 3], t, off + 3 * step)
        a4 = _vdot2(a4, a[sa + p + 4], t, off + 4 * step)
        a5 = _vdot2(a5, a[sa + p + 5], t, off + 5 * step)
        a6 = _vdot2(a6, a[sa + p + 6], t, off + 6 * step)
        a7 = _vdot2(a7, a[sa + p + 7], t, off + 7 * step)
    off = base + p8 * step
    if p8 < n_pairs:
        a0 = _vdot2(a0, a[sa + p8], t, off)
    if p8 + 1 < n_pairs:
        a1 = _vdot2(a1, a[sa + p8 + 1], t, off + step)
    if p8 + 2 < n_pairs:
        a2 = _vdot2(a2, a[sa + p8 + 2], t, off + 2 * step)
    if p8 + 3 < n_pairs:
        a3 = _vdot2(a3, a[sa + p8 + 3], t, off + 3 * step)
    if p8 + 4 < n_pairs:
        a4 = _vdot2(a4, a[sa + p8 + 4], t, off + 4 * step)
    if p8 + 5 < n_pairs:
        a5 = _vdot2(a5, a[sa + p8 + 5], t, off + 5 * step)
    if p8 + 6 < n_pairs:
        a6 = _vdot2(a6, a[sa + p8 + 6], t, off + 6 * step)
    return a0, a1, a2, a3, a4, a5, a6, a7


@numba.njit(inline="always")
def _vsum8(acc):  # pragma: no cover - compiled
    a0, a1, a2, a3, a4, a5, a6, a7 = acc
    return _vadd(_vadd(_vadd(a0, a1), _vadd(a2, a3)), _vadd(_vadd(a4, a5), _vadd(a6, a7)))


@numba.njit(inline="always")
def _row(
    a, t, src, rows, ptr, out, rscale, bias, tscale, acc, i, pairs, blocks
):  # pragma: no cover
    """Row i of `conv_rows` (acc int32 [2, 16] scratch). n_pairs = len(pairs), c16 = 16
    len(blocks): tuples whose length is part of their numba type, so both are compile-time
    constants (the loops unroll, the offsets fold). The root table is t's last row."""
    n_pairs = len(pairs)
    c16 = LANES * len(blocks)
    c_out = out.shape[1]
    row_stride = n_pairs * c16 * 2
    root = (t.shape[0] // row_stride - 1) * row_stride
    sa = i * n_pairs
    for ob in range(0, c16, LANES):
        z = _vzero()
        zero8 = (z, z, z, z, z, z, z, z)
        _vstore(acc, 0, _vsum8(_dot(a, t, sa, root + 2 * ob, zero8, n_pairs, c16)))
        sums = zero8
        for e in range(ptr[i], ptr[i + 1]):
            sums = _dot(a, t, src[e] * n_pairs, rows[e] * row_stride + 2 * ob, sums, n_pairs, c16)
        _vstore(acc, LANES, _vsum8(sums))
        for o in range(ob, min(ob + LANES, c_out)):  # numpy's order of the float32 operations
            r = np.float32(acc[o - ob]) * rscale[o] + bias[o]
            out[i, o] = r + np.float32(acc[LANES + o - ob]) * tscale[o]


@numba.njit(cache=True, nogil=True)
def conv_rows_serial(
    a, t, src, rows, ptr, out, rscale, bias, tscale, lo, hi, pairs, blocks
):  # pragma: no cover
    """Rows lo .. hi-1 of `conv_rows`, one thread (``pairs``, ``blocks``: see `_row`; one
    specialisation per shape)."""
    acc = np.empty(2 * LANES, np.int32)
    for i in range(lo, hi):
        _row(a, t, src, rows, ptr, out, rscale, bias, tscale, acc, i, pairs, blocks)


@numba.njit(cache=True, nogil=True, parallel=True)
def conv_rows_parallel(
    a, t, src, rows, ptr, out, rscale, bias, tscale, bounds, pairs, blocks
):  # pragma: no cover
    """`conv_rows` with row chunks [bounds[k], bounds[k+1]) over numba's threads."""
    for k in numba.prange(bounds.shape[0] - 1):
        acc = np.empty(2 * LANES, np.int32)
        for i in range(bounds[k], bounds[k + 1]):
            _row(a, t, src, rows, ptr, out, rscale, bias, tscale, acc, i, pairs, blocks)


@numba.njit(inline="always")
def _dot4(a, t, sa, base, acc, n_groups, c16):  # pragma: no cover - compiled
    """acc (4 accumulators) + the vpdpbusd products of the code quads a[sa : sa + n_groups]
    with the int8 table block at flat offset ``base`` (quad g into accumulator g mod 4)."""
    a0, a1, a2, a3 = acc
    step = c16 * 4
    g4 = n_groups - n_groups % 4
    for g in range(0, g4, 4):
        off = base + g * step
        a0 = _vdot4(a0, a[sa + g], t, off)
        a1 = _vdot4(a1, a[sa + g + 1], t, off + step)
        a2 = _vdot4(a2, a[sa + g + 2], t, off + 2 * step)
        a3 = _vdot4(a3, a[sa + g + 3], t, off + 3 * step)
    off = base + g4 * step
    if g4 < n_groups:
        a0 = _vdot4(a0, a[sa + g4], t, off)
    if g4 + 1 < n_groups:
        a1 = _vdot4(a1, a[sa + g4 + 1], t, off + step)
    if g4 + 2 < n_groups:
        a2 = _vdot4(a2, a[sa + g4 + 2], t, off + 2 * step)
    return a0, a1, a2, a3


@numba.njit(inline="always")
def _row4(
    a, t, corr, src, rows, ptr, out, rscale, bias, tscale, acc, i, groups, blocks
):  # pragma: no cover
    """Row i of `conv_rows`, VNNI layout: sum_c q T by vpdpbusd on uint8 code quads, minus the
    zero-point term zp sum_c T[r] (``corr`` int32 [R + 1, C16]) once per edge (exact, int32)."""
    n_groups = len(groups)
    c16 = LANES * len(blocks)
    c_out = out.shape[1]
    row_stride = n_groups * c16 * 4
    root_row = corr.shape[0] // c16 - 1
    sa = i * n_groups
    for ob in range(0, c16, LANES):
        z = _vzero()
        zero4 = (z, z, z, z)
        r0, r1, r2, r3 = _dot4(a, t, sa, root_row * row_stride + 4 * ob, zero4, n_groups, c16)
        rsum = _vsubload(_vadd(_vadd(r0, r1), _vadd(r2, r3)), corr, root_row * c16 + ob)
        _vstore(acc, 0, rsum)
        sums = zero4
        cacc = z
        for e in range(ptr[i], ptr[i + 1]):
            r = rows[e]
            sums = _dot4(a, t, src[e] * n_groups, r * row_stride + 4 * ob, sums, n_groups, c16)
            cacc = _vsubload(cacc, corr, r * c16 + ob)
        s0, s1, s2, s3 = sums
        _vstore(acc, LANES, _vadd(_vadd(_vadd(s0, s1), _vadd(s2, s3)), cacc))
        for o in range(ob, min(ob + LANES, c_out)):  # numpy's order of the float32 operations
            v = np.float32(acc[o - ob]) * rscale[o] + bias[o]
            out[i, o] = v + np.float32(acc[LANES + o - ob]) * tscale[o]


@numba.njit(cache=True, nogil=True)
def conv_quads_serial(
    a, t, corr, src, rows, ptr, out, rscale, bias, tscale, lo, hi, groups, blocks
):  # pragma: no cover
    """Rows lo .. hi-1 of `conv_rows` (VNNI layout), one thread."""
    acc = np.empty(2 * LANES, np.int32)
    for i in range(lo, hi):
        _row4(a, t, corr, src, rows, ptr, out, rscale, bias, tscale, acc, i, groups, blocks)


@numba.njit(cache=True, nogil=True, parallel=True)
def conv_quads_parallel(
    a, t, corr, src, rows, ptr, out, rscale, bias, tscale, bounds, groups, blocks
):  # pragma: no cover
    """`conv_rows` (VNNI layout) with row chunks [bounds[k], bounds[k+1]) over numba's threads."""
    for k in numba.prange(bounds.shape[0] - 1):
        acc = np.empty(2 * LANES, np.int32)
        for i in range(bounds[k], bounds[k + 1]):
            _row4(a, t, corr, src, rows, ptr, out, rscale, bias, tscale, acc, i, groups, blocks)


@numba.njit(inline="always")
def _dense_row4(a, t, corr, out, i, groups, c16):  # pragma: no cover - compiled
    """Row i of `integer_product`: out[i] = (q_i - zp) @ W (int32, VNNI layout, W = t's only
    row; c16 a runtime count: a tuple of C16 / 16 may exceed numba's parallel tuple limit)."""
    n_groups = len(groups)
    sa = i * n_groups
    z = _vzero()
    for ob in range(0, c16, LANES):
        r0, r1, r2, r3 = _dot4(a, t, sa, 4 * ob, (z, z, z, z), n_groups, c16)
        _vstore(out, i * c16 + ob, _vsubload(_vadd(_vadd(r0, r1), _vadd(r2, r3)), corr, ob))


@numba.njit(inline="always")
def _dense_block4(a, t, corr, out, i, groups, c16):  # pragma: no cover - compiled
    """Rows i .. i+3 of `integer_product` at once: each table vector is loaded once for four
    rows (a GEMM register block; the table streams from L2 a quarter as often)."""
    n_groups = len(groups)
    s0, s1, s2, s3 = i * n_groups, (i + 1) * n_groups, (i + 2) * n_groups, (i + 3) * n_groups
    for ob in range(0, c16, LANES):
        r0 = _vzero()
        r1 = r0
        r2 = r0
        r3 = r0
        for g in range(n_groups):
            off = (g * c16 + ob) * 4
            r0 = _vdot4(r0, a[s0 + g], t, off)
            r1 = _vdot4(r1, a[s1 + g], t, off)
            r2 = _vdot4(r2, a[s2 + g], t, off)
            r3 = _vdot4(r3, a[s3 + g], t, off)
        _vstore(out, i * c16 + ob, _vsubload(r0, corr, ob))
        _vstore(out, (i + 1) * c16 + ob, _vsubload(r1, corr, ob))
        _vstore(out, (i + 2) * c16 + ob, _vsubload(r2, corr, ob))
        _vstore(out, (i + 3) * c16 + ob, _vsubload(r3, corr, ob))


@numba.njit(inline="always")
def _dense_rows(a, t, corr, out, lo, hi, groups, c16):  # pragma: no cover - compiled
    i = lo
    while i + 4 <= hi:
        _dense_block4(a, t, corr, out, i, groups, c16)
        i += 4
    while i < hi:
        _dense_row4(a, t, corr, out, i, groups, c16)
        i += 1


@numba.njit(cache=True, nogil=True)
def dense_quads_serial(a, t, corr, out, lo, hi, groups, c16):  # pragma: no cover - compiled
    _dense_rows(a, t, corr, out, lo, hi, groups, c16)


@numba.njit(cache=True, nogil=True, parallel=True)
def dense_quads_parallel(a, t, corr, out, bounds, groups, c16):  # pragma: no cover
    for k in numba.prange(bounds.shape[0] - 1):
        _dense_rows(a, t, corr, out, bounds[k], bounds[k + 1], groups, c16)


def integer_product(a: np.ndarray, t: np.ndarray, corr: np.ndarray, n: int) -> np.ndarray:
    """int32 [n, C16] = (q - zp) @ W, exact: ``a`` the `quantize_quads` codes as int32 [n * G],
    (t, corr) = `quad_table`(empty LUT, W) [1, G, C16, 4] (VNNI hosts only). Rows split over
    threads in chunks above the parallel threshold; integer, so any split gives the same bits."""
    n_groups, c16 = t.shape[1:3]
    if not HAS_VNNI or t.dtype != np.int8 or t.shape[0] != 1 or a.shape != (n * n_groups,):
        raise ValueError(f"codes {a.shape}, table {t.shape}: expected the VNNI layout of 1 row")
    out = np.empty((n, c16), np.int32)
    if n == 0:
        return out
    groups, c16_ = (0,) * n_groups, np.int64(c16)
    tf, cf, of = t.reshape(-1), np.ascontiguousarray(corr, np.int32).reshape(-1), out.reshape(-1)
    k = threads.apply()
    if (
        k < 2
        or n < 2
        or n * 4 * n_groups * c16 < kernels.PARALLEL_MIN_MACS
        or n_groups > numba.config.PARFOR_MAX_TUPLE_SIZE
    ):
        dense_quads_serial(a, tf, cf, of, 0, n, groups, c16_)
    else:
        bounds = kernels.row_chunks(np.arange(n + 1, dtype=np.int64), min(n, 4 * k))
        dense_quads_parallel(a, tf, cf, of, bounds, groups, c16_)
    return out


@numba.njit(cache=True, nogil=True)
def quantize_quads(x, inv_scale, offset, lo, hi):  # pragma: no cover - compiled
    """q uint8 [N, 4 G] (G = ceil(C_in / 4)): the codes of `quantize_pairs` in columns < C_in,
    0 past it (the quad table is 0 there); ``q.view(np.int32)`` are the vpdpbusd quads."""
    n, c_in = x.shape
    width = 4 * ((c_in + 3) // 4)
    q = np.zeros((n, width), np.uint8)
    for s in range(n):
        for c in range(c_in):
            q[s, c] = np.uint8(min(max(np.rint(x[s, c] * inv_scale) + offset, lo), hi))
    return q


@numba.njit(cache=True, nogil=True)
def quantize_pairs(x, inv_scale, offset, lo, hi, zp):  # pragma: no cover - compiled
    """(q uint8 [N, C_in], a int32 [N * P]) from float32 x [N, C_in]: the codes
    q = clip(rint(x inv_scale) + offset, lo, hi) (int8: offset 128, [1, 255]; uint8: offset
    zp, [0, 255]: the same values as `int8.ActQuant.codes`) and the int16 pairs of q - zp,
    channel 2p in the low half of a[s P + p], 2p + 1 in the high half (0 past C_in).
    Two flat passes (codes, then pairs) so that both loops vectorise."""
    n, c_in = x.shape
    n_pairs = (c_in + 1) // 2
    xf = x.reshape(-1)
    q = np.empty(n * c_in, np.uint8)
    for k in range(n * c_in):
        q[k] = np.uint8(min(max(np.rint(xf[k] * inv_scale) + offset, lo), hi))
    a = np.empty(n * n_pairs, np.int32)
    if c_in % 2 == 0:
        for k in range(n * n_pairs):
            v0 = np.int32(q[2 * k]) - zp
            v1 = np.int32(q[2 * k + 1]) - zp
            a[k] = (v0 & 0xFFFF) | (v1 << 16)
    else:
        for s in range(n):
            base = s * c_in
            for p in range(n_pairs - 1):
                v0 = np.int32(q[base + 2 * p]) - zp
                v1 = np.int32(q[base + 2 * p + 1]) - zp
                a[s * n_pairs + p] = (v0 & 0xFFFF) | (v1 << 16)
            a[s * n_pairs + n_pairs - 1] = (np.int32(q[base + c_in - 1]) - zp) & 0xFFFF
    return q.reshape(n, c_in), a


def pair_table(table_q: np.ndarray, root_q: np.ndarray) -> np.ndarray:
    """t int16 [R + 1, P, C16, 2]: the LUT [R, C_in, C_out] int8 (R may be 0) and, as row R, the
    root weights [C_in, C_out] as int16 pairs t[r, p, o, k] = T[r, 2p + k, o] (zero past C_in
    and C_out), P = ceil(C_in / 2), C16 = C_out rounded up to a multiple of 16."""
    table = np.concatenate([table_q, root_q[None]], axis=0)
    r, c_in, c_out = table.shape
    n_pairs = (c_in + 1) // 2
    c16 = -(-c_out // LANES) * LANES
    padded = np.zeros((r, 2 * n_pairs, c16), np.int16)
    padded[:, :c_in, :c_out] = table
    return np.ascontiguousarray(padded.reshape(r, n_pairs, 2, c16).transpose(0, 1, 3, 2))


def quad_table(table_q: np.ndarray, root_q: np.ndarray, zp: int) -> tuple[np.ndarray, np.ndarray]:
    """(t int8 [R + 1, G, C16, 4], corr int32 [R + 1, C16]): the LUT (and the root as row R)
    for vpdpbusd, t[r, g, o, k] = T[r, 4g + k, o] (zero past C_in and C_out), G = ceil(C_in /
    4); corr[r, o] = zp sum_c T[r, c, o], so that (q - zp) T = q T - corr exactly."""
    table = np.concatenate([table_q, root_q[None]], axis=0).astype(np.int8)
    r, c_in, c_out = table.shape
    n_groups = (c_in + 3) // 4
    c16 = -(-c_out // LANES) * LANES
    padded = np.zeros((r, 4 * n_groups, c16), np.int8)
    padded[:, :c_in, :c_out] = table
    t = np.ascontiguousarray(padded.reshape(r, n_groups, 4, c16).transpose(0, 1, 3, 2))
    corr = (np.int64(zp) * padded.astype(np.int64).sum(axis=1)).astype(np.int32)
    return t, corr


def max_row_edges(c_in: int) -> int:
    """Most in-edges of one node for which the int32 row sum cannot overflow."""
    return _INT32_MAX // (c_in * 255 * 127)


def conv_rows(
    a: np.ndarray,
    t: np.ndarray,
    src: np.ndarray,
    rows: np.ndarray,
    ptr: np.ndarray,
    root_scale: np.ndarray,
    bias: np.ndarray,
    table_scale: np.ndarray,
    corr: np.ndarray | None = None,
) -> np.ndarray:
    """out [N, C_out] float32 of the int8 LUT conv (or, with no edges, an int8 linear layer):

        out[i] = (float32(R_i) * root_scale + bias) + float32(M_i) * table_scale

    R_i = (q_i - zp) @ root, M_i = sum over node i's in-edges of (q[src] - zp) @ T[row] (int32,
    exact), each float32 operation rounded in this order (numpy's order of the int8 layer's
    formula). Two layouts, the same integers: ``t`` int16 (`pair_table` [R + 1, P, C16, 2],
    ``a`` the `quantize_pairs` pairs int32 [N * P]) or ``t`` int8 (`quad_table` [R + 1, G, C16,
    4] with its ``corr``, ``a`` the `quantize_quads` codes viewed as int32 [N * G]; VNNI
    hosts only). Dst-sorted CSR ``ptr`` int64 [N + 1], ``src``/``rows`` int64 [E]; scales and
    bias float32 [C_out]. Parallel over row chunks when the work is large enough
    (kernels.parallel_chunks): the same bits for any thread count.
    """
    quads = t.dtype == np.int8
    n, (n_groups, c16, width) = ptr.shape[0] - 1, t.shape[1:4]
    c_in = width * n_groups  # padded
    c_out = bias.shape[0]
    if (
        a.shape != (n * n_groups,)
        or width != (4 if quads else 2)
        or not c_out <= c16 < c_out + LANES
        or (quads and (corr is None or corr.shape != (t.shape[0], c16)))
    ):
        raise ValueError(f"codes {a.shape}, table {t.shape}, C_out {c_out}: shapes disagree")
    if quads and not HAS_VNNI:
        raise ValueError("the int8 quad layout needs avx512vnni; use pair_table")
    vecs = [np.ascontiguousarray(np.broadcast_to(v, (c_out,)), np.float32)
            for v in (root_scale, bias, table_scale)]  # fmt: skip
    out = np.empty((n, c_out), np.float32)
    if n <= 0:
        return out
    most = int(np.max(np.diff(ptr))) + 1  # + the root term
    if most > max_row_edges(c_in):
        raise ValueError(
            f"a node has {most - 1} in-edges; the int32 sum of the int8 LUT conv allows at most "
            f"{max_row_edges(c_in) - 1} at C_in {c_in}"
        )
    tf = t.reshape(-1)
    groups, blocks = (0,) * n_groups, (0,) * (c16 // LANES)
    bounds = kernels.parallel_chunks(ptr, c_in * c16)
    if bounds is None and n * c_in * c16 >= kernels.PARALLEL_MIN_MACS:
        bounds = kernels.row_chunks(np.arange(n + 1, dtype=np.int64), 4 * threads.apply())
    too_long = max(n_groups, c16 // LANES) > numba.config.PARFOR_MAX_TUPLE_SIZE
    serial = bounds is None or threads.apply() < 2 or too_long  # (numba's parallel tuples)
    if quads:
        cf = np.ascontiguousarray(corr, np.int32).reshape(-1)
        if serial:
            conv_quads_serial(a, tf, cf, src, rows, ptr, out, *vecs, 0, n, groups, blocks)
        else:
            conv_quads_parallel(a, tf, cf, src, rows, ptr, out, *vecs, bounds, groups, blocks)
    elif serial:
        conv_rows_serial(a, tf, src, rows, ptr, out, *vecs, 0, n, groups, blocks)
    else:
        conv_rows_parallel(a, tf, src, rows, ptr, out, *vecs, bounds, groups, blocks)
    return out


@numba.njit(cache=True, nogil=True)
def _lut_terms(pos, src, dst, n, radius):  # pragma: no cover - compiled
    """(ptr int64 [n + 1], src_sorted int64 [E], rows int64 [E]): edges in stable dst order.

    dst already non-decreasing (the graph builders emit edges grouped by destination): no
    permutation, src is copied as is; else a stable counting sort, O(E).
    """
    n_edges = src.shape[0]
    side = 2 * radius + 1
    ptr = np.zeros(n + 1, np.int64)
    ordered = True
    for e in range(n_edges):
        ptr[dst[e] + 1] += 1
        if e > 0 and dst[e] < dst[e - 1]:
            ordered = False
    for i in range(n):
        ptr[i + 1] += ptr[i]
    src_sorted = np.empty(n_edges, np.int64)
    rows = np.empty(n_edges, np.int64)
    fill = ptr[:-1].copy()
    for e in range(n_edges):
        s, d = src[e], dst[e]
        if ordered:
            k = e
        else:
            k = fill[d]
            fill[d] += 1
        src_sorted[k] = s
        dx = min(max(pos[s, 0] - pos[d, 0], -radius), radius) + radius
        dy = min(max(pos[s, 1] - pos[d, 1], -radius), radius) + radius
        rows[k] = dx * side + dy
    return ptr, src_sorted, rows


def lut_terms(
    pos: np.ndarray, src: np.ndarray, dst: np.ndarray, radius: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ptr, src_sorted, rows) of `conv_rows` for a graph of pos.shape[0] nodes: the stable
    dst-sorted CSR and each sorted edge's LUT row `spline.lut_index`(dx, dy, r); the same
    arrays as kernels.csr_lut_terms without its ``order``, and no sort where dst is sorted."""
    n = int(pos.shape[0])
    dst = np.ascontiguousarray(dst, np.int64)
    if dst.size and (int(dst.min()) < 0 or int(dst.max()) >= n):
        raise ValueError(f"edge destinations outside 0..{n - 1}")
    return _lut_terms(
        np.ascontiguousarray(pos, np.int64),
        np.ascontiguousarray(src, np.int64),
        dst,
        np.int64(n),
        np.int64(radius),
    )
