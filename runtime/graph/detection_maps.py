"""Detection maps: graph node outputs -> dense maps (DAGr), and decoding into boxes (OpenCV NMS).

Dense maps (DAGr ``SplineConvToDense.to_dense``): a node at whole pixel q = (q_x, q_y) of a pooled
stage has the float32 position p = q * float32(1/[W, H]) (`eventad.runtime.graph.voxel_pooling`); on the
(gx, gy) grid of that scale (voxel size s = float32(1/g)) it lands in cell
``(trunc(p_x / s_x), trunc(p_y / s_y))`` (float32 quotients). The map is zero where no node
lands; where several do, the one with the highest node index wins (the published
``dense[b, :, y, x] = values`` assignment writes in node order on CPU).

Decoding a map [4 + 1 + nc, h, w] of one scale with stride (s_x, s_y) in sensor pixels:
centre = ((j + reg_x) s_x, (i + reg_y) s_y), size = (exp(reg_w) s_x, exp(reg_h) s_y),
score = sigmoid(obj) * max_c sigmoid(cls_c). DAGr (the published default, ``stride="dagr"``)
uses one stride per scale for both axes, ``ceil(float32(1/h) * H)`` (Net.strides: 16 and 32 at
H = 160), which is what a trained checkpoint's box regressions assume; ``"per_axis"`` uses
(W / w, H / h). Thresholds and NMS here are deployment choices (docs/config.md).
"""

from __future__ import annotations

import cv2
import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.graph.voxel_pooling import pooled_positions, voxel_size


def dense_cells(pos: np.ndarray, grid: tuple[int, int], width: int, height: int) -> np.ndarray:
    """Flat cell ``v_y * gx + v_x`` (int64 [N]) of whole-pixel node positions pos [N, 2].

    v = trunc(float32(q / [W, H]) / float32(1/g)) as in the module docstring, clipped to the grid
    (a position the published code would index outside the map with cannot come from pooling).
    """
    gx, gy = int(grid[0]), int(grid[1])
    if pos.shape[0] == 0:
        return np.zeros(0, np.int64)
    v = (pooled_positions(pos, width, height) / voxel_size((gx, gy))[:2]).astype(np.int64)
    vx = np.clip(v[:, 0], 0, gx - 1)
    vy = np.clip(v[:, 1], 0, gy - 1)
    return vy * gx + vx


def last_writer(cells: np.ndarray, n_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """(occupied cells, the highest node index landing in each), both int64, cells ascending."""
    writer = np.full(n_cells, -1, np.int64)
    np.maximum.at(writer, np.asarray(cells, np.int64), np.arange(len(cells), dtype=np.int64))
    hit = np.flatnonzero(writer >= 0)
    return hit, writer[hit]


def dense_map(
    values: np.ndarray,
    cells: np.ndarray,
    hw: tuple[int, int],
    batch: np.ndarray | None = None,
    n_frames: int = 1,
) -> np.ndarray:
    """Node values [N, C] written to their cells (last writer wins), 0 elsewhere.

    float32 [C, h, w] without ``batch``; with ``batch`` (frame of each node, int [N]) the
    published [B, C, h, w] of ``n_frames`` frames.
    """
    hh, ww = hw
    n_cells = hh * ww
    flat = np.asarray(cells, np.int64)
    frames = 1 if batch is None else int(n_frames)
    if batch is not None:
        flat = flat + n_cells * np.asarray(batch, np.int64)
    out = np.zeros((frames * n_cells, values.shape[1]), np.float32)
    hit, node = last_writer(flat, frames * n_cells)
    out[hit] = values[node]
    out = out.reshape(frames, hh, ww, -1).transpose(0, 3, 1, 2)
    return np.ascontiguousarray(out[0] if batch is None else out)


def dagr_stride(map_height: int, height: int) -> int:
    """DAGr's stride of a detection scale: ceil(float32(1/h) * float32(H)) pixels (both axes)."""
    return int(np.ceil(np.float32(1.0 / map_height) * np.float32(height)))


def decode_detections(
    maps: list[np.ndarray],
    width: int,
    height: int,
    *,
    score_threshold: float = 0.3,
    nms_iou: float = 0.5,
    max_detections: int = 50,
    stride: str = "dagr",
) -> np.ndarray:
    """Boxes [K, 6]: x, y, w, h (top-left, pixels), score, class, after NMS."""
    if stride not in ("dagr", "per_axis"):
        raise InputError(
            "decode_detections", "", field="stride", expected="'dagr' or 'per_axis'", got=stride
        )
    rows = []
    for m in maps:
        c, h, w = m.shape
        if stride == "dagr":
            sx = sy = dagr_stride(h, height)
        else:
            sx, sy = width / w, height / h
        flat = m.reshape(c, -1).astype(np.float64)
        ii, jj = np.divmod(np.arange(h * w), w)
        sig = 1.0 / (1.0 + np.exp(-np.clip(flat[4:], -50, 50)))
        cls = np.argmax(sig[1:], axis=0)
        score = sig[0] * sig[1:].max(axis=0)
        keep = score >= score_threshold
        if not keep.any():
            continue
        cx = (jj + flat[0]) * sx
        cy = (ii + flat[1]) * sy
        bw = np.exp(np.clip(flat[2], -10, 10)) * sx
        bh = np.exp(np.clip(flat[3], -10, 10)) * sy
        rows.append(np.stack([cx - bw / 2, cy - bh / 2, bw, bh, score, cls], axis=1)[keep])
    if not rows:
        return np.zeros((0, 6), dtype=np.float32)
    det = np.concatenate(rows)
    idx = cv2.dnn.NMSBoxes(det[:, :4].tolist(), det[:, 4].tolist(), score_threshold, nms_iou)
    idx = np.asarray(idx, dtype=np.int64).ravel()[:max_detections]
    return det[idx].astype(np.float32)
