"""The asynchronous runtime's fast paths give exactly what the kernels they replace give.

Channel-last sampling, the graph search with per-pixel newest times (``ring_t``), the fused
voxel-pair slot kernels and the parallel bookkeeping kernels (stage-0 CSR, segment max, basis
weights) are checked bit for bit against the original kernels / numpy sequences, at 1 and 2
threads where they run in parallel.
"""

from __future__ import annotations

import numba
import numpy as np
import pytest

from eventad.runtime.core import threads
from eventad.runtime.graph import event_graph as graph
from eventad.runtime.graph import sampling
from eventad.runtime.incremental import update_kernels as ik
from tests.conftest import random_events


@pytest.fixture(autouse=True)
def _restore_threads():
    saved, saved_numba = threads._THREADS, numba.get_num_threads()
    yield
    threads._THREADS = saved
    numba.set_num_threads(saved_numba)


def _reference_sample(fmap: np.ndarray, pos: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear sample of fmap [C, h, w] in numpy, float64 products and sum in kernel order."""
    c, h, w = fmap.shape
    fx = sampling._map_coord(pos[:, 0], width, w).astype(np.float64)
    fy = sampling._map_coord(pos[:, 1], height, h).astype(np.float64)
    x0 = np.clip(np.floor(fx).astype(np.int64), 0, w - 1)
    y0 = np.clip(np.floor(fy).astype(np.int64), 0, h - 1)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = (fx - x0)[:, None], (fy - y0)[:, None]
    f = fmap.astype(np.float64)
    v = (
        f[:, y0, x0].T * ((1 - ax) * (1 - ay))
        + f[:, y0, x1].T * (ax * (1 - ay))
        + f[:, y1, x0].T * ((1 - ax) * ay)
        + f[:, y1, x1].T * (ax * ay)
    )
    return v.astype(np.float32)


def test_channel_last_sampling_is_the_reference_bit_for_bit(rng):
    fmap = rng.standard_normal((16, 24, 30)).astype(np.float32)
    pos = rng.uniform(0, 1, (30_000, 2)).astype(np.float32)
    pos[:4] = [[0, 0], [1 - 1 / 320, 1 - 1 / 240], [0.5, 0], [0, 0.5]]  # borders: clamped
    ref = _reference_sample(fmap, pos, 320, 240)
    hwc = sampling.channel_last(fmap)
    assert hwc.shape == (24, 30, 16) and hwc.flags.c_contiguous
    for n in (1, 2):
        with threads.use_threads(n):
            np.testing.assert_array_equal(sampling.sample_nodes(fmap, pos, 320, 240), ref)
            np.testing.assert_array_equal(sampling.sample_nodes_hwc(hwc, pos, 320, 240), ref)
            wide = np.full((pos.shape[0], 20), 7.0, np.float32)  # into columns of a wider array
            sampling.sample_nodes_hwc(hwc, pos, 320, 240, wide[:, 1:17])
            np.testing.assert_array_equal(wide[:, 1:17], ref)
            assert np.all(wide[:, [0, 17, 18, 19]] == 7.0)


def test_search_with_newest_times_is_search_insert_across_calls(rng):
    """Micro-batches through `search_insert_t` (ring_t kept across calls, entries expiring)
    give `search_insert`'s neighbours (which reads the newest times from the rings)."""
    w, h, k_max, depth = 32, 24, 15, 15
    ev = random_events(rng, 6000, w, h, duration_us=60_000)
    x, y, t = (np.ascontiguousarray(ev[f], np.int64) for f in ("x", "y", "t"))
    dxs, dys = graph.spiral_offsets(2)
    npix = w * h
    rings = [np.empty((npix, depth), np.int64) for _ in range(2)]
    heads = [np.zeros(npix, np.int64) for _ in range(2)]
    ring_t = np.full(npix, graph.T_NONE, np.int64)
    got, ref = np.empty((x.size, k_max), np.int64), np.empty((x.size, k_max), np.int64)
    cuts = np.linspace(0, x.size, 13).astype(np.int64)
    no_cut = np.zeros(0, np.int64)
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        lo = int(np.searchsorted(t, t[b - 1] - 20_000, side="right"))  # expiry: lo moves on
        args = (x[a:b], y[a:b], t[a:b], int(a), t, 0, lo, no_cut)
        rest = (w, h, dxs, dys, 3_000)
        graph.search_insert(*args, rings[0], heads[0], *rest, k_max, ref[a:b])
        graph.search_insert_t(*args, rings[1], heads[1], ring_t, *rest, k_max, got[a:b])
    np.testing.assert_array_equal(got, ref)
    found = (ref >= 0).sum(1)
    assert found.min() < k_max and found.max() == k_max  # the gate cuts, lists fill
    newest = np.full(npix, graph.T_NONE, np.int64)
    newest[y * w + x] = t  # the last write per pixel is its newest event
    np.testing.assert_array_equal(ring_t, newest)


def test_replay_search_leaves_its_rings_empty(rng):
    w, h = 16, 12
    ev = random_events(rng, 800, w, h, duration_us=20_000)
    x, y, t = (np.ascontiguousarray(ev[f], np.int64) for f in ("x", "y", "t"))
    dxs, dys = graph.spiral_offsets(1)
    ring, head = np.empty((w * h, 5), np.int64), np.zeros(w * h, np.int64)
    ring_t = np.full(w * h, graph.T_NONE, np.int64)
    want = rng.random(x.size) < 0.3
    nbr = np.empty((int(want.sum()), 5), np.int64)
    graph.replay_search(x, y, t, 100, want, ring, head, ring_t, w, h, dxs, dys, 2_000, 5, nbr)
    assert not head.any() and np.all(ring_t == graph.T_NONE)
    full = np.empty((x.size, 5), np.int64)
    graph.search_insert(
        x, y, t, 100, t, 100, 100, np.zeros(0, np.int64), np.empty_like(ring),
        np.zeros(w * h, np.int64), w, h, dxs, dys, 2_000, 5, full,
    )  # fmt: skip
    np.testing.assert_array_equal(nbr, full[want])


def test_fused_pair_slots_equal_keys_then_slots(rng):
    nx, ny, nt1, ax, ay = 7, 5, 2, 2, 1
    nxy = nx * ny
    m = nxy * nt1
    n = 400
    vd = rng.integers(0, m, n)
    vx, vy = vd % nxy % nx, vd % nxy // nx
    sx = np.clip(vx + rng.integers(-ax, ax + 1, n), 0, nx - 1)
    sy = np.clip(vy + rng.integers(-ay, ay + 1, n), 0, ny - 1)
    vs = sx + nx * sy + nxy * rng.integers(0, nt1, n)
    vs[:20] = vd[:20]  # same voxel: no pair
    vox = np.concatenate([vs, vd])  # event i (src) and n + i (dst)
    cols = ik.voxel_columns(m, nx, nxy)
    src, dst = np.arange(n, dtype=np.int64), np.arange(n, 2 * n, dtype=np.int64)
    ref = ik.pair_slots(ik.pair_keys(src, dst, vox, 0, m), m, nx, nxy, ax, ay)
    np.testing.assert_array_equal(ik.pair_slots_of(src, dst, vox, 0, cols, m, nxy, ax, ay), ref)
    nbr = np.full((2 * n, 3), -1, np.int64)  # dst rows n.. hold their source, one dead entry
    nbr[n:, 0] = src
    nbr[n:, 1] = rng.integers(0, 5, n)  # below valid_from: ignored
    ref = ik.pair_slots(ik.pair_keys_range(nbr, vox, n, 2 * n, 5, 0, m), m, nx, nxy, ax, ay)
    got = ik.pair_slots_range(nbr, vox, n, 2 * n, 5, 0, cols, m, nxy, ax, ay)
    np.testing.assert_array_equal(got, ref)
    assert ref.size > 0
    far = np.array([0, ax + 1], np.int64)  # voxels 0 and ax + 1: columns too far apart
    with pytest.raises(ValueError, match="edge radius"):
        ik.pair_slots_of(
            np.array([0]), np.array([1]), far, 0, cols, m, nxy, ax, ay
        )  # fmt: skip


def test_parallel_bookkeeping_kernels_are_the_serial_ones(rng):
    n_rows, k = 6000, 15
    base, lo = 10, 500
    nbr = rng.integers(0, 6000 + base, (n_rows, k))
    nbr[rng.random((n_rows, k)) < 0.2] = -1
    x, y = rng.integers(0, 320, n_rows), rng.integers(0, 240, n_rows)
    rows = np.sort(rng.choice(np.arange(lo, n_rows + base), 5000, replace=False))
    ser = ik.stage0_csr(rows, nbr, x, y, lo, base, 4, -1)
    for n in (1, 2):
        with threads.use_threads(n):
            par = ik.stage0_csr_parallel(rows, nbr, x, y, lo, base, 4, -1)
        for a, b in zip(ser, par, strict=True):
            np.testing.assert_array_equal(a, b)
    # segment max: -0.0 / 0.0 ties and NaN keep the serial kernel's (first-seen) choice
    m, n = 300, 9000
    za = rng.standard_normal((n, 5)).astype(np.float32)
    zb = rng.standard_normal((n, 3)).astype(np.float32)
    za[::7] = 0.0
    za[3::7] = -0.0
    zb[::101, 1] = np.nan
    stamp = rng.integers(-1, 5, n)
    members = np.argsort(rng.integers(0, m, n), kind="stable")
    mv = np.sort(rng.integers(0, m, n))
    for against in (False, True):
        x0 = rng.standard_normal((m, 8)).astype(np.float32)
        x0[::5] = -0.0
        s0 = rng.integers(-1, 5, m)
        xs, ss = x0.copy(), s0.copy()
        ik.segment_max(members, mv, za, zb, stamp, xs, ss, against)
        for nt in (1, 2):
            with threads.use_threads(nt):
                xp, sp = x0.copy(), s0.copy()
                ik.segment_max_parallel(members, mv, za, zb, stamp, xp, sp, against)
            assert xp.tobytes() == xs.tobytes()  # signed zeros and NaN bits included
            np.testing.assert_array_equal(sp, ss)
    k64 = rng.standard_normal((25, 9, 7))
    from eventad.runtime.graph.spline import spline_basis

    idx, w = spline_basis(rng.random((50, 2)), 5)
    rows = rng.permutation(60)[:50]
    ref = np.zeros((60, 9, 7), np.float32)
    ik.basis_weights(idx, w, k64, ref, rows)
    for nt in (1, 2):
        with threads.use_threads(nt):
            out = np.zeros_like(ref)
            ik.basis_weights_parallel(idx, w, k64, out, rows)
        np.testing.assert_array_equal(out, ref)


def test_stable_order_is_stable_argsort(rng):
    for m, n in ((1, 10), (50, 3000), (4480, 40_000)):
        keys = rng.integers(0, m, n)
        np.testing.assert_array_equal(ik.stable_order(keys, m), np.argsort(keys, kind="stable"))
    assert ik.stable_order(np.zeros(0, np.int64), 3).size == 0


def test_stage0_csr_reuse_is_a_fresh_csr(rng):
    """Rows of an earlier CSR copy their segments (root key replaced); the others are searched:
    the result equals stage0_csr of the new rows, for subsets, supersets and disjoint sets."""
    n_rows, k = 3000, 15
    base, lo = 10, 500
    nbr = rng.integers(0, n_rows + base, (n_rows, k))
    nbr[rng.random((n_rows, k)) < 0.2] = -1
    x, y = rng.integers(0, 320, n_rows), rng.integers(0, 240, n_rows)
    pool = np.arange(lo, n_rows + base)
    prev = np.sort(rng.choice(pool, 1500, replace=False))
    p_src, p_key, p_ptr, _ = ik.stage0_csr(prev, nbr, x, y, lo, base, 4, 7)
    extra = np.setdiff1d(pool, prev)[:400]
    cases = {
        "superset": np.union1d(prev, extra),
        "subset": prev[::3],
        "disjoint": extra,
        "same": prev,
        "empty": np.zeros(0, np.int64),
    }
    for name, rows in cases.items():
        for root in (7, -1):
            ref = ik.stage0_csr(rows, nbr, x, y, lo, base, 4, root)
            got = ik.stage0_csr_reuse(rows, prev, p_src, p_key, p_ptr, nbr, x, y, lo, base, 4, root)
            for a, b in zip(ref, got, strict=True):
                np.testing.assert_array_equal(a, b, err_msg=name)
    assert (p_key[p_ptr[:-1]] == 7).all()  # the earlier CSR is left as it was


def test_rows_citing_is_the_numpy_mask(rng):
    nbr = rng.integers(-1, 400, (500, 15))
    for start, stop, s0, s1 in (
        (0, 500, 10, 30),
        (37, 311, 0, 1),
        (200, 200, 0, 400),
        (5, 9, 50, 50),
    ):
        ref = np.flatnonzero(((nbr[start:stop] >= s0) & (nbr[start:stop] < s1)).any(axis=1))
        got = ik.rows_citing(nbr, start, stop, s0, s1)
        np.testing.assert_array_equal(got, ref + start)
        assert got.dtype == np.int64
    assert ik.rows_citing(nbr, 0, 500, 10, 30).size > 0


def test_rows_citing_flagged_is_the_numpy_mask(rng):
    nbr = rng.integers(-1, 400, (500, 15))
    for start, stop, s0, n_flag in ((0, 500, 10, 60), (37, 311, 0, 1), (200, 200, 0, 400),
                                    (5, 90, 350, 200), (0, 500, 0, 0)):  # fmt: skip
        flag = rng.random(n_flag) < 0.3
        rel = nbr[start:stop] - s0
        ok = (rel >= 0) & (rel < n_flag)
        hit = np.zeros(rel.shape, bool)
        hit[ok] = flag[rel[ok]]
        got = ik.rows_citing_flagged(nbr, start, stop, s0, flag)
        np.testing.assert_array_equal(got, np.flatnonzero(hit.any(axis=1)) + start)
        assert got.dtype == np.int64
    flag = np.zeros(60, bool)
    flag[::7] = True
    assert ik.rows_citing_flagged(nbr, 0, 500, 10, flag).size > 0


def test_pooled_csr_and_out_of_segments_are_the_numpy_sequences(rng):
    """A pooled level's extended CSR (root term, then in-edges in destination order with
    lut_index keys) and its out-neighbours, against the mask-and-bincount forms they replace."""
    from eventad.runtime.graph.spline import lut_index

    m, r = 300, 3
    keys = np.unique(rng.integers(0, m * m, 2500))
    keys = keys[keys // m != keys % m]
    src, dst = keys // m, keys % m
    order = np.argsort(dst, kind="stable")
    src_by_dst, dst_by_dst = src[order], dst[order]
    starts = np.zeros(m + 1, np.int64)
    np.cumsum(np.bincount(dst, minlength=m), out=starts[1:])
    src_ptr = np.zeros(m + 1, np.int64)
    np.cumsum(np.bincount(src, minlength=m), out=src_ptr[1:])
    pos = rng.integers(0, 40, (m, 2))
    for rows in (np.sort(rng.choice(m, 70, replace=False)), np.arange(m), np.zeros(0, np.int64)):
        flag = np.zeros(m, bool)
        flag[rows] = True
        sel = flag[dst_by_dst]
        es, ed = src_by_dst[sel], dst_by_dst[sel]
        loc = np.full(m, -1, np.int64)
        loc[rows] = np.arange(rows.size)
        ptr = np.zeros(rows.size + 1, np.int64)
        np.cumsum(np.bincount(loc[ed], minlength=rows.size), out=ptr[1:])
        key = lut_index(pos[es, 0] - pos[ed, 0], pos[es, 1] - pos[ed, 1], r)
        ref = ik.extend_csr(rows, es, key, ptr, -1)
        got = ik.pooled_csr(rows.astype(np.int64), src_by_dst, starts, pos, r, -1)
        for a, b in zip(got[:3], ref, strict=True):
            np.testing.assert_array_equal(a, b)
        assert got[3] == es.size
        hit = np.zeros(m, bool)
        hit[dst[flag[src]]] = True
        np.testing.assert_array_equal(
            ik.out_of_segments(rows.astype(np.int64), src_ptr, dst, m), np.flatnonzero(hit)
        )
    every = lut_index(pos[src, 0] - pos[dst, 0], pos[src, 1] - pos[dst, 1], r)
    assert {0, (2 * r + 1) ** 2 - 1} <= set(every.tolist())  # offsets clipped both ways
    assert ((every > 0) & (every < (2 * r + 1) ** 2 - 1)).any()  # and some inside the window


def test_missing_keys_and_cached_slots_are_the_numpy_masks(rng):
    """`missing_keys`: np.unique of the keys >= 0 not cached; `cached_slots`: each key's cache
    entry, 0 for root terms (-1); the scratch flags are all False again afterwards."""
    for n_slots, n_keys in ((1, 0), (49, 30), (7569, 600), (7569, 20_000)):
        slot = np.where(rng.random(n_slots) < 0.5, rng.integers(1, 500, n_slots), -1)
        key = rng.integers(-1, n_slots, n_keys)
        seen = np.zeros(n_slots, np.bool_)
        off = key[key >= 0]
        np.testing.assert_array_equal(
            ik.missing_keys(key, slot, seen), np.unique(off[slot[off] < 0])
        )
        assert not seen.any()
        want = np.zeros(n_keys, np.int64)
        want[key >= 0] = slot[off]
        np.testing.assert_array_equal(ik.cached_slots(key, slot), want)
