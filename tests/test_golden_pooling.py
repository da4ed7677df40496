"""DAGr's voxel pooling, node positions and image sampling against the published code's fixtures.

graph.npz (one window) and e2e.npz (a batch of 3 frame windows) record every ``Pooling`` of the
peer's ``Net.forward``: its input positions/batch/features, the raw ``grid_cluster`` id, the
consecutive cluster, the pooled positions, batch, edges and features. Integer outputs and the
float32 positions must match exactly (README: structural); float features that depend on a
summation order get 10x the fixture's recorded float32-vs-float64 gap of that array (README,
"Suggested tolerance"). The stage-1 edges are the fixture's own, to isolate pooling from the
edge builder.
"""

from __future__ import annotations

import json
from functools import lru_cache

import numpy as np
import pytest

from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.graph.event_graph import GraphParams
from eventad.runtime.graph.network import build_structure
from eventad.runtime.graph.sampling import normalised_positions, sample_nodes
from eventad.runtime.graph.voxel_pooling import (
    event_positions,
    grid_pool,
    reduce_features,
    voxel_counts,
)
from tests.golden import GOLDEN, load_npz

pytestmark = pytest.mark.skipif(GOLDEN is None, reason="shared/golden fixtures not available")

W, H, T = 213, 160, 1_000_000
GRIDS = [(56, 40), (28, 20), (14, 10), (7, 5)]  # pooling_dim_at_output 5x7 (layout.json)
REDUCE = ["max", "max", "max", "mean"]
PARAMS = GraphParams(W, H, 3, 10_000, 16, 128)


@lru_cache(maxsize=1)
def _gap() -> dict:
    """Recorded max |f32 - f64| per graph.npz array (meta.json)."""
    meta = json.loads((GOLDEN / "seed0" / "meta.json").read_text())
    return meta["files"]["graph.npz"]["f32_vs_f64"]


def _tol(name: str) -> float:
    return 10.0 * float(_gap()[name]["max_abs"])


@lru_cache(maxsize=1)
def _graph() -> dict:
    return load_npz("graph")


@lru_cache(maxsize=1)
def _e2e() -> dict:
    return load_npz("e2e")


def _events(x, y, t, p) -> np.ndarray:
    ev = np.zeros(len(x), EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"], ev["p"] = x, y, t, p
    return ev


def test_voxel_counts_and_sizes_are_the_peers_buffers():
    """n = trunc(end / size) + 1 with end = float32(0.9999999): one t voxel, gx x gy in x, y."""
    for gx, gy in GRIDS:
        assert voxel_counts((gx, gy)).tolist() == [gx, gy, 1]


def test_event_positions_are_the_loader_positions():
    g = _graph()
    pos = event_positions(g["ev_x"], g["ev_y"], g["ev_raw_t"][g["ev_raw_y"] < H], W, H, T)
    np.testing.assert_array_equal(pos, g["batch.pos"])
    assert pos[-1, 2] == 1.0 and (pos[:-1, 2] < 1.0).sum() >= 1
    np.testing.assert_array_equal(normalised_positions(g["ev_x"], g["ev_y"], W, H), pos[:, :2])
    # a batch: every frame is shifted by its own newest event (e2e: 3 frames)
    e = _e2e()
    xs, ys, ts, bs = [], [], [], []
    for f in range(3):
        keep = e[f"f{f}.ev_raw_y"] < H
        xs.append(e[f"f{f}.ev_raw_x"][keep])
        ys.append(e[f"f{f}.ev_raw_y"][keep])
        ts.append(e[f"f{f}.ev_raw_t"][keep])
        bs.append(np.full(int(keep.sum()), f))
    b = np.concatenate(bs)
    np.testing.assert_array_equal(b, e["batch.batch"])
    pos = event_positions(np.concatenate(xs), np.concatenate(ys), np.concatenate(ts), W, H, T, b)
    np.testing.assert_array_equal(pos, e["batch.pos"])


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_each_pool_of_one_window(k):
    """Every pool of graph.npz from its recorded inputs."""
    g = _graph()
    edges = g["edge_index"] if k == 1 else g[f"pool{k - 1}.out_edge_index"]
    pool = grid_pool(
        g[f"pool{k}.in_pos"], g[f"pool{k}.in_batch"], edges[0], edges[1], GRIDS[k - 1], W, H
    )
    np.testing.assert_array_equal(pool.grid_id, g[f"pool{k}.grid_id"])
    np.testing.assert_array_equal(pool.cluster, g[f"pool{k}.cluster"])
    np.testing.assert_array_equal(pool.pos_norm, g[f"pool{k}.out_pos"])
    np.testing.assert_array_equal(pool.batch, g[f"pool{k}.out_batch"])
    np.testing.assert_array_equal(np.stack([pool.src, pool.dst]), g[f"pool{k}.out_edge_index"])
    # whole pixels: the float32 position is q * float32(1 / [W, H])
    wh = np.float32(1.0) / np.array([W, H], np.float32)
    np.testing.assert_array_equal(pool.pos.astype(np.float32) * wh, pool.pos_norm[:, :2])
    x = reduce_features(g[f"pool{k}.in_x"], pool, REDUCE[k - 1])
    if REDUCE[k - 1] == "max":
        np.testing.assert_array_equal(x, g[f"pool{k}.out_x"])  # max: no rounding at all
    else:
        np.testing.assert_allclose(x, g[f"pool{k}.out_x"], atol=_tol(f"pool{k}.out_x"), rtol=0)


def test_boundary_rows_are_misplaced_like_the_peer():
    """Float32 truncation puts some rows in the voxel below the exact integer one (README item 1)
    and the newest event gets its own t voxel (item 2): the fixture exercises both."""
    g = _graph()
    pos = g["pool1.in_pos"]
    gx, gy = GRIDS[0]
    vy = g["pool1.grid_id"] % (gx * gy) // gx
    exact = g["ev_y"].astype(np.int64) * gy // H
    assert np.any(vy != exact)
    vt = g["pool1.grid_id"] // (gx * gy)
    np.testing.assert_array_equal(vt, (pos[:, 2] == 1.0).astype(np.int64))


def _chain(events: np.ndarray, batch: np.ndarray | None, edges: np.ndarray):
    return build_structure(
        events, PARAMS, [*GRIDS, None], time_window_us=T, batch=batch, edges=(edges[0], edges[1])
    )


def test_structure_of_one_window_chains_all_pools():
    g = _graph()
    ev = _events(g["ev_x"], g["ev_y"], g["ev_raw_t"][g["ev_raw_y"] < H], g["ev_p"])
    stages = _chain(ev, None, g["edge_index"])
    assert [s.pos.shape[0] for s in stages] == [3956, 601, 360, 137, 36]
    for k in range(1, 5):
        pool = stages[k - 1].pool
        np.testing.assert_array_equal(stages[k - 1].pos_norm, g[f"pool{k}.in_pos"])
        np.testing.assert_array_equal(pool.grid_id, g[f"pool{k}.grid_id"])
        np.testing.assert_array_equal(stages[k].pos_norm, g[f"pool{k}.out_pos"])
        np.testing.assert_array_equal(
            np.stack([stages[k].src, stages[k].dst]), g[f"pool{k}.out_edge_index"]
        )
    # the layers' position feature is pos[:, :2] (net.py rel_delta)
    np.testing.assert_array_equal(stages[0].pos_norm[:, :2], g["conv_block1.in_x"][:, -2:])
    for k, name in enumerate(["layer2", "layer3", "layer4", "layer5"], start=1):
        np.testing.assert_array_equal(stages[k].pos_norm[:, :2], g[f"{name}.in_x"][:, -2:])
    assert stages[4].pos_norm[:, 2].max() == 1.0  # the newest event's node survives to out4


def test_structure_of_a_batch_leaks_across_frames_like_the_peer():
    """e2e.npz: 3 frames in one batch; a frame's t/T = 1 voxel is the next frame's t = 0 voxel."""
    e = _e2e()
    b = e["batch.batch"]
    ev = _events(
        np.rint(e["batch.pos"][:, 0] * W), np.rint(e["batch.pos"][:, 1] * H), 0, e["batch.x"][:, 0]
    )
    # t does not matter once pos_norm is given: rebuild it from the frames' raw times
    ts = np.concatenate([e[f"f{f}.ev_raw_t"][e[f"f{f}.ev_raw_y"] < H] for f in range(3)]).astype(
        np.int64
    )
    ev["t"] = ts
    stages = _chain(ev, b, e["graph.edge_index"])
    np.testing.assert_array_equal(stages[0].pos_norm, e["batch.pos"])
    for k in range(1, 5):
        pool = stages[k - 1].pool
        np.testing.assert_array_equal(pool.grid_id, e[f"graph.pool{k}.grid_id"])
        np.testing.assert_array_equal(pool.cluster, e[f"graph.pool{k}.cluster"])
        np.testing.assert_array_equal(pool.pos_norm, e[f"graph.pool{k}.out_pos"])
        np.testing.assert_array_equal(pool.batch, e[f"graph.pool{k}.out_batch"])
    np.testing.assert_array_equal(stages[4].pos_norm, e["out4.pos"])
    np.testing.assert_array_equal(stages[4].batch, e["out4.batch"])
    assert np.bincount(stages[4].batch).tolist() == [35, 35, 36]
    # clusters mixing frames exist (pool1: frames 1 + 2 for seed 0), and edges never cross a
    # frame at stage 0
    src, dst = stages[0].src, stages[0].dst
    assert np.all(b[src] == b[dst])
    c1 = stages[0].pool.cluster
    mixed = np.unique(c1[b == 1]).tolist()
    assert set(mixed) & set(np.unique(c1[b == 2]).tolist())


def test_image_sampling_is_sample_features():
    """grid_sample(align_corners) at pos * [W, H] of each stage's nodes (net.py:200-228)."""
    g, c = _graph(), load_npz("cnn")
    got = sample_nodes(c["feat0"][0], g["batch.pos"], W, H)
    np.testing.assert_allclose(
        got, g["conv_block1.in_x"][:, 1:17], atol=_tol("conv_block1.in_x"), rtol=0
    )
    for k in range(1, 5):
        fmap = c[f"feat{k}"][0]
        got = sample_nodes(fmap, g[f"pool{k}.in_pos"], W, H, g[f"pool{k}.in_batch"])
        want = g[f"pool{k}.in_x"][:, -fmap.shape[0] :]
        np.testing.assert_allclose(got, want, atol=_tol(f"pool{k}.in_x"), rtol=0)


def test_batched_structure_from_raw_events_end_to_end():
    """build_structure on the 3 frames' raw events with a batch vector (our edge builder, one
    event graph per frame) gives the peer's stage-1 edges and every pooled stage of e2e.npz."""
    e = _e2e()
    parts, frames = [], []
    for f in range(3):
        keep = e[f"f{f}.ev_raw_y"] < H
        parts.append(
            _events(
                e[f"f{f}.ev_raw_x"][keep],
                e[f"f{f}.ev_raw_y"][keep],
                e[f"f{f}.ev_raw_t"][keep],
                2 * e[f"f{f}.ev_raw_p"][keep].astype(np.int8) - 1,
            )
        )
        frames.append(np.full(int(keep.sum()), f))
    stages = build_structure(
        np.concatenate(parts),
        PARAMS,
        [*GRIDS, None],
        time_window_us=T,
        batch=np.concatenate(frames),
    )
    np.testing.assert_array_equal(np.stack([stages[0].src, stages[0].dst]), e["graph.edge_index"])
    for k in range(1, 5):
        np.testing.assert_array_equal(stages[k - 1].pool.grid_id, e[f"graph.pool{k}.grid_id"])
        np.testing.assert_array_equal(stages[k].pos_norm, e[f"graph.pool{k}.out_pos"])
        np.testing.assert_array_equal(stages[k].batch, e[f"graph.pool{k}.out_batch"])
    assert [s.pos.shape[0] for s in stages] == [7636, 1244, 767, 362, 106]
