"""Numba message kernels of the spline convolutions (one place; used by the batch and async runtimes).

All kernels are destination-row CSR: output row i owns the edges [ptr[i], ptr[i+1]) and sums
them in edge order, so each row is computed by one thread with one fixed order and the results
are bitwise identical for any thread count (runtime/core/threads.py sets the count).

``csr_messages`` (float32):  out[i] += sum_e feats[src[e]] @ table[widx[e]]   [C_in] @ [C_in, C_out]
``basis_messages`` (mode "kernel"):  out[i] += sum_e sum_j weight[e, j] z[src[e] kk + index[e, j]]

Summation order of ``csr_messages`` (per output element o, float32, fixed by the code, never by
the thread count or the serial / parallel build):
* C_out a multiple of 16 (every layer of tiny and paper): output tiles of W channels (W = 64 if
  64 | C_out, else 32 if 32 | C_out, else 16), one pass over the row's edges per tile, with K
  partial sums (K = 2 for W = 64, else 4): a_k = sum over the edges in order, and within an
  edge over the channels c = k, k + K, ... ascending, each term one fused multiply-add
  (llvm.fma, single rounding); then out[i, o] += a_0 + a_1 (K = 2) or
  out[i, o] += (a_0 + a_1) + (a_2 + a_3) (K = 4). W = 64 skips zero inputs (exact: 0 x w
  adds nothing, weights finite; its 4-line LUT slice is worth the branch), W = 16, 32 do not
  (the unpredictable branch costs more than the 1-2 lines it saves; ``TILES``). The tile is
  LLVM IR written here (`_tile_codegen`): <16 x float> accumulators in registers, one vector
  load of the LUT row slice per term, the feature broadcast. Numba's own loop kept the
  accumulator in memory (a load and a store around every FMA); stage 0 runs 2.4-3.5x faster
  with the tile in bench/bench_kernels.py, 2.2-2.7x inside the async run (docs/threads.md).
* other C_out (generic numba loop, `_row_generic`): C_out <= ``NARROW_COUT``: two partial sums a_0
  (even c) and a_1 (odd c), out[i, o] += a_0 + a_1, zero inputs not skipped; wider: one partial
  sum over (edge, channel) in order, zero inputs skipped (exact: 0 x w = 0 adds nothing). No FMA
  contraction and no reassociation: each term is a product rounded to float32, then added, so
  the bits cannot depend on whether LLVM vectorises or fuses a loop in one build and not in
  another (the serial and the parallel kernels are separate builds).

Summation order of ``basis_messages`` (per output element): with 4 basis terms per edge and
C_out a multiple of 16, tiles of W = 64 / 32 / 16 channels (the largest dividing C_out) with 4
partial sums: a_j = sum over the edges in order of weight[e, j] z[src[e] kk + index[e, j]]
(llvm.fma; int32 z converted to float32 first; zero weights skipped, exact), out[i, o] +=
(a_0 + a_1) + (a_2 + a_3). Otherwise one sum in (edge, basis) order, zero weights skipped.

Dispatch: work = edges x C_in x C_out multiply-adds; below ``PARALLEL_MIN_MACS`` (measured:
bench/bench_kernels.py, "launch" row) or with one thread the serial kernel runs, else the
``prange`` kernel over row chunks of equal edge counts. Both call the same row code.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from eventad.runtime.core import threads

# Only flags that change no result for finite inputs: no "reassoc" (reordered sums), no
# "contract" (a * b + c fused where LLVM chooses, which may differ between the serial and the
# parallel build), no "nsz"/"arcp". The FMAs that the tiles want are explicit llvm.fma calls.
FASTMATH = {"nnan", "ninf"}
NARROW_COUT = 16  # generic loop, C_out at or below: two accumulators, no zero skip
PARALLEL_MIN_MACS = 1 << 24  # below: the serial kernel (~2-4 ms of work; docs/threads.md)
SHARED_MIN_MACS = 1 << 22  # lanes sharing cores: run_each chunks from here (~1 ms of work)
LANES = 16  # float32 lanes of one vector accumulator (<16 x float>: one zmm or two ymm)
# (tile width W = output channels per pass over a row's edges, partial sums K, zero inputs
# skipped); K x W / 16 vector accumulators (8 zmm at most) stay in registers; measured choice
# (bench/bench_kernels.py; docs/threads.md)
TILES = ((64, 2, True), (32, 4, False), (16, 4, False))


def _tile_codegen(width: int, k_sums: int, skip_zeros: bool):
    """LLVM IR of one (row, tile) of `csr_messages`: explicit <16 x float> FMAs, stack accumulators.

    acc[k][j] (k < k_sums partial sums, j < width / 16 vectors) live in allocas that mem2reg
    turns into registers; channel c goes to partial c mod k_sums; out[i, t0:t0 + width] +=
    the partials summed pairwise (0+1)+(2+3). Vector loads are unaligned (align 4). With
    skip_zeros a zero feature skips its term (a branch; pays where the LUT slice is 4+ lines).
    """
    nv = width // LANES

    def codegen(context, builder, sig, args):  # pragma: no cover - runs at compile time
        fa, sa, wa, pa, ta, oa = (
            context.make_array(t)(context, builder, v) for t, v in zip(sig.args[:6], args[:6])
        )
        i, t0 = args[6], args[7]
        f32, i64, i32 = ir.FloatType(), ir.IntType(64), ir.IntType(32)
        vty = ir.VectorType(f32, LANES)
        fma = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(vty, [vty] * 3), "llvm.fma.v16f32"
        )
        undef = ir.Constant(vty, ir.Undefined)
        splat = ir.Constant(ir.VectorType(i32, LANES), [0] * LANES)
        zero = ir.Constant(vty, [0.0] * LANES)
        acc = [[cgutils.alloca_once_value(builder, zero) for _ in range(nv)] for _ in range(k_sums)]
        c_in = builder.extract_value(fa.shape, 1)
        c_out = builder.extract_value(oa.shape, 1)

        def const(v):
            return ir.Constant(i64, v)

        def load_int(arr, idx):
            v = builder.load(builder.gep(arr.data, [idx], inbounds=True))
            return builder.sext(v, i64) if v.type.width < 64 else v

        def vec_ptr(base, off):
            return builder.bitcast(builder.gep(base, [off], inbounds=True), vty.as_pointer())

        def term(fp, tp, c, k):  # acc[k] = fma(feats[s, c], table[w, c, t0:t0 + width], acc[k])
            v = builder.load(builder.gep(fp, [c], inbounds=True))
            vb = builder.shuffle_vector(builder.insert_element(undef, v, ir.Constant(i32, 0)),
                                        undef, splat)  # fmt: skip

            def fmas():
                base = builder.mul(c, c_out)
                for j in range(nv):
                    row = builder.load(vec_ptr(tp, builder.add(base, const(LANES * j))), align=4)
                    builder.store(builder.call(fma, [vb, row, builder.load(acc[k][j])]), acc[k][j])

            if skip_zeros:
                with builder.if_then(builder.fcmp_ordered("!=", v, ir.Constant(f32, 0.0))):
                    fmas()
            else:
                fmas()

        lo = load_int(pa, i)
        hi = load_int(pa, builder.add(i, const(1)))
        n_full = builder.udiv(c_in, const(k_sums))
        c_tail = builder.mul(n_full, const(k_sums))
        with cgutils.for_range_slice(builder, lo, hi, const(1), inc=True) as (e, _):
            s = load_int(sa, e)
            w = load_int(wa, e)
            fp = builder.gep(fa.data, [builder.mul(s, c_in)], inbounds=True)
            tp = builder.gep(
                ta.data, [builder.add(builder.mul(builder.mul(w, c_in), c_out), t0)], inbounds=True
            )
            with cgutils.for_range(builder, n_full) as loop:
                c = builder.mul(loop.index, const(k_sums))
                for k in range(k_sums):
                    term(fp, tp, builder.add(c, const(k)), k)
            for k in range(k_sums - 1):  # channels c_tail .. c_in - 1 (fewer than k_sums)
                c = builder.add(c_tail, const(k))
                with builder.if_then(builder.icmp_signed("<", c, c_in)):
                    term(fp, tp, c, k)
        for j in range(nv):
            vals = [builder.load(a[j]) for a in acc]
            while len(vals) > 1:
                vals = [builder.fadd(vals[q], vals[q + 1]) for q in range(0, len(vals), 2)]
            op = vec_ptr(
                oa.data, builder.add(builder.mul(i, c_out), builder.add(t0, const(LANES * j)))
            )
            builder.store(builder.fadd(builder.load(op, align=4), vals[0]), op, align=4)
        return context.get_dummy_value()

    return codegen


def _tile_intrinsic(width: int, k_sums: int, skip_zeros: bool):
    """Numba intrinsic (feats, src, widx, ptr, table, out, i, t0) -> None for one tile width."""

    def typer(typingctx, feats, src, widx, ptr, table, out, i, t0):
        f32 = (feats, table, out)
        if not all(isinstance(a, types.Array) and a.layout == "C" for a in (*f32, src, widx, ptr)):
            return None
        if any(a.dtype != types.float32 for a in f32) or (feats.ndim, table.ndim, out.ndim) != (
            2,
            3,
            2,
        ):
            return None
        if (
            not all(isinstance(a.dtype, types.Integer) for a in (src, widx))
            or ptr.dtype != types.int64
        ):
            return None
        sig = types.void(feats, src, widx, ptr, table, out, types.int64, types.int64)
        return sig, _tile_codegen(width, k_sums, skip_zeros)

    typer.__name__ = f"_tile{width}"
    return intrinsic(typer)


_tile64, _tile32, _tile16 = (_tile_intrinsic(*t) for t in TILES)


@numba.njit(inline="always", fastmath=FASTMATH)
def _row_generic(feats, src, widx, ptr, table, out, acc, i):  # pragma: no cover - compiled
    """Row i of `csr_messages` for C_out not a multiple of 16 (acc: float32 [2, C_out] scratch)."""
    c_in = feats.shape[1]
    c_out = out.shape[1]
    for o in range(c_out):
        acc[0, o] = 0.0
        acc[1, o] = 0.0
    if c_out <= NARROW_COUT:
        c2 = c_in - c_in % 2
        for e in range(ptr[i], ptr[i + 1]):
            s = src[e]
            w = widx[e]
            for c in range(0, c2, 2):
                v0 = feats[s, c]
                v1 = feats[s, c + 1]
                for o in range(c_out):
                    acc[0, o] += v0 * table[w, c, o]
                    acc[1, o] += v1 * table[w, c + 1, o]
            if c2 < c_in:
                v0 = feats[s, c2]
                for o in range(c_out):
                    acc[0, o] += v0 * table[w, c2, o]
        for o in range(c_out):
            out[i, o] += acc[0, o] + acc[1, o]
    else:
        for e in range(ptr[i], ptr[i + 1]):
            s = src[e]
            w = widx[e]
            for c in range(c_in):
                v = feats[s, c]
                if v != 0.0:
                    for o in range(c_out):
                        acc[0, o] += v * table[w, c, o]
        for o in range(c_out):
            out[i, o] += acc[0, o]


@numba.njit(inline="always", fastmath=FASTMATH)
def _row(feats, src, widx, ptr, table, out, acc, i):  # pragma: no cover - compiled
    """Row i of `csr_messages`: the register tiles where 16 | C_out, else the generic loop."""
    c_out = out.shape[1]
    if c_out % 64 == 0:
        for t0 in range(0, c_out, 64):
            _tile64(feats, src, widx, ptr, table, out, i, t0)
    elif c_out % 32 == 0:
        for t0 in range(0, c_out, 32):
            _tile32(feats, src, widx, ptr, table, out, i, t0)
    elif c_out % 16 == 0:
        for t0 in range(0, c_out, 16):
            _tile16(feats, src, widx, ptr, table, out, i, t0)
    else:
        _row_generic(feats, src, widx, ptr, table, out, acc, i)


@numba.njit(cache=True, nogil=True, fastmath=FASTMATH)
def csr_messages_serial(feats, src, widx, ptr, table, out, lo, hi):  # pragma: no cover
    """Rows lo .. hi-1 of `csr_messages`, one thread."""
    acc = np.zeros((2, out.shape[1]), np.float32)
    for i in range(lo, hi):
        _row(feats, src, widx, ptr, table, out, acc, i)


@numba.njit(cache=True, nogil=True, fastmath=FASTMATH, parallel=True)
def csr_messages_parallel(feats, src, widx, ptr, table, out, bounds):  # pragma: no cover
    """`csr_messages` with row chunks [bounds[k], bounds[k+1]) spread over numba's threads."""
    for k in numba.prange(bounds.shape[0] - 1):
        acc = np.zeros((2, out.shape[1]), np.float32)
        for i in range(bounds[k], bounds[k + 1]):
            _row(feats, src, widx, ptr, table, out, acc, i)


def row_chunks(ptr: np.ndarray, chunks: int) -> np.ndarray:
    """int64 [chunks + 1] row bounds splitting the CSR rows into runs of about equal edges."""
    n = ptr.shape[0] - 1
    target = np.linspace(0, int(ptr[-1]), chunks + 1)
    bounds = np.searchsorted(ptr, target, side="left").astype(np.int64)
    bounds[0], bounds[-1] = 0, n
    return np.maximum.accumulate(np.minimum(bounds, n))


def parallel_chunks(ptr: np.ndarray, macs_per_edge: int) -> np.ndarray | None:
    """Row bounds for the parallel kernel, or None where the serial kernel should run."""
    n = ptr.shape[0] - 1
    if n < 2:
        return None
    work = int(ptr[-1]) * int(macs_per_edge)
    if work < PARALLEL_MIN_MACS:
        return None
    k = threads.apply()
    if k < 2:
        return None
    return row_chunks(ptr, min(n, 4 * k))


def shared_chunks(ptr: np.ndarray, macs_per_edge: int) -> np.ndarray | None:
    """Row bounds of `threads.run_each` chunks while the two lanes of the pipelined runtime
    share their cores (`threads.lanes_share`), or None (then `parallel_chunks` decides). From
    ``SHARED_MIN_MACS`` on: a chunk costs a call, not a parallel launch, so smaller work pays."""
    n = ptr.shape[0] - 1
    if n < 2 or int(ptr[-1]) * int(macs_per_edge) < SHARED_MIN_MACS or not threads.lanes_share():
        return None
    return row_chunks(ptr, min(n, 2 * threads.get_graph_threads()))


def csr_messages(feats, src, widx, ptr, table, out) -> None:
    """out[i] += sum over e in [ptr[i], ptr[i+1]) of feats[src[e]] @ table[widx[e]] (float32).

    feats float32 [N_src, C_in]; src, widx int [E]; ptr int64 [N + 1]; table float32
    [T, C_in, C_out]; out float32 [N, C_out] (accumulated into). The compiled kernels take
    C-contiguous arrays (the register tiles load whole rows); others are copied here. Parallel
    over rows when the work is large enough (module docstring); same bits for any thread count.
    """
    n = ptr.shape[0] - 1
    if n <= 0:
        return
    feats = np.ascontiguousarray(feats, np.float32)
    table = np.ascontiguousarray(table, np.float32)
    src, widx = np.ascontiguousarray(src), np.ascontiguousarray(widx)
    ptr = np.ascontiguousarray(ptr, np.int64)
    dst = np.ascontiguousarray(out, np.float32)  # out itself where it is already
    shared = shared_chunks(ptr, feats.shape[1] * out.shape[1])
    if shared is not None:

        def chunk(c: int) -> None:
            csr_messages_serial(feats, src, widx, ptr, table, dst, shared[c], shared[c + 1])

        threads.run_each(chunk, shared.shape[0] - 1)
    else:
        bounds = parallel_chunks(ptr, feats.shape[1] * out.shape[1])
        if bounds is None:
            csr_messages_serial(feats, src, widx, ptr, table, dst, 0, n)
        else:
            csr_messages_parallel(feats, src, widx, ptr, table, dst, bounds)
    if dst is not out:
        out[...] = dst


def linear_rows(
    x: np.ndarray,
    weight: np.ndarray,
    bias: np.ndarray | None = None,
    rows: np.ndarray | None = None,
) -> np.ndarray:
    """x[rows] @ weight + bias, float32 [N, C_out], by the row kernel of `csr_messages`.

    x float32 [N_x, C_in], weight [C_in, C_out], bias [C_out] (None: zero), rows int [N]
    (None: every row of x; read in place, the same bits as gathering them first). One message
    per output row: out = bias, then out[i] += the row's tiled sum (module docstring), so the
    bits are the same for any thread count and any host. (numpy's BLAS is not: OpenBLAS picks
    a different kernel and summation order at 1 and at 2 threads; docs/threads.md.)
    """
    n = x.shape[0] if rows is None else rows.shape[0]
    out = np.empty((n, weight.shape[1]), np.float32)
    out[:] = 0.0 if bias is None else bias
    if n:
        csr_messages(
            np.ascontiguousarray(x, np.float32),
            np.arange(n, dtype=np.int64) if rows is None else np.asarray(rows, np.int64),
            np.zeros(n, np.int64),
            np.arange(n + 1, dtype=np.int64),
            np.ascontiguousarray(weight, np.float32)[None],
            out,
        )
    return out


BASIS_WIDTHS = (64, 32, 16)  # `basis_messages` tile widths (C_out multiple), 4 partials each


def _basis_codegen(width: int):
    """LLVM IR of one (row, tile) of `basis_messages` with 4 basis terms per edge.

    Partial sum j (< 4) takes basis term j of every edge in edge order (fma of the weight
    broadcast and the z row slice, z int32 converted to float32 first); zero weights skip
    their term; out[i, t0:t0 + width] += (a_0 + a_1) + (a_2 + a_3). Registers as in
    `_tile_codegen`.
    """
    nv = width // LANES

    def codegen(context, builder, sig, args):  # pragma: no cover - runs at compile time
        za, sa, xa, wa, pa, oa = (
            context.make_array(t)(context, builder, v) for t, v in zip(sig.args[:6], args[:6])
        )
        kk, i, t0 = args[6], args[7], args[8]
        z_int = isinstance(sig.args[0].dtype, types.Integer)
        f32, i64, i32 = ir.FloatType(), ir.IntType(64), ir.IntType(32)
        vty = ir.VectorType(f32, LANES)
        zty = ir.VectorType(i32, LANES) if z_int else vty
        fma = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(vty, [vty] * 3), "llvm.fma.v16f32"
        )
        undef = ir.Constant(vty, ir.Undefined)
        splat = ir.Constant(ir.VectorType(i32, LANES), [0] * LANES)
        zero = ir.Constant(vty, [0.0] * LANES)
        acc = [[cgutils.alloca_once_value(builder, zero) for _ in range(nv)] for _ in range(4)]
        c_out = builder.extract_value(oa.shape, 1)
        n_basis = builder.extract_value(xa.shape, 1)

        def const(v):
            return ir.Constant(i64, v)

        def load_int(ptr, idx):
            v = builder.load(builder.gep(ptr, [idx], inbounds=True))
            return builder.sext(v, i64) if v.type.width < 64 else v

        lo = load_int(pa.data, i)
        hi = load_int(pa.data, builder.add(i, const(1)))
        with cgutils.for_range_slice(builder, lo, hi, const(1), inc=True) as (e, _):
            base = builder.mul(load_int(sa.data, e), kk)
            first = builder.mul(e, n_basis)
            for j in range(4):
                q = builder.add(first, const(j))
                w = builder.load(builder.gep(wa.data, [q], inbounds=True))
                with builder.if_then(builder.fcmp_ordered("!=", w, ir.Constant(f32, 0.0))):
                    row = builder.add(base, load_int(xa.data, q))
                    zp = builder.gep(za.data, [builder.add(builder.mul(row, c_out), t0)])
                    wb = builder.shuffle_vector(
                        builder.insert_element(undef, w, ir.Constant(i32, 0)), undef, splat
                    )
                    for k in range(nv):
                        vp = builder.gep(zp, [const(LANES * k)], inbounds=True)
                        zv = builder.load(builder.bitcast(vp, zty.as_pointer()), align=4)
                        if z_int:
                            zv = builder.sitofp(zv, vty)
                        builder.store(
                            builder.call(fma, [wb, zv, builder.load(acc[j][k])]), acc[j][k]
                        )
        for k in range(nv):
            a = [builder.load(acc[j][k]) for j in range(4)]
            total = builder.fadd(builder.fadd(a[0], a[1]), builder.fadd(a[2], a[3]))
            off = builder.add(builder.mul(i, c_out), builder.add(t0, const(LANES * k)))
            op = builder.bitcast(builder.gep(oa.data, [off], inbounds=True), vty.as_pointer())
            builder.store(builder.fadd(builder.load(op, align=4), total), op, align=4)
        return context.get_dummy_value()

    return codegen


def _basis_intrinsic(width: int):
    """Numba intrinsic (z, src, index, weight, ptr, out, kk, i, t0) -> None for one width."""

    def typer(typingctx, z, src, index, weight, ptr, out, kk, i, t0):
        arrays = (z, src, index, weight, ptr, out)
        if not all(isinstance(a, types.Array) and a.layout == "C" for a in arrays):
            return None
        if z.dtype not in (types.float32, types.int32) or (z.ndim, index.ndim, out.ndim) != (
            2,
            2,
            2,
        ):
            return None
        if weight.dtype != types.float32 or out.dtype != types.float32 or ptr.dtype != types.int64:
            return None
        if not all(isinstance(a.dtype, types.Integer) for a in (src, index)):
            return None
        sig = types.void(z, src, index, weight, ptr, out, types.int64, types.int64, types.int64)
        return sig, _basis_codegen(width)

    typer.__name__ = f"_basis{width}"
    return intrinsic(typer)


_basis64, _basis32, _basis16 = (_basis_intrinsic(w) for w in BASIS_WIDTHS)


@numba.njit(inline="always", fastmath=FASTMATH)
def _basis_row_generic(z, src, index, weight, ptr, kk, out, acc, i):  # pragma: no cover
    """Row i of `basis_messages` outside the tiles: one sum in (edge, basis) order."""
    c_out = out.shape[1]
    for o in range(c_out):
        acc[o] = 0.0
    for e in range(ptr[i], ptr[i + 1]):
        base = src[e] * kk
        for j in range(index.shape[1]):
            w = weight[e, j]
            if w != 0.0:
                row = base + index[e, j]
                for o in range(c_out):
                    acc[o] += w * np.float32(z[row, o])
    for o in range(c_out):
        out[i, o] += acc[o]


@numba.njit(inline="always", fastmath=FASTMATH)
def _basis_row(z, src, index, weight, ptr, kk, out, acc, i):  # pragma: no cover - compiled
    """Row i of `basis_messages`: register tiles where 16 | C_out and 4 basis terms."""
    c_out = out.shape[1]
    if index.shape[1] != 4 or c_out % 16 != 0:
        _basis_row_generic(z, src, index, weight, ptr, kk, out, acc, i)
    elif c_out % 64 == 0:
        for t0 in range(0, c_out, 64):
            _basis64(z, src, index, weight, ptr, out, kk, i, t0)
    elif c_out % 32 == 0:
        for t0 in range(0, c_out, 32):
            _basis32(z, src, index, weight, ptr, out, kk, i, t0)
    else:
        for t0 in range(0, c_out, 16):
            _basis16(z, src, index, weight, ptr, out, kk, i, t0)


@numba.njit(cache=True, nogil=True, fastmath=FASTMATH)
def basis_messages_serial(z, src, index, weight, ptr, kk, out, lo, hi):  # pragma: no cover
    acc = np.zeros(out.shape[1], np.float32)
    for i in range(lo, hi):
        _basis_row(z, src, index, weight, ptr, kk, out, acc, i)


@numba.njit(cache=True, nogil=True, fastmath=FASTMATH, parallel=True)
def basis_messages_parallel(z, src, index, weight, ptr, kk, out, bounds):  # pragma: no cover
    for k in numba.prange(bounds.shape[0] - 1):
        acc = np.zeros(out.shape[1], np.float32)
        for i in range(bounds[k], bounds[k + 1]):
            _basis_row(z, src, index, weight, ptr, kk, out, acc, i)


def basis_messages(z, src, index, weight, ptr, kk: int, out) -> None:
    """Mode "kernel" messages: out[i] += sum_e sum_j weight[e, j] z[src[e] kk + index[e, j]].

    z [N_src kk, C_out] (float32, or int32 codes of the int8 runtime: converted per term);
    index int [E, 4], weight float32 [E, 4] (spline basis); edges dst-sorted with row pointers
    ptr int64 [N + 1]; out float32 [N, C_out]. Summation order: module docstring. Arguments
    are made C-contiguous here (copies only where they are not).
    """
    n = ptr.shape[0] - 1
    if n <= 0:
        return
    if z.dtype != np.int32:
        z = np.ascontiguousarray(z, np.float32)
    z, src, index = np.ascontiguousarray(z), np.ascontiguousarray(src), np.ascontiguousarray(index)
    weight = np.ascontiguousarray(weight, np.float32)
    ptr = np.ascontiguousarray(ptr, np.int64)
    dst = np.ascontiguousarray(out, np.float32)  # out itself where it is already
    bounds = parallel_chunks(ptr, index.shape[1] * out.shape[1])
    if bounds is None:
        basis_messages_serial(z, src, index, weight, ptr, np.int64(kk), dst, 0, n)
    else:
        basis_messages_parallel(z, src, index, weight, ptr, np.int64(kk), dst, bounds)
    if dst is not out:
        out[...] = dst


def dst_csr(dst: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(order, ptr): edges sorted stably by destination (int64 [E]) and row pointers [n + 1]."""
    dst = np.asarray(dst, np.int64)
    order = np.argsort(dst, kind="stable")
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(dst, minlength=n), out=ptr[1:])
    return order, ptr


@numba.njit(cache=True, nogil=True)
def _csr_lut_terms(pos, src, dst, n, radius):  # pragma: no cover - compiled
    """Counting sort of the edges by dst (stable), and each sorted edge's LUT row."""
    n_edges = src.shape[0]
    side = 2 * radius + 1
    ptr = np.zeros(n + 1, np.int64)
    for e in range(n_edges):
        ptr[dst[e] + 1] += 1
    for i in range(n):
        ptr[i + 1] += ptr[i]
    fill = ptr[:-1].copy()
    order = np.empty(n_edges, np.int64)
    src_sorted = np.empty(n_edges, np.int64)
    rows = np.empty(n_edges, np.int64)
    for e in range(n_edges):
        s, d = src[e], dst[e]
        k = fill[d]
        fill[d] += 1
        order[k] = e
        src_sorted[k] = s
        dx = min(max(pos[s, 0] - pos[d, 0], -radius), radius) + radius
        dy = min(max(pos[s, 1] - pos[d, 1], -radius), radius) + radius
        rows[k] = dx * side + dy
    return order, ptr, src_sorted, rows


def csr_lut_terms(
    pos: np.ndarray, src: np.ndarray, dst: np.ndarray, radius: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(order, ptr, src_sorted, rows): the dst-sorted CSR (stable, O(E) counting sort) of a
    graph of pos.shape[0] nodes and each sorted edge's LUT row `spline.lut_index`(dx, dy, r)."""
    return _csr_lut_terms(
        np.ascontiguousarray(pos, np.int64),
        np.ascontiguousarray(src, np.int64),
        np.ascontiguousarray(dst, np.int64),
        np.int64(pos.shape[0]),
        np.int64(radius),
    )
