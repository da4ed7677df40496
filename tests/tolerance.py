"""Derived float32 tolerances (issue 11), written once for the whole suite.

A float32 result is compared with a reference, never with a bare constant tuned on one machine.

Rounding model. u = eps32 / 2 = 2^-24 is float32's unit roundoff. A dot product (or a sum) of K
terms computed in float32 in any order, with or without FMA, blocked or not (the kernel that
torch/onnxruntime/numpy picks for the CPU: AVX-512, AVX2, scalar, one thread or many) has

    |fl(sum_k w_k x_k) - sum_k w_k x_k| <= lambda * sqrt(K) * u * sum_k |w_k x_k|

with probability >= 1 - 2 exp(-lambda^2 / 2) (Higham & Mary, "A new approach to probabilistic
rounding error analysis", SISC 2019). With lambda = 8 (failure probability ~3e-14 per dot
product) this is ``4 * eps32 * sqrt(K) * scale`` with ``scale = sum_k |w_k x_k|``
(`f32_dot_bound`). Through ``depth`` dependent layers whose nonlinearities are 1-Lipschitz
(ReLU, sigmoid, tanh, max, mean) and whose weights have gain ~1 (normalised initialisation) the
per-layer bounds add: multiply by ``depth``.

Where the absolute-term sum is not at hand (an end-to-end network), the bound is the
``numpy.testing.assert_allclose`` form relative to the output's magnitude,
``max|got - ref| <= atol + rtol * max|ref|`` (`assert_close_max`), with
``rtol = c * eps32 * sqrt(K) * depth`` from the widest reduction K and the depth, and
``atol`` a few eps32 for outputs whose reference is ~0.

``weights_rtol(module)`` takes K and depth from a torch module's weights: K the widest fan-in
(+1 for the bias), depth the number of weight tensors (an upper bound of the longest chain).
Scores that are probabilities ``s = sigmoid(z)`` (`prob_bound`): sigmoid is 1/4-Lipschitz, so
``|ds| <= eps32 * |s| + |dz| / 4`` with the logit's own bound ``atol + rtol * max|z|`` and ``z``
recovered from the reference scores, ``z = log(s / (1 - s))`` in float64.

Two float32 implementations (e.g. onnxruntime and torch) are compared through the float64
function: |a - b| <= |a - f| + |b - f|, i.e. twice one implementation's bound.

Float64 arithmetic checked with ``pytest.approx``'s default (rel = 1e-6) or with abs = 1e-12
on O(1) quantities is fine as is: float64's eps is 2.2e-16, so those are >= 10^3 x any
rounding of the short computations they check, and any real defect moves results by far more.
"""

from __future__ import annotations

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)  # 2^-23 = 1.19e-7
EPS64 = float(np.finfo(np.float64).eps)  # 2^-52 = 2.2e-16


def f32_dot_bound(k: int, scale: float, depth: int = 1, c: float = 4.0) -> float:
    """|float32 - exact| after ``depth`` chained dot products of length <= ``k`` whose absolute
    terms sum to <= ``scale``: ``c * eps32 * sqrt(k) * scale * depth`` (module docstring)."""
    return c * EPS32 * float(np.sqrt(k)) * scale * depth


def f32_rtol(k: int, depth: int = 1, c: float = 4.0) -> float:
    """The relative form of `f32_dot_bound` (scale = 1): ``c * eps32 * sqrt(k) * depth``."""
    return f32_dot_bound(k, 1.0, depth, c)


def weights_rtol(*modules, steps: int = 1, c: float = 4.0) -> float:
    """`f32_rtol` with K = the widest fan-in of any >= 2-d weight of ``modules`` (torch modules
    on one chain: ``prod(shape[1:]) + 1``, conv ``C_in/g * kh * kw`` or a matrix's width, + 1
    for the bias) and depth = number of such weights x ``steps`` (recurrent steps)."""
    ws = [p for m in modules for p in m.parameters() if p.dim() >= 2]
    k = max(int(np.prod(p.shape[1:])) + 1 for p in ws)
    return f32_rtol(k, len(ws) * steps, c)


def graph_rtol(net, c: float = 4.0) -> float:
    """`f32_rtol` for a numpy `GraphNetwork` (runtime/graph/network.py): per output of a spline conv,
    K = (max_neighbors x 4 basis terms per edge (2 x 2 non-zero degree-1 B-splines; a LUT
    entry is 1) + 1 root) x C_in + 1 bias; depth = 3 weights per stage (conv_a, conv_b, skip)."""
    k = depth = 0
    for st in net.stages:
        for w in (st.conv_a, st.conv_b):
            if w is not None:
                k = max(k, (net.params.max_neighbors * 4 + 1) * int(w.root.shape[0]) + 1)
        depth += 3
    return f32_rtol(k, depth, c)


def logit_of(scores: np.ndarray) -> np.ndarray:
    """z = log(s / (1 - s)) in float64 (the logit behind a sigmoid probability)."""
    s = np.clip(np.asarray(scores, np.float64), 1e-300, 1 - 1e-16)
    return np.log(s / (1 - s))


def prob_bound(ref_scores: np.ndarray, rtol: float, atol: float = 8 * EPS32) -> float:
    """Bound on |s - s_ref| for sigmoid probabilities whose logits obey ``atol + rtol * max|z|``:
    ``eps32 * max|s| + (atol + rtol * max|z|) / 4`` (sigmoid' <= 1/4; s rounded to float32)."""
    s = np.asarray(ref_scores, np.float64)
    z_scale = float(np.max(np.abs(logit_of(s)), initial=0.0))
    return EPS32 * float(np.max(np.abs(s), initial=0.0)) + (atol + rtol * z_scale) / 4


def max_abs_error(got: np.ndarray, ref: np.ndarray) -> float:
    """max |got - ref| in float64 (shapes must match)."""
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    assert got.shape == ref.shape, f"shape {got.shape} != {ref.shape}"
    return float(np.max(np.abs(got - ref), initial=0.0))


def assert_close_max(
    got: np.ndarray, ref: np.ndarray, *, rtol: float, atol: float = 8 * EPS32, what: str = ""
) -> float:
    """Assert ``max|got - ref| <= atol + rtol * max|ref|`` (NaN fails); returns the error."""
    err = max_abs_error(got, ref)
    scale = float(np.max(np.abs(np.asarray(ref, np.float64)), initial=0.0))
    bound = atol + rtol * scale
    assert err <= bound, f"{what}: max abs error {err:.3g} > {bound:.3g} (max|ref| {scale:.3g})"
    return err


def assert_close_f32(
    got: np.ndarray,
    ref: np.ndarray,
    *,
    k: int,
    scale: float,
    depth: int = 1,
    pair: bool = False,
    what: str = "",
) -> float:
    """Assert ``max|got - ref| <= f32_dot_bound(k, scale, depth)`` (x2 when ``pair``: two float32
    implementations compared with each other rather than with a float64 reference)."""
    err = max_abs_error(got, ref)
    bound = f32_dot_bound(k, scale, depth) * (2 if pair else 1)
    assert err <= bound, f"{what}: max abs error {err:.3g} > {bound:.3g} (K={k}, depth={depth})"
    return err
