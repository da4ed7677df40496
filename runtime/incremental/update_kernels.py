"""Numba kernels of the asynchronous runtime's bookkeeping (runtime/incremental/network.py).

They replace numpy sequences that built temporaries of the size of a micro-batch's edge list
(concatenate, boolean masks, unique, reduceat) with single passes. Each one computes exactly
what the numpy sequence it replaces computed (same values, same order where order matters);
tests/test_incremental_gnn.py checks them against those sequences.

* ``stage0_csr``: the CSR of stage-0 rows with each row's root term first (the conv kernel's
  extended form), then its self edge, then its live in-edges in visit order, with each edge's
  LUT key ``(clip(dx) + r) (2r + 1) + clip(dy) + r`` (runtime/graph/spline.py ``lut_index``) and the
  root's key given by the caller (the LUT's root row, or ROOT_KEY = -1 in kernel mode);
* ``extend_csr``: the same extended form (root first) of a given CSR edge list;
* ``pooled_csr``: that form for rows of a pooled level from its destination-sorted edges, and
  ``out_of_segments``: the destinations of edges leaving given voxels, from the source-sorted
  ones (one pass over those rows' edges, not masks over every edge of the level);
* ``pair_keys_range`` / ``pair_keys``: stage-1 voxel-pair keys ``vox[src] m + vox[dst]`` of
  level-0 edges whose ends lie in different voxels (with ``pair_slots``, the definitional form
  that the fused ``pair_slots_range`` / ``pair_slots_of`` below replace in the runtime; kept as
  the tests' reference);
* ``pair_slots`` / ``slot_pairs``: a voxel pair's slot in the count table [m, NB] indexed by
  destination voxel and the source's offset from it (an edge joins pixels at most the search
  radius apart, so NB is small: 50 for tiny, the table fits in L2 where an m x m one did not);
* ``update_pair_counts``: add -1 / +1 per slot to the pair counts and report the slots whose
  count left or reached zero (net over the whole update);
* ``mark_attaining``: flag the voxels where a leaving (or lowered) member attains the pooled
  maximum in some channel (those need a full recompute);
* ``segment_max``: per run of equal voxel ids, the channel-wise maximum of the members'
  (out, img) rows and stamps (``np.maximum.reduceat``), optionally against the current value;
* ``stream_max`` / ``stream_max_flagged``: ``segment_max`` of pool 1 with the members read in
  seq order (sequential rows; every voxel sees its members in the sorted form's order, so the
  same bits) instead of sorted by voxel first;
* ``members_by_voxel``: live events of flagged voxels sorted by (voxel, seq), a stable
  counting sort (``argsort(kind="stable")``);
* ``stable_order``: ``argsort(kind="stable")`` of voxel ids as a counting sort;
* ``missing_keys`` / ``cached_slots``: a kernel-mode conv's LUT keys not in its offset cache
  (sorted, distinct: ``np.unique(off[slot[off] < 0])``) and each key's cache entry (0 for the
  root term), one pass each instead of masks over every edge;
* ``basis_weights``: kernel-mode W(dx, dy) = sum_j B_j W_k(j) per offset (the einsum over a
  gathered [E, 4, C_in, C_out] float64 array it replaces, bit for bit);
* ``pair_slots_range`` / ``pair_slots_of``: ``pair_slots`` of ``pair_keys_range`` /
  ``pair_keys`` in one pass, the voxel columns read from a [3, m] table (`voxel_columns`)
  instead of five integer divisions per edge;
* ``rows_citing`` / ``rows_citing_flagged``: the rows with an in-edge from a seq range / from
  flagged seqs (expiry's lost in-edges, a stage's out-neighbours), one pass each;
* ``stage0_csr_reuse``: ``stage0_csr`` of conv b's rows copying the segments of conv a's CSR
  for the rows both convs compute (a row's segment depends only on the row and the graph);
* ``stage0_csr_parallel``, ``segment_max_parallel``, ``basis_weights_parallel``: the same
  results in parallel over rows / voxels / offsets (each output is written by one iteration in
  the serial kernel's order, so the bits do not depend on the thread count); used above
  ``PARALLEL_MIN_ROWS`` rows (512 offsets), where a parallel launch pays for itself.

Sizes: N rows, E edges, K = max_neighbors - 1, m voxels of the pool-1 level. All O(N K + m).
"""

from __future__ import annotations

import numba
import numpy as np

ROOT_KEY = -1  # key of a row's root term in the extended CSR


@numba.njit(cache=True, nogil=True)
def _lut_key(dx: int, dy: int, r: int) -> int:  # pragma: no cover - compiled
    cx = min(max(dx, -r), r) + r
    cy = min(max(dy, -r), r) + r
    return cx * (2 * r + 1) + cy


@numba.njit(inline="always")
def _stage0_count(rows_seq, nbr, lo, base, i):  # pragma: no cover - compiled
    """Terms of row i in `stage0_csr`: root, self edge, live ``nbr`` entries."""
    row = rows_seq[i] - base
    c = 2
    for j in range(nbr.shape[1]):
        if nbr[row, j] >= lo:
            c += 1
    return c


@numba.njit(inline="always")
def _stage0_fill(rows_seq, nbr, x, y, lo, base, r, root_key, self_key, p, src, key, i):
    """Write row i's terms of `stage0_csr` from offset p."""  # pragma: no cover - compiled
    row = rows_seq[i] - base
    src[p] = row
    key[p] = root_key
    src[p + 1] = row
    key[p + 1] = self_key
    p += 2
    xd = x[row]
    yd = y[row]
    for j in range(nbr.shape[1]):
        s = nbr[row, j]
        if s >= lo:
            sr = s - base
            src[p] = sr
            key[p] = _lut_key(x[sr] - xd, y[sr] - yd, r)
            p += 1


@numba.njit(cache=True, nogil=True)
def stage0_csr(rows_seq, nbr, x, y, lo, base, r, root_key):  # pragma: no cover - compiled
    """Extended CSR of stage-0 rows ``rows_seq`` (seqs, int64 [R]).

    Returns (src [R + E] store rows, key [R + E] LUT key or ``root_key``, ptr [R + 1], E): per row
    the root term (src = the row itself), the self edge (key of offset (0, 0)), then every
    ``nbr`` entry >= ``lo`` (live) in visit order; E counts the edges (self edges included).
    """
    n = rows_seq.shape[0]
    ptr = np.empty(n + 1, np.int64)
    ptr[0] = 0
    for i in range(n):
        ptr[i + 1] = ptr[i] + _stage0_count(rows_seq, nbr, lo, base, i)
    total = ptr[n]
    src = np.empty(total, np.int64)
    key = np.empty(total, np.int64)
    self_key = _lut_key(0, 0, r)
    for i in range(n):
        _stage0_fill(rows_seq, nbr, x, y, lo, base, r, root_key, self_key, ptr[i], src, key, i)
    return src, key, ptr, total - n


@numba.njit(cache=True, nogil=True)
def pooled_csr(rows, src_by_dst, dst_ptr, pos, r, root_key):  # pragma: no cover - compiled
    """Extended CSR of pooled-level rows ``rows`` (voxel ids, sorted, int64 [R]): per row its root
    term (src = the row, key ``root_key``), then its in-edges in ``src_by_dst`` order (the
    level's edge sources sorted by destination; voxel v's: [dst_ptr[v], dst_ptr[v + 1])) with
    the LUT key of pos[src] - pos[v] (int64 [m, 2] whole pixels). Returns (src [R + E], key
    [R + E], ptr [R + 1], E): ``extend_csr`` of the rows' in-edges with ``lut_index`` keys, in
    one pass over those edges instead of masks over every edge of the level."""
    n = rows.shape[0]
    ptr = np.empty(n + 1, np.int64)
    ptr[0] = 0
    for i in range(n):
        v = rows[i]
        ptr[i + 1] = ptr[i] + 1 + dst_ptr[v + 1] - dst_ptr[v]
    total = ptr[n]
    src = np.empty(total, np.int64)
    key = np.empty(total, np.int64)
    for i in range(n):
        v = rows[i]
        p = ptr[i]
        src[p] = v
        key[p] = root_key
        p += 1
        xv = pos[v, 0]
        yv = pos[v, 1]
        for j in range(dst_ptr[v], dst_ptr[v + 1]):
            s = src_by_dst[j]
            src[p] = s
            key[p] = _lut_key(pos[s, 0] - xv, pos[s, 1] - yv, r)
            p += 1
    return src, key, ptr, total - n


@numba.njit(cache=True, nogil=True)
def out_of_segments(nodes, src_ptr, dst, m):  # pragma: no cover - compiled
    """Sorted unique destinations of the edges leaving ``nodes`` (voxel ids), the level's edges
    sorted by source (voxel v's: [src_ptr[v], src_ptr[v + 1]) of ``dst``); int64."""
    hit = np.zeros(m, np.bool_)
    for i in range(nodes.shape[0]):
        v = nodes[i]
        for j in range(src_ptr[v], src_ptr[v + 1]):
            hit[dst[j]] = True
    return np.flatnonzero(hit).astype(np.int64)


@numba.njit(cache=True, nogil=True)
def extend_csr(rows, src, key, ptr, root_key):  # pragma: no cover - compiled
    """Root term first (key ``root_key``): (src_ext [R + E], key_ext [R + E], ptr_ext [R + 1])
    of a CSR edge list (``src``/``key`` [E], ``ptr`` [R + 1]) for output rows ``rows``."""
    n = rows.shape[0]
    e = src.shape[0]
    src_ext = np.empty(n + e, np.int64)
    key_ext = np.empty(n + e, np.int64)
    ptr_ext = np.empty(n + 1, np.int64)
    p = 0
    for i in range(n):
        ptr_ext[i] = p
        src_ext[p] = rows[i]
        key_ext[p] = root_key
        p += 1
        for j in range(ptr[i], ptr[i + 1]):
            src_ext[p] = src[j]
            key_ext[p] = key[j]
            p += 1
    ptr_ext[n] = p
    return src_ext, key_ext, ptr_ext


@numba.njit(cache=True, nogil=True)
def pair_keys_range(nbr, vox, start, stop, valid_from, base, m):  # pragma: no cover - compiled
    """Keys vox[s] m + vox[d] of the in-edges s -> d (s = nbr[d] >= valid_from) of events
    d in [start, stop) (seqs) whose two ends lie in different voxels; int64 [<= (stop-start) K]."""
    k = nbr.shape[1]
    out = np.empty((stop - start) * k, np.int64)
    c = 0
    for d in range(start, stop):
        dr = d - base
        vd = vox[dr]
        for j in range(k):
            s = nbr[dr, j]
            if s >= valid_from:
                vs = vox[s - base]
                if vs != vd:
                    out[c] = vs * m + vd
                    c += 1
    return out[:c]


@numba.njit(cache=True, nogil=True)
def pair_keys(src_seq, dst_seq, vox, base, m):  # pragma: no cover - compiled
    """Keys vox[s] m + vox[d] of edges (s, d) (seqs) with vox[s] != vox[d]."""
    out = np.empty(src_seq.shape[0], np.int64)
    c = 0
    for i in range(src_seq.shape[0]):
        vs = vox[src_seq[i] - base]
        vd = vox[dst_seq[i] - base]
        if vs != vd:
            out[c] = vs * m + vd
            c += 1
    return out[:c]


_MARK = -(1 << 30)  # a count that reached zero while removing (restored before returning)


@numba.njit(cache=True, nogil=True)
def update_pair_counts(count, key_rem, key_add):  # pragma: no cover - compiled
    """count[k] -= 1 per ``key_rem``, then += 1 per ``key_add`` (int32 pair counts, k = slot).

    Returns (gone, came): slots with count > 0 before and 0 after, and 0 before and > 0 after
    (each once, in first-seen order). Removals never take a count below zero (each removed edge
    was counted), so a count reaches zero at most once while removing and leaves it at most
    once while adding; a key that does both keeps an edge.
    """
    hit0 = np.empty(key_rem.shape[0], np.int64)
    n0 = 0
    for i in range(key_rem.shape[0]):
        k = key_rem[i]
        count[k] -= 1
        if count[k] == 0:
            count[k] = _MARK
            hit0[n0] = k
            n0 += 1
    came = np.empty(key_add.shape[0], np.int64)
    n1 = 0
    for i in range(key_add.shape[0]):
        k = key_add[i]
        v = count[k]
        if v == _MARK:  # removed to zero, comes back: no change of the edge set
            count[k] = 1
        elif v == 0:
            count[k] = 1
            came[n1] = k
            n1 += 1
        else:
            count[k] = v + 1
    gone = np.empty(n0, np.int64)
    n2 = 0
    for i in range(n0):
        k = hit0[i]
        if count[k] == _MARK:
            count[k] = 0
            gone[n2] = k
            n2 += 1
    return gone[:n2], came[:n1]


@numba.njit(cache=True, nogil=True)
def mark_attaining(z_a, z_b, rows, vox_of, x, full):  # pragma: no cover - compiled
    """full[v] = True where member row i (``rows[i]`` of ``z_a`` [., Ca] and ``z_b`` [., Cb],
    voxel ``vox_of[i]``) equals the pooled x[v] = max over members in some channel:
    ``np.any(concat(z_a, z_b)[rows] == x[vox_of], axis=1)``."""
    ca = z_a.shape[1]
    cb = z_b.shape[1]
    for i in range(rows.shape[0]):
        v = vox_of[i]
        if full[v]:
            continue
        r = rows[i]
        hit = False
        for c in range(ca):
            if z_a[r, c] == x[v, c]:
                hit = True
                break
        if not hit:
            for c in range(cb):
                if z_b[r, c] == x[v, ca + c]:
                    hit = True
                    break
        if hit:
            full[v] = True


@numba.njit(cache=True, nogil=True)
def segment_max(members, mv, z_a, z_b, stamp, x, x_stamp, against_current):  # pragma: no cover
    """Per run of equal ``mv`` (members sorted by voxel): x[v] = channel-wise max of
    concat(z_a, z_b)[members of v] and x_stamp[v] = max stamp; with ``against_current`` the
    maximum also includes the current x[v] / x_stamp[v]. NaN propagates as in np.maximum."""
    ca = z_a.shape[1]
    cb = z_b.shape[1]
    n = members.shape[0]
    i = 0
    while i < n:
        v = mv[i]
        j = i
        r = members[i]
        if not against_current:
            for c in range(ca):
                x[v, c] = z_a[r, c]
            for c in range(cb):
                x[v, ca + c] = z_b[r, c]
            x_stamp[v] = stamp[r]
            j = i + 1
        while j < n and mv[j] == v:
            r = members[j]
            for c in range(ca):
                a = z_a[r, c]
                cur = x[v, c]
                if a > cur or a != a:
                    x[v, c] = a
            for c in range(cb):
                a = z_b[r, c]
                cur = x[v, ca + c]
                if a > cur or a != a:
                    x[v, ca + c] = a
            if stamp[r] > x_stamp[v]:
                x_stamp[v] = stamp[r]
            j += 1
        i = j


@numba.njit(cache=True, nogil=True)
def members_by_voxel(vox_live, flag, m):  # pragma: no cover - compiled
    """(live offsets sorted by (voxel, offset), their voxels, start of each voxel's run) of the
    entries of ``vox_live`` [N] whose voxel is flagged (``flag`` [m]); a counting sort."""
    cnt = np.zeros(m + 1, np.int64)
    total = 0
    for i in range(vox_live.shape[0]):
        v = vox_live[i]
        if flag[v]:
            cnt[v + 1] += 1
            total += 1
    n_runs = 0
    for v in range(m):
        if cnt[v + 1] > 0:
            n_runs += 1
        cnt[v + 1] += cnt[v]
    starts = np.empty(n_runs, np.int64)
    c = 0
    for v in range(m):
        if cnt[v + 1] > cnt[v]:
            starts[c] = cnt[v]
            c += 1
    members = np.empty(total, np.int64)
    mv = np.empty(total, np.int64)
    for i in range(vox_live.shape[0]):
        v = vox_live[i]
        if flag[v]:
            p = cnt[v]
            members[p] = i
            mv[p] = v
            cnt[v] = p + 1
    return members, mv, starts


@numba.njit(cache=True, nogil=True)
def pair_slots(keys, m, nx, nxy, ax, ay):  # pragma: no cover - compiled
    """Slots of voxel-pair keys vs m + vd in the neighbour-offset count table [m, NB]:
    slot = vd NB + ((dvx + ax) (2 ay + 1) + dvy + ay) nt1 + vt_s, NB = (2ax+1)(2ay+1) nt1,
    with (dvx, dvy) = voxel-column offset of the source from the destination and vt_s the
    source's t voxel (voxel id v = vx + nx vy + nxy vt, nt1 = m / nxy t voxels).

    A level-0 edge joins events at most ``radius_px`` apart, so |dvx| <= ax, |dvy| <= ay
    (``pair_offsets``); a key outside that range raises ValueError."""
    nt1 = m // nxy
    wy = 2 * ay + 1
    nb = (2 * ax + 1) * wy * nt1
    out = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        vs = keys[i] // m
        vd = keys[i] - vs * m
        ts = vs // nxy
        rs = vs - ts * nxy
        rd = vd % nxy
        dvx = rs % nx - rd % nx
        dvy = rs // nx - rd // nx
        if dvx < -ax or dvx > ax or dvy < -ay or dvy > ay:
            raise ValueError("voxel pair farther apart than the edge radius allows")
        out[i] = vd * nb + ((dvx + ax) * wy + dvy + ay) * nt1 + ts
    return out


@numba.njit(cache=True, nogil=True)
def slot_pairs(slots, m, nx, nxy, ax, ay):  # pragma: no cover - compiled
    """Inverse of ``pair_slots``: the keys vs m + vd of table slots."""
    nt1 = m // nxy
    wy = 2 * ay + 1
    nb = (2 * ax + 1) * wy * nt1
    out = np.empty(slots.shape[0], np.int64)
    for i in range(slots.shape[0]):
        vd = slots[i] // nb
        code = slots[i] - vd * nb
        ts = code % nt1
        c2 = code // nt1
        dvy = c2 % wy - ay
        dvx = c2 // wy - ax
        rd = vd % nxy
        vs = (rd % nx + dvx) + nx * (rd // nx + dvy) + nxy * ts
        out[i] = vs * m + vd
    return out


@numba.njit(cache=True, nogil=True)
def missing_keys(key, slot, seen):  # pragma: no cover - compiled
    """int64 sorted distinct keys k >= 0 of ``key`` with ``slot[k] < 0`` (not cached).
    ``seen`` bool [len(slot)], all False: scratch, all False again on return."""
    found = np.empty(min(key.shape[0], slot.shape[0]), np.int64)
    n = 0
    for e in range(key.shape[0]):
        k = key[e]
        if k >= 0 and slot[k] < 0 and not seen[k]:
            seen[k] = True
            found[n] = k
            n += 1
    out = np.sort(found[:n])
    for i in range(n):
        seen[out[i]] = False
    return out


@numba.njit(cache=True, nogil=True)
def cached_slots(key, slot):  # pragma: no cover - compiled
    """int64 [E]: ``slot[key[e]]``, 0 (the root weight's entry) where ``key[e] < 0``."""
    out = np.zeros(key.shape[0], np.int64)
    for e in range(key.shape[0]):
        if key[e] >= 0:
            out[e] = slot[key[e]]
    return out


@numba.njit(inline="always")
def _basis_weight_one(index, weight, kernel64, out, rows, e):  # pragma: no cover - compiled
    """`basis_weights` of offset ``e``: out[rows[e]] = float32(((0 + b0 W0) + b1 W1) + b2 W2)
    + b3 W3), float64, in one pass over its four kernels (no accumulator array in between)."""
    b0, b1, b2, b3 = weight[e, 0], weight[e, 1], weight[e, 2], weight[e, 3]
    k0, k1 = kernel64[index[e, 0]], kernel64[index[e, 1]]
    k2, k3 = kernel64[index[e, 2]], kernel64[index[e, 3]]
    dst = out[rows[e]]
    for i in range(kernel64.shape[1]):
        for o in range(kernel64.shape[2]):
            dst[i, o] = (((0.0 + b0 * k0[i, o]) + b1 * k1[i, o]) + b2 * k2[i, o]) + b3 * k3[i, o]


@numba.njit(cache=True, nogil=True)
def basis_weights(index, weight, kernel64, out, rows):  # pragma: no cover - compiled
    """out[rows[e]] = float32(sum_j weight[e, j] kernel64[index[e, j]]), j = 0..3 in order,
    float64 (``np.einsum("ek,ekio->eio", weight, kernel64[index])`` without its [E, 4, C_in,
    C_out] gather, written to the rows ``rows`` of ``out``: the offset cache's free entries);
    each offset's matrix is computed on its own, whatever else is built with it. Degree-1
    2-D splines: four basis functions per offset (ValueError otherwise)."""
    if index.shape[1] != 4 or weight.shape[1] != 4:
        raise ValueError("basis_weights: four basis functions per offset expected")
    for e in range(index.shape[0]):
        _basis_weight_one(index, weight, kernel64, out, rows, e)


def voxel_columns(m: int, nx: int, nxy: int) -> np.ndarray:
    """int64 [3, m]: per voxel id v = vx + nx vy + nxy vt its (vx, vy, vt), the lookup table of
    `pair_slots_range` / `pair_slots_of` (no divisions per edge)."""
    v = np.arange(m, dtype=np.int64)
    r = v % nxy
    return np.ascontiguousarray(np.stack([r % nx, r // nx, v // nxy]))


@numba.njit(inline="always")
def _slot(vs, vd, cols, nb, wy, nt1, ax, ay):  # pragma: no cover - compiled
    """`pair_slots` of the pair (vs, vd) from the voxel table ``cols`` (`voxel_columns`)."""
    dvx = cols[0, vs] - cols[0, vd]
    dvy = cols[1, vs] - cols[1, vd]
    if dvx < -ax or dvx > ax or dvy < -ay or dvy > ay:
        raise ValueError("voxel pair farther apart than the edge radius allows")
    return vd * nb + ((dvx + ax) * wy + dvy + ay) * nt1 + cols[2, vs]


@numba.njit(cache=True, nogil=True)
def pair_slots_range(
    nbr, vox, start, stop, valid_from, base, cols, m, nxy, ax, ay
):  # pragma: no cover - compiled
    """``pair_slots(pair_keys_range(nbr, vox, start, stop, valid_from, base, m), ...)`` in one
    pass (same slots, same order), with the voxel columns from ``cols`` [3, m]."""
    nt1 = m // nxy
    wy = 2 * ay + 1
    nb = (2 * ax + 1) * wy * nt1
    k = nbr.shape[1]
    out = np.empty((stop - start) * k, np.int64)
    c = 0
    for d in range(start, stop):
        dr = d - base
        vd = vox[dr]
        for j in range(k):
            s = nbr[dr, j]
            if s >= valid_from:
                vs = vox[s - base]
                if vs != vd:
                    out[c] = _slot(vs, vd, cols, nb, wy, nt1, ax, ay)
                    c += 1
    return out[:c]


@numba.njit(cache=True, nogil=True)
def pair_slots_of(src_seq, dst_seq, vox, base, cols, m, nxy, ax, ay):  # pragma: no cover
    """``pair_slots(pair_keys(src_seq, dst_seq, vox, base, m), ...)`` in one pass."""
    nt1 = m // nxy
    wy = 2 * ay + 1
    nb = (2 * ax + 1) * wy * nt1
    out = np.empty(src_seq.shape[0], np.int64)
    c = 0
    for i in range(src_seq.shape[0]):
        vs = vox[src_seq[i] - base]
        vd = vox[dst_seq[i] - base]
        if vs != vd:
            out[c] = _slot(vs, vd, cols, nb, wy, nt1, ax, ay)
            c += 1
    return out[:c]


# rows below which stage0_csr / segment_max stay on one thread: a parallel launch costs up to
# milliseconds on a loaded host, more than these O(rows) passes save at the bench's 10k-40k rows
PARALLEL_MIN_ROWS = 1 << 17


@numba.njit(cache=True, nogil=True, parallel=True)
def stage0_csr_parallel(rows_seq, nbr, x, y, lo, base, r, root_key):  # pragma: no cover
    """`stage0_csr` in parallel over rows (a count pass, a prefix sum, a fill pass: every row
    is written at the offset the serial kernel gives it, so the result is the same)."""
    n = rows_seq.shape[0]
    cnt = np.empty(n, np.int64)
    for i in numba.prange(n):
        cnt[i] = _stage0_count(rows_seq, nbr, lo, base, i)
    ptr = np.empty(n + 1, np.int64)
    ptr[0] = 0
    for i in range(n):
        ptr[i + 1] = ptr[i] + cnt[i]
    total = ptr[n]
    src = np.empty(total, np.int64)
    key = np.empty(total, np.int64)
    self_key = _lut_key(0, 0, r)
    for i in numba.prange(n):
        _stage0_fill(rows_seq, nbr, x, y, lo, base, r, root_key, self_key, ptr[i], src, key, i)
    return src, key, ptr, total - n


@numba.njit(cache=True, nogil=True)
def run_starts(mv):  # pragma: no cover - compiled
    """Start of each run of equal values of ``mv`` [N], then N: int64 [runs + 1]."""
    n = mv.shape[0]
    c = 0
    for i in range(n):
        if i == 0 or mv[i] != mv[i - 1]:
            c += 1
    out = np.empty(c + 1, np.int64)
    c = 0
    for i in range(n):
        if i == 0 or mv[i] != mv[i - 1]:
            out[c] = i
            c += 1
    out[c] = n
    return out


@numba.njit(cache=True, nogil=True, parallel=True)
def segment_max_parallel(
    members, mv, z_a, z_b, stamp, x, x_stamp, against_current
):  # pragma: no cover - compiled
    """`segment_max` in parallel over runs (each run writes its own voxel, members in the same
    order as the serial kernel: the same bits, -0.0 / NaN included). Runs of one voxel must be
    contiguous (members sorted by voxel)."""
    st = run_starts(mv)
    for r in numba.prange(st.shape[0] - 1):
        segment_max(
            members[st[r] : st[r + 1]], mv[st[r] : st[r + 1]], z_a, z_b, stamp, x, x_stamp,
            against_current,
        )  # fmt: skip


@numba.njit(cache=True, nogil=True, parallel=True)
def basis_weights_parallel(index, weight, kernel64, out, rows):  # pragma: no cover - compiled
    """`basis_weights` in parallel over offsets (each offset's matrix on its own: same bits)."""
    if index.shape[1] != 4 or weight.shape[1] != 4:
        raise ValueError("basis_weights: four basis functions per offset expected")
    for e in numba.prange(index.shape[0]):
        _basis_weight_one(index, weight, kernel64, out, rows, e)


@numba.njit(cache=True, nogil=True)
def stable_order(keys, m):  # pragma: no cover - compiled
    """``np.argsort(keys, kind="stable")`` of integer keys in [0, m): a counting sort, O(N + m)."""
    start = np.zeros(m + 1, np.int64)
    for i in range(keys.shape[0]):
        start[keys[i] + 1] += 1
    for v in range(m):
        start[v + 1] += start[v]
    out = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        v = keys[i]
        out[start[v]] = i
        start[v] += 1
    return out


@numba.njit(cache=True, nogil=True)
def stage0_csr_reuse(
    rows_seq, prev_rows, prev_src, prev_key, prev_ptr, nbr, x, y, lo, base, r, root_key
):  # pragma: no cover - compiled
    """``stage0_csr(rows_seq, ...)`` reusing the segments of an earlier ``stage0_csr`` of
    ``prev_rows`` (same graph state and radius; both row sets sorted and unique).

    A row's segment depends only on the row (its root, self edge, live ``nbr`` entries), so a row
    of ``prev_rows`` gets its earlier segment copied with its root key set to ``root_key``; the
    other rows are computed as ``stage0_csr`` computes them. Same four results, bit for bit.
    """
    n = rows_seq.shape[0]
    k = nbr.shape[1]
    n_prev = prev_rows.shape[0]
    ptr = np.empty(n + 1, np.int64)
    at = np.full(n, -1, np.int64)  # index of the row in prev_rows, or -1
    ptr[0] = 0
    total = 0
    ia = 0
    for i in range(n):
        rs = rows_seq[i]
        while ia < n_prev and prev_rows[ia] < rs:
            ia += 1
        if ia < n_prev and prev_rows[ia] == rs:
            at[i] = ia
            c = prev_ptr[ia + 1] - prev_ptr[ia]
        else:
            row = rs - base
            c = 2
            for j in range(k):
                if nbr[row, j] >= lo:
                    c += 1
        total += c
        ptr[i + 1] = total
    src = np.empty(total, np.int64)
    key = np.empty(total, np.int64)
    self_key = _lut_key(0, 0, r)
    for i in range(n):
        p = ptr[i]
        a = at[i]
        if a >= 0:
            q = prev_ptr[a]
            for j in range(ptr[i + 1] - p):
                src[p + j] = prev_src[q + j]
                key[p + j] = prev_key[q + j]
            key[p] = root_key
            continue
        row = rows_seq[i] - base
        src[p] = row
        key[p] = root_key
        src[p + 1] = row
        key[p + 1] = self_key
        p += 2
        xd = x[row]
        yd = y[row]
        for j in range(k):
            s = nbr[row, j]
            if s >= lo:
                sr = s - base
                src[p] = sr
                key[p] = _lut_key(x[sr] - xd, y[sr] - yd, r)
                p += 1
    return src, key, ptr, total - n


@numba.njit(cache=True, nogil=True)
def rows_citing(nbr, start, stop, s0, s1):  # pragma: no cover - compiled
    """Rows r in [start, stop) (ascending) with some ``nbr[r, j]`` in [s0, s1): int64 [R];
    ``np.flatnonzero(((nbr >= s0) & (nbr < s1)).any(axis=1)) + start`` over those rows."""
    k = nbr.shape[1]
    out = np.empty(max(stop - start, 0), np.int64)
    c = 0
    for r in range(start, stop):
        for j in range(k):
            v = nbr[r, j]
            if v >= s0 and v < s1:
                out[c] = r
                c += 1
                break
    return out[:c].copy()


@numba.njit(cache=True, nogil=True)
def rows_citing_flagged(nbr, start, stop, s0, flag):  # pragma: no cover - compiled
    """Rows r in [start, stop) (ascending) with some ``nbr[r, j] - s0`` in [0, len(flag)) and
    flagged there: int64 [R]; the mask ``flag[nbr - s0].any(axis=1)`` (out of range: False)
    over those rows, in one pass without its [R, K] temporaries."""
    k = nbr.shape[1]
    n = flag.shape[0]
    out = np.empty(max(stop - start, 0), np.int64)
    c = 0
    for r in range(start, stop):
        for j in range(k):
            v = nbr[r, j] - s0
            if v >= 0 and v < n and flag[v]:
                out[c] = r
                c += 1
                break
    return out[:c].copy()


@numba.njit(inline="always")
def _max_into(z_a, z_b, stamp, r, v, x, x_stamp):  # pragma: no cover - compiled
    """x[v] = max(x[v], concat(z_a, z_b)[r]) channel-wise (NaN propagates as in segment_max),
    x_stamp[v] = max(x_stamp[v], stamp[r])."""
    ca = z_a.shape[1]
    for c in range(ca):
        a = z_a[r, c]
        if a > x[v, c] or a != a:
            x[v, c] = a
    for c in range(z_b.shape[1]):
        a = z_b[r, c]
        if a > x[v, ca + c] or a != a:
            x[v, ca + c] = a
    if stamp[r] > x_stamp[v]:
        x_stamp[v] = stamp[r]


@numba.njit(cache=True, nogil=True)
def stream_max(rows, vox_of, z_a, z_b, stamp, x, x_stamp):  # pragma: no cover - compiled
    """``segment_max(..., against_current=True)`` of members ``rows`` (store rows, in seq
    order) with voxels ``vox_of``, read in that order instead of sorted by voxel: each voxel
    sees its members in the same order, so the same bits, with sequential reads."""
    for i in range(rows.shape[0]):
        _max_into(z_a, z_b, stamp, rows[i], vox_of[i], x, x_stamp)


@numba.njit(cache=True, nogil=True)
def stream_max_flagged(vox_live, flag, row0, z_a, z_b, stamp, x, x_stamp):  # pragma: no cover
    """``segment_max(members_by_voxel(vox_live, flag), ..., against_current=False)``: x[v] =
    the channel-wise max of the (z_a, z_b) rows of the live events in flagged voxels (row of
    live event i: ``row0 + i``), x_stamp[v] their max stamp; events read in seq order (each
    voxel's members in the order the sorted form visits them: the same bits)."""
    ca = z_a.shape[1]
    cb = z_b.shape[1]
    seen = np.zeros(flag.shape[0], np.bool_)
    for i in range(vox_live.shape[0]):
        v = vox_live[i]
        if not flag[v]:
            continue
        r = row0 + i
        if seen[v]:
            _max_into(z_a, z_b, stamp, r, v, x, x_stamp)
            continue
        seen[v] = True
        for c in range(ca):
            x[v, c] = z_a[r, c]
        for c in range(cb):
            x[v, ca + c] = z_b[r, c]
        x_stamp[v] = stamp[r]


@numba.njit(cache=True, nogil=True)
def replace_keys(keys, gone, came):  # pragma: no cover - compiled
    """``np.union1d(keys[~np.isin(keys, gone)], came)`` for sorted unique ``keys`` and sorted
    unique ``gone`` (a subset of keys) and ``came`` (disjoint from keys): one merge, O(K + G +
    C) instead of two sorts."""
    out = np.empty(keys.shape[0] - gone.shape[0] + came.shape[0], np.int64)
    i = j = c = o = 0
    nk, ng, nc = keys.shape[0], gone.shape[0], came.shape[0]
    while i < nk or c < nc:
        if i < nk and j < ng and keys[i] == gone[j]:
            i += 1
            j += 1
            continue
        if c >= nc or (i < nk and keys[i] < came[c]):
            out[o] = keys[i]
            i += 1
        else:
            out[o] = came[c]
            c += 1
        o += 1
    return out[:o]
