"""Voxel-grid pooling of a graph over (x, y) (DAGr ``Pooling``), numpy.

A node at integer pixel (x, y) falls in voxel (floor(x gx / W), floor(y gy / H)) of a gx x gy grid.
Pooled nodes are the non-empty voxels in increasing voxel order (vy * gx + vx); the pooled
position is the floor of the members' mean pixel position (DAGr rounds down onto the pixel
grid); pooled edges are the unique (cluster[src], cluster[dst]) pairs with self loops removed.
Features are reduced by max (pool1..3) or mean (pool4) by `reduce_features`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PoolResult:
    """Structure of one pooling step. cluster: [N] pooled node of each input node."""

    cluster: np.ndarray  # int64 [N]
    pos: np.ndarray  # int64 [M, 2] pixel positions of the pooled nodes
    src: np.ndarray  # int64 [E']
    dst: np.ndarray  # int64 [E']
    counts: np.ndarray  # int64 [M] members per pooled node
    order: np.ndarray  # int64 [N] input nodes sorted by cluster (for reduceat)
    starts: np.ndarray  # int64 [M] start of each cluster in `order`

    @property
    def num_nodes(self) -> int:
        return int(self.pos.shape[0])


def voxel_pool(
    pos: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
    grid: tuple[int, int],
    width: int,
    height: int,
) -> PoolResult:
    """Pool nodes at integer pixel positions ``pos`` [N, 2] on a (gx, gy) voxel grid."""
    gx, gy = int(grid[0]), int(grid[1])
    pos = pos.astype(np.int64)
    n = pos.shape[0]
    if n == 0:
        e = np.zeros(0, dtype=np.int64)
        return PoolResult(e, np.zeros((0, 2), np.int64), e, e, e, e, e)
    voxel = (pos[:, 1] * gy // height) * gx + pos[:, 0] * gx // width
    uniq, cluster, counts = np.unique(voxel, return_inverse=True, return_counts=True)
    cluster = cluster.astype(np.int64).ravel()
    m = uniq.shape[0]
    sums = np.zeros((m, 2), dtype=np.int64)
    np.add.at(sums, cluster, pos)
    new_pos = sums // counts[:, None]
    cs, cd = cluster[src], cluster[dst]
    keep = cs != cd
    pair = np.unique(cs[keep] * m + cd[keep])
    order = np.argsort(cluster, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    return PoolResult(cluster, new_pos, pair // m, pair % m, counts.astype(np.int64), order, starts)


def reduce_features(features: np.ndarray, pool: PoolResult, reduce: str) -> np.ndarray:
    """Per pooled node, the max or mean of its members' features [N, C] -> [M, C]."""
    if pool.num_nodes == 0:
        return np.zeros((0, features.shape[1]), dtype=features.dtype)
    sorted_feats = features[pool.order]
    if reduce == "max":
        return np.maximum.reduceat(sorted_feats, pool.starts, axis=0)
    if reduce == "mean":
        total = np.add.reduceat(sorted_feats.astype(np.float64), pool.starts, axis=0)
        return (total / pool.counts[:, None]).astype(features.dtype)
    raise ValueError(f"reduce must be 'max' or 'mean', got {reduce!r}")
