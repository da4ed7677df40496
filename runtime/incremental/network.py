"""The graph branch, updated per micro-batch of events at a cost proportional to what changed.

State is explicit and per layer (DAGr's asynchronous mode, shared/reference/model.md):

* stage 0 (``conv1``) lives on the events of the window (rows of the graph's RowStore):
  ``xin`` (polarity, image feature, position), ``h = relu(S_a(xin))``, ``out`` and the image
  feature of the next map ``img``; a new event only adds rows (its in-edges come from older
  events), expiry removes rows and the in-edges they fed, and the events whose full list lost a
  source are searched again (``GraphDelta.researched``: their in-edge sets change, sources may
  be added) and handled like rows that lost edges (rows recomputed, the stage-1 counts of
  their old edges removed and of their new ones added);
* stages 1..4 live on voxels (dense arrays indexed by DAGr's voxel id vx + nx vy + nx ny vt,
  runtime/graph/voxel_pooling.py; ``alive`` marks non-empty ones, so alive ids in increasing order are the
  batch's node order): pooled input ``x``, whole-pixel position ``pos``, ``xin``, ``h``, ``out``,
  the pooled image stamp, and the level's edges (unique voxel pairs; stage 1 keeps a count of
  the stage-0 edges behind each pair).

Voxels (DAGr, float32): an event is in t voxel vt = 1 iff it is the window's newest (t/T = 1.0),
so each update with newer events moves the previous newest events to vt = 0 (re-keying their
stage-1 edges and recomputing both voxels); a pooled node is in t voxel 1 iff its members are.
The pooled position of a touched voxel is recomputed from its members exactly as the batch does
(float32 sum of the members' (x/W, y/H) in batch order, then floor((mean + 1e-5) / (1/W))). Not
modelled: the batch's float32 mean t/T of a vt = 0 node rounding up to 1.0 (which would put it
in t voxel 1); a search over clusters of up to 5000 events within 100 us of the newest found no
case (the mean stays <= 1 - 2^-24), see docs/config.md. ``window_us`` must not exceed the
model's ``time_window_us`` (t/T in (0, 1]).

Update rule of one stage with inputs changed on rows X, positions changed on P and in-edge sets
changed on E (both the edge's existence and its attribute count):
    rows of S_a to recompute  R_a = X | P | E | out(X | P)
    rows of S_b to recompute  R_b = H | P | X | E | out(H | P),  H = rows of R_a whose h changed
and only the rows of R_b whose output changed are handed to the pooling. A recomputed row is
computed from scratch from its (cached) neighbours, exactly as the batch does; a row whose
inputs did not change is never touched. Pooling recomputes only voxels whose members changed;
a max-pooled voxel losing (or lowering) a member that does not attain its maximum in any
channel is updated by ``max(old, new members)`` without visiting the other members.

Lazy mode (``lazy=True``): ``update`` brings stage 0 and the stage-1 structure up to date and
records the voxels touched and the level-1 edge destinations changed; stages 1..4 are computed
at the next read (``stage(i >= 1)``, ``stage_hidden``, ``output``, ``flush``) for the union of
what the pending updates changed, against the snapshot taken at the first of them. Recomputed
rows are computed from scratch, so every read equals the eager runtime bit for bit.

Pipelined mode (``pipeline=True``, eager only): when the graph kernels have more than one
thread, pool 1's second half (the pooled features and positions of the touched voxels) and
stages 1..4 of an update run on a worker thread (runtime/core/threads.py ``run_beside``: it
holds one core while it runs) and ``update`` returns after pool 1's structure (level-1 edges,
member counts). The next update's search, row insertion and stage 0 run beside the worker, and
it waits for it before its own pool 1 (which writes what the worker reads), meanwhile taking
chunks of the worker's kernels; the worker, once done, takes chunks of the caller's
(``threads.run_each``: the lanes share their cores). What the worker reads of the event rows
does not change under it: rows are only appended (beside the rows it reads), stage 0's new
outputs of old rows are held back until it is done, and a move of the rows keeps the worker's,
from its update's first expired event on, where they were
(``IncrementalEventGraph.update(keep_from=)``, ``RowStore.reserve``). Every read (``stage``,
``stage_hidden``, ``output``, ``flush``, ``set_frame``) waits first. So the bits are those of
the eager runtime (tests/test_exact_any_threads.py, with the worker held back as long as it can
be). An update's ``UpdateStats`` hold its stage 0 and pool 1 at once and its stages 1..4 once
they are waited for (by the next update, a read, ``flush``, ``wait``), so read them after
that. In lazy mode, stages 1..4 that a read computes are reported by the next ``update`` or
``flush``; in every mode the reports add up to ``macs``.

Bookkeeping (CSR construction, voxel-pair counts, max pooling, members by voxel) runs in the
numba kernels of runtime/incremental/update_kernels.py.

Image features (policy ``insertion``, DAGr's asynchronous mode): an event samples the fusion
maps of the latest frame when it is inserted (its *stamp*); a pooled node uses the frame of its
newest member (the maximum stamp of its members). When a frame arrives nothing is recomputed;
with one frame in the window this is exactly the batch runtime. Policy ``refresh`` re-stamps
every live event with the new frame (a from-scratch recompute per frame), which is exactly
``GraphNetwork.run`` with the latest maps at every instant. docs/async.md discusses both.

Spline convolutions run through one kernel (runtime/graph/message_kernels.py): per output row, the root
product and one C_in x C_out matrix-vector product per in-edge with W(dx, dy) from the LUT (mode
"lut") or, in mode "kernel", from W(dx, dy) = sum_k B_k W_k computed once per offset and cached.

Work accounting (MACs, one multiply-add = 1): per spline conv, ``root`` = rows x C_in x C_out,
``msg`` = edges x C_in x C_out (the self edge of stage 0 included), ``lutbuild`` = 4 x C_in x
C_out per newly cached offset (kernel mode); ``skip`` = rows x C_in x C_out. Zero inputs are
skipped by the kernel but still counted. Pooling, sampling, bias and ReLU count 0.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from concurrent.futures import Future
from contextlib import nullcontext
from dataclasses import dataclass, field

import numpy as np

from eventad.runtime.core import threads
from eventad.runtime.core.errors import InputError
from eventad.runtime.core.progress import StageTimer
from eventad.runtime.graph.message_kernels import csr_messages as _csr_messages
from eventad.runtime.graph.message_kernels import linear_rows as _linear_rows
from eventad.runtime.graph.network import GraphNetwork, GraphOutput, GraphState, SplineWeights
from eventad.runtime.graph.sampling import channel_last, normalised_positions, sample_nodes_hwc
from eventad.runtime.graph.spline import edge_attributes, lut_index, spline_basis
from eventad.runtime.graph.voxel_pooling import (
    POS_EPS,
    grid_ids,
    pixel_scale,
    pooled_positions,
    scatter_mean_f32,
    voxel_counts,
    voxel_size,
)
from eventad.runtime.incremental import update_kernels as _ik
from eventad.runtime.incremental.event_graph import IncrementalEventGraph

FRAME_POLICIES = ("insertion", "refresh")
NO_FRAME = -1  # stamp of events inserted before any frame: image features are zero


@dataclass
class MacCounter:
    """Multiply-accumulates by key ``stage.part.kind`` (root, msg, lutbuild) or ``stage.skip``."""

    counts: dict[str, int] = field(default_factory=dict)

    def add(self, key: str, n: int) -> None:
        if n:
            self.counts[key] = self.counts.get(key, 0) + int(n)

    def add_all(self, other: MacCounter) -> None:
        """Add every count of ``other``."""
        for key, n in other.counts.items():
            self.add(key, n)

    def total(self) -> int:
        return int(sum(self.counts.values()))

    def per_stage(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for k, v in self.counts.items():
            s = k.split(".")[0]
            out[s] = out.get(s, 0) + v
        return out

    def copy(self) -> MacCounter:
        return MacCounter(dict(self.counts))

    def minus(self, other: MacCounter) -> MacCounter:
        keys = set(self.counts) | set(other.counts)
        return MacCounter(
            {
                k: self.counts.get(k, 0) - other.counts.get(k, 0)
                for k in keys
                if self.counts.get(k, 0) != other.counts.get(k, 0)
            }
        )


@dataclass
class UpdateStats:
    """One micro-batch: sizes, rows recomputed per stage and MACs performed."""

    inserted: int
    expired: int
    dropped_late: int
    rows: dict[str, int]
    macs: MacCounter

    def as_dict(self) -> dict:
        return {
            "inserted": self.inserted,
            "expired": self.expired,
            "dropped_late": self.dropped_late,
            "rows": dict(self.rows),
            "macs": self.macs.total(),
            "macs_per_stage": self.macs.per_stage(),
        }


#: MiB of W(dx, dy) matrices cached per kernel-mode spline conv (`IncrementalGNN`)
DEFAULT_OFFSET_CACHE_MB = 16.0


class _Conv:
    """One folded spline conv: per-offset weight matrices W(dx, dy) and its MAC key prefix.

    Mode "lut": the bundle's table. Mode "kernel": W(dx, dy) = sum_k B_k(e(dx, dy)) W_k is
    computed the first time an offset occurs and cached (at most ``cache_bytes``; when full,
    the least recently used offsets the current request does not use give their entries to
    the missing ones), so a message costs C_in x C_out as with a LUT.
    """

    def __init__(
        self,
        w: SplineWeights,
        key: str,
        width: int,
        height: int,
        cache_bytes: int = int(DEFAULT_OFFSET_CACHE_MB * (1 << 20)),
    ) -> None:
        self.w = w
        self.key = key
        self.width = width
        self.height = height
        self.c_in, self.c_out = w.root.shape
        self.kernel = w.mode != "lut"
        self.side = 2 * w.radius + 1
        self.bias = np.asarray(w.bias, np.float32)
        self.seconds = 0.0  # time spent in the kernel (for achieved MAC rates)
        root = np.asarray(w.root, np.float32)[None]
        if self.kernel:  # entry 0 is the root weight, then cached offsets
            self.slot = np.full(self.side * self.side, -1, np.int64)
            self._seen = np.zeros(self.slot.size, np.bool_)  # `missing_keys` scratch
            self.cache = np.zeros((16, self.c_in, self.c_out), np.float32)
            self.cache[0] = root[0]
            self.n_cached = 1
            self.max_entries = max(16, cache_bytes // (4 * self.c_in * self.c_out))
            # per entry: its LUT key (-1: the root weight, or free) and the request that last
            # used it (least recently used entries are reused first when the cache is full)
            self.entry_key = np.full(self.max_entries, -1, np.int64)
            self.last_use = np.zeros(self.max_entries, np.int64)
            self.requests = 0
            self.kernel64 = w.table.astype(np.float64)
        else:  # the bundle's LUT with the root weight appended
            self.table = np.ascontiguousarray(np.concatenate([w.table, root]), np.float32)
            self.root_index = self.table.shape[0] - 1
        # key of the root term in an extended CSR: the LUT row itself, or ROOT_KEY (kernel mode)
        self.root_key = _ik.ROOT_KEY if self.kernel else self.root_index

    def nbytes(self) -> int:
        if not self.kernel:
            return 0
        return int(
            self.cache.nbytes + self.slot.nbytes + self.entry_key.nbytes + self.last_use.nbytes
        )

    def max_nbytes(self) -> int:
        """Largest ``nbytes`` the offset cache can reach."""
        if not self.kernel:
            return 0
        per_entry = self.c_in * self.c_out * 4 + self.entry_key.itemsize + self.last_use.itemsize
        return int(self.max_entries * per_entry + self.slot.nbytes)

    def weights(self, dx: np.ndarray, dy: np.ndarray, macs: MacCounter):
        """(index [E], table [T, C_in, C_out]) with table[index[e]] = W(dx_e, dy_e)."""
        return self.weights_of_keys(lut_index(dx, dy, self.w.radius), macs)

    def weights_of_keys(self, key: np.ndarray, macs: MacCounter):
        """(index [E], table) for LUT keys ``key`` [E] (``lut_index``; ``root_key``: the root
        weight), building the kernel-mode offsets not cached yet."""
        if not self.kernel:  # the keys are the LUT's rows
            return key, self.table
        key = np.ascontiguousarray(key, np.int64)
        missing = _ik.missing_keys(key, self.slot, self._seen)
        self.requests += 1
        if missing.size:
            entries = np.arange(self.n_cached, self.n_cached + missing.size)
            if self.n_cached + missing.size > self.max_entries:
                wanted = np.unique(key[key >= 0])
                if 1 + wanted.size > self.max_entries:  # more offsets than the cache holds
                    return self._one_off(key, key < 0, wanted, macs)
                entries = self._evict(wanted, missing.size)
            need = max(self.n_cached, int(entries[-1]) + 1)  # <= max_entries
            if need > self.cache.shape[0]:
                cap = self.cache.shape[0]
                while cap < need:
                    cap *= 2
                cap = min(cap, self.max_entries)
                grown = np.empty((cap, self.c_in, self.c_out), np.float32)  # written before read
                grown[: self.n_cached] = self.cache[: self.n_cached]
                self.cache = grown
            self._build(missing, self.cache, macs, entries)
            self.slot[missing] = entries
            self.entry_key[entries] = missing
            self.n_cached = need
        index = _ik.cached_slots(key, self.slot)
        self.last_use[index] = self.requests
        return index, self.cache  # entry 0: the root weight

    def _evict(self, wanted: np.ndarray, n_missing: int) -> np.ndarray:
        """Entries for ``n_missing`` offsets in a full cache: the entries never used, then the
        least recently used of those this request does not use (``wanted``: its offsets,
        sorted), which stop being cached; the entries it uses keep their matrices."""
        spare = np.arange(self.n_cached, self.max_entries)
        used = np.zeros(self.n_cached, np.bool_)
        used[0] = True  # the root weight
        used[self.slot[wanted[self.slot[wanted] >= 0]]] = True
        candidates = np.flatnonzero(~used)
        order = np.argsort(self.last_use[candidates], kind="stable")  # oldest first
        victims = np.sort(candidates[order[: n_missing - spare.size]])
        self.slot[self.entry_key[victims]] = -1
        self.entry_key[victims] = -1
        return np.concatenate([victims, spare])

    def _build(
        self, offsets: np.ndarray, out: np.ndarray, macs: MacCounter, rows: np.ndarray | None = None
    ) -> None:
        """W(dx, dy) of the LUT keys ``offsets`` into ``out[rows]`` (default: rows 0..n-1 of
        ``out`` [>= n, C_in, C_out])."""
        n = offsets.size
        rows = np.arange(n, dtype=np.int64) if rows is None else rows.astype(np.int64, copy=False)
        if rows.size != n or (n and (rows.min() < 0 or rows.max() >= out.shape[0])):
            raise ValueError(f"rows {rows} for {n} offsets into {out.shape[0]}")  # no bound checks
        r = self.w.radius
        mdx, mdy = offsets // self.side - r, offsets % self.side - r
        index, weight = spline_basis(
            edge_attributes(mdx, mdy, self.width, self.height, self.w.max_offset),
            self.w.kernel_size,
        )
        # W = sum_j B_j W_k(j) per offset, float64 in a fixed order (bit-equal to the einsum
        # it replaces, and independent of which offsets are built together)
        if n >= 64 and threads.lanes_share():  # in chunks either lane may take
            bounds = np.linspace(0, n, min(n, 4 * threads.get_graph_threads()) + 1).astype(np.int64)

            def chunk(c: int) -> None:
                lo, hi = bounds[c], bounds[c + 1]
                _ik.basis_weights(index[lo:hi], weight[lo:hi], self.kernel64, out, rows[lo:hi])

            threads.run_each(chunk, bounds.size - 1)
        else:
            build = _ik.basis_weights
            if n >= 512 and threads.apply() > 1:  # offsets independent: same bits
                build = _ik.basis_weights_parallel
            build(index, weight, self.kernel64, out, rows)
        macs.add(f"{self.key}.lutbuild", n * 4 * self.c_in * self.c_out)

    def _one_off(
        self, key: np.ndarray, is_root: np.ndarray, wanted: np.ndarray, macs: MacCounter
    ) -> tuple[np.ndarray, np.ndarray]:
        """(index, table) of a request with more distinct offsets (``wanted``, sorted) than the
        cache holds: a table of this request only (entry 0 the root weight, then ``wanted``),
        cached offsets copied, the others built; the cache is left as it was."""
        table = np.empty((1 + wanted.size, self.c_in, self.c_out), np.float32)
        table[0] = self.cache[0]
        cached = self.slot[wanted] >= 0
        table[1:][cached] = self.cache[self.slot[wanted[cached]]]
        built = np.empty((int((~cached).sum()), self.c_in, self.c_out), np.float32)
        self._build(wanted[~cached], built, macs)
        table[1:][~cached] = built
        widx = np.zeros(key.size, np.int64)
        widx[~is_root] = 1 + np.searchsorted(wanted, key[~is_root])
        return widx, table

    def apply_ext(
        self,
        feats: np.ndarray,
        src_ext: np.ndarray,
        key_ext: np.ndarray,
        ptr_ext: np.ndarray,
        n_msg: int,
        macs: MacCounter,
    ) -> np.ndarray:
        """S(feats) on the rows of an extended CSR (runtime/incremental/update_kernels.py: each row's
        root term first, key ``root_key``, then its ``n_msg`` messages in all); float32
        [R, C_out]."""
        n = ptr_ext.size - 1
        widx, table = self.weights_of_keys(key_ext, macs)
        macs.add(f"{self.key}.root", n * self.c_in * self.c_out)
        macs.add(f"{self.key}.msg", n_msg * self.c_in * self.c_out)
        out = np.empty((n, self.c_out), np.float32)
        out[:] = self.bias
        feats = np.ascontiguousarray(feats)
        t0 = time.perf_counter()
        _csr_messages(feats, src_ext, widx, ptr_ext, table, out)
        self.seconds += time.perf_counter() - t0
        return out


class _PooledLevel:
    """Dense per-voxel state of stage l >= 1 (nodes = non-empty voxels of the previous pool)."""

    def __init__(self, m: int, c_x: int, c_out: int) -> None:
        self.m = m
        self.alive = np.zeros(m, bool)
        self.pos = np.zeros((m, 2), np.int64)
        self.stamp = np.full(m, NO_FRAME, np.int64)
        self.count = np.zeros(m, np.int64)
        self.nxy = m // 2  # voxel ids >= nxy are the t/T = 1.0 voxels
        self.x = np.zeros((m, c_x), np.float32)
        self.xin = np.zeros((m, c_x + 2), np.float32)
        self.h = np.zeros((m, c_out), np.float32)
        self.out = np.zeros((m, c_out), np.float32)
        self.set_keys(np.zeros(0, np.int64))  # sorted unique src * m + dst
        self.img: np.ndarray | None = None  # [m, C_img_next] image feature for the next pool
        self.cluster = np.full(m, -1, np.int64)  # voxel of the next pool (alive nodes)
        # snapshot taken when this level's structure is updated (read by the stage update)
        self.was_alive = np.zeros(m, bool)
        self.pos_before = np.zeros((m, 2), np.int64)
        self.stamp_before = np.full(m, NO_FRAME, np.int64)
        self.stamp_changed = np.zeros(0, np.int64)

    def snapshot(self) -> np.ndarray:
        """Remember alive/pos/stamps before a structure update; returns the stamps before it."""
        self.was_alive = self.alive.copy()
        self.pos_before = self.pos.copy()
        self.stamp_before = self.stamp.copy()
        return self.stamp_before

    def set_keys(self, keys: np.ndarray) -> None:
        """The level's edges: sorted unique keys src m + dst (so sorted by source), and the same
        edges sorted by destination, with each voxel's segment in both orders."""
        self.keys = keys
        self.src = keys // self.m
        self.dst = keys % self.m
        order = _ik.stable_order(self.dst, self.m)  # np.argsort(dst, kind="stable")
        self.src_by_dst = self.src[order]  # the same edges' sources sorted by destination
        self.src_ptr = _segment_starts(self.src, self.m)  # voxel v's out-edges in src / dst
        self.dst_ptr = _segment_starts(self.dst, self.m)  # its in-edges in src_by_dst

    def out_of(self, nodes: np.ndarray) -> np.ndarray:
        """Destinations of edges leaving ``nodes`` (sorted, unique)."""
        if nodes.size == 0 or self.src.size == 0:
            return np.zeros(0, np.int64)
        return _ik.out_of_segments(
            nodes.astype(np.int64, copy=False), self.src_ptr, self.dst, self.m
        )


@dataclass
class _Pool1Work:
    """What pool 1's second half (`IncrementalGNN._pool1_features`) reads of one update: the
    voxels touched, the level's alive flags before it, the seq ranges expired [e0, e1),
    inserted [n0, n1) and moved to t voxel 0 [mv0, mv1), the expired events' voxels and the
    moved events' old ones, the stage-0 rows whose output changed (and the old outputs of the
    old ones), the live range [lo, hi), the store's base and its columns, all as of the update."""

    touched: np.ndarray
    alive_before: np.ndarray
    e0: int
    e1: int
    n0: int
    n1: int
    mv0: int
    mv1: int
    exp_v: np.ndarray
    mv_old: np.ndarray
    changed0: np.ndarray
    old_changed: np.ndarray
    old_z: np.ndarray
    lo: int
    hi: int
    base: int
    cols: dict[str, np.ndarray]


def _segment_starts(ids: np.ndarray, m: int) -> np.ndarray:
    """int64 [m + 1]: where each value 0..m-1's run starts in the sorted ``ids``, then ids.size."""
    starts = np.zeros(m + 1, np.int64)
    np.cumsum(np.bincount(ids, minlength=m), out=starts[1:])
    return starts


def _voxel(pos_norm: np.ndarray, vt: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """DAGr voxel id (runtime/graph/voxel_pooling.py ``grid_ids``) of float32 (x/W, y/H) [N, 2] in t voxel vt.

    vt = 1 for the window's newest events (t/T = 1.0) and the pooled nodes that hold them, else 0
    (the pooled mean t of a vt = 0 node is < 1; see the module docstring for the one exception).
    """
    pos3 = np.concatenate([pos_norm[:, :2], np.asarray(vt, np.float32)[:, None]], axis=1)
    return grid_ids(pos3, None, grid)


def _level_size(grid: tuple[int, int]) -> int:
    """Voxels of one pooled level: n_x n_y (n_t + 1) (the t/T = 1.0 voxels included)."""
    nx, ny, nt = voxel_counts(grid).tolist()
    return nx * ny * (nt + 1)


def _pooled_q(
    values: np.ndarray, index: np.ndarray, counts: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Whole-pixel pooled positions int64 [K, 2] of K voxels from their members' float32
    (x/W, y/H) ``values`` [N, 2] in batch order (``index``: voxel slot 0..K-1 of each member)."""
    mean = scatter_mean_f32(values, index, counts)
    wh = pixel_scale(width, height)
    return np.floor_divide(mean + POS_EPS, wh).astype(np.int64)


def _union(*arrays: np.ndarray) -> np.ndarray:
    """Sorted union of integer arrays (int64)."""
    parts = [a for a in arrays if a.size]
    if not parts:
        return np.zeros(0, np.int64)
    a = np.sort(np.concatenate(parts).astype(np.int64, copy=False))
    keep = np.empty(a.size, bool)
    keep[0] = True
    np.not_equal(a[1:], a[:-1], out=keep[1:])
    return a[keep]


def _union_ids(
    size: int, *arrays: np.ndarray, offset: int = 0, ranges: Sequence[tuple[int, int]] = ()
) -> np.ndarray:
    """`_union` of integer arrays with values in [0, size) and of the ranges [a, b) (given
    with ``offset`` added, as the result is): a flag per value instead of a sort, O(N + size)."""
    flag = np.zeros(size, bool)
    for a in arrays:
        flag[a] = True
    for a, b in ranges:
        flag[a - offset : b - offset] = True
    out = np.flatnonzero(flag)
    return out + offset if offset else out


def _with_new(old: np.ndarray, n0: int, n1: int) -> np.ndarray:
    """Sorted union of ``old`` (sorted, unique, < n0) and the new rows n0..n1-1."""
    new = np.arange(n0, n1, dtype=np.int64)
    if old.size and old[-1] >= n0:  # not expected (old rows only); the general union
        return _union(old, new)
    return np.concatenate([old.astype(np.int64, copy=False), new])


def _segment_max(members, mv, z_a, z_b, stamp, x, x_stamp, against_current: bool) -> None:
    """`incremental_kernels.segment_max`, in parallel over voxels for large inputs (same bits)."""
    if members.size >= _ik.PARALLEL_MIN_ROWS and threads.apply() > 1:
        _ik.segment_max_parallel(members, mv, z_a, z_b, stamp, x, x_stamp, against_current)
    else:
        _ik.segment_max(members, mv, z_a, z_b, stamp, x, x_stamp, against_current)


def _rows_changed(new: np.ndarray, old: np.ndarray) -> np.ndarray:
    return np.any(new != old, axis=1) if new.shape[0] else np.zeros(0, bool)


#: the parts of an update an `IncrementalGNN.timer` sees: neighbour search and expiry, image
#: sampling and voxel ids of the new events, conv1 (CSR, skip, ReLU, its kernels), pool 1's
#: structure (level-1 edges, member counts) and its features (pooled inputs and positions),
#: layers 2..5 with pooling 2..4 (also in flush), and the wait for the worker (pipelined mode:
#: pool 1's features and layers 2..5 run on it, beside the next update)
UPDATE_PARTS = (
    "graph_build",
    "insert_rows",
    "stage0",
    "pool1",
    "pool1_features",
    "stages1_4",
    "stages1_4_wait",
)


class IncrementalGNN:
    """The five graph stages of a bundle over a sliding window, updated per micro-batch.

    ``update(events, t_now)`` inserts a time-sorted micro-batch (EVENT_DTYPE) and expires
    events with ``t <= t_now - window_us``; ``set_frame(maps)`` makes the 5 fusion maps of a
    new RGB frame current. ``stage(i)`` returns stage i's nodes in batch order. ``tiles``: the
    neighbour search's column tiles (runtime/graph/tiled_search.py; any count gives the same
    bits, as does any thread count). ``pipeline``: pool 1's features and stages 1..4 of an
    update run beside the next update on a worker thread (module docstring; same bits, eager
    mode only; with one graph thread it runs as the eager runtime). ``offset_cache_mb``: the
    W(dx, dy) cache of each kernel-mode spline conv, MiB (least recently used offsets are
    rebuilt first; values do not depend on it, only how many offsets are built).
    """

    def __init__(
        self,
        net: GraphNetwork,
        window_us: int,
        frame_policy: str = "insertion",
        capacity: int = 4096,
        lazy: bool = False,
        tiles: int | None = None,
        pipeline: bool = False,
        offset_cache_mb: float = DEFAULT_OFFSET_CACHE_MB,
    ) -> None:
        if not 0 < offset_cache_mb < math.inf:
            raise InputError(
                "offset_cache_mb", "", expected="a finite size > 0 (MiB)", got=repr(offset_cache_mb)
            )
        if frame_policy not in FRAME_POLICIES:
            raise InputError(
                "frame_policy", "", expected=" or ".join(FRAME_POLICIES), got=repr(frame_policy)
            )
        t_window = int(getattr(net, "time_window_us", 1_000_000))
        if not 0 < int(window_us) <= t_window:
            raise InputError(
                "window_us",
                "the async window must fit the positions' time normalisation (t/T in (0, 1])",
                expected=f"1..{t_window} us",
                got=int(window_us),
            )
        int8 = [
            f"{st.name}.{part}"
            for st in net.stages
            for part, w in (("conv_a", st.conv_a), ("conv_b", st.conv_b))
            if not isinstance(w, SplineWeights)
        ]
        if int8:
            raise InputError(
                "bundle",
                "the asynchronous runtime runs float32 graph layers; this bundle's graph "
                f"layers {', '.join(int8[:3])}{' ...' if len(int8) > 3 else ''} are int8",
                field="graph.precision",
                expected="a float32 graph (an `eventad export` bundle)",
                hint="run an int8 bundle with --mode batch",
            )
        if pipeline and lazy:
            raise InputError(
                "pipeline",
                "the pipelined runtime computes stages 1..4 after every update; lazy mode "
                "computes them at the next read",
                expected="pipeline=False with lazy=True",
                got="pipeline=True, lazy=True",
            )
        self.net = net
        self.pipeline = bool(pipeline)
        # stages 1..4 of the last update on the worker thread (pipelined mode) and that update's
        # stats (completed when they are waited for); lazy stages 1..4 computed by reads and
        # not reported yet
        self._background: tuple[Future, UpdateStats] | None = None
        self._worker_reads_from: int | None = None  # seq: the running worker's first row
        # stage 0's outputs of old rows (rows, values) computed while the worker runs
        self._deferred_out: tuple[np.ndarray, np.ndarray] | None = None
        self._unreported: tuple[dict[str, int], MacCounter] = ({}, MacCounter())
        self.window_us = int(window_us)
        self.frame_policy = frame_policy
        self.capacity = capacity
        self.lazy = bool(lazy)
        self.tiles = tiles  # column tiles of the neighbour search (None: the graph's default)
        p = net.params
        self.width, self.height = p.width, p.height
        cache_bytes = int(offset_cache_mb * (1 << 20))
        self.convs = [
            (
                _Conv(st.conv_a, f"{st.name}.conv_a", p.width, p.height, cache_bytes),
                _Conv(st.conv_b, f"{st.name}.conv_b", p.width, p.height, cache_bytes),
            )
            for st in net.stages
        ]
        self.macs = MacCounter()
        # optional per-part wall time of update/flush (benchmarks: eventad bench async);
        # parts: UPDATE_PARTS
        self.timer: StageTimer | None = None
        self.frames: dict[int, list[np.ndarray]] = {}
        self.frame_index = NO_FRAME
        self._reset()

    # ------------------------------------------------------------------ state
    def _reset(self) -> None:
        self._wait_stages()
        net = self.net
        self.graph = IncrementalEventGraph(net.params, self.window_us, self.capacity, self.tiles)
        st0 = net.stages[0]
        ca, cb = self.convs[0]
        c_in0, c_out0 = st0.skip_weight.shape
        self.img_channels = [c_in0 - 3] + [
            st.skip_weight.shape[0] - 2 - net.stages[i].skip_weight.shape[1]
            for i, st in enumerate(net.stages[1:])
        ]
        s = self.graph.store
        s.add("stamp", (), np.int64, fill=NO_FRAME)
        s.add("xin", (c_in0,), np.float32)
        s.add("h", (c_out0,), np.float32)
        s.add("out", (c_out0,), np.float32)
        if len(net.stages) > 1:
            s.add("img", (self.img_channels[1],), np.float32)
            s.add("vox", (), np.int64)
        self.levels: list[_PooledLevel] = []
        for i in range(1, len(net.stages)):
            m = _level_size(net.stages[i - 1].pool_grid)
            c_prev = net.stages[i - 1].skip_weight.shape[1]
            c_out = net.stages[i].skip_weight.shape[1]
            lvl = _PooledLevel(m, c_prev + self.img_channels[i], c_out)
            if i + 1 < len(net.stages):
                lvl.img = np.zeros((m, self.img_channels[i + 1]), np.float32)
            self.levels.append(lvl)
        self.t_newest: int | None = None  # t of the window's newest event (t/T = 1.0)
        # lazy mode: (voxels touched, level-1 edge destinations changed) since the last
        # computation of stages 1..4; None when they are up to date
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        # level-0 edges per voxel pair (src voxel, dst voxel), stored per destination voxel and
        # source offset (runtime/incremental/update_kernels.py pair_slots): [m1 x NB] int32
        m1 = self.levels[0].m if self.levels else 0
        self._pair_geom = (m1, 1, 1, 0, 0)
        self._vox_cols = np.zeros((3, 0), np.int64)
        n_slots = 0
        if self.levels:
            grid = st0.pool_grid
            nx, ny, _ = voxel_counts(grid).tolist()
            size = voxel_size(grid)
            r = int(net.params.radius_px)
            # events at most r px apart: voxel columns at most ceil(r / voxel px) + 1 apart
            ax = int(np.ceil(r / (float(size[0]) * self.width))) + 1
            ay = int(np.ceil(r / (float(size[1]) * self.height))) + 1
            self._pair_geom = (m1, nx, nx * ny, ax, ay)
            self._vox_cols = _ik.voxel_columns(m1, nx, nx * ny)
            n_slots = m1 * (2 * ax + 1) * (2 * ay + 1) * (m1 // (nx * ny))
        self.edge_count1 = np.zeros(n_slots, np.int32)

    def set_frame(self, maps: Sequence[np.ndarray]) -> int:
        """Make the fusion maps [C_l, h_l, w_l] (5) of a new frame current; returns its index."""
        if len(maps) != len(self.net.stages):
            raise InputError(
                "maps", "", expected=f"{len(self.net.stages)} fusion maps", got=len(maps)
            )
        self._wait_stages()
        self.frame_index += 1
        # channel-last [h, w, C] (runtime/graph/sampling.py): a node's corner reads are contiguous
        self.frames[self.frame_index] = [channel_last(m) for m in maps]
        if self.frame_policy == "refresh" and self.graph.num_live:
            events = self.graph.window_events()
            t_now = self.graph.t_now
            self._reset()
            self.update(events, t_now)
        self._drop_old_frames()
        return self.frame_index

    def _drop_old_frames(self) -> None:
        g = self.graph
        oldest = int(g.col("stamp", g.lo, g.lo + 1)[0]) if g.num_live else self.frame_index
        for k in [k for k in self.frames if k < min(oldest, self.frame_index)]:
            del self.frames[k]

    def _sample(
        self,
        level_map: int,
        pos_norm: np.ndarray,
        stamps: np.ndarray | int,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """Image feature of map ``level_map`` at float32 positions [N, 2], per node's frame
        (``stamps`` [N], or one int for all); written into ``out`` [N, C] if given."""
        c = self.img_channels[level_map]
        n = pos_norm.shape[0]
        if np.ndim(stamps) == 0:  # one frame for every node: no masks
            s = int(stamps)
            if out is None:
                out = np.empty((n, c), np.float32)
            if s == NO_FRAME:
                out[:] = 0.0
                return out
            return sample_nodes_hwc(
                self.frames[s][level_map], pos_norm, self.width, self.height, out
            )
        if out is None:
            out = np.zeros((n, c), np.float32)
        else:
            out[:] = 0.0
        for s in np.unique(stamps).tolist():
            if s == NO_FRAME:
                continue
            m = stamps == s
            fmap = self.frames[s][level_map]
            out[m] = sample_nodes_hwc(fmap, pos_norm[m], self.width, self.height)
        return out

    # ------------------------------------------------------------------ update
    def update(self, events: np.ndarray, t_now: int | None = None) -> UpdateStats:
        """Insert a micro-batch, expire old events, bring every stage up to date.

        Lazy mode: stage 0 and the stage-1 structure (members, pooled inputs, positions,
        edges) are brought up to date; stages 1..4 wait for the next read (``flush``).
        Pipelined mode: stages 1..4 run on the worker; the returned stats get their rows and
        MACs when they are waited for (by the next update, a read or ``flush``)."""
        g = self.graph
        before = self.macs.copy()
        with self._part("graph_build"):  # a running worker reads rows from its update's e0 on
            delta = g.update(events, t_now, keep_from=self._worker_reads_from)
        e0, e1 = delta.expired
        n0, n1 = delta.inserted
        rows: dict[str, int] = {}
        with self._part("insert_rows"):
            self._insert_rows(n0, n1)
        re_seq, re_old = delta.researched, delta.old_nbr
        with self._part("stage0"):
            changed0, old_z0, lost = self._stage0(e0, e1, n0, n1, re_seq, rows)
        # the previous update's pool 1 features and stages 1..4 (pipelined): their MACs join
        # `macs`, not this update's; then stage 0's new outputs of old rows, which they read
        earlier = self._wait_stages()
        background = False
        if self.levels:
            with self._part("pool1"):
                touched, edge_dst, work = self._pool1(
                    e0, e1, n0, n1, changed0, old_z0, lost, re_seq, re_old
                )
            if self._pending is None:
                self._pending = (touched, edge_dst)
            else:
                self._pending = (
                    _union(self._pending[0], touched),
                    _union(self._pending[1], edge_dst),
                )
            background = self.pipeline and threads.apply() > 1
            if not background:
                if work is not None:
                    with self._part("pool1_features"):
                        self._pool1_features(work)
                if not self.lazy:
                    with self._part("stages1_4"):
                        self._compute_levels(self._take_pending(), rows, self.macs)
        self._drop_old_frames()  # before the worker reads the frames
        macs = self.macs.minus(before).minus(earlier)
        # lazy mode: stages 1..4 that a read computed since the last report (already in `before`)
        read_rows, read_macs = self._take_unreported()
        read_rows.update(rows)
        macs.add_all(read_macs)
        stats = UpdateStats(n1 - n0, e1 - e0, delta.dropped_late, read_rows, macs)
        if background:
            self._start_stages(stats, work)
        return stats

    def _write_deferred(self) -> None:
        """Stage 0's new outputs of old rows, held back while the worker read the old ones."""
        if self._deferred_out is not None:
            rows, values = self._deferred_out
            self._deferred_out = None
            self.graph.store.cols["out"][rows] = values

    def _take_unreported(self) -> tuple[dict[str, int], MacCounter]:
        """Rows and MACs of lazy stages 1..4 that a read computed since the last report;
        cleared."""
        out, self._unreported = self._unreported, ({}, MacCounter())
        return out

    def _take_pending(self) -> tuple[np.ndarray, np.ndarray]:
        pending, self._pending = self._pending, None
        return pending

    def _start_stages(self, stats: UpdateStats, pool1: _Pool1Work | None) -> None:
        """Pool 1's features (``pool1``) and stages 1..4 of what is pending on the worker
        thread, with their own rows and MACs, which join ``stats`` (the update's) when waited
        for."""
        pending, rows, macs = self._take_pending(), {}, MacCounter()

        def work() -> tuple[dict[str, int], MacCounter]:
            if pool1 is not None:
                with self._part("pool1_features"):
                    self._pool1_features(pool1)
            with self._part("stages1_4"):
                self._compute_levels(pending, rows, macs)
            return rows, macs

        self._background = (threads.run_beside(work), stats)
        # the rows it reads: the update's expired and live events (stages 1..4: levels only)
        self._worker_reads_from = None if pool1 is None else pool1.e0

    def _wait_stages(self) -> MacCounter:
        """Wait for the worker's stages 1..4 (pipelined mode); their rows and MACs join their
        update's stats and ``macs``. Returns those MACs (empty when none was running). The
        worker's errors raise here."""
        running, self._background = self._background, None
        self._worker_reads_from = None
        if running is None:
            return MacCounter()
        future, stats = running
        try:
            with self._part("stages1_4_wait"):
                done_rows, done_macs = threads.wait_beside(future)
        finally:  # the event rows are whole again, whether the worker finished or failed
            self._write_deferred()
        self.macs.add_all(done_macs)
        stats.macs.add_all(done_macs)
        stats.rows.update(done_rows)
        return done_macs

    @property
    def pending(self) -> bool:
        """Stages 1..4 are behind the events (lazy mode, updates since the last read)."""
        return self._pending is not None

    def flush(self) -> UpdateStats | None:
        """Bring stages 1..4 up to date (lazy mode; a no-op when nothing is pending).

        Exact: the pooled stages are recomputed for the union of what every pending update
        touched, against the state of their last computation, which is what one update with all
        those events would do. Returns the work done (``inserted`` = ``expired`` = 0; with what
        reads computed since the last update), or None. Pipelined mode: waits for the last
        update's stages 1..4, which complete that update's stats; returns None.
        """
        self._catch_up()
        rows, macs = self._take_unreported()
        return UpdateStats(0, 0, 0, rows, macs) if rows or macs.counts else None

    def wait(self) -> None:
        """Wait for the worker's stages 1..4 (pipelined mode; a no-op otherwise): afterwards every
        update's stats are complete and ``macs`` is whole. Lazy pending work stays pending."""
        self._wait_stages()

    def _catch_up(self) -> None:
        """Stages 1..4 up to date before a read: the worker waited for (pipelined), what is
        pending computed (lazy; its rows and MACs wait in ``_unreported``)."""
        self._wait_stages()
        if self._pending is None:
            return
        rows, macs = self._unreported
        done = MacCounter()
        with self._part("stages1_4"):
            self._compute_levels(self._take_pending(), rows, done)
        self.macs.add_all(done)
        macs.add_all(done)

    def _part(self, name: str):
        """``self.timer.part(name)``, or a no-op context without a timer."""
        return nullcontext() if self.timer is None else self.timer.part(name)

    def _compute_levels(
        self, pending: tuple[np.ndarray, np.ndarray], rows: dict[str, int], macs: MacCounter
    ) -> None:
        """Stages 1..4 for the voxels touched (and level-1 edge sets changed) since the last
        computation (``pending``, taken from ``_pending``); MACs counted in ``macs``."""
        touched, edge_dst = pending
        lvl0 = self.levels[0]
        lvl0.stamp_changed = touched[lvl0.stamp[touched] != lvl0.stamp_before[touched]]
        for li, lvl in enumerate(self.levels):
            name = self.net.stages[li + 1].name
            oc, died, moved, new_alive = self._stage_pooled(
                li + 1, lvl, touched, edge_dst, rows, name, macs
            )
            if li + 1 < len(self.levels):
                touched, edge_dst = self._pool_next(
                    li + 1, lvl, self.levels[li + 1], oc, died, moved, new_alive
                )

    def _insert_rows(self, n0: int, n1: int) -> None:
        if n1 == n0:
            return
        g = self.graph
        cols = g.store.cols
        r = slice(n0 - g.store.base, n1 - g.store.base)
        pos_norm = normalised_positions(cols["x"][r], cols["y"][r], self.width, self.height)
        cols["stamp"][r] = self.frame_index
        xin = cols["xin"][r]  # [polarity, image feature (map 0), position]
        c0 = self.img_channels[0]
        xin[:, 0] = cols["p"][r]
        self._sample(0, pos_norm, self.frame_index, xin[:, 1 : 1 + c0])
        xin[:, 1 + c0 :] = pos_norm
        if self.levels:
            self._sample(1, pos_norm, self.frame_index, cols["img"][r])
            vt = cols["t"][r] == int(cols["t"][n1 - 1 - g.store.base])  # the newest: t/T = 1
            cols["vox"][r] = _voxel(pos_norm, vt, self.net.stages[0].pool_grid)

    def _conv0(
        self, conv: _Conv, rows_seq: np.ndarray, feat: str, prev: tuple | None = None
    ) -> tuple[np.ndarray, tuple]:
        """S(feat) on stage-0 rows: self edge + live in-edges; (float32 [R, C_out], the CSR).

        ``prev``: the CSR returned by an earlier call in the same graph state; rows it covers
        reuse their segments (`stage0_csr_reuse`; the same CSR as a fresh `stage0_csr`)."""
        g = self.graph
        cols = g.store.cols
        r = conv.w.radius
        args = (cols["nbr"], cols["x"], cols["y"], g.lo, g.store.base, r, conv.root_key)
        if prev is not None and prev[0] == r:
            _, p_rows, p_src, p_key, p_ptr, p_msg, p_root = prev
            if p_root == conv.root_key and np.array_equal(p_rows, rows_seq):
                src, key, ptr, n_msg = p_src, p_key, p_ptr, p_msg  # the same rows: as is
            else:
                src, key, ptr, n_msg = _ik.stage0_csr_reuse(
                    rows_seq, p_rows, p_src, p_key, p_ptr, *args
                )
        elif rows_seq.size >= _ik.PARALLEL_MIN_ROWS and threads.apply() > 1:
            src, key, ptr, n_msg = _ik.stage0_csr_parallel(rows_seq, *args)
        else:
            src, key, ptr, n_msg = _ik.stage0_csr(rows_seq, *args)
        csr = (r, rows_seq, src, key, ptr, n_msg, conv.root_key)
        return conv.apply_ext(cols[feat], src, key, ptr, int(n_msg), self.macs), csr

    def _stage0(
        self, e0: int, e1: int, n0: int, n1: int, researched: np.ndarray, rows: dict[str, int]
    ):
        """Stage 0 on the events. Returns (rows whose output changed, their old pool input,
        rows whose in-edges changed: lost a source to expiry or searched again)."""
        g = self.graph
        cols = g.store.cols
        b = g.store.base
        st = self.net.stages[0]
        ca, cb = self.convs[0]
        lost = _union(self._lost_in_edges(e0, e1), researched)
        # row sets are sorted: their old rows (< n0) come first, then every new row n0..n1-1
        ra = _with_new(lost, n0, n1)
        new_rows = slice(n0 - b, n1 - b)
        csr_a = None
        if ra.size:
            h_new, csr_a = self._conv0(ca, ra, "xin")
            np.maximum(h_new, 0.0, out=h_new)  # in place: the same values as a new array
            na = int(np.searchsorted(ra, n0))
            old_a = ra[:na]
            ch = old_a[_rows_changed(h_new[:na], cols["h"][old_a - b])]
            cols["h"][old_a - b] = h_new[:na]
            cols["h"][new_rows] = h_new[na:]
            nb = g.out_neighbors(ch)
            rb = _with_new(_union(old_a, nb[nb < n0]), n0, n1)
        else:
            rb = ra
        rows[f"{st.name}.conv_a"] = int(ra.size)
        rows[f"{st.name}.conv_b"] = int(rb.size)
        if rb.size == 0:
            return rb, (rb, np.zeros((0, 0), np.float32)), lost
        rr = rb - b
        xin_all = cols["xin"]
        self.macs.add(f"{st.name}.skip", rr.size * xin_all.shape[1] * st.skip_weight.shape[1])
        out = self._conv0(cb, rb, "h", csr_a)[0]  # float32; relu(S_b(h) + skip) in place
        out += _linear_rows(xin_all, st.skip_weight, st.skip_bias, rr)
        np.maximum(out, 0.0, out=out)
        nb_old = int(np.searchsorted(rb, n0))
        old_b = rr[:nb_old]
        diff = np.ones(rb.size, bool)
        diff[:nb_old] = _rows_changed(out[:nb_old], cols["out"][old_b])
        changed = rb[diff]
        old_changed = changed[changed < n0]
        old_z = (
            np.concatenate([cols["out"][old_changed - b], cols["img"][old_changed - b]], axis=1)
            if self.levels
            else np.zeros((0, 0), np.float32)
        )
        if self._background is not None:  # the worker reads the old rows' outputs: later
            self._deferred_out = (old_b, out[:nb_old])
        else:
            cols["out"][old_b] = out[:nb_old]
        cols["out"][new_rows] = out[nb_old:]
        return changed, (old_changed, old_z), lost

    def _lost_in_edges(self, e0: int, e1: int) -> np.ndarray:
        """Live events with an in-edge from the expired events [e0, e1)."""
        g = self.graph
        if e1 == e0 or g.num_live == 0:
            return np.zeros(0, np.int64)
        b = g.store.base
        t_last = int(g.store.cols["t"][e1 - 1 - b])
        t = g.col("t")
        stop = g.lo + int(np.searchsorted(t, t_last + self.net.params.time_gate_us, side="right"))
        return _ik.rows_citing(g.store.cols["nbr"], g.lo - b, stop - b, e0, e1) + b

    # ------------------------------------------------------------------ pooling into stage 1
    def _moved_newest(self, n0: int, n1: int) -> tuple[int, int]:
        """Seq range of the live events that were the newest (t/T = 1.0, t voxel 1) before this
        update and are not any more (newer events arrived): they move to t voxel 0."""
        g = self.graph
        if n1 == n0 or n0 <= g.lo:
            return n0, n0
        b = g.store.base
        t = g.store.cols["t"]
        t_old = int(t[n0 - 1 - b])
        if int(t[n1 - 1 - b]) == t_old:
            return n0, n0
        return g.lo + int(np.searchsorted(g.col("t", g.lo, n0), t_old, side="left")), n0

    def _pool1(self, e0, e1, n0, n1, changed0, old, lost, re_seq, re_old):
        """The structure of stage 1 after the stage-0 update: voxel-pair edges, member counts,
        the moved events' voxels; returns (voxels touched, level-1 edge destinations changed,
        the second half's work or None: `_pool1_features`, pooled features and positions).

        ``re_seq`` / ``re_old``: events searched again after expiry and their lists before
        (GraphDelta): their old level-0 edges are removed, their new ones added. The level's
        snapshot (alive, positions, stamps as of its last stage computation) is taken only when
        nothing is pending (lazy mode accumulates several updates before a computation)."""
        g = self.graph
        cols = g.store.cols
        b = g.store.base
        lvl = self.levels[0]
        m = lvl.m
        old_changed, old_z = old
        vox = cols["vox"]
        nbr_all = cols["nbr"]
        mv0, mv1 = self._moved_newest(n0, n1)
        # --- edges: level-0 edges removed (touching expired events, or re-keyed because their
        # destination left the t/T = 1 voxel) and added (new events, re-keyed ones)
        vgeom = (self._vox_cols, m, self._pair_geom[2], self._pair_geom[3], self._pair_geom[4])
        # every event before this batch expired (a micro-batch as long as the window): every
        # counted edge goes, so the count table is cleared instead of removing edge by edge
        turnover = e1 > e0 and g.lo >= n0 and lost.size == 0 and re_seq.size == 0
        if turnover:
            slot_exp = np.zeros(0, np.int64)
            self.edge_count1[:] = 0
        else:
            slot_exp = _ik.pair_slots_range(nbr_all, vox, e0, e1, e0, b, *vgeom)
        nbr_lost = nbr_all[lost - b]  # searched-again rows: new lists, all live
        hit = (nbr_lost >= e0) & (nbr_lost < e1)
        d_lost = np.broadcast_to(lost[:, None], nbr_lost.shape)[hit]
        s_lost = nbr_lost[hit]
        hit = re_old >= e0  # searched again: every edge of the old list (before expiry)
        s_re_old = re_old[hit]
        d_re_old = np.broadcast_to(re_seq[:, None], re_old.shape)[hit]
        s_mv, d_mv = g.edges_of(mv0, mv1)
        if re_seq.size and mv1 > mv0:  # a re-searched moved row: its edges are handled above
            keep = ~np.isin(d_mv, re_seq)
            s_mv, d_mv = s_mv[keep], d_mv[keep]
        slot_rem = np.concatenate(
            [
                slot_exp,
                _ik.pair_slots_of(
                    np.concatenate([s_lost, s_re_old, s_mv]),
                    np.concatenate([d_lost, d_re_old, d_mv]),
                    vox,
                    b,
                    *vgeom,
                ),
            ]
        )
        mv_old = vox[mv0 - b : mv1 - b].copy()
        vox[mv0 - b : mv1 - b] -= lvl.nxy  # t voxel 1 -> 0, same (x, y) voxel
        mv_new = vox[mv0 - b : mv1 - b]
        nbr_re = nbr_all[re_seq - b]
        hit = nbr_re >= g.lo
        s_re = nbr_re[hit]
        d_re = np.broadcast_to(re_seq[:, None], nbr_re.shape)[hit]
        slot_add = np.concatenate(
            [
                _ik.pair_slots_range(nbr_all, vox, n0, n1, g.lo, b, *vgeom),
                _ik.pair_slots_of(
                    np.concatenate([s_re, s_mv]), np.concatenate([d_re, d_mv]), vox, b, *vgeom
                ),
            ]
        )
        edge_dst = np.zeros(0, np.int64)
        if turnover:  # new edge set = the batch's pairs; gone / came net of the old set
            geom = self._pair_geom
            came = _ik.update_pair_counts(self.edge_count1, slot_rem, slot_add)[1]
            new_keys = np.sort(_ik.slot_pairs(came, *geom))
            old_keys = lvl.keys
            if not np.array_equal(new_keys, old_keys):
                gone = np.setdiff1d(old_keys, new_keys, assume_unique=True)
                came = np.setdiff1d(new_keys, old_keys, assume_unique=True)
                lvl.set_keys(new_keys)
                edge_dst = np.unique(np.concatenate([gone, came]) % m)
        elif slot_rem.size or slot_add.size:
            geom = self._pair_geom
            gone, came = _ik.update_pair_counts(self.edge_count1, slot_rem, slot_add)
            gone, came = _ik.slot_pairs(gone, *geom), _ik.slot_pairs(came, *geom)
            if gone.size or came.size:
                # union1d(keys without gone, came): gone are kept keys, came new ones
                lvl.set_keys(_ik.replace_keys(lvl.keys, np.sort(gone), np.sort(came)))
                edge_dst = np.unique(np.concatenate([gone, came]) % m)
        # --- members
        exp_v = vox[e0 - b : e1 - b]
        new_v = vox[n0 - b : n1 - b]
        alive_before = lvl.count > 0  # after the previous update (not the last computation)
        lvl.count += (
            np.bincount(new_v, minlength=m)
            - np.bincount(exp_v, minlength=m)
            + np.bincount(mv_new, minlength=m)
            - np.bincount(mv_old, minlength=m)
        )
        ch_v = vox[changed0 - b]
        touched = _union_ids(m, exp_v, new_v, ch_v, mv_old, mv_new)
        if self._pending is None:
            lvl.snapshot()
        work = None
        if touched.size:
            work = _Pool1Work(
                touched, alive_before, e0, e1, n0, n1, mv0, mv1, exp_v.copy(), mv_old,
                changed0, old_changed, old_z, g.lo, g.hi, b, dict(cols),
            )  # fmt: skip
        return touched, edge_dst, work

    def _pool1_features(self, w: _Pool1Work) -> None:
        """Pooled features (max or mean, stamps) and positions of the voxels ``w.touched``,
        from the event rows as they were at the update (``w``): the second half of pool 1,
        beside the next update in pipelined mode (module docstring)."""
        lvl = self.levels[0]
        m = lvl.m
        st0 = self.net.stages[0]
        touched, alive_before, b, cols = w.touched, w.alive_before, w.base, w.cols
        e0, e1, n0, n1, mv0, mv1 = w.e0, w.e1, w.n0, w.n1, w.mv0, w.mv1
        exp_v, mv_old, changed0 = w.exp_v, w.mv_old, w.changed0
        old_changed, old_z = w.old_changed, w.old_z
        vox = cols["vox"]
        vox_live = vox[w.lo - b : w.hi - b]
        alive_t = lvl.count[touched] > 0
        # --- pooled features of touched voxels
        reduce = st0.pool_reduce
        full = np.zeros(m, bool)
        out_cur, img_cur, stamp_cur = cols["out"], cols["img"], cols["stamp"]
        if reduce == "max":
            # members that left or changed: do they attain the old max in some channel?
            if e1 > e0:
                _ik.mark_attaining(
                    out_cur, img_cur, np.arange(e0 - b, e1 - b, dtype=np.int64), exp_v, lvl.x, full
                )
            if old_changed.size:
                oc_v = vox[old_changed - b]
                _ik.mark_attaining(
                    old_z, old_z[:, :0], np.arange(old_z.shape[0], dtype=np.int64), oc_v, lvl.x,
                    full,
                )  # fmt: skip
            full[mv_old] = True  # the t/T = 1 voxel they leave
        else:
            full[touched] = True
        full &= lvl.count > 0
        incr = touched[alive_t & ~full[touched]]
        if incr.size:
            # max(old, new values of joining or changed members)
            grow = _union_ids(
                n1 - w.lo, changed0 - w.lo, offset=w.lo, ranges=((n0, n1), (mv0, mv1))
            )
            gv = vox[grow - b]
            flag = np.zeros(m, bool)
            flag[incr] = True
            sel = flag[gv]
            grow, gv = grow[sel], gv[sel]
            fresh = incr[~alive_before[incr]]
            lvl.x[fresh] = -np.inf
            lvl.stamp[fresh] = NO_FRAME
            if grow.size:  # in seq order: each voxel's members in the sorted form's order
                _ik.stream_max(grow - b, gv, out_cur, img_cur, stamp_cur, lvl.x, lvl.stamp)
        fv = np.flatnonzero(full)
        if fv.size and reduce == "max":  # the live events read in seq order
            _ik.stream_max_flagged(
                vox_live, full, w.lo - b, out_cur, img_cur, stamp_cur, lvl.x, lvl.stamp
            )
        elif fv.size:  # float32 sequential mean in batch (seq) order, as the batch pooling
            members, mv, starts = self._members0(full, w)
            z = np.concatenate([out_cur[members], img_cur[members]], axis=1)
            cnt = np.diff(np.append(starts, mv.size))
            red = scatter_mean_f32(z, np.repeat(np.arange(starts.size), cnt), cnt)
            lvl.x[mv[starts]] = red
            lvl.stamp[mv[starts]] = np.maximum.reduceat(stamp_cur[members], starts)
        alive_v = touched[alive_t]
        if alive_v.size:  # float32 mean of the members' (x/W, y/H), floored onto the pixel grid
            flag = np.zeros(m, bool)
            flag[alive_v] = True
            members, mv, starts = self._members0(flag, w)
            cnt = np.diff(np.append(starts, mv.size))
            pn = normalised_positions(
                cols["x"][members], cols["y"][members], self.width, self.height
            )
            seg = np.repeat(np.arange(starts.size), cnt)
            lvl.pos[mv[starts]] = _pooled_q(pn, seg, cnt, self.width, self.height)
        dead_v = touched[~alive_t]
        lvl.x[dead_v] = 0.0
        lvl.stamp[dead_v] = NO_FRAME

    @staticmethod
    def _members0(flag: np.ndarray, w: _Pool1Work) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Events live at the update ``w`` in the stage-1 voxels flagged in ``flag`` [m]: (store
        rows sorted by voxel, then seq; their voxels; start of each voxel's run)."""
        vox_live = w.cols["vox"][w.lo - w.base : w.hi - w.base]
        members, mv, starts = _ik.members_by_voxel(vox_live, flag, flag.shape[0])
        return members + (w.lo - w.base), mv, starts

    # ------------------------------------------------------------------ stages 1..4
    def _stage_pooled(
        self,
        si: int,
        lvl: _PooledLevel,
        touched: np.ndarray,
        edge_dst: np.ndarray,
        rows: dict[str, int],
        name: str,
        macs: MacCounter,
    ):
        """Bring stage ``si`` up to date; returns (out changed, died, moved, newly alive)."""
        st = self.net.stages[si]
        ca, cb = self.convs[si]
        was_alive = lvl.was_alive
        lvl.alive[touched] = lvl.count[touched] > 0
        alive = lvl.alive
        t_alive = touched[alive[touched]]
        old_xin = lvl.xin[t_alive].copy()
        new_xin = np.concatenate(
            [lvl.x[t_alive], pooled_positions(lvl.pos[t_alive], self.width, self.height)], axis=1
        )
        newly = was_alive[t_alive] == 0
        xc_mask = newly | _rows_changed(new_xin, old_xin)
        xc = t_alive[xc_mask]
        lvl.xin[t_alive] = new_xin
        moved = t_alive[~newly & np.any(lvl.pos[t_alive] != lvl.pos_before[t_alive], axis=1)]
        died = touched[was_alive[touched] & ~alive[touched]]
        lvl.xin[died] = 0.0
        e_in = edge_dst[alive[edge_dst]] if edge_dst.size else edge_dst
        xp = _union(xc, moved)
        ra = _union(xp, e_in, lvl.out_of(xp))
        ra = ra[alive[ra]]
        hc = np.zeros(0, np.int64)
        if ra.size:
            h_new = self._conv_pooled(ca, lvl, ra, lvl.xin, macs)  # float32; relu in place
            np.maximum(h_new, 0.0, out=h_new)
            diff = ~was_alive[ra] | _rows_changed(h_new, lvl.h[ra])
            hc = ra[diff]
            lvl.h[ra] = h_new
        hp = _union(hc, moved)
        rb = _union(hp, xc, e_in, lvl.out_of(hp))
        rb = rb[alive[rb]]
        oc = np.zeros(0, np.int64)
        if rb.size:
            macs.add(f"{name}.skip", rb.size * lvl.xin.shape[1] * st.skip_weight.shape[1])
            out = self._conv_pooled(
                cb, lvl, rb, lvl.h, macs
            )  # float32; relu(S_b(h) + skip) in place
            out += _linear_rows(lvl.xin, st.skip_weight, st.skip_bias, rb)
            np.maximum(out, 0.0, out=out)
            diff = ~was_alive[rb] | _rows_changed(out, lvl.out[rb])
            oc = rb[diff]
            lvl.out[rb] = out
        lvl.h[died] = 0.0
        lvl.out[died] = 0.0
        rows[f"{name}.conv_a"] = int(ra.size)
        rows[f"{name}.conv_b"] = int(rb.size)
        # why rows were recomputed: inputs changed (or newly alive), moved, in-edges changed
        rows[f"{name}.inputs_changed"] = int(xc.size)
        rows[f"{name}.moved"] = int(moved.size)
        rows[f"{name}.edges_changed"] = int(e_in.size)
        rows[f"{name}.alive"] = int(np.count_nonzero(alive))
        return oc, died, moved, t_alive[newly]

    def _conv_pooled(
        self,
        conv: _Conv,
        lvl: _PooledLevel,
        rows_: np.ndarray,
        feats: np.ndarray,
        macs: MacCounter,
    ) -> np.ndarray:
        """S(feats) on voxel rows ``rows_`` (sorted) of a pooled level: root + bias + the
        messages of each row's in-edges (destination order) at whole-pixel offsets."""
        src, key, ptr, n_msg = _ik.pooled_csr(
            rows_.astype(np.int64, copy=False),
            lvl.src_by_dst,
            lvl.dst_ptr,
            lvl.pos,
            conv.w.radius,
            conv.root_key,
        )
        return conv.apply_ext(feats, src, key, ptr, int(n_msg), macs)

    def _pool_next(self, si: int, lvl: _PooledLevel, nxt: _PooledLevel, oc, died, moved, newly):
        """Pool stage ``si`` (level ``lvl``) into the next level; returns (touched, edge dsts)."""
        st = self.net.stages[si]
        grid = st.pool_grid
        alive = lvl.alive
        resample = _union(moved, newly, lvl.stamp_changed)
        resample = resample[alive[resample]]
        if resample.size:
            pn = pooled_positions(lvl.pos[resample], self.width, self.height)
            lvl.img[resample] = self._sample(si + 1, pn, lvl.stamp[resample])
        old_cluster = lvl.cluster.copy()
        upd = _union(resample, oc, died)
        if upd.size:
            pn = pooled_positions(lvl.pos[upd], self.width, self.height)
            cl = np.where(alive[upd], _voxel(pn, upd >= lvl.nxy, grid), -1)
            lvl.cluster[upd] = cl
        aff = _union(old_cluster[upd], lvl.cluster[upd]) if upd.size else np.zeros(0, np.int64)
        aff = aff[aff >= 0]
        # edges of the next level: unique cluster pairs of this level's edges
        cs, cd = lvl.cluster[lvl.src], lvl.cluster[lvl.dst]
        k = cs != cd
        new_keys = np.unique(cs[k] * nxt.m + cd[k])
        changed_keys = np.setxor1d(new_keys, nxt.keys, assume_unique=True)
        nxt.set_keys(new_keys)
        edge_dst = np.unique(changed_keys % nxt.m)
        old_stamp = nxt.snapshot()
        if aff.size:
            flag = np.zeros(nxt.m, bool)
            flag[aff] = True
            members = np.flatnonzero(alive & (lvl.cluster >= 0))
            members = members[flag[lvl.cluster[members]]]
            nxt.count[aff] = 0
            nxt.x[aff] = 0.0
            nxt.stamp[aff] = NO_FRAME
            if members.size:
                mc = lvl.cluster[members]
                order = _ik.stable_order(mc, nxt.m)  # argsort(mc, kind="stable")
                members, mc = members[order], mc[order]
                bounds = _ik.run_starts(mc)  # run starts, then mc.size
                starts, cnt = bounds[:-1], np.diff(bounds)
                heads = mc[starts]
                seg = np.repeat(np.arange(starts.size), cnt)
                nxt.count[heads] = cnt
                if st.pool_reduce == "max":  # np.maximum.reduceat of (out, img), and stamps
                    _segment_max(members, mc, lvl.out, lvl.img, lvl.stamp, nxt.x, nxt.stamp, False)
                else:  # float32 sequential mean in batch (voxel id) order
                    z = np.concatenate([lvl.out[members], lvl.img[members]], axis=1)
                    nxt.x[heads] = scatter_mean_f32(z, seg, cnt)
                    nxt.stamp[heads] = np.maximum.reduceat(lvl.stamp[members], starts)
                pn = pooled_positions(lvl.pos[members], self.width, self.height)
                nxt.pos[heads] = _pooled_q(pn, seg, cnt, self.width, self.height)
        nxt.stamp_changed = aff[nxt.stamp[aff] != old_stamp[aff]]
        return aff, edge_dst

    # ------------------------------------------------------------------ outputs
    def stage(self, i: int) -> GraphState:
        """Stage ``i``'s nodes in batch order: pixel positions, output features, edges."""
        g = self.graph
        if i > 0:
            self._catch_up()
        else:
            self._wait_stages()  # the MAC count is whole after a read
        if i == 0:
            src, dst = g.window_edges()  # dst-major, self edge first, then visit order
            pos = np.stack([g.col("x"), g.col("y")], axis=1)
            return GraphState(pos, g.col("out").copy(), src, dst)
        lvl = self.levels[i - 1]
        nodes = np.flatnonzero(lvl.alive)
        loc = np.full(lvl.m, -1, np.int64)
        loc[nodes] = np.arange(nodes.size)
        return GraphState(lvl.pos[nodes].copy(), lvl.out[nodes].copy(), loc[lvl.src], loc[lvl.dst])

    def stage_hidden(self, i: int) -> np.ndarray:
        """h = relu(S_a(xin)) of stage ``i`` in batch order."""
        self._wait_stages()
        if i == 0:
            return self.graph.col("h").copy()
        self._catch_up()
        lvl = self.levels[i - 1]
        return lvl.h[lvl.alive].copy()

    def output(self) -> GraphOutput:
        """Stage-4/5 states and the graph detection maps, as ``GraphNetwork.run`` returns them."""
        net = self.net
        s1, s2 = self.stage(3), self.stage(4)
        det = [
            net._det_map(s, head, hw) for s, head, hw in zip((s1, s2), net.det_heads, net.det_maps)
        ]
        counts = {"events": self.graph.num_live}
        return GraphOutput(s1, s2, det, counts)

    def bytes_bound(
        self, max_window_events: int, max_batch_events: int, max_frames: int | None = None
    ) -> int:
        """An upper bound on ``nbytes()`` with at most ``max_window_events`` live events and
        ``max_batch_events`` per update.

        The RowStore holds the previous window plus the new batch (pipelined: plus the batch
        before, whose expired rows the worker reads) and doubles while that needs more than half
        of it: capacity <= 4 (max_window + max_batch) rows, 4 (max_window + 2 max_batch)
        pipelined (or the initial one).
        Frames: those stamped on live events (``max_frames``; default window / 1 ms + 2).
        Kernel-mode offset caches: at most ``cache_bytes`` each.
        """
        s = self.graph.store
        row = sum(a.itemsize * int(np.prod(a.shape[1:])) for a in s.cols.values())
        batches = 2 if self.pipeline else 1
        rows = max(self.capacity, 4 * (max_window_events + batches * max_batch_events))
        fixed = self.graph.fixed_nbytes() + self.edge_count1.nbytes
        for lvl in self.levels:
            m = lvl.m
            fixed += sum(
                a.nbytes
                for a in vars(lvl).values()
                if isinstance(a, np.ndarray) and a.shape[:1] == (m,)
            )
            fixed += 3 * 8 * m * m  # edge keys and their two orderings: at most m^2 pairs
        n_frames = max_frames if max_frames is not None else self.window_us // 1000 + 2
        frame_bytes = max((sum(x.nbytes for x in maps) for maps in self.frames.values()), default=0)
        caches = sum(c.max_nbytes() for pair in self.convs for c in pair)
        return int(row * rows + fixed + caches + n_frames * frame_bytes)

    def nbytes(self) -> int:
        """Memory held by the state (bytes), frames included."""
        total = self.graph.nbytes() + self.edge_count1.nbytes
        for lvl in self.levels:
            total += sum(a.nbytes for a in vars(lvl).values() if isinstance(a, np.ndarray))
        total += sum(m.nbytes for maps in self.frames.values() for m in maps)
        total += sum(c.nbytes() for pair in self.convs for c in pair)
        return int(total)
