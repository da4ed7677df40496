"""The asynchronous loop: batch-equal at frames, inter-frame head updates, overload policies.

Tolerances (issue 11, tests/tolerance.py): two float32 paths of the same model (async vs batch,
micro-batches by count vs by time) agree within twice one path's bound against the exact
function: scores `prob_bound`, features ``atol + rtol * max|f|``, with ``rtol = weights_rtol``
of the model (or its graph branch). Frame scores with and without inter-frame peeks run the
same inputs through the same kernels: bitwise equal. The overload test runs on a deterministic
clock (`CostClock`), so its bounds are exact and independent of this machine's speed and load.
"""

from __future__ import annotations

import numpy as np
import pytest

from eventad.runtime.core.errors import InputError
from eventad.runtime.incremental.reference import IncrementalGNN
from eventad.runtime.loops.batch import OnnxBackend, run_clip
from eventad.runtime.loops.realtime import (
    ArraySource,
    RealtimeOptions,
    SyntheticStream,
    TrackBook,
    detection_delay_ms,
    run_clip_async,
    run_realtime,
)
from eventad.runtime.model.bundle import load_bundle
from tests.conftest import synthetic_clip
from tests.tolerance import EPS32, max_abs_error, prob_bound, weights_rtol


@pytest.fixture(scope="module")
def backend(tiny_bundle):
    return OnnxBackend(load_bundle(tiny_bundle), threads=1)


@pytest.fixture(scope="module")
def cfg(tiny_bundle):
    return load_bundle(tiny_bundle).config


@pytest.fixture(scope="module")
def model(cfg):
    """The torch model the tiny bundle was exported from (seed 0): its weights size the bounds."""
    from eventad.export.model import build_model

    return build_model(cfg, seed=0)


def _frame_scores(rows):
    fr = [r for r in rows if r.get("kind", "frame") == "frame"]
    return np.array([r["score"] for r in fr]), [(r["frame"], r["track_id"]) for r in fr]


def test_refresh_policy_reproduces_the_batch_runtime(backend, cfg, model):
    clip = synthetic_clip(n_frames=3)
    ref = run_clip(clip, backend, cfg)
    res = run_clip_async(
        clip, backend, cfg, RealtimeOptions(head_rate_ms=None), frame_policy="refresh"
    )
    s_ref, k_ref = _frame_scores(ref.rows)
    s_rt, k_rt = _frame_scores(res.rows)
    assert k_rt == k_ref and len(k_ref) == 9
    assert max_abs_error(s_rt, s_ref) <= 2 * prob_bound(s_ref, weights_rtol(model))
    # the default (insertion) policy differs only through the image features of older events
    ins = run_clip_async(clip, backend, cfg, RealtimeOptions(head_rate_ms=None))
    assert _frame_scores(ins.rows)[1] == k_ref
    assert np.abs(_frame_scores(ins.rows)[0] - s_ref).max() < 0.1


def test_inter_frame_updates_peek_without_changing_frame_scores(backend, cfg):
    clip = synthetic_clip(n_frames=3)
    plain = run_clip_async(clip, backend, cfg, RealtimeOptions(head_rate_ms=None))
    inter = run_clip_async(clip, backend, cfg, RealtimeOptions(head_rate_ms=10.0))
    s0, k0 = _frame_scores(plain.rows)
    s1, k1 = _frame_scores(inter.rows)
    assert k0 == k1
    # head states committed at frames only: the frame calls get the same inputs -> same bits
    np.testing.assert_array_equal(s1, s0)
    between = [r for r in inter.rows if r["kind"] == "inter"]
    times = sorted({r["t_us"] for r in between})
    frames = set(clip.frame_times_us.tolist())
    assert times and not frames & set(times)
    assert all(t % 10_000 == 0 for t in times)
    # 4 head ticks between two frames 50 ms apart, 3 tracks each
    assert inter.summary()["head_inter"] == len(times) == 2 * 4
    assert len(between) == 3 * len(times)
    # after its second frame, a track's box moves with its velocity (6 px per 50 ms here)
    t1 = int(clip.frame_times_us[1])
    b0 = [r["box"][0] for r in between if r["track_id"] == 1 and r["t_us"] > t1]
    # float32 boxes < 320 px: each position is rounded (eps32/2 relative), a difference of two
    # of them and the velocity step add a few ulps of 320: 4 eps32 x 320
    np.testing.assert_allclose(np.diff(b0), 6 * 10 / 50, rtol=0, atol=4 * EPS32 * 320)
    first = [r["box"][0] for r in between if r["track_id"] == 1 and r["t_us"] < t1]
    assert len(set(first)) == 1  # seen once: carried without motion


def test_track_book_carries_boxes_by_velocity():
    tb = TrackBook(320, 240)
    tb.observe(0, np.array([7]), np.array([[10, 20, 30, 40]], np.float32))
    ids, b = tb.boxes_at(25_000)
    np.testing.assert_allclose(b, [[10, 20, 30, 40]])  # seen once: velocity 0
    tb.observe(50_000, np.array([7, 8]), np.array([[20, 10, 30, 44], [5, 5, 5, 5]], np.float32))
    ids, b = tb.boxes_at(75_000)
    assert ids.tolist() == [7, 8]
    # half a frame further: box + v * dt in float32, a few roundings of values <= 46
    np.testing.assert_allclose(b[0], [25, 5, 30, 46], rtol=0, atol=4 * EPS32 * 46)
    np.testing.assert_allclose(b[1], [5, 5, 5, 5])
    _, far = tb.boxes_at(10_000_000)
    assert far[0, 1] == 0 and far[0, 0] == 319  # clipped to the sensor


def test_detection_delay():
    rows = [
        {"t_us": t, "track_id": k, "score": s}
        for t, k, s in [(90, 3, 0.9), (100, 3, 0.2), (105, 1, 0.95), (110, 3, 0.7), (150, 3, 0.8)]
    ]
    assert detection_delay_ms(rows, 100, [3], 0.5) == pytest.approx(0.010)
    assert detection_delay_ms(rows, 100, [3], 0.99) is None


class CostClock:
    """A deterministic clock for the paced loop: wall time advances only by ``sleep`` and by a
    fixed cost per graph update, ``overhead_s + per_event_s * events`` (a machine of
    ``1 / per_event_s`` events/s), so the overload behaviour does not depend on this machine's
    speed or load (the loop reads time only through ``clock``/``sleep``: run_realtime)."""

    def __init__(self, per_event_s: float, overhead_s: float) -> None:
        self.t = 0.0
        self.per_event_s, self.overhead_s = per_event_s, overhead_s

    def __call__(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += max(0.0, seconds)

    def charge(self, gnn: IncrementalGNN) -> IncrementalGNN:
        """Make every ``gnn.update`` advance the clock by its cost (this instance only)."""
        update = gnn.update

        def costed(events, t_now):
            self.t += self.overhead_s + self.per_event_s * int(events.shape[0])
            return update(events, t_now)

        gnn.update = costed
        return gnn


# the modelled machine: 5 us per event + 0.1 ms per update = 200 k events/s, 15x below 3 M/s
PER_EVENT_S, OVERHEAD_S = 5e-6, 1e-4


def _overload_run(backend, policy: str, rate: float = 3e6, duration_us: int = 600_000, clock=None):
    net = backend.gnn
    gnn = IncrementalGNN(net, 50_000)
    src = SyntheticStream(rate, duration_us, 320, 240, seed=3)
    opts = RealtimeOptions(
        micro_batch_us=5_000,
        head_rate_ms=None,
        max_speed=False,
        queue_events=4_000,
        max_lag_ms=20.0,
        overload=policy,
        max_window_events=30_000,
    )
    if clock is None:
        res = run_realtime(src, gnn, opts)
    else:
        res = run_realtime(src, clock.charge(gnn), opts, clock=clock, sleep=clock.sleep)
    return res, src, gnn


@pytest.mark.parametrize("policy", ["drop-oldest", "subsample"])
def test_overload_drops_are_counted_and_lag_is_bounded(backend, policy):
    clock = CostClock(PER_EVENT_S, OVERHEAD_S)
    res, src, gnn = _overload_run(backend, policy, clock=clock)
    s = res.summary()
    assert s["events_in"] == src.generated  # every event is processed or counted as dropped
    assert s["events_in"] == s["events_processed"] + s["events_dropped"]
    # every processed event was charged to the clock: the modelled machine (200 k ev/s) ran
    assert s["events_processed"] * PER_EVENT_S <= res.wall_s + 1e-9
    assert s["events_dropped"] > s["events_processed"]
    if policy == "subsample":
        assert s["dropped"]["dropped_subsample"] > 0
        assert max(u["subsample"] for u in res.updates) > 1
    # The lag recorded at a boundary is max(lag before any drop, lag after the update). Before:
    # at most the previous boundary's end lag; after: the lag left by the policy (<= the limit L
    # without a drop; < L + one micro-batch after one) plus the update's own time. The policy
    # acts past L (drop-oldest) or past 4 L (subsample's backstop), so with time only from
    # the clock: max lag <= k L + micro-batch + worst update, k = 1 or 4. Exact, no slack.
    worst_update_ms = max(u["latency_ms"] for u in res.updates)
    assert worst_update_ms <= 1e3 * (OVERHEAD_S + PER_EVENT_S * 4_000) + 1e-6
    k = 1 if policy == "drop-oldest" else 4
    assert s["lag_ms"]["max"] <= k * 20.0 + 5.0 + worst_update_ms + 1e-6
    assert s["lag_ms"]["max"] > 20.0  # it was overloaded
    assert gnn.graph.num_live <= 30_000
    assert res.peak_state_bytes <= gnn.bytes_bound(30_000, 4_000)


def test_block_policy_never_drops(backend):
    res, src, _ = _overload_run(backend, "block", rate=2e6, duration_us=60_000)
    s = res.summary()
    assert s["events_dropped"] == s["dropped"]["dropped_queue"] + s["dropped"]["dropped_window"]
    assert s["dropped"]["dropped_lag"] == 0 and s["dropped"]["dropped_subsample"] == 0
    assert s["blocked_s"] > 0  # the source had to wait


def test_max_speed_processes_everything(backend):
    ev = synthetic_clip(n_frames=2).events
    gnn = IncrementalGNN(backend.gnn, 50_000)
    res = run_realtime(
        ArraySource(ev), gnn, RealtimeOptions(micro_batch_us=2_000, head_rate_ms=None)
    )
    s = res.summary()
    assert s["events_processed"] == ev.size and s["events_dropped"] == 0
    t0, t1 = int(ev["t"][0]), int(ev["t"][-1])
    assert s["updates"] == (t1 + 1_999) // 2_000 - t0 // 2_000
    assert s["macs_per_event"] > 0


def test_bad_options():
    with pytest.raises(InputError, match="overload"):
        RealtimeOptions(overload="panic")
    with pytest.raises(InputError, match="micro_batch_us"):
        RealtimeOptions(micro_batch_us=0)


def test_cli_run_async(tiny_bundle, tmp_path, capsys):
    import json

    from eventad.cli import main
    from eventad.sim.writer import ClipOptions, simulate_clip, write_clip

    clip = write_clip(
        simulate_clip(ClipOptions(scenario="normal", seed=2, n_frames=3)), tmp_path / "clip"
    )
    out = tmp_path / "scores.jsonl"
    code = main(
        [
            "run",
            str(tiny_bundle),
            str(clip),
            "--mode",
            "async",
            "--max-speed",
            "--head-rate-ms",
            "10",
            "--out",
            str(out),
            "--json",
        ]
    )
    assert code == 0
    s = json.loads(capsys.readouterr().out)
    assert s["mode"] == "async" and s["frames"] == 3 and s["events_dropped"] == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == s["objects"] and {r["kind"] for r in rows} == {"frame", "inter"}
    assert (
        main(["run", str(tiny_bundle), str(clip), "--mode", "async", "--micro-batch-ms", "0"]) == 2
    )


def test_micro_batches_by_count_reach_the_same_state(backend, model):
    ev = synthetic_clip(n_frames=2).events
    states = []
    for cap in (0, 97):
        gnn = IncrementalGNN(backend.gnn, 50_000)
        res = run_realtime(
            ArraySource(ev),
            gnn,
            RealtimeOptions(micro_batch_us=20_000, micro_batch_events=cap, head_rate_ms=None),
        )
        states.append(gnn.stage(4))
        n_updates = sum(u["updates"] for u in res.updates)
        assert res.summary()["events_processed"] == ev.size
        if cap:
            assert all(u["events"] <= cap * u["updates"] for u in res.updates)
            assert n_updates >= ev.size // cap
    # two float32 evaluation orders of the graph branch: twice one's bound (module docstring)
    ref = states[0].feats
    bound = 2 * (8 * EPS32 + weights_rtol(model.graph) * float(np.abs(ref).max()))
    assert max_abs_error(states[1].feats, ref) <= bound
    np.testing.assert_array_equal(states[1].pos, states[0].pos)


def _clip_run(clip, backend, cfg, opts, image=None):
    """run_realtime over a clip as run_clip_async builds it; ``image`` replaces the CNN call."""
    from eventad.runtime.loops.realtime import clip_feed, head_runner, stream_span

    feed = clip_feed(clip, backend, cfg)
    if image is not None:
        feed.image = image
    head = head_runner(backend, cfg)
    t0, t1 = stream_span(clip.events["t"], clip.frame_times_us)
    gnn = IncrementalGNN(backend.gnn, cfg.graph.window_us)
    return run_realtime(ArraySource(clip.events, t0, t1), gnn, opts, frames=feed, head=head)


@pytest.mark.parametrize("max_speed", [True, False])
def test_frame_overlap_gives_the_serial_results_bit_for_bit(backend, cfg, max_speed):
    """The CNN runs on a worker thread beside the updates, yet the maps become current at the
    frame's boundary: every row (scores, boxes) equals the serial loop's exactly."""
    import threading

    clip = synthetic_clip(n_frames=4)
    runs = {}
    for overlap in (False, True):
        seen: list[tuple[str, int]] = []

        def image(x, _seen=seen):
            _seen.append((threading.current_thread().name, int(x.size)))
            return backend.image(x)

        opts = RealtimeOptions(
            head_rate_ms=10.0,
            max_speed=max_speed,
            speed=50.0,  # paced: 50x real time, no overload within these limits
            max_lag_ms=1e6,
            overlap_frames=overlap,
        )
        res = _clip_run(clip, backend, cfg, opts, image=image)
        assert res.summary()["events_dropped"] == 0 and res.counters["frames"] == 4
        names = {n for n, _ in seen}
        assert len(seen) == 4  # each frame's CNN once (no frame computed twice)
        if overlap:
            assert all(n.startswith("eventad-cnn") for n in names)
        else:
            assert names == {threading.current_thread().name}
        runs[overlap] = res
    a, b = runs[False].rows, runs[True].rows
    assert len(a) == len(b) > 0 and {r["kind"] for r in a} == {"frame", "inter"}
    for ra, rb in zip(a, b, strict=True):
        assert ra["score"] == rb["score"] and ra["box"] == rb["box"]
        assert (ra["t_us"], ra["track_id"], ra["kind"]) == (rb["t_us"], rb["track_id"], rb["kind"])
    assert all("frame_wait_ms" in u for u in runs[True].updates)


def test_frame_overlap_raises_the_workers_error(backend, cfg):
    import threading

    clip = synthetic_clip(n_frames=3)
    calls = []

    def image(x):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("cnn failed on frame 1")
        return backend.image(x)

    before = {t.name for t in threading.enumerate()}
    with pytest.raises(RuntimeError, match="cnn failed on frame 1"):
        _clip_run(clip, backend, cfg, RealtimeOptions(head_rate_ms=None), image=image)
    workers = {t.name for t in threading.enumerate() if t.name.startswith("eventad-cnn")}
    assert not workers - before  # the worker thread was shut down
