"""Object features from graph nodes (EventAD): one vector per tracked box.

For a box (x, y, w, h) in sensor pixels (top-left corner) with centre c, over the last graph
layer's nodes at pixel positions p_j:
- nodes inside the box: inverse-distance weights w_j = 1 / (|p_j - c| + 1), normalised;
- else the ``k`` nearest nodes to c (uniform mean);
- with no nodes at all: a zero vector.
The weights are returned as a matrix so that torch (training) and numpy (runtime) apply the same
weights: features = weights @ node_features.
"""

from __future__ import annotations

import numpy as np


def object_feature_weights(node_pos: np.ndarray, boxes: np.ndarray, k: int = 5) -> np.ndarray:
    """Weights [N_obj, N_nodes] (float64, rows sum to 1 or are all zero)."""
    n_obj = boxes.shape[0]
    n_nodes = node_pos.shape[0]
    weights = np.zeros((n_obj, n_nodes), dtype=np.float64)
    if n_nodes == 0 or n_obj == 0:
        return weights
    px = node_pos[:, 0].astype(np.float64)[None, :]
    py = node_pos[:, 1].astype(np.float64)[None, :]
    bx, by, bw, bh = (boxes[:, i].astype(np.float64)[:, None] for i in range(4))
    cx, cy = bx + bw / 2, by + bh / 2
    dist = np.hypot(px - cx, py - cy)
    inside = (px >= bx) & (px <= bx + bw) & (py >= by) & (py <= by + bh)
    idw = np.where(inside, 1.0 / (dist + 1.0), 0.0)
    has_inside = inside.any(axis=1)
    weights[has_inside] = idw[has_inside] / idw[has_inside].sum(axis=1, keepdims=True)
    rest = np.flatnonzero(~has_inside)
    if rest.size:
        kk = min(k, n_nodes)
        nearest = np.argsort(dist[rest], axis=1, kind="stable")[:, :kk]
        weights[rest[:, None], nearest] = 1.0 / kk
    return weights


def normalised_boxes(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """Box features for the anomaly head: [x / W, y / H, w / W, h / H] float32 [N, 4]."""
    scale = np.array([width, height, width, height], dtype=np.float64)
    return (boxes.astype(np.float64) / scale).astype(np.float32)
