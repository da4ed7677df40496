"""Numba message kernels of the spline convolutions (one place; used by the batch and async runtimes).

All kernels are destination-row CSR: output row i owns the edges [ptr[i], ptr[i+1]) and sums
them in edge order, so each row is computed by one thread with one fixed order and the results
are bitwise identical for any thread count (runtime/threads.py sets the count).

``csr_messages`` (float32):  out[i] += sum_e feats[src[e]] @ table[widx[e]]   [C_in] @ [C_in, C_out]
``basis_messages`` (mode "kernel"):  out[i] += sum_e sum_j weight[e, j] z[src[e] kk + index[e, j]]

Summation order of ``csr_messages`` (per output element o, float32, FMA contraction allowed but
no reassociation, so the order is the source's):
* C_out <= ``NARROW_COUT``: two partial sums a_0 (even channels c) and a_1 (odd c) over the
  row's edges in order, out[i, o] += a_0 + a_1. Two independent chains hide the FMA latency
  that bounds one chain when C_out is one or two vectors wide; zero inputs are not skipped (an
  unpredictable branch per channel costs more than the FMAs it saves at this width).
* wider: one partial sum over (edge, channel) in order, zero inputs skipped (exact: 0 x w = 0
  adds nothing, weights finite).

Dispatch: work = edges x C_in x C_out multiply-adds; below ``PARALLEL_MIN_MACS`` (measured:
bench/bench_kernels.py, "launch" row) or with one thread the serial kernel runs, else the
``prange`` kernel over row chunks of equal edge counts. Both inline the same row function.
"""

from __future__ import annotations

import numba
import numpy as np

from eventad.runtime import threads

# Not "reassoc": the compiler may not reorder a sum, so serial and parallel builds of the same
# row function give the same bits. "contract" lets a * b + c become one FMA.
FASTMATH = {"nnan", "ninf", "nsz", "arcp", "contract"}
NARROW_COUT = 16  # C_out at or below: two accumulators, no zero skip
PARALLEL_MIN_MACS = 1 << 24  # below: the serial kernel (~2-4 ms of work; docs/threads.md)


@numba.njit(inline="always", fastmath=FASTMATH)
def _row(feats, src, widx, ptr, table, out, acc, i):  # pragma: no cover - compiled
    """Row i of `csr_messages` (acc: float32 [2, C_out] scratch)."""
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


def csr_messages(feats, src, widx, ptr, table, out) -> None:
    """out[i] += sum over e in [ptr[i], ptr[i+1]) of feats[src[e]] @ table[widx[e]] (float32).

    feats float32 [N_src, C_in] C-contiguous; src, widx int [E]; ptr int64 [N + 1]; table
    float32 [T, C_in, C_out]; out float32 [N, C_out] (accumulated into). Parallel over rows
    when the work is large enough (module docstring); same bits for any thread count.
    """
    n = ptr.shape[0] - 1
    if n <= 0:
        return
    bounds = parallel_chunks(ptr, feats.shape[1] * out.shape[1])
    if bounds is None:
        csr_messages_serial(feats, src, widx, ptr, table, out, 0, n)
    else:
        csr_messages_parallel(feats, src, widx, ptr, table, out, bounds)


@numba.njit(inline="always", fastmath=FASTMATH)
def _basis_row(z, src, index, weight, ptr, kk, out, acc, i):  # pragma: no cover - compiled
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
    ptr int64 [N + 1]; out float32 [N, C_out]. Per row one float32 sum in (edge, basis) order.
    """
    n = ptr.shape[0] - 1
    if n <= 0:
        return
    bounds = parallel_chunks(ptr, index.shape[1] * out.shape[1])
    if bounds is None:
        basis_messages_serial(z, src, index, weight, ptr, np.int64(kk), out, 0, n)
    else:
        basis_messages_parallel(z, src, index, weight, ptr, np.int64(kk), out, bounds)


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
