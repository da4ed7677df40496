"""`eventad bench async` measurement helpers: stage breakdown bookkeeping and thread scaling.

Timings themselves are not asserted (a shared machine); what must hold is the accounting: the
exclusive parts add up to the update time, every part is non-negative up to timer resolution,
and the outputs at 1 thread and at every core are bitwise identical.
"""

from __future__ import annotations

import pytest

from eventad.benchmarks import async_runtime as ba
from eventad.runtime.model.bundle import load_bundle


@pytest.fixture(scope="module")
def stream(tiny_bundle):
    b = load_bundle(tiny_bundle)
    cfg = b.config
    ev = ba.constant_rate_events(200_000, 300_000, cfg.sensor.width, cfg.sensor.height)
    return b.graph_network(), ev, cfg.graph.window_us


def test_stage_ms_adds_up(stream):
    net, ev, window = stream
    r = ba.throughput(net, ev, window, 50_000, 150_000, 100_000, warm_us=100_000)
    sm = r["stage_ms"]
    parts = {k: v for k, v in sm.items() if k != "total"}
    assert {"graph_build", "stage0", "pool1", "conv1.spline", "other"} <= set(parts)
    assert sum(parts.values()) == pytest.approx(sm["total"], rel=1e-9)
    assert all(v > -1e-3 for v in parts.values()), parts  # exclusive parts: none negative
    assert r["events"] > 0 and r["events_per_s"] > 0


def test_thread_scaling_identical(stream):
    net, ev, window = stream
    out = ba.thread_scaling(net, ev, window, 50_000, 150_000, 100_000)
    assert out["identical"]
    assert set(out["runs"]) == {str(k) for k in out["threads"]}
    digests = {r["output_digest"] for r in out["runs"].values()}
    assert len(digests) == 1
    if len(out["threads"]) > 1:
        assert 0.0 <= out["model"]["parallel_fraction"] <= 1.0
        assert 1.0 <= out["model"]["speedup_12_cores"] <= 12.0
        pipe = out["pipelined"]
        assert pipe["run"]["pipeline"] and pipe["run"]["output_digest"] in digests
        assert pipe["run"]["macs"] == out["runs"]["1"]["macs"]  # the same work, every MAC once
        assert 0.0 <= pipe["parallel_fraction"] <= 1.0
        for busy in pipe["cores_busy"].values():  # CPU seconds / wall seconds: 0 < x <= cores
            assert 0.0 < busy <= max(out["threads"]) + 0.5
        st = out["model"]["stages"]
        lanes = st["pipelined_lanes"]
        t1 = sum(v for k, v in out["runs"]["1"]["stage_ms"].items() if k not in ("total", "other"))
        assert sum(lanes.values()) == pytest.approx(t1, rel=1e-9)  # the lanes cover the update
        # the pipelined bound is at least the eager one: the worker's lane moves off the update
        assert st["parallel_fraction_structural_pipelined"] >= st["parallel_fraction_structural"]
        two = st["pipelined_two_cores"]  # the worker's parts and the caller's pool 1 in series
        worker = two["chain_ms"] - out["runs"]["1"]["stage_ms"]["pool1"]
        assert two["caller_lane_ms"] + worker == pytest.approx(t1, rel=1e-9)
        assert 1.0 <= two["speedup_unshared"] <= 2.0 + 1e-9
        lim = pipe["cpu_limit"]  # events/s = cores busy / CPU per event, in every run
        for r in (out["runs"]["1"], pipe["run"]):
            assert r["events_per_s"] * r["cpu_us_per_event"] / 1e6 == pytest.approx(
                r["cores_busy"], rel=1e-9
            )
        cpu1 = out["runs"]["1"]["cpu_us_per_event"]
        assert lim["events_per_s_limit"] == pytest.approx(lim["cores"] * 1e6 / cpu1, rel=1e-12)
        busy_share = lim["cores_busy"] / lim["cores"]
        assert lim["fraction_of_limit"] == pytest.approx(
            busy_share / lim["cpu_per_event_vs_1_thread"], rel=1e-9
        )
        assert {"stage0", "stages1_4", "stages1_4_wait"} <= set(lim["parts"])
        assert all(v["off_cpu_ms"] >= 0.0 and v["cpu_ms"] >= 0.0 for v in lim["parts"].values())


def test_pipelined_stage_ms_adds_up_without_the_worker(stream):
    """Pipelined: the worker's parts overlap the update's, so "other" leaves them out and the
    update's own parts (the wait for the worker included) add up to its time."""
    net, ev, window = stream
    r = ba.throughput(net, ev, window, 50_000, 150_000, 100_000, warm_us=100_000, pipeline=True)
    sm = r["stage_ms"]
    own = {k: v for k, v in sm.items() if k != "total" and k not in ba.BESIDE_PARTS}
    own = {k: v for k, v in own.items() if not k.endswith(".spline") or k.startswith("conv1")}
    assert sum(own.values()) == pytest.approx(sm["total"], rel=1e-9)
    assert all(v > -1e-3 for v in sm.values()), sm


def test_stage_timer_counts_each_parts_own_thread_cpu():
    """``cpu_seconds`` is the CPU time of the thread in the part: a part that sleeps on a worker
    thread while the main thread computes shows its wall time off the CPU (a process-wide clock
    would give it the main thread's CPU)."""
    import threading
    import time

    from eventad.runtime.core.progress import StageTimer

    timer = StageTimer(("never",))
    stop = threading.Event()

    def sleeper() -> None:
        with timer.part("sleep"):
            time.sleep(0.2)
        stop.set()

    t = threading.Thread(target=sleeper)
    t.start()
    with timer.part("spin"):
        x = 0
        while not stop.is_set():  # the main thread computes the whole time the worker sleeps
            x += 1
    t.join()
    assert timer.seconds["never"] == timer.cpu_seconds["never"] == 0.0
    assert timer.seconds["sleep"] >= 0.2
    assert timer.cpu_seconds["sleep"] < 0.5 * timer.seconds["sleep"]
    # one thread's CPU time never exceeds its wall time (clock resolution: 1 ms of slack)
    assert 0.0 < timer.cpu_seconds["spin"] <= timer.seconds["spin"] + 1e-3
