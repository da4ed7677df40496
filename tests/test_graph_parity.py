"""The numpy LUT graph branch (runtime) equals the torch reference built by definition."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eventad.export.bake import bake_graph
from eventad.export.graph_branch import GraphBranch, GraphDetHead
from eventad.runtime.core.config import load_config
from eventad.runtime.graph.event_graph import GraphParams
from eventad.runtime.graph.network import GraphNetwork, build_structure
from tests.conftest import random_events
from tests.tolerance import EPS32, assert_close_max, graph_rtol


def randomise_batch_norms(module: torch.nn.Module, gen: torch.Generator) -> None:
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen) * 0.1)


# Tolerance (issue 11, tests/tolerance.py): both sides are float32 with different summation
# orders and message paths (LUT vs spline basis), so twice one side's bound against the exact
# function: max|ours - torch| <= 16 eps32 + 2 graph_rtol(net) max|torch| (graph_rtol: K = the
# widest spline-conv reduction, depth = 3 weights per stage). The fixture README records
# LUT-vs-basis gaps up to rel 2.3e-6 at the paper geometry: far inside; a swapped map is not.


def _bound(net, ref: np.ndarray) -> float:
    return 16 * EPS32 + 2 * graph_rtol(net) * float(np.abs(ref).max())


def _setup(config: str, rng):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    cfg = load_config(config)
    branch, head = GraphBranch(cfg).eval(), GraphDetHead(cfg).eval()
    randomise_batch_norms(branch, gen)
    randomise_batch_norms(head, gen)
    arrays, meta = bake_graph(branch, head, cfg, cfg.detection_maps)
    # each LUT entry is a float64 weight rounded once to float32: <= eps32 / 2 relative (x2)
    lut_max = max(float(np.abs(a).max()) for k, a in arrays.items() if k.endswith(".lut"))
    assert meta["layers"][0]["mode"] == "lut" and meta["lut_max_error"] <= EPS32 * lut_max
    return cfg, branch, head, GraphNetwork.from_arrays(arrays, meta)


def _maps(cfg, rng, frames: int) -> list[np.ndarray]:
    """Fusion maps [B, C_l, h_l, w_l] of random values."""
    sizes = [(40, 53), (30, 40), (15, 20), (8, 10), (4, 5)]
    return [
        rng.normal(size=(frames, cfg.graph.widths[i + 1], *sizes[i])).astype(np.float32)
        for i in range(5)
    ]


def batched_window(cfg, net, rng, frames: int, n_events: int):
    """(events, batch or None, structure) of ``frames`` random windows of n_events / frames
    events each, as one batch (one window: batch None)."""
    w, h = cfg.sensor.width, cfg.sensor.height
    per = [random_events(rng, n_events // frames, w, h) for _ in range(frames)]
    events = np.concatenate(per)
    batch = np.repeat(np.arange(frames), [e.size for e in per]) if frames > 1 else None
    graphs = build_structure(
        events,
        GraphParams.from_config(cfg),
        net.pool_grids,
        time_window_us=cfg.graph.time_window_us,
        batch=batch,
    )
    return events, batch, graphs


@pytest.mark.parametrize("frames", [1, 3])
@pytest.mark.parametrize("config", ["tiny", "paper"])
def test_numpy_graph_equals_torch(config, frames, rng):
    """Every stage of the numpy runtime equals the torch reference on one window or a batch of
    windows (DAGr's batched pooling: frames share voxels through the t/T = 1 voxel)."""
    cfg, branch, _, net = _setup(config, rng)
    events, batch, graphs = batched_window(cfg, net, rng, frames, 4000)
    maps = _maps(cfg, rng, frames)
    out = net.run(events, maps if frames > 1 else [m[0] for m in maps], graphs)
    with torch.no_grad():
        t_outs = branch(
            torch.from_numpy(events["p"].astype(np.float32)),
            graphs,
            [torch.from_numpy(m) for m in maps],
        )
    assert out.scale2.pos.shape[0] > 5  # the test exercises pooled graphs with edges
    assert out.counts["edges.layer5"] > 0
    rtol = 2 * graph_rtol(net)
    assert_close_max(out.scale1.feats, t_outs[3].numpy(), rtol=rtol, atol=16 * EPS32)
    assert_close_max(out.scale2.feats, t_outs[4].numpy(), rtol=rtol, atol=16 * EPS32)
    bound = _bound(net, t_outs[4].numpy())
    assert np.abs(out.scale2.feats).max() > 10 * bound  # not a trivially small output
    np.testing.assert_array_equal(out.scale2.batch, graphs[4].batch)
    np.testing.assert_array_equal(out.scale2.pos_norm, graphs[4].pos_norm)
    if frames > 1:
        src, dst = graphs[0].src, graphs[0].dst
        assert np.all(batch[src] == batch[dst])  # stage-0 edges stay inside a frame
        assert set(graphs[4].batch.tolist()) == set(range(frames))
        # frame f's nodes sample frame f's maps: other maps give other features
        swapped = [m[::-1].copy() for m in maps]
        other = net.run(events, swapped, graphs)
        assert np.abs(other.scale2.feats - out.scale2.feats).max() > 10 * bound


def test_empty_window_runs(rng):
    cfg = load_config("tiny")
    branch, head = GraphBranch(cfg).eval(), GraphDetHead(cfg).eval()
    arrays, meta = bake_graph(branch, head, cfg)
    net = GraphNetwork.from_arrays(arrays, meta)
    from eventad.runtime.core.events import EVENT_DTYPE

    maps = [np.zeros((cfg.graph.widths[i + 1], 4, 4), np.float32) for i in range(5)]
    out = net.run(np.zeros(0, EVENT_DTYPE), maps)
    assert out.scale2.feats.shape == (0, 32)
    assert out.det[1].shape == (7, 5, 7)  # the pool4 grid


def test_bad_batch_vector_is_an_input_error(rng):
    cfg = load_config("tiny")
    events = random_events(rng, 50, cfg.sensor.width, cfg.sensor.height)
    params = GraphParams.from_config(cfg)
    grids = [*cfg.graph.pool_grids, None]
    from eventad.runtime.core.errors import InputError

    with pytest.raises(InputError, match="batch"):
        build_structure(events, params, grids, batch=np.zeros(49, np.int64))
    with pytest.raises(InputError, match="non-decreasing"):
        build_structure(events, params, grids, batch=np.r_[np.ones(25), np.zeros(25)])


def test_batched_structure_needs_a_map_per_frame(rng):
    from eventad.runtime.core.errors import InputError
    from eventad.runtime.graph.sampling import sample_nodes

    fmap = rng.normal(size=(4, 6, 8)).astype(np.float32)
    pos = rng.uniform(0, 1, size=(10, 3)).astype(np.float32)
    with pytest.raises(InputError, match="fusion maps"):
        sample_nodes(fmap, pos, 320, 240, np.r_[np.zeros(5, np.int64), np.ones(5, np.int64)])
    # one frame: the same as the map sampled directly (DAGr's coordinate, align_corners=True)
    got = sample_nodes(fmap, pos, 320, 240)
    gx = 2 * (torch.from_numpy(pos[:, 0]) * 320) / 319 - 1  # net.py's operation order
    gy = 2 * (torch.from_numpy(pos[:, 1]) * 240) / 239 - 1
    grid = torch.stack([gx, gy], -1).view(1, 1, -1, 2)
    want = torch.nn.functional.grid_sample(
        torch.from_numpy(fmap)[None], grid, mode="bilinear", align_corners=True
    )[0, :, 0].t()
    # same float32 coordinates; torch's float32 bilinear weights vs ours: a few eps32 of the map
    # (4 terms with weights summing to 1: f32_dot_bound(4, max|map|) = 8 eps32 max|map|; x2)
    np.testing.assert_allclose(got, want.numpy(), atol=16 * EPS32 * np.abs(fmap).max(), rtol=0)
