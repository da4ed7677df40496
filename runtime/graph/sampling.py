"""Bilinear sampling of image feature maps at graph nodes (``grid_sample``, align_corners=True).

A node at pixel (x, y) of a W x H sensor samples a map of size h x w at map coordinates
    (x / (W - 1) (w - 1), y / (H - 1) (h - 1)),
which is torch's ``grid_sample(..., align_corners=True)`` with grid = 2 x / (W - 1) - 1 (DAGr).

`sample_nodes` is DAGr's ``sample_features`` (net.py): the pixel coordinate is the float32
position times the sensor size, x = pos_x W, the grid coordinate g = 2 x / (W - 1) - 1 and the
map coordinate ((g + 1) / 2) (w - 1), all in float32; a node of frame b samples frame b's map
(DAGr's third grid coordinate 2 b / (B - 1) - 1 lands on depth b up to float32 rounding).

Layout: the kernels read channel-last maps [h, w, C] (`channel_last`), so a node's four corner
reads are contiguous C-vectors; maps given as [C, h, w] are transposed once per call. Per node
and channel the value is float32(v00 w00 + v01 w01 + v10 w10 + v11 w11), the products and the
sum in float64 in that order (the same bits in either layout and with any thread count).
"""

from __future__ import annotations

import numba
import numpy as np

from eventad.runtime.core import threads
from eventad.runtime.core.errors import InputError


@numba.njit(inline="always")
def _sample_one(fmap, x, y, sx, sy, out, i):  # pragma: no cover - compiled
    """out[i, :] = bilinear sample of the channel-last map fmap [h, w, C] at (x[i] sx, y[i] sy)."""
    h, w, c = fmap.shape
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
    r00 = fmap[y0, x0]
    r01 = fmap[y0, x1]
    r10 = fmap[y1, x0]
    r11 = fmap[y1, x1]
    o = out[i]
    for k in range(c):
        o[k] = r00[k] * w00 + r01[k] * w01 + r10[k] * w10 + r11[k] * w11


@numba.njit(cache=True, nogil=True)
def _sample_serial(fmap, x, y, sx, sy, out):  # pragma: no cover - compiled
    for i in range(x.shape[0]):
        _sample_one(fmap, x, y, sx, sy, out, i)


@numba.njit(cache=True, nogil=True, parallel=True)
def _sample_parallel(fmap, x, y, sx, sy, out):  # pragma: no cover - compiled
    for i in numba.prange(x.shape[0]):
        _sample_one(fmap, x, y, sx, sy, out, i)


# nodes x channels below which sampling stays on one thread (channel-last reads made a value
# about 4x cheaper than the [C, h, w] kernel's, so a launch needs 4x the values to pay off)
PARALLEL_MIN_VALUES = 1 << 18


def channel_last(fmap: np.ndarray) -> np.ndarray:
    """A [C, h, w] map (or [B, C, h, w] maps) as contiguous float32 channel-last [(B,) h, w, C]."""
    a = np.asarray(fmap, np.float32)
    return np.ascontiguousarray(np.moveaxis(a, -3, -1))


def _sample(fmap_hwc, x, y, sx, sy, out) -> None:
    """out[i] = bilinear sample of fmap [h, w, C] (channel-last) at (x[i] sx, y[i] sy); nodes are
    independent, so the parallel build (over nodes) gives the same bits as the serial one.
    ``out`` [N, C] may be a view with unit channel stride (e.g. columns of a wider array)."""
    if out.size >= PARALLEL_MIN_VALUES and threads.apply() > 1:
        _sample_parallel(fmap_hwc, x, y, sx, sy, out)
    else:
        _sample_serial(fmap_hwc, x, y, sx, sy, out)


def bilinear_sample(
    fmap: np.ndarray, x: np.ndarray, y: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Sample ``fmap`` [C, h, w] at sensor pixels (x, y) [N]; returns [N, C] float32."""
    c, h, w = fmap.shape
    out = np.empty((x.shape[0], c), dtype=np.float32)
    if x.shape[0]:
        _sample(
            channel_last(fmap),
            np.asarray(x, np.float64),
            np.asarray(y, np.float64),
            (w - 1) / (width - 1),
            (h - 1) / (height - 1),
            out,
        )
    return out


def _map_coord(p: np.ndarray, size: int, map_size: int) -> np.ndarray:
    """float32 map coordinate of normalised positions p [N] (DAGr + grid_sample, align_corners)."""
    one, two = np.float32(1.0), np.float32(2.0)
    g = two * (np.asarray(p, np.float32) * np.float32(size)) / np.float32(size - 1) - one
    return ((g + one) / two) * np.float32(map_size - 1)


def sample_nodes_hwc(
    fmap_hwc: np.ndarray,
    pos_norm: np.ndarray,
    width: int,
    height: int,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """`sample_nodes` of one frame's channel-last map [h, w, C] (float32, contiguous, see
    `channel_last`) at float32 positions [N, >=2]; writes ``out`` [N, C] float32 (a view with
    unit channel stride is fine; allocated if None) and returns it."""
    h, w, c = fmap_hwc.shape
    n = int(pos_norm.shape[0])
    if out is None:
        out = np.empty((n, c), dtype=np.float32)
    if n:
        mx = _map_coord(pos_norm[:, 0], width, w).astype(np.float64)
        my = _map_coord(pos_norm[:, 1], height, h).astype(np.float64)
        _sample(fmap_hwc, mx, my, 1.0, 1.0, out)
    return out


def sample_nodes(
    fmap: np.ndarray,
    pos_norm: np.ndarray,
    width: int,
    height: int,
    batch: np.ndarray | None = None,
) -> np.ndarray:
    """Sample ``fmap`` [C, h, w] (one frame) or [B, C, h, w] at float32 positions [N, >=2].

    ``batch`` [N] picks each node's frame (None: frame 0). Returns [N, C] float32.
    """
    maps = fmap[None] if fmap.ndim == 3 else fmap
    _, c, h, w = maps.shape
    n = int(pos_norm.shape[0])
    out = np.empty((n, c), dtype=np.float32)
    if n == 0:
        return out
    mx = _map_coord(pos_norm[:, 0], width, w).astype(np.float64)
    my = _map_coord(pos_norm[:, 1], height, h).astype(np.float64)
    frames = np.zeros(n, np.int64) if batch is None else np.asarray(batch, np.int64)
    if frames.shape != (n,) or frames.min() < 0 or frames.max() >= maps.shape[0]:
        raise InputError(
            "fusion maps",
            "a node's frame has no map",
            expected=f"[B, C, h, w] maps with B > {int(frames.max())} for {n} nodes",
            got=f"maps {tuple(fmap.shape)}, frames {frames.shape}",
        )
    if frames[0] == frames[-1] and np.all(frames == frames[0]):  # one frame: no masks
        _sample(channel_last(maps[frames[0]]), mx, my, 1.0, 1.0, out)
        return out
    for b in np.unique(frames).tolist():
        sel = frames == b
        res = np.empty((int(sel.sum()), c), np.float32)
        _sample(channel_last(maps[b]), mx[sel], my[sel], 1.0, 1.0, res)
        out[sel] = res
    return out


def normalised_positions(x: np.ndarray, y: np.ndarray, width: int, height: int) -> np.ndarray:
    """DAGr's position feature of events at pixels (x, y): float32 (x / W, y / H) [N, 2].

    Each quotient is a float32 division (as torch divides the int16 pixel by the int size).
    Pooled nodes use `eventad.runtime.graph.voxel_pooling.pooled_positions` instead (q * float32(1 / W)).
    """
    return np.stack(
        [
            np.asarray(x, np.float32) / np.float32(width),
            np.asarray(y, np.float32) / np.float32(height),
        ],
        axis=1,
    )
