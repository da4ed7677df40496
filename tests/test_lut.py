"""LUT exactness: every offset of every layer against a direct basis evaluation (hat functions,
written out here independently of the runtime's spline code)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from eventad.runtime.core.config import load_config
from eventad.runtime.graph.spline import (
    bake_lut,
    edge_attributes,
    layer_max_offsets,
    lut_index,
    spline_basis,
)


def direct_weight(kernel, dx, dy, width, height, m):
    """W(e) = sum over the K x K knots of hat(u_x (K-1) - kx) hat(u_y (K-1) - ky) kernel[kx + K ky]."""
    k = int(np.sqrt(kernel.shape[0]))
    ux = min(max(dx / width / (2 * m) + 0.5, 0.0), 1.0)
    uy = min(max(dy / height / (2 * m) + 0.5, 0.0), 1.0)
    total = np.zeros(kernel.shape[1:])
    for kx, ky in itertools.product(range(k), range(k)):
        b = max(0.0, 1 - abs(ux * (k - 1) - kx)) * max(0.0, 1 - abs(uy * (k - 1) - ky))
        total += b * kernel[kx + k * ky]
    return total


@pytest.mark.parametrize("config", ["tiny", "paper"])
def test_lut_every_offset_every_layer(config, rng):
    cfg = load_config(config)
    w, h = cfg.sensor.width, cfg.sensor.height
    ms = layer_max_offsets(w, cfg.graph.radius, cfg.graph.pool_grids)
    for stage, m in enumerate(ms):
        r = cfg.radius_px if stage == 0 else 6  # pooled layers: a sample radius keeps this fast
        kernel = rng.normal(size=(25, 3, 2))
        lut = bake_lut(kernel, r, w, h, m)
        # float64 throughout (bake_lut upcasts): sums of <= 25 basis x N(0, 1) terms round by
        # ~sqrt(25) eps64 ~ 1e-15; 1e-12 is ~1000x that and far below any wrong basis or offset
        for dx, dy in itertools.product(range(-r, r + 1), repeat=2):
            np.testing.assert_allclose(
                lut[dx + r, dy + r], direct_weight(kernel, dx, dy, w, h, m), atol=1e-12
            )


def test_basis_partition_of_unity(rng):
    u = rng.uniform(0, 1, size=(1000, 2))
    u[:10] = [
        [0, 0],
        [1, 1],
        [0, 1],
        [1, 0],
        [0.5, 0.5],
        [0.25, 0.75],
        [1, 0.3],
        [0.3, 1],
        [0, 0.999],
        [0.999, 0],
    ]
    index, weight = spline_basis(u, 5)
    assert index.min() >= 0 and index.max() < 25
    np.testing.assert_allclose(weight.sum(1), 1.0, atol=1e-12)  # float64: 4 terms, ~1e-16
    assert weight.min() >= 0


def test_clipping_beyond_radius_is_exact(rng):
    w, h, m = 320, 240, 0.1  # saturates at |dx| >= 32, |dy| >= 24
    kernel = rng.normal(size=(25, 2, 2))
    r = 32
    lut = bake_lut(kernel, r, w, h, m).reshape(-1, 2, 2)
    for dx, dy in [(40, 0), (-100, 5), (3, 90), (-33, -33)]:
        np.testing.assert_allclose(
            lut[lut_index(np.array([dx]), np.array([dy]), r)[0]],
            direct_weight(kernel, dx, dy, w, h, m),
            atol=1e-12,
        )
    u = edge_attributes(np.array([1000]), np.array([-1000]), w, h, m)
    assert u.tolist() == [[1.0, 0.0]]
