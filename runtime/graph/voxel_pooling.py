"""Voxel-grid pooling exactly as DAGr computes it (``Pooling`` + torch_cluster ``grid_cluster``).

Node positions are float32 ``pos = [x/W, y/H, t/T]`` (`event_positions`; the newest event of a
frame window has t/T = 1.0) and a batch (frame) index b. All arithmetic below is float32 as in
the published code (shared/golden/README.md, "Peer behaviour pinned" 1-3, 5):

* voxel sizes s = (float32(1/gx), float32(1/gy), 1, 1), start 0, end e = (0.9999999, 0.9999999,
  0.9999999, B-1); per dimension the index v_d = trunc(pos_d / s_d) (float32 quotient) and the
  count n_d = trunc(e_d / s_d) + 1 (so n_t = 1);
  ``grid_id = v_x + n_x v_y + n_x n_y v_t + n_x n_y n_t v_b``. Consequences: float32
  truncation misplaces some boundary rows, the newest event (t/T = 1.0, v_t = 1) gets a voxel of
  its own, and in a batch frame b's v_t = 1 voxel *is* frame b+1's v_t = 0 voxel (they merge);
* pooled nodes are the distinct grid ids in increasing order (``cluster`` = consecutive id);
* pooled position: m = (sequential float32 sum of the members' pos, in input order) / count;
  q = floor((m_xy + 1e-5) / float32(1/[W, H])) (exact floor division) is a whole pixel, and the
  pooled pos is ``[q * float32(1/[W, H]), m_t]``;
* pooled batch = batch of the *last* member (input order);
* pooled edges = the unique (cluster[src], cluster[dst]) pairs without self loops, sorted by
  (src, dst) (torch.unique(dim=-1));
* features (`reduce_features`): max (pool1-3) or the float32 sequential mean (pool4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from eventad.runtime.core import threads

END = np.float32(0.9999999)  # DAGr's grid_cluster end for x, y and t (float32 0.99999988)
POS_EPS = np.float32(1e-5)  # added to the mean before flooring onto the pixel grid


@dataclass(frozen=True)
class PoolResult:
    """Structure of one pooling step (N input nodes -> M pooled nodes)."""

    cluster: np.ndarray  # int64 [N] pooled node of each input node (consecutive id)
    grid_id: np.ndarray  # int64 [N] raw grid_cluster voxel id
    pos: np.ndarray  # int64 [M, 2] whole-pixel positions q of the pooled nodes
    pos_norm: np.ndarray  # float32 [M, 3] DAGr positions [q_x/W, q_y/H, mean t/T]
    batch: np.ndarray  # int64 [M] frame of each pooled node (its last member's)
    src: np.ndarray  # int64 [E'] pooled edges, sorted by (src, dst)
    dst: np.ndarray  # int64 [E']
    counts: np.ndarray  # int64 [M] members per pooled node
    order: np.ndarray  # int64 [N] input nodes sorted by cluster (stable, for reduceat)
    starts: np.ndarray  # int64 [M] start of each cluster in `order`

    @property
    def num_nodes(self) -> int:
        return int(self.pos.shape[0])


def pixel_scale(width: int, height: int) -> np.ndarray:
    """DAGr's ``wh_inv`` = float32(1) / float32([W, H]), float32 [2]."""
    return np.float32(1.0) / np.array([width, height], np.float32)


def voxel_size(grid: tuple[int, int]) -> np.ndarray:
    """float32 [4] voxel sizes (1/gx, 1/gy, 1, 1) (DAGr rounds the double 1/g to float32)."""
    gx, gy = int(grid[0]), int(grid[1])
    return np.array([1.0 / gx, 1.0 / gy, 1.0, 1.0], np.float32)


def voxel_counts(grid: tuple[int, int]) -> np.ndarray:
    """int64 [3] voxels per dimension (n_x, n_y, n_t) = trunc(end / size) + 1."""
    size = voxel_size(grid)[:3]
    return (np.full(3, END, np.float32) / size).astype(np.int64) + 1


def event_positions(
    x: np.ndarray,
    y: np.ndarray,
    t: np.ndarray,
    width: int,
    height: int,
    time_window_us: int,
    batch: np.ndarray | None = None,
) -> np.ndarray:
    """DAGr node positions float32 [N, 3] = [x/W, y/H, t'/T] with t' = T + t - t_last.

    t_last is the newest (last) event of the node's frame window (``batch``: frame index per
    event, non-decreasing; None = one window), so the newest event has t'/T = 1.0 exactly.
    Every quotient is a float32 division of float32 operands (the loader's int16/int32 values
    divided by the int normaliser in torch).
    """
    n = int(np.shape(x)[0])
    t = np.asarray(t, np.int64)
    if n == 0:
        return np.zeros((0, 3), np.float32)
    if batch is None:
        t_last = np.full(n, t[-1], np.int64)
    else:
        b = np.asarray(batch, np.int64)
        last = np.flatnonzero(np.append(b[1:] != b[:-1], True))  # last index of each frame
        t_last = np.repeat(t[last], np.diff(np.concatenate([[-1], last])))
    shifted = (int(time_window_us) + t - t_last).astype(np.float32)
    out = np.empty((n, 3), np.float32)
    out[:, 0] = np.asarray(x, np.float32) / np.float32(width)
    out[:, 1] = np.asarray(y, np.float32) / np.float32(height)
    out[:, 2] = shifted / np.float32(time_window_us)
    return out


def pooled_positions(q: np.ndarray, width: int, height: int) -> np.ndarray:
    """float32 [M, 2] normalised (x, y) of whole-pixel pooled positions q [M, 2]: q * wh_inv."""
    return np.asarray(q, np.float32) * pixel_scale(width, height)


def grid_ids(pos_norm: np.ndarray, batch: np.ndarray | None, grid: tuple[int, int]) -> np.ndarray:
    """grid_cluster voxel id int64 [N] of float32 positions [N, 3] and frames [N]."""
    size = voxel_size(grid)
    v = (np.asarray(pos_norm, np.float32)[:, :3] / size[:3]).astype(np.int64)
    nx, ny, nt = voxel_counts(grid).tolist()
    ids = v[:, 0] + nx * v[:, 1] + nx * ny * v[:, 2]
    if batch is not None:
        ids = ids + nx * ny * nt * np.asarray(batch, np.int64)
    return ids


@numba.njit(cache=True, nogil=True)
def _scatter_add_f32(values, index, out):  # pragma: no cover - compiled
    """out[index[i]] += values[i] for i = 0..N-1 in order, float32 (torch scatter_add_ on CPU)."""
    for i in range(values.shape[0]):
        k = index[i]
        for c in range(values.shape[1]):
            out[k, c] += values[i, c]


def scatter_mean_f32(values: np.ndarray, index: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """float32 [M, C]: sequential float32 sum of values [N, C] per index, / float32(count)."""
    m = counts.shape[0]
    out = np.zeros((m, values.shape[1]), np.float32)
    if values.shape[0]:
        _scatter_add_f32(np.ascontiguousarray(values, np.float32), np.asarray(index, np.int64), out)
    return out / np.maximum(counts, 1).astype(np.float32)[:, None]


def pool_positions(
    pos_norm: np.ndarray, cluster: np.ndarray, counts: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """(q int64 [M, 2], pooled pos float32 [M, 3]) of the members' float32 mean (see module)."""
    mean = scatter_mean_f32(pos_norm, cluster, counts)
    wh = pixel_scale(width, height)
    qf = np.floor_divide(mean[:, :2] + POS_EPS, wh)  # floor of the exact quotient (torch div floor)
    out = mean.copy()
    out[:, :2] = qf * wh
    return qf.astype(np.int64), out


def grid_pool(
    pos_norm: np.ndarray,
    batch: np.ndarray | None,
    src: np.ndarray,
    dst: np.ndarray,
    grid: tuple[int, int],
    width: int,
    height: int,
) -> PoolResult:
    """DAGr ``Pooling`` structure of nodes at float32 positions [N, 3] with frames [N]."""
    n = int(pos_norm.shape[0])
    e = np.zeros(0, np.int64)
    if n == 0:
        return PoolResult(
            e, e, np.zeros((0, 2), np.int64), np.zeros((0, 3), np.float32), e, e, e, e, e, e
        )
    b = np.zeros(n, np.int64) if batch is None else np.asarray(batch, np.int64)
    gid = grid_ids(pos_norm, b, grid)
    uniq, cluster, counts = np.unique(gid, return_inverse=True, return_counts=True)
    cluster = cluster.astype(np.int64).ravel()
    m = int(uniq.shape[0])
    q, pooled = pool_positions(pos_norm, cluster, counts, width, height)
    cs, cd = cluster[np.asarray(src, np.int64)], cluster[np.asarray(dst, np.int64)]
    keep = cs != cd
    pair = np.unique(cs[keep] * m + cd[keep])
    order = np.argsort(cluster, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    last = order[starts + counts - 1]  # the stable sort keeps input order within a cluster
    return PoolResult(
        cluster,
        gid,
        q,
        pooled,
        b[last],
        pair // m,
        pair % m,
        counts.astype(np.int64),
        order,
        starts,
    )


@numba.njit(inline="always")
def _segment_max_row(values, order, starts, out, m):  # pragma: no cover - compiled
    lo = starts[m]
    hi = starts[m + 1] if m + 1 < starts.shape[0] else order.shape[0]
    for c in range(values.shape[1]):
        out[m, c] = values[order[lo], c]
    for k in range(lo + 1, hi):
        i = order[k]
        for c in range(values.shape[1]):
            v = values[i, c]
            if v > out[m, c] or v != v:  # NaN propagates (np.maximum)
                out[m, c] = v


@numba.njit(cache=True, nogil=True)
def _segment_max_serial(values, order, starts, out):  # pragma: no cover - compiled
    for m in range(starts.shape[0]):
        _segment_max_row(values, order, starts, out, m)


@numba.njit(cache=True, nogil=True, parallel=True)
def _segment_max_parallel(values, order, starts, out):  # pragma: no cover - compiled
    for m in numba.prange(starts.shape[0]):
        _segment_max_row(values, order, starts, out, m)


PARALLEL_MIN_VALUES = 1 << 18  # member values below which max pooling stays on one thread


def segment_max(values: np.ndarray, order: np.ndarray, starts: np.ndarray, out: np.ndarray):
    """out[m] = per channel max of values [N, C] (any float dtype) over the members
    order[starts[m]:starts[m+1]]: ``np.maximum.reduceat(values[order], starts)`` without the
    gather, parallel over pooled nodes (a max is exact: same bits for any thread count)."""
    if starts.shape[0] == 0:
        return
    if values.size >= PARALLEL_MIN_VALUES and threads.apply() > 1:
        _segment_max_parallel(values, order, starts, out)
    else:
        _segment_max_serial(values, order, starts, out)


def reduce_features(features: np.ndarray, pool: PoolResult, reduce: str) -> np.ndarray:
    """Per pooled node, the max or (float32 sequential) mean of its members' features [N, C]."""
    if pool.num_nodes == 0:
        return np.zeros((0, features.shape[1]), dtype=features.dtype)
    if reduce == "max":
        values = np.ascontiguousarray(features)
        out = np.empty((pool.num_nodes, features.shape[1]), values.dtype)
        segment_max(values, pool.order, pool.starts, out)
        return out
    if reduce == "mean":
        return scatter_mean_f32(features, pool.cluster, pool.counts)
    raise ValueError(f"reduce must be 'max' or 'mean', got {reduce!r}")
