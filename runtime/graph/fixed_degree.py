"""The fixed-degree (destination-major, padded) form of a stage graph: what graph.onnx reads.

The CPU builds the structure (runtime/graph/network.py `build_structure`); the feature path on
an accelerator (graph.onnx, docs/graph_onnx.md) reads it as dense tensors, so it needs gathers,
matrix products and reductions only, never a scatter:

- neighbour slots of level l, [N_l, S_l] with S_l the largest in-degree (at least 1): slot s of
  node i is its s-th in-edge in stable destination order (the CSR order of the numba kernels);
  ``src`` the edge's source (0 in a padded slot), ``valid`` 1 or 0;
- per slot, the LUT row (`spline.lut_index` of the clipped offset) and the 4 degree-1 B-spline
  terms (kernel index, weight; weight 0 in a padded slot) of the level's max offset;
- pooling after level l as two padded tables (a segment reduction without a scatter): ``chunks``
  [R, CHUNK] lists each voxel's members in runs of CHUNK (a voxel's runs are consecutive rows),
  ``groups`` [M, P] lists each voxel's runs (P = the most runs of any voxel); a max or a sum is
  a Gather + a masked ReduceMax / ReduceSum per table. Memory is N + M * P rows instead of
  M * (largest voxel).

Indices are int32 (TensorRT 8 binds no int64 input), masks float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eventad.runtime.graph.spline import edge_attributes, spline_basis
from eventad.runtime.graph.voxel_pooling import PoolResult

CHUNK = 16  # members per row of a pooling table
BASIS_TERMS = 4  # non-zero degree-1 B-spline terms per edge in 2-D


@dataclass(frozen=True)
class Slots:
    """Padded in-edges of N nodes: src int32 [N, S], valid float32 [N, S], edge int64 [N, S]
    (the edge id in the caller's (src, dst) arrays, -1 in a padded slot)."""

    src: np.ndarray
    valid: np.ndarray
    edge: np.ndarray

    @property
    def width(self) -> int:
        return int(self.src.shape[1])


def slot_width(deg: np.ndarray) -> int:
    """S: the largest in-degree ``deg`` [N] of a level, at least 1 (a padded slot)."""
    return max(1, int(np.max(deg, initial=0)))


def pool_dims(counts: np.ndarray, chunk: int = CHUNK) -> tuple[np.ndarray, int, int]:
    """(runs per pooled node int64 [M], R = table rows (at least 1), P = the most runs) of a
    pooling step whose pooled nodes have ``counts`` [M] members."""
    runs = (np.asarray(counts, np.int64) + chunk - 1) // chunk
    return runs, max(1, int(runs.sum())), max(1, int(np.max(runs, initial=0)))


def neighbour_slots(n: int, src: np.ndarray, dst: np.ndarray) -> Slots:
    """Destination-major padded slots of the edges src -> dst of an ``n``-node graph."""
    src = np.asarray(src, np.int64)
    dst = np.asarray(dst, np.int64)
    order = np.argsort(dst, kind="stable")
    deg = np.bincount(dst, minlength=n) if n else np.zeros(0, np.int64)
    width = slot_width(deg)
    starts = np.concatenate([[0], np.cumsum(deg)[:-1]]) if n else np.zeros(0, np.int64)
    d_sorted = dst[order]
    rank = np.arange(order.shape[0], dtype=np.int64) - starts[d_sorted]
    edge = np.full((n, width), -1, np.int64)
    edge[d_sorted, rank] = order
    valid = edge >= 0
    slot_src = np.where(valid, src[np.maximum(edge, 0)] if src.size else 0, 0).astype(np.int32)
    return Slots(slot_src, valid.astype(np.float32), edge)


def _offsets(pos: np.ndarray, slots: Slots) -> tuple[np.ndarray, np.ndarray]:
    """Integer offsets src - dst per slot (0 in a padded slot), int64 [N, S] each."""
    pos = np.asarray(pos, np.int64)
    n = pos.shape[0]
    s = slots.src.astype(np.int64)
    dx = pos[s, 0] - pos[np.arange(n)[:, None], 0] if n else np.zeros(s.shape, np.int64)
    dy = pos[s, 1] - pos[np.arange(n)[:, None], 1] if n else np.zeros(s.shape, np.int64)
    ok = slots.valid > 0
    return np.where(ok, dx, 0), np.where(ok, dy, 0)


def lut_rows(pos: np.ndarray, slots: Slots, radius: int) -> np.ndarray:
    """LUT row of each slot, int32 [N, S]: (clip(dx) + r) (2r + 1) + clip(dy) + r."""
    dx, dy = _offsets(pos, slots)
    side = 2 * radius + 1
    cx = np.clip(dx, -radius, radius) + radius
    cy = np.clip(dy, -radius, radius) + radius
    return (cx * side + cy).astype(np.int32)


def basis_slots(
    pos: np.ndarray, slots: Slots, width: int, height: int, max_offset: float, kernel_size: int
) -> tuple[np.ndarray, np.ndarray]:
    """(kernel index int32 [N, S, 4], weight float32 [N, S, 4]) per slot; weight 0 where padded.

    The weights are the float32 roundings of `spline.spline_basis` (as the numba kernels use)."""
    dx, dy = _offsets(pos, slots)
    n, s = dx.shape
    index, weight = spline_basis(
        edge_attributes(dx.ravel(), dy.ravel(), width, height, max_offset), kernel_size
    )
    weight = weight.astype(np.float32).reshape(n, s, BASIS_TERMS) * slots.valid[..., None]
    return index.astype(np.int32).reshape(n, s, BASIS_TERMS), weight


@dataclass(frozen=True)
class PoolTables:
    """A pooling step as two padded tables (module docstring). chunks int32 [R, CHUNK] (node
    ids), chunk_valid float32 [R, CHUNK]; groups int32 [M, P] (chunk rows), group_valid float32
    [M, P]; counts float32 [M, 1] members per pooled node (for a mean)."""

    chunks: np.ndarray
    chunk_valid: np.ndarray
    groups: np.ndarray
    group_valid: np.ndarray
    counts: np.ndarray


def pool_tables(pool: PoolResult, chunk: int = CHUNK) -> PoolTables:
    """The tables of a pooling step from its members sorted by pooled node (order, starts)."""
    counts = np.asarray(pool.counts, np.int64)
    m = counts.shape[0]
    runs, n_rows, p = pool_dims(counts, chunk)
    first_row = np.concatenate([[0], np.cumsum(runs)[:-1]]).astype(np.int64)
    chunks = np.zeros((n_rows, chunk), np.int32)
    chunk_valid = np.zeros((n_rows, chunk), np.float32)
    if m:
        member = np.arange(pool.order.shape[0], dtype=np.int64)
        owner = np.repeat(np.arange(m), counts)
        k = member - np.asarray(pool.starts, np.int64)[owner]  # rank within its pooled node
        row = first_row[owner] + k // chunk
        chunks[row, k % chunk] = pool.order
        chunk_valid[row, k % chunk] = 1.0
    groups = np.zeros((m, p), np.int32)
    group_valid = np.zeros((m, p), np.float32)
    if m:
        j = np.arange(p)[None, :]
        ok = j < runs[:, None]
        groups[ok] = (first_row[:, None] + j)[ok]
        group_valid[ok] = 1.0
    return PoolTables(chunks, chunk_valid, groups, group_valid, counts.astype(np.float32)[:, None])
