"""Every layer of the incremental GNN equals a from-scratch batch pass over the same window.

The async graph's edges are checked against `build_event_graph` on the window at every
comparison (no pixel of these streams holds more than fifo_depth live events), so every stage
equals the batch GraphNetwork on the window, expiry (and the re-search it triggers) included.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.graph.event_graph import build_event_graph
from eventad.runtime.graph.network import build_structure
from eventad.runtime.incremental.reference import IncrementalGNN, batch_macs, reference_forward
from eventad.runtime.model.bundle import load_bundle
from tests.conftest import random_events
from tests.tolerance import EPS32, graph_rtol


def _tol(ref: np.ndarray, net) -> float:
    """Float32 outputs of two summation orders (the async CSR kernel vs the batch kernels): twice
    one order's bound against the exact function (tests/tolerance.py), ``2 (8 eps32 + rtol
    max|ref|)`` with ``rtol = graph_rtol(net)`` (K = widest spline-conv reduction, depth = the
    network's weights)."""
    return 2 * (8 * EPS32 + graph_rtol(net) * float(np.abs(ref).max(initial=0.0)))


@pytest.fixture(scope="module")
def net(tiny_bundle):
    return load_bundle(tiny_bundle).graph_network()


def _random_maps(net, rng: np.random.Generator) -> list[np.ndarray]:
    """Fusion maps of the right channel counts (small spatial size)."""
    chans = [net.stages[0].skip_weight.shape[0] - 3] + [
        st.skip_weight.shape[0] - 2 - net.stages[i].skip_weight.shape[1]
        for i, st in enumerate(net.stages[1:])
    ]
    sizes = [(32, 40), (16, 20), (8, 10), (4, 5), (2, 3)]
    return [
        rng.standard_normal((c, h, w)).astype(np.float32)
        for c, (h, w) in zip(chans, sizes, strict=True)
    ]


def _assert_matches(
    inc: IncrementalGNN, net, events: np.ndarray, stamps: np.ndarray, frames: dict
) -> int:
    """Compare every stage with reference_forward on the live window; returns nodes compared.

    ``events``/``stamps``: every inserted event and its frame, in insertion (seq) order.
    """
    g = inc.graph
    window = events[g.lo : g.hi]
    np.testing.assert_array_equal(g.window_events(), window)
    # the async graph is the batch builder's on the window (causal insertion, the one documented
    # difference, needs a pixel with more than fifo_depth live events: none in these streams)
    edges = g.window_edges()
    p = net.params
    assert (
        np.bincount(window["y"].astype(np.int64) * p.width + window["x"]).max(initial=0)
        <= p.fifo_depth
    )
    batch_edges = build_event_graph(window["x"], window["y"], window["t"], p)
    np.testing.assert_array_equal(edges[0], batch_edges[0])
    np.testing.assert_array_equal(edges[1], batch_edges[1])
    structure = build_structure(
        window,
        net.params,
        net.pool_grids,
        time_window_us=net.time_window_us,
        edges=edges,
    )
    ref = reference_forward(net, window, stamps[g.lo : g.hi], frames, structure)
    total = 0
    for s, r in enumerate(ref):
        got = inc.stage(s)
        np.testing.assert_array_equal(got.pos, r.pos)
        np.testing.assert_array_equal(got.src, r.src)
        np.testing.assert_array_equal(got.dst, r.dst)
        np.testing.assert_allclose(got.feats, r.out, atol=_tol(r.out, net), rtol=0)
        np.testing.assert_allclose(inc.stage_hidden(s), r.h, atol=_tol(r.h, net), rtol=0)
        total += r.out.shape[0]
    return total


def _replay(
    net,
    events: np.ndarray,
    rng: np.random.Generator,
    window_us: int,
    max_batch: int,
    frame_prob: float,
    check_every: int = 1,
    policy: str = "insertion",
    tiles: int | None = None,
) -> int:
    inc = IncrementalGNN(net, window_us, frame_policy=policy, capacity=64, tiles=tiles)
    frames: dict[int, list[np.ndarray]] = {}
    kept: list[np.ndarray] = []
    kept_stamps: list[np.ndarray] = []
    i = step = compared = 0
    while i < events.size:
        if rng.random() < frame_prob:
            maps = _random_maps(net, rng)
            if policy == "refresh" and kept:  # the live events are inserted again, seq from 0
                live = np.concatenate(kept)[inc.graph.lo : inc.graph.hi]
                kept, kept_stamps = [live], [np.zeros(live.size, np.int64)]
            frames[inc.set_frame(maps)] = maps
        batch = events[i : i + int(rng.integers(0, max_batch + 1))]
        inc.update(batch)
        i += batch.size
        step += 1
        # a micro-batch longer than the window never inserts its too-old events
        batch = batch[batch["t"] > inc.graph.t_now - window_us]
        kept.append(batch)
        kept_stamps.append(np.full(batch.size, inc.frame_index, np.int64))
        if step % check_every == 0 or i >= events.size:
            stamps = np.concatenate(kept_stamps)
            if policy == "refresh":  # every live event sees the newest frame
                stamps[:] = inc.frame_index
            compared += _assert_matches(inc, net, np.concatenate(kept), stamps, frames)
    return compared


def test_reference_with_one_frame_is_the_batch_runtime(net, rng):
    ev = random_events(rng, 2500, 320, 240, duration_us=50_000)
    maps = _random_maps(net, rng)
    ref = reference_forward(net, ev, np.zeros(ev.size, np.int64), {0: maps})
    out = net.run(ev, maps)
    np.testing.assert_array_equal(ref[3].out, out.scale1.feats)
    np.testing.assert_array_equal(ref[4].out, out.scale2.feats)
    other = reference_forward(net, ev, np.ones(ev.size, np.int64), {1: _random_maps(net, rng)})
    # stamps matter: another frame moves the output well past the comparisons' tolerance
    assert np.abs(other[4].out - ref[4].out).max() > 10 * _tol(ref[4].out, net)


@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 1500),
    duration=st.integers(5_000, 150_000),
    window=st.integers(3_000, 60_000),
    max_batch=st.sampled_from([1, 30, 400, 2000]),
    clustered=st.booleans(),
    frame_prob=st.sampled_from([0.0, 0.1, 0.5]),
)
def test_incremental_equals_batch_on_random_streams(
    net, seed, n, duration, window, max_batch, clustered, frame_prob
):
    rng = np.random.default_rng(seed)
    if max_batch == 1:  # event by event: fewer events, compared every 20 updates
        n = min(n, 120)
    ev = random_events(rng, n, 320, 240, duration_us=duration, clustered=clustered)
    every = {1: 20, 30: 5}.get(max_batch, 1)
    assert _replay(net, ev, rng, window, max_batch, frame_prob, check_every=every) > 0


def test_incremental_equals_batch_on_simulated_clip(net):
    from eventad.sim.writer import ClipOptions, simulate_clip

    clip = simulate_clip(ClipOptions(scenario="rush-out", seed=1, n_frames=30))
    ev = clip.events[(clip.events["t"] > 1_300_000) & (clip.events["t"] <= 1_390_000)]
    rng = np.random.default_rng(0)
    assert ev.size > 5_000
    # 5 ms-ish micro-batches into the 50 ms window, frames now and then
    assert _replay(net, ev, rng, 50_000, 2_000, 0.2, check_every=4) > ev.size


def _dense_patch(rng: np.random.Generator, n: int, duration_us: int) -> np.ndarray:
    """Events in a 24 x 18 px patch (320 x 240 sensor): many full in-edge lists (16 edges)."""
    ev = random_events(rng, n, 24, 18, duration_us=duration_us, clustered=False)
    ev["x"] += 150
    ev["y"] += 100
    return ev


@pytest.mark.parametrize("window", [15_000, 2_000])
def test_re_search_after_expiry_equals_batch(net, window):
    """Full lists that lose a source to expiry are searched again and gain sources further out;
    every stage follows (conv rows, pool-1 edge counts). A window shorter than the 10 ms gate
    also re-searches events that move out of the t/T = 1 voxel in the same update."""
    rng = np.random.default_rng(7)
    ev = _dense_patch(rng, 2500, 60_000)
    inc_probe = IncrementalGNN(net, window)
    assert _replay(net, ev, rng, window, 25, 0.1, check_every=3) > 0
    for i in range(0, ev.size, 25):
        inc_probe.update(ev[i : i + 25])
    assert inc_probe.graph.researched_total > 200


def test_re_search_with_mean_pooling_and_kernel_mode(rng):
    net = _random_net(["kernel", "lut", "kernel", "lut", "kernel"], ["mean", "max", "mean", "max"])
    ev = _dense_patch(rng, 1500, 40_000)
    assert _replay(net, ev, rng, 8_000, 30, 0.2, check_every=2) > 0


def test_refresh_policy_equals_latest_frame_batch(net, rng):
    ev = random_events(rng, 1200, 320, 240, duration_us=80_000)
    assert _replay(net, ev, rng, 30_000, 150, 0.3, policy="refresh") > 0
    inc = IncrementalGNN(net, 30_000, frame_policy="refresh")
    maps = _random_maps(net, rng)
    inc.set_frame(maps)
    inc.update(ev)
    out = net.run(inc.graph.window_events(), maps)
    np.testing.assert_allclose(
        inc.stage(4).feats, out.scale2.feats, atol=_tol(out.scale2.feats, net), rtol=0
    )


def test_macs_of_a_full_pass_equal_the_batch_count(net, rng):
    ev = random_events(rng, 3000, 320, 240, duration_us=40_000)
    inc = IncrementalGNN(net, 50_000)
    inc.set_frame(_random_maps(net, rng))
    stats = inc.update(ev)
    expect = batch_macs(net, net.structure(ev)).counts
    got = {k: v for k, v in stats.macs.counts.items() if not k.endswith("lutbuild")}
    assert got == expect
    # one more event: a small fraction of a recompute, and conv1's count is exact
    later = ev[-1:].copy()
    later["t"] += 1
    one = inc.update(later)
    assert 0 < one.macs.total() < 0.2 * stats.macs.total()
    deg = int((inc.graph.col("nbr")[-1] >= inc.graph.lo).sum()) + 1  # with the self edge
    ci, co = net.stages[0].skip_weight.shape
    assert one.macs.counts["conv1.conv_a.msg"] == deg * ci * co
    assert one.macs.counts["conv1.conv_a.root"] == ci * co


def _spy(part, seen: list[str]):
    """``part`` (a StageTimer's) that also records the names it is entered with in ``seen``."""

    def spy(name):
        seen.append(name)
        return part(name)

    return spy


def test_stage_timer_sees_every_part_and_changes_nothing(net, rng):
    """The runtime's own per-part timer (what `eventad bench async` reads): every part of
    UPDATE_PARTS is entered and timed (lazy flushes count as stages1_4; the wait for the
    worker only in pipelined mode, at 2 threads), and the outputs are the bits of an untimed
    run."""
    from eventad.runtime.core import threads
    from eventad.runtime.core.progress import StageTimer
    from eventad.runtime.incremental.network import UPDATE_PARTS

    ev = random_events(rng, 4000, 320, 240, duration_us=40_000)
    maps = _random_maps(net, rng)
    plain = IncrementalGNN(net, 30_000)
    timed = IncrementalGNN(net, 30_000, lazy=True)
    piped = IncrementalGNN(net, 30_000, pipeline=True)
    entered: dict[int, list[str]] = {id(timed): [], id(piped): []}
    for inc in (timed, piped):
        inc.timer = StageTimer(UPDATE_PARTS)
        inc.timer.part = _spy(inc.timer.part, entered[id(inc)])
    with threads.use_threads(2) as n:
        for inc in (plain, timed, piped):
            inc.set_frame(maps)
            for chunk in np.array_split(ev, 4):
                inc.update(chunk)
            inc.flush()
    lazy_parts = set(UPDATE_PARTS) - {"stages1_4_wait"}
    assert set(timed.timer.seconds) == set(UPDATE_PARTS)
    assert set(entered[id(timed)]) == lazy_parts
    assert entered[id(timed)].count("stages1_4") == 1  # one flush
    assert all(timed.timer.seconds[k] > 0 for k in lazy_parts)
    if n > 1:  # four updates, each one's stages 1..4 on the worker, each waited for once
        assert set(entered[id(piped)]) == set(UPDATE_PARTS)
        assert entered[id(piped)].count("stages1_4") == 4
        assert entered[id(piped)].count("stages1_4_wait") == 4
    for s in range(5):
        a = plain.stage(s)
        for b in (timed.stage(s), piped.stage(s)):
            np.testing.assert_array_equal(a.pos, b.pos)
            np.testing.assert_array_equal(a.feats, b.feats)


def test_expiry_empties_the_state(net, rng):
    ev = random_events(rng, 500, 320, 240, duration_us=20_000)
    inc = IncrementalGNN(net, 10_000)
    inc.update(ev)
    inc.update(np.zeros(0, EVENT_DTYPE), int(ev["t"][-1]) + 10_000)
    assert inc.graph.num_live == 0
    for s in range(5):
        assert inc.stage(s).pos.shape[0] == 0
    assert all(not lvl.alive.any() and lvl.src.size == 0 for lvl in inc.levels)


def test_bad_options(net):
    with pytest.raises(InputError, match="frame_policy"):
        IncrementalGNN(net, 10_000, frame_policy="latest")
    inc = IncrementalGNN(net, 10_000)
    with pytest.raises(InputError, match="fusion maps"):
        inc.set_frame([np.zeros((1, 2, 2), np.float32)])


def _random_net(modes: list[str], reduces: list[str], seed: int = 0):
    """A random graph branch with chosen conv modes per stage and pooling reductions."""
    from eventad.runtime.graph.event_graph import GraphParams
    from eventad.runtime.graph.network import DetHead, GraphNetwork, SplineWeights, Stage
    from eventad.runtime.graph.spline import bake_lut, layer_max_offsets, saturation_radius

    rng = np.random.default_rng(seed)
    w, h, k = 320, 240, 5
    widths = [1, 4, 6, 5, 5, 5]
    grids = [(56, 40), (28, 20), (14, 10), (7, 5)]
    offsets = layer_max_offsets(w, 0.01, grids)
    stages = []
    for i, name in enumerate(("conv1", "layer2", "layer3", "layer4", "layer5")):
        co = widths[i + 1]
        ci = widths[i] + co + 2
        r = saturation_radius(offsets[i], w, h)

        def conv(c_in, i=i, r=r, co=co):
            kern = rng.normal(0, 0.4, (k * k, c_in, co)).astype(np.float32)
            table = (
                kern
                if modes[i] == "kernel"
                else bake_lut(kern, r, w, h, offsets[i]).reshape(-1, c_in, co).astype(np.float32)
            )
            return SplineWeights(
                rng.normal(0, 0.4, (c_in, co)).astype(np.float32),
                rng.normal(0, 0.1, co).astype(np.float32),
                modes[i],
                table,
                r,
                offsets[i],
                k,
            )

        stages.append(
            Stage(
                name,
                conv(ci),
                conv(co),
                rng.normal(0, 0.4, (ci, co)).astype(np.float32),
                rng.normal(0, 0.1, co).astype(np.float32),
                grids[i] if i < 4 else None,
                reduces[i] if i < 4 else None,
            )
        )

    def head_conv(c_in: int, c_out: int, i: int) -> SplineWeights:
        kern = rng.normal(0, 0.4, (k * k, c_in, c_out)).astype(np.float32)
        root = rng.normal(0, 0.4, (c_in, c_out)).astype(np.float32)
        return SplineWeights(root, np.zeros(c_out, np.float32), "kernel", kern, 0, offsets[i], k)

    heads = [  # DAGr GNNHead on stage 4 / 5 (5 channels): stem, cls/reg towers, preds
        DetHead(*(head_conv(5, c, 3 + s) for c in (5, 5, 2, 5, 4, 1))) for s in range(2)
    ]
    return GraphNetwork(stages, heads, GraphParams(w, h, 4, 10_000, 16, 128), [(14, 14), (7, 7)])


def test_any_mode_and_reduction_per_stage(rng):
    """Kernel mode on stage 0, LUT mode on pooled stages, mean pooling after stage 0."""
    net = _random_net(["kernel", "lut", "kernel", "lut", "kernel"], ["mean", "max", "mean", "max"])
    ev = random_events(rng, 1500, 320, 240, duration_us=60_000)
    assert _replay(net, ev, rng, 20_000, 200, 0.2, check_every=2) > 0
    inc = IncrementalGNN(net, 20_000)
    inc.update(ev)
    assert inc.output().det[0].shape == (7, 14, 14)


def test_newest_events_leave_their_own_voxel_when_newer_ones_arrive(net):
    """DAGr gives the window's newest event (t/T = 1.0) a t voxel of its own; an update with newer
    events moves the previous newest back into their (x, y) voxel (runtime/graph/voxel_pooling.py)."""

    def events(xy_t):
        ev = np.zeros(len(xy_t), EVENT_DTYPE)
        for i, (x, y, t) in enumerate(xy_t):
            ev[i] = (x, y, t, 1)
        return ev

    inc = IncrementalGNN(net, 50_000)
    inc.update(events([(100, 100, 10), (101, 100, 20), (100, 101, 30), (101, 101, 40)]))
    assert inc.stage(1).pos.tolist() == [[100, 100], [101, 101]]  # t voxel 0, then the newest
    inc.update(events([(300, 200, 50)]))
    # (100+101+100+101)/4 = 100.5 -> pixel 100; the new event is alone in t voxel 1
    assert inc.stage(1).pos.tolist() == [[100, 100], [300, 200]]
    window = inc.graph.window_events()
    graphs = net.structure(window)
    np.testing.assert_array_equal(inc.stage(1).pos, graphs[1].pos)
    np.testing.assert_array_equal(inc.stage(4).pos, graphs[4].pos)
    # same-timestamp newcomers share the t/T = 1 voxel and nothing moves
    inc.update(events([(300, 201, 50)]))
    assert inc.stage(1).pos.tolist() == [[100, 100], [300, 200]]  # mean y 200.5 -> 200
    graphs = net.structure(inc.graph.window_events())
    for s in range(1, 5):
        np.testing.assert_array_equal(inc.stage(s).pos, graphs[s].pos)


def test_window_must_fit_the_time_normalisation(net):
    with pytest.raises(InputError, match="window_us"):
        IncrementalGNN(net, net.time_window_us + 1)


# ---------------------------------------------------------------- lazy pooled stages


def _lockstep_lazy(net, ev: np.ndarray, rng, window: int, max_batch: int, read_prob: float):
    """Eager and lazy states fed the same micro-batches (and frames); at random reads the lazy
    one's every stage equals the eager one's bit for bit (same rows, same kernel, same edge
    order), and the MACs of its updates plus its reads add up to its counter. Returns (eager
    MACs, lazy MACs, reads)."""
    eager = IncrementalGNN(net, window, capacity=64)
    lazy = IncrementalGNN(net, window, capacity=64, lazy=True)
    frames: dict[int, list[np.ndarray]] = {}
    kept: list[np.ndarray] = []
    kept_stamps: list[np.ndarray] = []
    lazy_sum = 0
    i = reads = 0
    while i < ev.size:
        if rng.random() < 0.1:
            maps = _random_maps(net, rng)
            frames[eager.set_frame(maps)] = maps
            lazy.set_frame(maps)
        batch = ev[i : i + int(rng.integers(0, max_batch + 1))]
        eager.update(batch)
        st_l = lazy.update(batch)
        lazy_sum += st_l.macs.total()
        # the update itself computes stage 0 only; the pooled stages wait for a read
        assert set(st_l.macs.per_stage()) <= {net.stages[0].name}
        i += batch.size
        batch = batch[batch["t"] > eager.graph.t_now - window]
        kept.append(batch)
        kept_stamps.append(np.full(batch.size, eager.frame_index, np.int64))
        if rng.random() < read_prob or i >= ev.size:
            fl = lazy.flush()
            lazy_sum += fl.macs.total() if fl is not None else 0
            assert not lazy.pending
            reads += 1
            for s in range(len(net.stages)):
                a, b = eager.stage(s), lazy.stage(s)
                np.testing.assert_array_equal(a.pos, b.pos)
                np.testing.assert_array_equal(a.src, b.src)
                np.testing.assert_array_equal(a.dst, b.dst)
                np.testing.assert_array_equal(a.feats, b.feats)
                np.testing.assert_array_equal(eager.stage_hidden(s), lazy.stage_hidden(s))
    assert lazy_sum == lazy.macs.total()
    # and the lazy state is the batch pass on the window (within the float32 tolerance)
    assert _assert_matches(lazy, net, np.concatenate(kept), np.concatenate(kept_stamps), frames)
    return eager.macs.total(), lazy.macs.total(), reads


@settings(
    max_examples=12,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 1200),
    duration=st.integers(5_000, 120_000),
    window=st.integers(3_000, 60_000),
    max_batch=st.sampled_from([1, 30, 400]),
    read_prob=st.sampled_from([0.05, 0.3, 1.0]),
)
def test_lazy_pooled_stages_equal_eager_and_batch(
    net, seed, n, duration, window, max_batch, read_prob
):
    rng = np.random.default_rng(seed)
    if max_batch == 1:
        n = min(n, 150)
    ev = random_events(rng, n, 320, 240, duration_us=duration, clustered=bool(seed % 2))
    _lockstep_lazy(net, ev, rng, window, max_batch, read_prob)


def test_lazy_with_mean_pooling_kernel_mode_and_re_search(rng):
    """Several updates between reads with expiry, re-searched lists, voxels that die and come
    back, mean pooling and kernel-mode stage 0."""
    net = _random_net(["kernel", "lut", "kernel", "lut", "kernel"], ["mean", "max", "mean", "max"])
    ev = _dense_patch(rng, 1500, 40_000)
    _lockstep_lazy(net, ev, rng, 8_000, 30, 0.2)


def test_lazy_reads_every_few_micro_batches_cost_less(net):
    """On a driving-like clip, 5 ms micro-batches read every 4th: the pooled stages run once per
    read, on the union of what changed, instead of at every micro-batch."""
    from eventad.sim.writer import ClipOptions, simulate_clip

    clip = simulate_clip(ClipOptions(scenario="rush-out", seed=1, n_frames=30))
    ev = clip.events[(clip.events["t"] > 1_300_000) & (clip.events["t"] <= 1_360_000)]
    eager = IncrementalGNN(net, 50_000)
    lazy = IncrementalGNN(net, 50_000, lazy=True)
    maps = _random_maps(net, np.random.default_rng(0))
    eager.set_frame(maps)
    lazy.set_frame(maps)
    t = ev["t"]
    full_passes = 0  # a read recomputes each pooled row at most once: <= a from-scratch pass
    for k, b in enumerate(range(1_305_000, 1_360_001, 5_000)):
        sel = ev[(t > b - 5_000) & (t <= b)]
        eager.update(sel, b)
        lazy.update(sel, b)
        if k % 4 == 3:
            np.testing.assert_array_equal(lazy.stage(4).feats, eager.stage(4).feats)
            full = batch_macs(net, net.structure(lazy.graph.window_events())).per_stage()
            full_passes += sum(v for s, v in full.items() if s != net.stages[0].name)
    assert not lazy.pending  # the last update was read
    stage0 = net.stages[0].name
    e_st, l_st = eager.macs.per_stage(), lazy.macs.per_stage()
    assert e_st[stage0] == l_st[stage0]  # stage 0 is computed at every update in both
    pooled_e = eager.macs.total() - e_st[stage0]
    pooled_l = lazy.macs.total() - l_st[stage0]
    # 3 computations on the union of 4 updates' changes instead of 12 (0.40x here)
    assert 0 < pooled_l < pooled_e
    pooled_no_build = sum(  # batch_macs has no offset-cache builds
        v for key, v in lazy.macs.counts.items() if not key.startswith(stage0 + ".")
        and not key.endswith("lutbuild")
    )  # fmt: skip
    assert pooled_no_build <= full_passes


# ---------------------------------------------------------------- bookkeeping kernels


def test_pair_count_kernel_equals_the_numpy_count(rng):
    from eventad.runtime.incremental.update_kernels import update_pair_counts

    for _ in range(20):
        m2 = int(rng.integers(1, 50))
        count = rng.integers(0, 3, m2).astype(np.int32)
        # removals only of existing edges (each removed edge was counted)
        pool = np.repeat(np.arange(m2), count)
        key_rem = rng.permutation(pool)[: int(rng.integers(0, pool.size + 1))]
        key_add = rng.integers(0, m2, int(rng.integers(0, 40)))
        before = count.copy()
        expect = before.copy()
        np.subtract.at(expect, key_rem, 1)
        np.add.at(expect, key_add, 1)
        gone, came = update_pair_counts(count, key_rem.astype(np.int64), key_add.astype(np.int64))
        np.testing.assert_array_equal(count, expect)
        np.testing.assert_array_equal(np.sort(gone), np.flatnonzero((before > 0) & (expect == 0)))
        np.testing.assert_array_equal(np.sort(came), np.flatnonzero((before == 0) & (expect > 0)))


def test_members_and_segment_max_kernels_equal_numpy(rng):
    from eventad.runtime.incremental.update_kernels import members_by_voxel, segment_max

    m = 30
    vox = rng.integers(0, m, 400)
    flag = rng.random(m) < 0.5
    members, mv, starts = members_by_voxel(vox, flag, m)
    sel = np.flatnonzero(flag[vox])
    order = np.argsort(vox[sel], kind="stable")
    np.testing.assert_array_equal(members, sel[order])
    np.testing.assert_array_equal(mv, vox[sel][order])
    np.testing.assert_array_equal(starts, np.flatnonzero(np.diff(mv, prepend=-1) != 0))
    za = rng.standard_normal((400, 3)).astype(np.float32)
    zb = rng.standard_normal((400, 2)).astype(np.float32)
    stamp = rng.integers(-1, 5, 400)
    x = rng.standard_normal((m, 5)).astype(np.float32)
    xs = rng.integers(-1, 5, m)
    x0, xs0 = x.copy(), xs.copy()
    red = np.maximum.reduceat(np.concatenate([za, zb], axis=1)[members], starts, axis=0)
    heads = mv[starts]
    segment_max(members, mv, za, zb, stamp, x, xs, False)
    np.testing.assert_array_equal(x[heads], red)
    np.testing.assert_array_equal(xs[heads], np.maximum.reduceat(stamp[members], starts))
    untouched = np.setdiff1d(np.arange(m), heads)
    np.testing.assert_array_equal(x[untouched], x0[untouched])
    x, xs = x0.copy(), xs0.copy()
    segment_max(members, mv, za, zb, stamp, x, xs, True)
    np.testing.assert_array_equal(x[heads], np.maximum(x0[heads], red))


def test_stream_max_kernels_are_segment_max_bit_for_bit(rng):
    """Members read in seq order (pool 1) give the sorted form's bits: signed zeros, NaN and
    ties included."""
    from eventad.runtime.incremental.update_kernels import (
        members_by_voxel,
        segment_max,
        stream_max,
        stream_max_flagged,
    )

    m, n = 25, 600
    vox = rng.integers(0, m, n)
    flag = rng.random(m) < 0.6
    za = rng.choice(np.array([-0.0, 0.0, 1.0, -1.0, 2.5, np.nan], np.float32), (n + 7, 3))
    zb = rng.standard_normal((n + 7, 4)).astype(np.float32)
    zb[rng.random(zb.shape) < 0.2] = -0.0
    stamp = rng.integers(-1, 6, n + 7)
    x0 = rng.standard_normal((m, 7)).astype(np.float32)
    xs0 = rng.integers(-1, 6, m)
    members, mv, _ = members_by_voxel(vox, flag, m)
    want, want_s = x0.copy(), xs0.copy()
    segment_max(members + 7, mv, za, zb, stamp, want, want_s, False)
    got, got_s = x0.copy(), xs0.copy()
    stream_max_flagged(vox, flag, 7, za, zb, stamp, got, got_s)
    assert want.tobytes() == got.tobytes() and np.array_equal(want_s, got_s)
    sel = np.flatnonzero(flag[vox])  # seq order
    want, want_s = x0.copy(), xs0.copy()
    segment_max(members + 7, mv, za, zb, stamp, want, want_s, True)
    got, got_s = x0.copy(), xs0.copy()
    stream_max(sel + 7, vox[sel], za, zb, stamp, got, got_s)
    assert want.tobytes() == got.tobytes() and np.array_equal(want_s, got_s)


def test_pair_slots_round_trip_and_refuse_far_pairs(rng):
    from eventad.runtime.incremental.update_kernels import pair_slots, slot_pairs

    nx, ny, nt1, ax, ay = 7, 5, 2, 2, 1
    nxy = nx * ny
    m = nxy * nt1
    vd = rng.integers(0, m, 300)
    vx, vy = vd % nxy % nx, vd % nxy // nx
    sx = np.clip(vx + rng.integers(-ax, ax + 1, vd.size), 0, nx - 1)
    sy = np.clip(vy + rng.integers(-ay, ay + 1, vd.size), 0, ny - 1)
    vs = sx + nx * sy + nxy * rng.integers(0, nt1, vd.size)
    keys = vs * m + vd
    slots = pair_slots(keys, m, nx, nxy, ax, ay)
    assert slots.min() >= 0 and slots.max() < m * (2 * ax + 1) * (2 * ay + 1) * nt1
    assert np.unique(slots).size == np.unique(keys).size  # one slot per pair
    np.testing.assert_array_equal(slot_pairs(slots, m, nx, nxy, ax, ay), keys)
    far = np.array([(0 + nx * 0) * m + (ax + 1)], np.int64)  # source 3 columns from destination
    with pytest.raises(ValueError, match="edge radius"):
        pair_slots(far, m, nx, nxy, ax, ay)


def test_lazy_work_measurement_reads_at_frames_and_head_ticks(net):
    """measure_async_work(lazy=True): the pooled stages run at frames and head ticks only; the
    per-update MACs (a read counted at its boundary) add up to the layers' total, stage 0 is
    the eager count, and with reads rarer than micro-batches the pooled work is smaller."""
    from eventad.runtime.capacity.layer_macs import measure_async_work
    from eventad.sim.writer import ClipOptions, simulate_clip

    clip = simulate_clip(ClipOptions(scenario="rush-out", seed=1, n_frames=30))
    ev = clip.events[(clip.events["t"] > 1_300_000) & (clip.events["t"] <= 1_360_000)]
    kw = dict(
        micro_batch_us=5_000, head_rate_ms=20.0, frame_times_us=[1_350_000], t_start=1_300_000
    )
    eager = measure_async_work(ev, net, 50_000, **kw)
    lazy = measure_async_work(ev, net, 50_000, lazy=True, **kw)
    assert sum(lazy.update_macs) == lazy.macs
    assert lazy.update_is_frame == eager.update_is_frame
    assert lazy.layers[0].macs == eager.layers[0].macs
    reads = sum(lazy.update_is_frame) + sum(lazy.update_is_head_tick)
    assert 0 < reads < lazy.updates
    pooled = [sum(m.layers[i].macs for i in range(1, 5)) for m in (eager, lazy)]
    assert 0 < pooled[1] < pooled[0]


def test_kernel_mode_offset_cache_when_full_keeps_what_the_request_uses(net, rng):
    """A small offset cache overflows on every request: each returned W(dx, dy) equals the one
    of an unbounded cache (the same basis product), entry 0 is the root weight, and only
    offsets missing from the cache are built (lutbuild MACs)."""
    from eventad.runtime.incremental.network import MacCounter, _Conv

    w = net.stages[1].conv_a
    assert w.mode == "kernel"
    ci, co = w.root.shape
    p = net.params
    small = _Conv(w, "t", p.width, p.height, cache_bytes=40 * 4 * ci * co)  # 40 entries
    big = _Conv(w, "t", p.width, p.height)
    side = 2 * w.radius + 1
    macs = MacCounter()
    for _ in range(6):
        key = rng.integers(0, side * side, 30)  # <= 30 distinct offsets per request
        key[rng.random(30) < 0.2] = -1  # root terms
        built0 = macs.counts.get("t.lutbuild", 0)
        cached = np.unique(key[key >= 0][small.slot[key[key >= 0]] >= 0])
        idx_s, tab_s = small.weights_of_keys(key, macs)
        idx_b, tab_b = big.weights_of_keys(key, MacCounter())
        np.testing.assert_array_equal(tab_s[idx_s], tab_b[idx_b])
        np.testing.assert_array_equal(
            tab_s[idx_s[key < 0]], np.broadcast_to(w.root, (int((key < 0).sum()), ci, co))
        )
        n_new = np.unique(key[key >= 0]).size - cached.size
        assert macs.counts.get("t.lutbuild", 0) - built0 == n_new * 4 * ci * co
        assert small.n_cached <= small.max_entries
        built1 = macs.counts.get("t.lutbuild", 0)
        idx_s, tab_s = small.weights_of_keys(key, macs)  # all cached now: nothing is built
        np.testing.assert_array_equal(tab_s[idx_s], tab_b[idx_b])
        assert macs.counts.get("t.lutbuild", 0) == built1


def test_kernel_mode_offset_cache_reuses_the_least_recently_used_entries(net, rng):
    """A full cache gives the entries of the offsets used longest ago to the missing ones and
    keeps every other entry: after requests A, B, C (C overflows by 6), B is still cached and A
    lost exactly 6 offsets. (Dropping every offset C does not use rebuilt all of B.)"""
    from eventad.runtime.incremental.network import MacCounter, _Conv

    w = net.stages[1].conv_a
    ci, co = w.root.shape
    p = net.params
    small = _Conv(w, "t", p.width, p.height, cache_bytes=40 * 4 * ci * co)  # 40 entries
    big = _Conv(w, "t", p.width, p.height)
    assert small.max_entries == 40
    side = 2 * w.radius + 1
    a, b, c = np.split(rng.choice(side * side, 45, replace=False), [20, 35])
    macs = MacCounter()

    def built(key) -> int:
        before = macs.counts.get("t.lutbuild", 0)
        idx_s, tab_s = small.weights_of_keys(key, macs)
        idx_b, tab_b = big.weights_of_keys(key, MacCounter())
        np.testing.assert_array_equal(tab_s[idx_s], tab_b[idx_b])
        return (macs.counts.get("t.lutbuild", 0) - before) // (4 * ci * co)

    assert (built(a), built(b)) == (20, 15)  # 1 + 35 entries in use
    assert built(c) == 10  # 4 free entries, then 6 of A's
    assert small.n_cached == 40
    assert built(b) == 0
    assert built(a) == 6  # into 6 of C's entries (C used before B)
    assert built(np.concatenate([b, c])) == 6  # C's 6, into A's entries
    assert small.n_cached <= small.max_entries


def test_offset_cache_size_is_an_option_and_checked(net):
    from eventad.runtime.core.errors import InputError
    from eventad.runtime.incremental.network import IncrementalGNN

    for bad in (0, -1.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match="offset_cache_mb"):
            IncrementalGNN(net, 50_000, offset_cache_mb=bad)
    small = IncrementalGNN(net, 50_000, offset_cache_mb=1)
    conv = next(c for pair in small.convs for c in pair if c.kernel)
    assert conv.max_entries == max(16, (1 << 20) // (4 * conv.c_in * conv.c_out))


def test_kernel_mode_request_larger_than_the_offset_cache(net, rng):
    """One request with more distinct offsets than the cache holds (dagr-l's 128x128 layers
    hold 256 in 16 MiB; a pooled level asks for more): a table of that request only, equal to
    an unbounded cache's weights; cached offsets are not rebuilt, the cache is unchanged.
    Before, the build wrote past the end of the cache (a segfault in `eventad bench budget
    --configs dagr-l`)."""
    from eventad.runtime.incremental.network import MacCounter, _Conv

    w = net.stages[1].conv_a
    ci, co = w.root.shape
    p = net.params
    small = _Conv(w, "t", p.width, p.height, cache_bytes=40 * 4 * ci * co)  # 40 entries
    big = _Conv(w, "t", p.width, p.height)
    side = 2 * w.radius + 1
    assert side * side > 150
    macs = MacCounter()
    first = rng.choice(side * side, 20, replace=False)
    small.weights_of_keys(first, macs)  # 20 offsets cached
    slot, n_cached = small.slot.copy(), small.n_cached
    key = np.concatenate([rng.choice(side * side, 150, replace=False), first[:5], [-1, -1]])
    rng.shuffle(key)
    built0 = macs.counts["t.lutbuild"]
    idx_s, tab_s = small.weights_of_keys(key, macs)
    idx_b, tab_b = big.weights_of_keys(key, MacCounter())
    np.testing.assert_array_equal(tab_s[idx_s], tab_b[idx_b])
    np.testing.assert_array_equal(tab_s[idx_s[key < 0]], np.broadcast_to(w.root, (2, ci, co)))
    n_new = np.setdiff1d(key[key >= 0], first).size
    assert macs.counts["t.lutbuild"] - built0 == n_new * 4 * ci * co
    assert small.n_cached == n_cached and np.array_equal(small.slot, slot)
    built = macs.counts["t.lutbuild"]
    idx_s, tab_s = small.weights_of_keys(first, macs)  # the cache still serves, unrebuilt
    idx_b, tab_b = big.weights_of_keys(first, MacCounter())
    np.testing.assert_array_equal(tab_s[idx_s], tab_b[idx_b])
    assert macs.counts["t.lutbuild"] == built


def test_basis_weight_kernel_is_the_einsum_bit_for_bit(rng):
    from eventad.runtime.graph.spline import spline_basis
    from eventad.runtime.incremental.update_kernels import basis_weights

    k64 = rng.standard_normal((25, 9, 7))
    idx, w = spline_basis(rng.random((50, 2)), 5)
    want = np.einsum("ek,ekio->eio", w, k64[idx]).astype(np.float32)
    out = np.empty((50, 9, 7), np.float32)
    basis_weights(idx, w, k64, out, np.arange(50))
    np.testing.assert_array_equal(out, want)
    rows = rng.permutation(80)[:50]  # into chosen rows of a larger table (the cache's free ones)
    table = np.full((80, 9, 7), np.nan, np.float32)
    basis_weights(idx, w, k64, table, rows)
    np.testing.assert_array_equal(table[rows], want)
    assert np.isnan(np.delete(table, rows, axis=0)).all()  # nothing else written


def test_replace_keys_is_the_numpy_set_update(rng):
    from eventad.runtime.incremental.update_kernels import replace_keys

    for n in (0, 1, 50, 3000):
        keys = np.unique(rng.integers(0, 10_000, n))
        gone = np.sort(rng.choice(keys, rng.integers(0, keys.size + 1), replace=False))
        pool = np.setdiff1d(np.arange(10_000), keys)
        came = np.sort(rng.choice(pool, int(rng.integers(0, 200)), replace=False))
        want = np.union1d(keys[~np.isin(keys, gone, assume_unique=True)], came)
        np.testing.assert_array_equal(replace_keys(keys, gone, came), want)


def test_lazy_read_work_is_reported_by_the_next_update(net, rng):
    """Lazy mode: stages 1..4 that a read computes are reported by the next update (or flush),
    so the reports add up to ``macs``; without the read that update would not report them."""
    ev = random_events(rng, 3000, 320, 240, duration_us=30_000)
    maps = _random_maps(net, rng)
    a, b = IncrementalGNN(net, 20_000, lazy=True), IncrementalGNN(net, 20_000, lazy=True)
    reports = {id(a): 0, id(b): 0}
    chunks = np.array_split(ev, 3)
    for g in (a, b):
        g.set_frame(maps)
        reports[id(g)] += g.update(chunks[0]).macs.total()
    read_macs = a.macs.total()
    a.stage(4)  # computes the pending stages 1..4
    read_macs = a.macs.total() - read_macs
    assert read_macs > 0
    got_a, got_b = a.update(chunks[1]), b.update(chunks[1])
    assert got_a.macs.total() > got_b.macs.total()  # a's includes what the read computed
    for g, got in ((a, got_a), (b, got_b)):
        reports[id(g)] += got.macs.total()
        last = g.flush()
        reports[id(g)] += last.macs.total() if last is not None else 0
        assert reports[id(g)] == g.macs.total()
