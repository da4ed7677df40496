"""Bilinear sampling of image feature maps at graph nodes (``grid_sample``, align_corners=True).

A node at pixel (x, y) of a W x H sensor samples a map of size h x w at map coordinates
    (x / (W - 1) (w - 1), y / (H - 1) (h - 1)),
which is torch's ``grid_sample(..., align_corners=True)`` with grid = 2 x / (W - 1) - 1 (DAGr).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _sample(fmap, x, y, sx, sy, out):  # pragma: no cover - compiled
    c, h, w = fmap.shape
    for i in range(x.shape[0]):
        fx = x[i] * sx
        fy = y[i] * sy
        x0 = min(max(int(np.floor(fx)), 0), w - 1)
        y0 = min(max(int(np.floor(fy)), 0), h - 1)
        x1 = min(x0 + 1, w - 1)
        y1 = min(y0 + 1, h - 1)
        ax = fx - x0
        ay = fy - y0
        w00 = (1 - ax) * (1 - ay)
        w01 = ax * (1 - ay)
        w10 = (1 - ax) * ay
        w11 = ax * ay
        for k in range(c):
            out[i, k] = (
                fmap[k, y0, x0] * w00
                + fmap[k, y0, x1] * w01
                + fmap[k, y1, x0] * w10
                + fmap[k, y1, x1] * w11
            )


def bilinear_sample(
    fmap: np.ndarray, x: np.ndarray, y: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Sample ``fmap`` [C, h, w] at sensor pixels (x, y) [N]; returns [N, C] float32."""
    c, h, w = fmap.shape
    out = np.empty((x.shape[0], c), dtype=np.float32)
    if x.shape[0]:
        _sample(
            np.ascontiguousarray(fmap, dtype=np.float32),
            np.asarray(x, np.float64),
            np.asarray(y, np.float64),
            (w - 1) / (width - 1),
            (h - 1) / (height - 1),
            out,
        )
    return out


def normalised_positions(x: np.ndarray, y: np.ndarray, width: int, height: int) -> np.ndarray:
    """The position features concatenated before every graph layer: (x / W, y / H) [N, 2]."""
    return np.stack([x / width, y / height], axis=1).astype(np.float32)
