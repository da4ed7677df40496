"""The int8 LUT kernel (runtime/graph/int8_kernels.py): exact int32 sums, the same bits at any
thread count, the same values as the integer formula of the int8 LUT conv (runtime/graph/int8_layers.py).

Every reference is an int64 numpy brute force; the kernel's sums are integers, so the checks
are equalities, not tolerances.
"""

from __future__ import annotations

import numpy as np
import pytest

from eventad.runtime.core import threads
from eventad.runtime.graph import int8_kernels
from eventad.runtime.graph import int8_layers as int8
from eventad.runtime.graph import message_kernels as kernels
from eventad.runtime.graph.message_kernels import csr_lut_terms

ACTS = (int8.ActQuant(0.02, 0, "int8"), int8.ActQuant(0.03, 77, "uint8"))
LAYOUTS = (
    "pairs",
    pytest.param(
        "quads",
        marks=pytest.mark.skipif(not int8_kernels.HAS_VNNI, reason="needs avx512vnni"),
    ),
)


def _packed(layout: str, act: int8.ActQuant, x: np.ndarray, table, root):
    """(a, t, corr) of `int8_kernels.conv_rows` in ``layout`` ("pairs" or "quads")."""
    a = act.kernel_codes(x, layout == "quads")
    if layout == "quads":
        return (a, *int8_kernels.quad_table(table, root, act.code_zero_point))
    return a, int8_kernels.pair_table(table, root), None


def _graph(rng: np.random.Generator, n: int, e: int, side: int = 40):
    pos = rng.integers(0, side, (n, 2))
    return pos, rng.integers(0, n, e), rng.integers(0, n, e)


def _brute_force(q, zp, table, pos, src, dst, radius) -> np.ndarray:
    """int64 [N, C_out]: sum over edges j -> i of (q[j] - zp) @ table[lut row of (j, i)]."""
    side = 2 * radius + 1
    dx = np.clip(pos[src, 0] - pos[dst, 0], -radius, radius) + radius
    dy = np.clip(pos[src, 1] - pos[dst, 1], -radius, radius) + radius
    rows = dx * side + dy
    msgs = np.einsum("ec,eco->eo", q[src].astype(np.int64) - zp, table[rows].astype(np.int64))
    ref = np.zeros((q.shape[0], table.shape[2]), np.int64)
    np.add.at(ref, dst, msgs)
    return ref


@pytest.mark.parametrize("act", ACTS, ids=lambda a: a.dtype)
def test_codes_and_pairs_match_codes(act):
    """The fused quantiser gives `ActQuant.codes` bit for bit (ties, saturation, infinities)
    and the int16 halves of each pair are q - zp (0 past an odd C_in)."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-4, 4, (300, 7)).astype(np.float32)
    x[0, :6] = np.array([0.5, 1.5, -0.5, -2.5, 1e9, -1e9], np.float32) * np.float32(act.scale)
    x[1, :2] = [np.inf, -np.inf]
    q, a = act.codes_and_pairs(x)
    np.testing.assert_array_equal(q, act.codes(x))
    pairs = a.reshape(300, 4)
    lo = (pairs << 16 >> 16).astype(np.int64)  # sign-extended low half
    hi = (pairs >> 16).astype(np.int64)
    v = q.astype(np.int64) - act.code_zero_point
    np.testing.assert_array_equal(lo, v[:, 0::2])
    np.testing.assert_array_equal(hi[:, :3], v[:, 1::2])
    assert np.all(hi[:, 3] == 0)
    quads = act.kernel_codes(x, True).view(np.uint8).reshape(300, 8)
    np.testing.assert_array_equal(quads[:, :7], q)  # VNNI layout: the codes, zero padded
    assert np.all(quads[:, 7] == 0)


@pytest.mark.parametrize(("c_in", "c_out"), [(19, 16), (16, 16), (5, 20), (3, 40)])
@pytest.mark.parametrize("act", ACTS, ids=lambda a: a.dtype)
@pytest.mark.parametrize("layout", LAYOUTS)
def test_conv_rows_exact(layout, act, c_in, c_out):
    """(float32(root) * s_root + bias) + float32(messages) * s_lut with both integer sums equal
    to the int64 brute force (odd C_in, C_out not a multiple of 16, both zero points)."""
    rng = np.random.default_rng(c_in * 100 + c_out)
    n, radius = 1500, 4
    pos, src, dst = _graph(rng, n, 20_000)
    x = rng.uniform(-3, 3, (n, c_in)).astype(np.float32)
    q = act.codes(x)
    table = rng.integers(-127, 128, ((2 * radius + 1) ** 2, c_in, c_out)).astype(np.int8)
    table[:, :, 0] = 127  # extreme weights against extreme codes
    root = rng.integers(-127, 128, (c_in, c_out)).astype(np.int8)
    _, ptr, s_sorted, rows = csr_lut_terms(pos, src, dst, radius)
    rs, bias, ts = (rng.uniform(0.001, 0.01, c_out).astype(np.float32) for _ in range(3))
    a, t, corr = _packed(layout, act, x, table, root)
    out = int8_kernels.conv_rows(a, t, s_sorted, rows, ptr, rs, bias, ts, corr)
    zp = act.code_zero_point
    ref = _brute_force(q, zp, table, pos, src, dst, radius)
    ref_root = (q.astype(np.int64) - zp) @ root.astype(np.int64)
    assert max(np.abs(ref).max(), np.abs(ref_root).max()) < 2**31
    r = ref_root.astype(np.int32).astype(np.float32) * rs + bias
    np.testing.assert_array_equal(out, r + ref.astype(np.int32).astype(np.float32) * ts)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_conv_rows_same_bits_any_thread_count(layout):
    """Row chunks over 2 threads (the parallel build) vs 1: the same bits."""
    rng = np.random.default_rng(3)
    n, c_in, c_out, radius = 20_000, 19, 16, 4
    pos, src, dst = _graph(rng, n, 300_000, side=300)
    x = rng.uniform(-1, 1, (n, c_in)).astype(np.float32)
    q = ACTS[0].codes(x)
    table = rng.integers(-127, 128, (81, c_in, c_out)).astype(np.int8)
    _, ptr, s_sorted, rows = csr_lut_terms(pos, src, dst, radius)
    a, t, corr = _packed(layout, ACTS[0], x, table, np.zeros((c_in, c_out), np.int8))
    scale, zero = np.full(c_out, 0.003, np.float32), np.zeros(c_out, np.float32)

    def run() -> np.ndarray:
        return int8_kernels.conv_rows(a, t, s_sorted, rows, ptr, zero, zero, scale, corr)

    with threads.use_threads(1):
        one = run()
    with threads.use_threads(2) as k:
        if k >= 2:  # the parallel kernel runs (work above the serial threshold)
            assert kernels.parallel_chunks(ptr, 20 * c_out) is not None
        two = run()
    np.testing.assert_array_equal(one, two)
    ref = _brute_force(q, 128, table, pos, src, dst, radius)
    np.testing.assert_array_equal(one, np.float32(0) + ref.astype(np.float32) * scale)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_int8_lut_conv_equals_integer_formula(layout, monkeypatch):
    """Int8SplineWeights.apply (mode "lut") = the int8 formula of runtime/graph/int8_layers.py's docstring:
    float32(root int32) s_x s_root + bias + float32(sum_e int32 messages) s_x s_lut, bit for bit
    (the grouped-by-LUT-row path it replaces computed exactly this), in either layout."""
    monkeypatch.setattr(int8_kernels, "HAS_VNNI", layout == "quads")
    rng = np.random.default_rng(5)
    n, c_in, c_out, radius = 800, 19, 16, 4
    act = int8.ActQuant(0.015, 0, "int8")
    rq, rs = int8.quantize_weight(rng.standard_normal((c_in, c_out)).astype(np.float32))
    tq, ts = int8.quantize_weight(
        rng.standard_normal(((2 * radius + 1) ** 2, c_in, c_out)).astype(np.float32)
    )
    bias = rng.standard_normal(c_out).astype(np.float32)
    w8 = int8.Int8SplineWeights(rq, rs, bias, "lut", tq, ts, radius, 0.1, 5, act)
    assert (w8._packed[1] is not None) == (layout == "quads")
    pos, src, dst = _graph(rng, n, 9000)
    x = rng.uniform(-1.5, 1.5, (n, c_in)).astype(np.float32)
    int8.clear_edge_caches()
    got = w8.apply(x, pos, src, dst, 320, 240)
    q, zp, s_x = act.codes(x), act.code_zero_point, np.float32(act.scale)
    root = (q.astype(np.int64) - zp) @ rq.astype(np.int64)
    out = root.astype(np.int32).astype(np.float32) * (s_x * rs) + bias
    agg = _brute_force(q, zp, tq, pos, src, dst, radius).astype(np.int32)
    np.testing.assert_array_equal(got, out + agg.astype(np.float32) * (s_x * ts))
    assert got.dtype == np.float32
    # no edges: the root term alone
    none = np.zeros(0, np.int64)
    np.testing.assert_array_equal(w8.apply(x, pos, none, none, 320, 240), out)


def test_int32_bound_is_enforced():
    """A node with more in-edges than the int32 sum allows is refused, not wrapped."""
    c_in = 20
    most = int8_kernels.max_row_edges(c_in)
    assert most * c_in * 255 * 127 < 2**31 <= (most + 1) * c_in * 255 * 127
    n, e = 2, most  # the root term + `most` edges: one term too many
    src, rows = np.zeros(e, np.int64), np.zeros(e, np.int64)
    ptr = np.array([0, e, e], np.int64)
    a = np.zeros(n * c_in // 2, np.int32)
    t = int8_kernels.pair_table(np.ones((1, c_in, 16), np.int8), np.ones((c_in, 16), np.int8))
    one = np.ones(16, np.float32)
    with pytest.raises(ValueError, match="in-edges"):
        int8_kernels.conv_rows(a, t, src, rows, ptr, one, one, one)
    ptr = np.array([0, e - 1, e - 1], np.int64)  # at the bound: runs
    assert int8_kernels.conv_rows(a, t, src, rows, ptr, one, one, one).shape == (n, 16)


def test_int8_linear_equals_integer_product():
    """Int8Linear (``x @ skip``): float32(int32 product) * s_x s_w, bit for bit, any N."""
    rng = np.random.default_rng(11)
    wq, ws = int8.quantize_weight(rng.standard_normal((21, 16)).astype(np.float32))
    for act in ACTS:
        lin = int8.Int8Linear(wq, ws, act)
        for n in (0, 1, 37, 70_000):
            x = rng.uniform(-2, 2, (n, 21)).astype(np.float32)
            q = act.codes(x).astype(np.int64) - act.code_zero_point
            y = (q @ wq.astype(np.int64)).astype(np.int32).astype(np.float32)
            np.testing.assert_array_equal(x @ lin, y * lin._scale)


@pytest.mark.parametrize("presorted", [True, False])
def test_lut_terms_match_csr_lut_terms(presorted):
    """The same CSR, sources and LUT rows as kernels.csr_lut_terms, dst sorted or not."""
    rng = np.random.default_rng(9)
    pos, src, dst = _graph(rng, 500, 6000)
    if presorted:
        order = np.argsort(dst, kind="stable")
        src, dst = src[order], dst[order]
    _, ptr, s_sorted, rows = csr_lut_terms(pos, src, dst, 3)
    got = int8_kernels.lut_terms(pos, src, dst, 3)
    for a, b in zip(got, (ptr, s_sorted, rows), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="destinations"):
        int8_kernels.lut_terms(pos, src, np.full_like(dst, 500), 3)


def test_int8_kernel_mode_conv_equals_unfused_layout():
    """Mode "kernel" with the root last in the fused product (kernel terms read in place) gives
    the bits of the root-first layout with a contiguous copy of the kernel terms."""
    from eventad.runtime.graph.message_kernels import basis_messages

    rng = np.random.default_rng(12)
    n, c_in, c_out, kk = 300, 33, 32, 25
    act = int8.ActQuant(0.02, 0, "int8")
    rq, rs = int8.quantize_weight(rng.standard_normal((c_in, c_out)).astype(np.float32))
    kq, ks = int8.quantize_weight(rng.standard_normal((kk, c_in, c_out)).astype(np.float32))
    bias = rng.standard_normal(c_out).astype(np.float32)
    w8 = int8.Int8SplineWeights(rq, rs, bias, "kernel", kq, ks, 4, 0.1, 5, act)
    pos, src, dst = _graph(rng, n, 2000)
    x = rng.uniform(-1.5, 1.5, (n, c_in)).astype(np.float32)
    int8.clear_edge_caches()
    got = w8.apply(x, pos, src, dst, 320, 240)
    q, zp, s_x = act.codes(x).astype(np.int64), act.code_zero_point, np.float32(act.scale)
    y = ((q - zp) @ np.concatenate([rq, kq.transpose(1, 0, 2).reshape(c_in, -1)], 1)).astype(
        np.int32
    )
    out = y[:, :c_out].astype(np.float32) * (rs * s_x) + bias
    ptr, src_d, index, weight = int8._edge_basis(pos, src, dst, 320, 240, 0.1, 5)
    agg = np.zeros((n, c_out), np.float32)
    z = np.ascontiguousarray(y[:, c_out:]).reshape(n * kk, c_out)
    basis_messages(z, src_d, index, weight, ptr, kk, agg)
    np.testing.assert_array_equal(got, out + agg * (s_x * ks))


@pytest.mark.skipif(not int8_kernels.HAS_VNNI, reason="needs avx512vnni")
@pytest.mark.parametrize("act", ACTS, ids=lambda a: a.dtype)
def test_integer_product_exact_any_thread_count(act):
    """The VNNI dense product (mode "kernel"'s fused product) = the int64 brute force, extreme
    codes and weights included, at 1 and 2 threads."""
    rng = np.random.default_rng(13)
    n, c_in, c_cols = 3003, 82, 1664  # 3003: blocks of 4 rows and a tail of 3
    x = rng.uniform(-4, 4, (n, c_in)).astype(np.float32)  # saturates: codes 0/1 and 255
    w = rng.integers(-127, 128, (c_in, c_cols)).astype(np.int8)
    w[:, :16] = -127
    t, corr = int8_kernels.quad_table(np.zeros((0, c_in, c_cols), np.int8), w, act.code_zero_point)
    a = act.kernel_codes(x, True)
    ref = (act.codes(x).astype(np.int64) - act.code_zero_point) @ w.astype(np.int64)
    for k in (1, 2):
        with threads.use_threads(k):
            np.testing.assert_array_equal(int8_kernels.integer_product(a, t, corr, n), ref)
