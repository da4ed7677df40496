"""The graph kernels give the same bits for any thread count, and the right numbers.

Each parallel kernel splits destination rows over threads; a row is summed by one thread in one
fixed order, so 1 and 2 threads (and the forced parallel build vs the serial fallback) must agree
bit for bit. Correctness: against a float64 brute force, within `tests.tolerance.f32_dot_bound`
(K = terms of one output's sum, scale = the sum of their absolute values).
"""

from __future__ import annotations

import numba
import numpy as np
import pytest

from eventad.runtime.core import threads
from eventad.runtime.graph import int8_layers as int8
from eventad.runtime.graph import message_kernels as kernels
from eventad.runtime.graph import sampling
from eventad.runtime.graph.network import edge_terms, spline_conv
from eventad.runtime.model.bundle import load_bundle
from tests.conftest import random_events
from tests.tolerance import f32_dot_bound


def _csr(rng: np.random.Generator, n: int, n_src: int, max_deg: int):
    """Random dst-CSR: row degrees 0..max_deg, sources anywhere; (src, ptr) int64."""
    deg = rng.integers(0, max_deg + 1, n)
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(deg, out=ptr[1:])
    return rng.integers(0, n_src, int(ptr[-1])), ptr


def _relu_feats(rng, n: int, c: int) -> np.ndarray:
    return np.maximum(rng.standard_normal((n, c)), 0).astype(np.float32)


def _both_counts(fn):
    """fn() at 1 and at 2 threads (2 is capped to the cores numba may use)."""
    with threads.use_threads(1):
        one = fn()
    with threads.use_threads(2):
        two = fn()
    return one, two


@pytest.fixture(autouse=True)
def _restore_threads():
    """Leave the process-wide setting as found (unset) for the tests that run after these."""
    saved, saved_numba = threads._THREADS, numba.get_num_threads()
    yield
    threads._THREADS = saved
    numba.set_num_threads(saved_numba)


def test_thread_setting():
    assert threads.graph_threads(0) == threads.max_threads() == threads.get_graph_threads()
    assert threads.graph_threads(10_000) == threads.max_threads()
    with threads.use_threads(1) as k:
        assert k == 1 and threads.apply() == 1
    assert threads.get_graph_threads() == threads.max_threads()
    threads._THREADS = None  # unset: a thread's own numba count is respected
    numba.set_num_threads(1)
    assert threads.apply() == 1
    with threads.use_threads(threads.max_threads()):
        assert numba.get_num_threads() == threads.max_threads()
    assert threads._THREADS is None and numba.get_num_threads() == 1
    with pytest.raises(ValueError, match="threads"):
        threads.graph_threads(-1)


def test_count_listeners_and_the_int8_product_follow_the_setting():
    """core/threads.py imports no room above it: graph/int8_layers.py registers its integer
    product's threads as a listener; a listener registered while a count is set gets it at once,
    and every later change (None when the setting is unset again) reaches it."""
    seen: list[int | None] = []
    old = threads._THREADS
    threads._THREADS = None
    try:
        with threads.use_threads(1):
            assert int8._ENGINE_THREADS == 1  # the listener int8 registered at import
            threads.on_count_change(seen.append)
            assert seen == [1]
        assert seen == [1, None] and int8._ENGINE_THREADS is None
        threads.graph_threads(threads.max_threads())
        assert seen[-1] == threads.max_threads() == int8._ENGINE_THREADS
    finally:
        threads._LISTENERS.remove(seen.append)
        threads._THREADS = old
        int8.set_integer_matmul_threads(old)


@pytest.mark.parametrize("c_in,c_out", [(19, 16), (16, 16), (33, 32), (82, 64), (32, 1)])
def test_csr_messages_same_bits_and_exact(c_in, c_out):
    rng = np.random.default_rng(c_in * 100 + c_out)
    entries = 81
    # enough rows (mean in-degree 12) for the work to pass the parallel threshold twice over
    n = max(6000, -(-2 * kernels.PARALLEL_MIN_MACS // (12 * c_in * c_out)))
    n_src = n
    src, ptr = _csr(rng, n, n_src, 24)
    widx = rng.integers(0, entries, src.size)
    feats = _relu_feats(rng, n_src, c_in)
    table = rng.standard_normal((entries, c_in, c_out)).astype(np.float32)
    init = rng.standard_normal((n, c_out)).astype(np.float32)
    assert src.size * c_in * c_out >= kernels.PARALLEL_MIN_MACS  # takes the parallel path

    def run():
        out = init.copy()
        kernels.csr_messages(feats, src, widx, ptr, table, out)
        return out

    one, two = _both_counts(run)
    np.testing.assert_array_equal(one, two)
    serial = init.copy()
    kernels.csr_messages_serial(feats, src, widx, ptr, table, serial, 0, n)
    forced = init.copy()
    kernels.csr_messages_parallel(feats, src, widx, ptr, table, forced, kernels.row_chunks(ptr, 7))
    np.testing.assert_array_equal(serial, forced)
    np.testing.assert_array_equal(serial, one)
    # float64 brute force: row i = init_i + sum_e feats[src_e] @ table[widx_e], by table entry
    dst = np.repeat(np.arange(n), np.diff(ptr))
    ref = init.astype(np.float64)
    scale = np.abs(ref)
    f64, t64 = feats.astype(np.float64), table.astype(np.float64)
    for t in range(entries):
        m = widx == t
        np.add.at(ref, dst[m], f64[src[m]] @ t64[t])
        np.add.at(scale, dst[m], np.abs(f64[src[m]]) @ np.abs(t64[t]))
    k = 24 * c_in + 1  # terms of one output element's sum (max in-degree x C_in + the initial)
    assert np.all(np.abs(one - ref) <= f32_dot_bound(k, 1.0) * scale)


def _tile_order_reference(feats, src, widx, ptr, table, init):
    """The documented register-tile order (kernels module docstring), emulated in numpy float32.

    Exact emulation only for products that are exact in float32 (features are powers of two):
    then each fused multiply-add rounds once, as a float32 add of the exact product does.
    """
    c_in, c_out = feats.shape[1], table.shape[2]
    _, k_sums, _ = next(t for t in kernels.TILES if c_out % t[0] == 0)
    out = init.copy()
    for i in range(ptr.shape[0] - 1):
        acc = np.zeros((k_sums, c_out), np.float32)
        for e in range(ptr[i], ptr[i + 1]):
            for c in range(c_in):
                acc[c % k_sums] += feats[src[e], c] * table[widx[e], c]
        if k_sums == 2:
            out[i] += acc[0] + acc[1]
        else:
            out[i] += (acc[0] + acc[1]) + (acc[2] + acc[3])
    return out


@pytest.mark.parametrize(
    "c_in,c_out", [(19, 16), (5, 16), (3, 32), (7, 48), (33, 64), (2, 128), (6, 96), (1, 64)]
)
def test_csr_messages_register_tile_order(c_in, c_out):
    """Every tile width (16, 32, 64, repeated tiles) and channel tail (c_in mod K) sums in the
    documented order, bit for bit, serial and forced parallel; zero inputs change nothing."""
    rng = np.random.default_rng(c_in * 1000 + c_out)
    n, entries = 150, 9
    src, ptr = _csr(rng, n, n, 9)
    widx = rng.integers(0, entries, src.size)
    feats = (2.0 ** rng.integers(-3, 4, (n, c_in))).astype(np.float32)
    feats[rng.random((n, c_in)) < 0.4] = 0.0  # ReLU-like zeros: the skipping tile and the others
    table = rng.standard_normal((entries, c_in, c_out)).astype(np.float32)
    init = rng.standard_normal((n, c_out)).astype(np.float32)
    ref = _tile_order_reference(feats, src, widx, ptr, table, init)
    serial = init.copy()
    kernels.csr_messages_serial(feats, src, widx, ptr, table, serial, 0, n)
    np.testing.assert_array_equal(serial, ref)
    forced = init.copy()
    kernels.csr_messages_parallel(feats, src, widx, ptr, table, forced, kernels.row_chunks(ptr, 5))
    np.testing.assert_array_equal(forced, ref)
    # int32 indices and non-contiguous arguments take the same path (copied where needed)
    wide = np.zeros((n, 2 * c_in), np.float32)
    wide[:, ::2] = feats
    out_f = np.asfortranarray(init)
    kernels.csr_messages(
        wide[:, ::2], src.astype(np.int32), widx.astype(np.int32), ptr, table, out_f
    )
    np.testing.assert_array_equal(out_f, ref)


def test_basis_messages_same_bits_and_exact():
    rng = np.random.default_rng(3)
    n, n_src, kk, c_out = 30_000, 4000, 25, 32
    src, ptr = _csr(rng, n, n_src, 12)
    index = rng.integers(0, kk, (src.size, 4))
    weight = rng.uniform(0, 1, (src.size, 4)).astype(np.float32)
    weight[rng.random(src.size) < 0.3, 2:] = 0.0  # on-grid offsets: zero basis terms
    assert src.size * 4 * c_out >= kernels.PARALLEL_MIN_MACS
    z = rng.standard_normal((n_src * kk, c_out)).astype(np.float32)
    zi = rng.integers(-(2**20), 2**20, (n_src * kk, c_out)).astype(np.int32)

    for table in (z, zi):

        def run(table=table):
            out = np.zeros((n, c_out), np.float32)
            kernels.basis_messages(table, src, index, weight, ptr, kk, out)
            return out

        one, two = _both_counts(run)
        np.testing.assert_array_equal(one, two)
        rows = src[:, None] * kk + index  # [E, 4]
        terms = weight.astype(np.float64)[:, :, None] * table[rows].astype(np.float64)
        dst = np.repeat(np.arange(n), np.diff(ptr))
        ref = np.zeros((n, c_out))
        scale = np.zeros((n, c_out))
        np.add.at(ref, dst, terms.sum(1))
        np.add.at(scale, dst, np.abs(terms).sum(1))
        # + one float32 rounding of each int32 code (|z| < 2^20 < 2^24: exact)
        assert np.all(np.abs(one - ref) <= f32_dot_bound(12 * 4 + 1, 1.0) * scale)


@pytest.mark.parametrize("c_out", [16, 32, 48, 64, 128])
def test_basis_messages_register_tile_order(c_out):
    """`basis_messages` tiles sum in the documented order (4 partials, one per basis term),
    bit for bit against a numpy float32 emulation (weights powers of two or zero: every product
    exact, so each fused multiply-add rounds as a float32 add does), float32 and int32 z."""
    rng = np.random.default_rng(c_out)
    n, n_src, kk = 120, 40, 25
    src, ptr = _csr(rng, n, n_src, 8)
    index = rng.integers(0, kk, (src.size, 4))
    weight = (2.0 ** rng.integers(-4, 1, (src.size, 4))).astype(np.float32)
    weight[rng.random((src.size, 4)) < 0.3] = 0.0
    z32 = rng.standard_normal((n_src * kk, c_out)).astype(np.float32)
    zi = rng.integers(-(2**20), 2**20, (n_src * kk, c_out)).astype(np.int32)
    for z in (z32, zi):
        init = rng.standard_normal((n, c_out)).astype(np.float32)
        ref = init.copy()
        zf = z.astype(np.float32)  # exact: |z| < 2^24
        for i in range(n):
            acc = np.zeros((4, c_out), np.float32)
            for e in range(ptr[i], ptr[i + 1]):
                for j in range(4):
                    acc[j] += weight[e, j] * zf[src[e] * kk + index[e, j]]
            ref[i] += (acc[0] + acc[1]) + (acc[2] + acc[3])
        serial = init.copy()
        kernels.basis_messages_serial(z, src, index, weight, ptr, np.int64(kk), serial, 0, n)
        np.testing.assert_array_equal(serial, ref)
        forced = init.copy()
        bounds = kernels.row_chunks(ptr, 5)
        kernels.basis_messages_parallel(z, src, index, weight, ptr, np.int64(kk), forced, bounds)
        np.testing.assert_array_equal(forced, ref)
        out_f = np.asfortranarray(init)  # non-contiguous out: copied and written back
        kernels.basis_messages(z, src.astype(np.int32), index, weight, ptr, kk, out_f)
        np.testing.assert_array_equal(out_f, ref)


def test_int8_lut_conv_same_bits(net):
    """An int8 LUT conv (products, scatter, small rows) at 1 and 2 threads."""
    fw = net.stages[0].conv_a
    rq, rs = int8.quantize_weight(fw.root)
    tq, ts = int8.quantize_weight(fw.table)
    w8 = int8.Int8SplineWeights(
        rq, rs, fw.bias, "lut", tq, ts, fw.radius, fw.max_offset, fw.kernel_size,
        int8.ActQuant(0.02, 0, "int8"),
    )  # fmt: skip
    rng = np.random.default_rng(8)
    g = net.structure(random_events(rng, 30_000, 320, 240, duration_us=200_000))[0]
    x = rng.uniform(-1, 1, (g.pos.shape[0], fw.root.shape[0])).astype(np.float32)
    assert g.src.size * fw.root.size >= kernels.PARALLEL_MIN_MACS

    def run():
        int8.clear_edge_caches()
        return w8.apply(x, g.pos, g.src, g.dst, 320, 240)

    one, two = _both_counts(run)
    np.testing.assert_array_equal(one, two)


def test_sampling_same_bits():
    rng = np.random.default_rng(5)
    fmap = rng.standard_normal((16, 32, 40)).astype(np.float32)
    pos = rng.uniform(0, 1, (20_000, 3)).astype(np.float32)
    one, two = _both_counts(lambda: sampling.sample_nodes(fmap, pos, 320, 240))
    np.testing.assert_array_equal(one, two)
    batch = (np.arange(pos.shape[0]) >= 7000).astype(np.int64)
    maps = np.stack([fmap, -fmap])
    got = sampling.sample_nodes(maps, pos, 320, 240, batch)
    np.testing.assert_array_equal(got[:7000], one[:7000])  # frame 0: the one-frame fast path
    np.testing.assert_array_equal(got[7000:], -one[7000:])  # bilinear is linear in the map


@pytest.fixture(scope="module")
def net(tiny_bundle):
    return load_bundle(tiny_bundle).graph_network()


def _maps(net, rng):
    chans = [net.stages[0].skip_weight.shape[0] - 3] + [
        st.skip_weight.shape[0] - 2 - net.stages[i].skip_weight.shape[1]
        for i, st in enumerate(net.stages[1:])
    ]
    sizes = [(32, 40), (16, 20), (8, 10), (4, 5), (2, 3)]
    return [rng.standard_normal((c, h, w)).astype(np.float32) for c, (h, w) in zip(chans, sizes)]


def test_graph_network_run_same_bits(net):
    """The batch GraphNetwork.run at 1 and 2 threads: every stage and both detection maps."""
    rng = np.random.default_rng(6)
    ev = random_events(rng, 30_000, 320, 240, duration_us=200_000)
    maps = _maps(net, rng)
    structure = net.structure(ev)
    st0 = net.stages[0].conv_a
    assert structure[0].src.size * st0.root.size >= kernels.PARALLEL_MIN_MACS
    one, two = _both_counts(lambda: net.run(ev, maps, structure))
    for a, b in zip(one.stages, two.stages, strict=True):
        np.testing.assert_array_equal(a.feats, b.feats)
    for a, b in zip(one.det, two.det, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.abs(one.scale2.feats).max() > 0  # not trivially equal


def test_spline_conv_matches_float64(net):
    """One LUT conv of the batch runtime (dst-sorted CSR kernel) against float64 brute force."""
    rng = np.random.default_rng(7)
    ev = random_events(rng, 8000, 320, 240)
    g = net.structure(ev)[0]
    w = net.stages[0].conv_a
    x = rng.standard_normal((g.pos.shape[0], w.root.shape[0])).astype(np.float32)
    got = spline_conv(x, g.pos, g.src, g.dst, w, 320, 240, edge_terms(g.pos, g.src, g.dst, w, 1, 1))
    from eventad.runtime.graph.spline import lut_index

    rows = lut_index(g.pos[g.src, 0] - g.pos[g.dst, 0], g.pos[g.src, 1] - g.pos[g.dst, 1], w.radius)
    x64, t64 = x.astype(np.float64), w.table.astype(np.float64)
    msg = np.einsum("ec,eco->eo", x64[g.src], t64[rows])
    ref = x64 @ w.root + w.bias
    np.add.at(ref, g.dst, msg)
    scale = np.abs(x64) @ np.abs(w.root) + np.abs(w.bias)
    np.add.at(scale, g.dst, np.einsum("ec,eco->eo", np.abs(x64[g.src]), np.abs(t64[rows])))
    deg = int(np.bincount(g.dst).max())
    k = (deg + 1) * w.root.shape[0] + 1
    # two float32 sums (root by BLAS, messages by the kernel) added: depth 2
    assert np.all(np.abs(got - ref) <= f32_dot_bound(k, 1.0, depth=2) * scale)


@pytest.mark.parametrize("fifo_depth", [128, 3])
def test_parallel_graph_search_is_the_serial_one(fifo_depth):
    """The batch builder's parallel search (per-pixel lists) gives search_insert's neighbours:
    clustered events, a time gate that cuts, and (fifo_depth 3) pixels over their queue depth."""
    from eventad.runtime.graph import event_graph as graph

    rng = np.random.default_rng(fifo_depth)
    ev = random_events(rng, 25_000, 64, 48, duration_us=100_000)  # many events per pixel
    p = graph.GraphParams(64, 48, 3, 2_000, 16, fifo_depth)
    x, y, t = (np.ascontiguousarray(ev[k], np.int64) for k in ("x", "y", "t"))
    n, k_max, depth, npix = x.size, p.max_neighbors - 1, p.ring_depth, 64 * 48
    pix_lo = np.zeros(npix, np.int64)
    graph.fifo_cutoff(x, y, 64, fifo_depth, pix_lo)
    if fifo_depth == 3:
        assert pix_lo.max() > 0  # the queue cut is exercised
    dxs, dys = graph.spiral_offsets(p.radius_px)
    serial = np.empty((n, k_max), np.int64)
    graph.search_insert(
        x, y, t, 0, t, 0, 0, pix_lo, np.empty((npix, depth), np.int64), np.zeros(npix, np.int64),
        64, 48, dxs, dys, p.time_gate_us, k_max, serial,
    )  # fmt: skip
    par = np.empty((n, k_max), np.int64)
    pstart, plist = graph.pixel_lists(x, y, 64, npix)
    graph.search_batch_parallel(
        x, y, t, pstart, plist, pix_lo, 64, 48, dxs, dys, p.time_gate_us, k_max, depth, par
    )
    np.testing.assert_array_equal(par, serial)
    found = (serial >= 0).sum(1)
    assert found.min() < k_max and found.max() == k_max  # gate / radius cut some searches
    assert n >= graph.PARALLEL_MIN_EVENTS
    one, two = _both_counts(lambda: graph.build_event_graph(x, y, t, p))
    np.testing.assert_array_equal(one[0], two[0])
    np.testing.assert_array_equal(one[1], two[1])


def test_max_pooling_is_reduceat_any_thread_count():
    from eventad.runtime.graph.voxel_pooling import grid_pool, reduce_features

    rng = np.random.default_rng(9)
    ev = random_events(rng, 40_000, 320, 240)
    pos = np.stack(
        [ev["x"] / np.float32(320), ev["y"] / np.float32(240), np.linspace(0, 1, ev.size)], 1
    ).astype(np.float32)
    pool = grid_pool(pos, None, np.zeros(0, np.int64), np.zeros(0, np.int64), (56, 40), 320, 240)
    feats = rng.standard_normal((ev.size, 16)).astype(np.float32)
    ref = np.maximum.reduceat(feats[pool.order], pool.starts, axis=0)
    one, two = _both_counts(lambda: reduce_features(feats, pool, "max"))
    np.testing.assert_array_equal(one, ref)
    np.testing.assert_array_equal(two, ref)
    f64 = feats.astype(np.float64)
    got64 = reduce_features(f64, pool, "max")
    assert got64.dtype == np.float64
    np.testing.assert_array_equal(got64, np.maximum.reduceat(f64[pool.order], pool.starts, axis=0))


def test_graph_threads_also_limit_blas():
    """--threads reaches numpy's BLAS pool, which started at import (env variables are late)."""
    from threadpoolctl import threadpool_info

    def blas() -> set[int]:
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    if not blas():
        pytest.skip("numpy without a BLAS threadpoolctl can see")
    before = blas()
    with threads.use_threads(1):
        assert blas() == {1}
    assert blas() == before  # the previous setting is back


def test_run_each_runs_every_item_once_on_up_to_n_threads():
    import threading

    for n, count in ((1, 5), (2, 7), (4, 3), (4, 40), (3, 0)):
        seen: list[int] = []
        names: set[str] = set()
        lock = threading.Lock()

        def work(i: int, seen=seen, names=names, lock=lock) -> None:
            with lock:
                seen.append(i)
                names.add(threading.current_thread().name)

        threads.run_each(work, count, n)
        assert sorted(seen) == list(range(count))
        assert len(names) <= max(1, min(n, count))

    def boom(i: int) -> None:
        if i == 3:
            raise ValueError("item 3")

    with pytest.raises(ValueError, match="item 3"):
        threads.run_each(boom, 6, 2)


@pytest.mark.parametrize("count", [None, 1, 2])
def test_run_beside_holds_one_core_while_it_runs(count):
    """While `run_beside` work runs, its kernels get one thread and every other thread's one
    fewer (at least one); after it the count is back, set or unset; its errors reach the future."""
    import threading

    go = threading.Event()

    def work() -> tuple[int, int]:
        go.wait(timeout=30)
        return threads.apply(), numba.get_num_threads()

    saved = threads._THREADS
    try:
        threads._THREADS = count
        base = threads.apply()
        future = threads.run_beside(work)
        during = threads.apply()
        go.set()
        assert future.result(timeout=30) == (1, 1)
        assert during == max(1, base - 1)
        assert threads.apply() == base and numba.get_num_threads() == base
    finally:
        threads._THREADS = saved
        threads.apply()

    def boom() -> None:
        raise ValueError("beside")

    with pytest.raises(ValueError, match="beside"):
        threads.run_beside(boom).result(timeout=30)
    assert threads._RUNNING_BESIDE[0] == 0


def _run_beside_until(release) -> object:
    """`run_beside` work that holds the worker until ``release`` is set."""
    return threads.run_beside(lambda: release.wait(timeout=30))


def test_run_each_items_of_the_caller_go_to_the_worker_when_its_work_ends():
    """While `run_beside` work runs, the caller's `run_each` items are also offered to the
    worker: it takes them when its work ends (here: item 1, while the caller is held in item 0
    until another thread has run it), and an item's error reaches the caller."""
    import threading

    release, second = threading.Event(), threading.Event()
    ran: dict[int, str] = {}

    def work(i: int) -> None:
        ran[i] = threading.current_thread().name
        if i == 0:
            release.set()  # the worker's own work ends: it is free to take item 1
            assert second.wait(timeout=30)
        else:
            second.set()

    future = _run_beside_until(release)
    assert threads.lanes_share()  # the caller's lane, while the worker runs
    threads.run_each(work, 2)
    future.result(timeout=30)
    assert ran[0] == threading.current_thread().name
    assert ran[1].startswith("graph-beside")
    assert not threads.lanes_share()

    def boom(i: int) -> None:
        if i == 0:
            release.set()
            second.wait(timeout=30)
        else:
            second.set()
            raise ValueError("item on the worker")

    release.clear(), second.clear()
    future = _run_beside_until(release)
    with pytest.raises(ValueError, match="item on the worker"):
        threads.run_each(boom, 2)
    future.result(timeout=30)


def test_wait_beside_runs_the_workers_items_meanwhile():
    """A caller waiting in `wait_beside` takes the items the worker's `run_each` offers (the
    worker is held in its first item until another thread ran the other); the worker's kernels
    see `lanes_share` only while someone waits; the result and errors come back."""
    import threading
    import time

    ran: dict[int, str] = {}
    other = threading.Event()
    share_seen: list[bool] = []

    def work(i: int) -> None:
        ran[i] = threading.current_thread().name
        if not other.is_set() and len(ran) == 1:
            assert other.wait(timeout=30)  # whichever thread came first waits for the other
        else:
            other.set()

    def beside() -> int:
        share_seen.append(threads.lanes_share())  # nobody waits yet
        started.set()
        deadline = time.monotonic() + 30
        while not threads._WAITING[0] and time.monotonic() < deadline:  # the caller is waiting
            time.sleep(0.001)
        share_seen.append(threads.lanes_share())
        threads.run_each(work, 2)
        return 7

    started = threading.Event()
    future = threads.run_beside(beside)
    assert started.wait(timeout=30)
    assert threads.wait_beside(future) == 7
    assert share_seen == [False, True]
    assert sorted(ran) == [0, 1]
    assert {ran[0][:12], ran[1][:12]} == {"graph-beside", threading.current_thread().name[:12]}
    assert threads._WAITING[0] == 0

    def fails() -> None:
        raise ValueError("worker")

    with pytest.raises(ValueError, match="worker"):
        threads.wait_beside(threads.run_beside(fails))
