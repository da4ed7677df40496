"""Bilinear sampling of image feature maps at graph nodes (``grid_sample``, align_corners=True).

A node at pixel (x, y) of a W x H sensor samples a map of size h x w at map coordinates
    (x / (W - 1) (w - 1), y / (H - 1) (h - 1)),
which is torch's ``grid_sample(..., align_corners=True)`` with grid = 2 x / (W - 1) - 1 (DAGr).
"""

from __future__ import annotations

import numpy as np


def bilinear_sample(fmap: np.ndarray, x: np.ndarray, y: np.ndarray, width: int, height: int) -> np.ndarray:
    """Sample ``fmap`` [C, h, w] at sensor pixels (x, y) [N]; returns [N, C] float32."""
    c, h, w = fmap.shape
    if x.shape[0] == 0:
        return np.zeros((0, c), dtype=np.float32)
    fx = x.astype(np.float64) * ((w - 1) / (width - 1))
    fy = y.astype(np.float64) * ((h - 1) / (height - 1))
    x0 = np.clip(np.floor(fx).astype(np.int64), 0, w - 1)
    y0 = np.clip(np.floor(fy).astype(np.int64), 0, h - 1)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    ax = (fx - x0)[:, None]
    ay = (fy - y0)[:, None]
    flat = fmap.reshape(c, h * w).T  # [h*w, C]
    out = (
        flat[y0 * w + x0] * ((1 - ax) * (1 - ay))
        + flat[y0 * w + x1] * (ax * (1 - ay))
        + flat[y1 * w + x0] * ((1 - ax) * ay)
        + flat[y1 * w + x1] * (ax * ay)
    )
    return out.astype(np.float32)


def normalised_positions(x: np.ndarray, y: np.ndarray, width: int, height: int) -> np.ndarray:
    """The position features concatenated before every graph layer: (x / W, y / H) [N, 2]."""
    return np.stack([x / width, y / height], axis=1).astype(np.float32)
