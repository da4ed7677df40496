"""Spline-convolution math shared by the torch reference and the numpy runtime.

Edge attribute (PyG ``Cartesian(norm=True)``, x and y only; DAGr):
    u = clip((pos[src] - pos[dst]) / (2 M) + 0.5, 0, 1),  pos = (x / W, y / H)
with M the layer's normalised maximum offset (`layer_max_offsets`).

Open B-spline basis of degree 1, dim 2, K = kernel_size knots per dimension (PyG SplineConv):
    v = u (K - 1);  i = min(floor(v), K - 2);  f = v - i
    per dimension: weight (1 - f) on knot i, f on knot i + 1
    kernel index = i_x + K * i_y (the first pseudo-coordinate varies fastest)
so W(e) = sum_k B_k(e) W_k has at most 4 non-zero terms.

Because node positions are integer pixels, an edge's attribute is a function of the integer offset
(dx, dy) = (x_src - x_dst, y_src - y_dst). The lookup table LUT[dx + r, dy + r] = W(e(dx, dy)) is
exact; offsets beyond r saturate the clip, so clipping (dx, dy) to [-r, r] keeps it exact.
"""

from __future__ import annotations

import math

import numpy as np


def layer_max_offsets(width: int, radius: float, pool_grids) -> list[float]:
    """Normalised maximum offset M of each of the five graph layers (DAGr's Cartesian max_value).

    conv_block1: M1 = 2 int(radius W + 2) / W; layer2 (after pool1): 2 M1;
    layer3..5 (after pool2..4): 2 max(1 / gx, 1 / gy) of that pool's grid.
    """
    m1 = 2.0 * int(radius * width + 2) / width
    out = [m1, 2.0 * m1]
    for gx, gy in pool_grids[1:]:
        out.append(2.0 * max(1.0 / gx, 1.0 / gy))
    return out


def saturation_radius(max_offset: float, width: int, height: int) -> int:
    """Smallest r with every |dx| >= r (|dy| >= r) saturating the clip in x (y)."""
    return int(math.ceil(max_offset * max(width, height) - 1e-9))


def edge_attributes(
    dx: np.ndarray, dy: np.ndarray, width: int, height: int, max_offset: float
) -> np.ndarray:
    """Pseudo-coordinates u [E, 2] in [0, 1] from integer pixel offsets src - dst (float64)."""
    ux = np.asarray(dx, dtype=np.float64) / width / (2.0 * max_offset) + 0.5
    uy = np.asarray(dy, dtype=np.float64) / height / (2.0 * max_offset) + 0.5
    return np.clip(np.stack([ux, uy], axis=-1), 0.0, 1.0)


def spline_basis(u: np.ndarray, kernel_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Degree-1 open B-spline basis in 2-D.

    u: [E, 2] in [0, 1]. Returns (index [E, 4] int64 into K*K kernels, weight [E, 4] float64);
    the four weights are >= 0 and sum to 1.
    """
    k = kernel_size
    v = np.asarray(u, dtype=np.float64) * (k - 1)
    i = np.minimum(np.floor(v), k - 2).astype(np.int64)
    f = v - i
    ix, iy = i[:, 0], i[:, 1]
    fx, fy = f[:, 0], f[:, 1]
    index = np.stack(
        [ix + k * iy, ix + 1 + k * iy, ix + k * (iy + 1), ix + 1 + k * (iy + 1)], axis=1
    )
    weight = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return index, weight


def offset_grid(r: int) -> tuple[np.ndarray, np.ndarray]:
    """All integer offsets of [-r, r]^2 as (dx, dy) [(2r+1)^2], dx-major (LUT order)."""
    d = np.arange(-r, r + 1)
    dx, dy = np.meshgrid(d, d, indexing="ij")
    return dx.ravel(), dy.ravel()


def bake_lut(kernel: np.ndarray, r: int, width: int, height: int, max_offset: float) -> np.ndarray:
    """LUT[2r+1, 2r+1, C_in, C_out] with LUT[dx + r, dy + r] = sum_k B_k(e(dx, dy)) kernel[k].

    kernel: [K*K, C_in, C_out].
    """
    kk, cin, cout = kernel.shape
    k = int(round(math.sqrt(kk)))
    dx, dy = offset_grid(r)
    index, weight = spline_basis(edge_attributes(dx, dy, width, height, max_offset), k)
    kern = kernel.astype(np.float64)
    lut = np.einsum("ek,ekio->eio", weight, kern[index])
    return lut.reshape(2 * r + 1, 2 * r + 1, cin, cout)


def lut_index(dx: np.ndarray, dy: np.ndarray, r: int) -> np.ndarray:
    """Flat LUT row of each offset (clipped to [-r, r]): (dx + r) (2r + 1) + (dy + r)."""
    cx = np.clip(dx, -r, r) + r
    cy = np.clip(dy, -r, r) + r
    return (cx * (2 * r + 1) + cy).astype(np.int64)


def hat_basis_weight(kernel: np.ndarray, u: np.ndarray) -> np.ndarray:
    """W(u) = sum_k B_k(u) kernel[k] by direct evaluation of all K*K basis products.

    Degree-1 open B-splines are hat functions: B_(kx,ky)(u) = hat(u_x (K-1) - kx) hat(u_y (K-1) - ky),
    hat(s) = max(0, 1 - |s|). Independent of `spline_basis` (used to check LUTs). u: [E, 2].
    """
    kk = kernel.shape[0]
    k = int(round(math.sqrt(kk)))
    knots = np.arange(k, dtype=np.float64)
    bx = np.maximum(0.0, 1.0 - np.abs(u[:, 0:1] * (k - 1) - knots[None, :]))  # [E, K]
    by = np.maximum(0.0, 1.0 - np.abs(u[:, 1:2] * (k - 1) - knots[None, :]))
    b = (by[:, :, None] * bx[:, None, :]).reshape(-1, kk)  # index kx + K ky
    return np.einsum("ek,kio->eio", b, kernel.astype(np.float64))


def lut_max_error(
    kernel: np.ndarray, lut: np.ndarray, r: int, width: int, height: int, max_offset: float
) -> float:
    """Max |LUT[dx, dy] - W(e(dx, dy))| over every offset in [-r, r]^2 (direct basis evaluation)."""
    dx, dy = offset_grid(r)
    direct = hat_basis_weight(kernel, edge_attributes(dx, dy, width, height, max_offset))
    return float(np.max(np.abs(lut.reshape(direct.shape).astype(np.float64) - direct)))
