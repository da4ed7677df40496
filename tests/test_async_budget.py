"""The budget of the asynchronous runtime: work from its counters, host calibration of its
update rate and overhead, latency per micro-batch, max event rate, and `eventad bench budget`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eventad.runtime.capacity.async_calibration import solve_overhead
from eventad.runtime.capacity.budget import (
    BudgetOptions,
    StreamLoad,
    estimate_work,
    evaluate_chip,
    latency_estimate,
    max_event_rate,
    model_spec_from_manifest,
)
from eventad.runtime.capacity.chip_profiles import load_profile
from eventad.runtime.capacity.layer_macs import (
    AsyncLayerCounts,
    AsyncWorkMeasurement,
    ConvCounts,
    measure_async_work,
)
from eventad.runtime.core.errors import InputError
from tests.test_budget import CHIP, tiny_manifest


def _chip_with(tmp_path, tops: float, extra: str):
    """tests/test_budget.py's test chip (10 % gather, 50 % dense, 50 % bandwidth) plus ``extra``
    TOML."""
    path = tmp_path / "test-chip.toml"
    path.write_text(CHIP.format(tops=tops, gbps=1000.0) + "\n" + extra)
    return load_profile(path)


@pytest.fixture(scope="module")
def sim_clip(tmp_path_factory):
    """A 10-frame (0.5 s) simulated clip folder: long enough for a quick async calibration."""
    from eventad.sim.writer import ClipOptions, simulate_clip, write_clip

    out = tmp_path_factory.mktemp("clips") / "clip"
    return write_clip(simulate_clip(ClipOptions(scenario="normal", seed=0, n_frames=10)), out)


def _clip_parts(tiny_bundle, sim_clip, n_frames=4):
    import dataclasses

    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    bundle = load_bundle(tiny_bundle)
    clip = read_clip(sim_clip)
    t = clip.events["t"]
    hi = np.searchsorted(t, clip.frame_times_us[n_frames - 1], side="right")
    sub = dataclasses.replace(
        clip,
        frame_times_us=clip.frame_times_us[:n_frames],
        frame_paths=clip.frame_paths[:n_frames],
        events=clip.events[:hi],
    )
    return bundle, sub


def test_counters_equal_the_asynchronous_run(tiny_bundle, sim_clip):
    from eventad.runtime.loops.batch import OnnxBackend
    from eventad.runtime.loops.realtime import RealtimeOptions, run_clip_async
    from eventad.runtime.model.preprocess import preprocess_image

    bundle, sub = _clip_parts(tiny_bundle, sim_clip)
    backend = OnnxBackend(bundle)
    img = bundle.config.image

    def maps(i):
        return backend.image(preprocess_image(sub.frame(i), img))[0]

    m = measure_async_work(
        sub.events,
        backend.gnn,
        bundle.config.graph.window_us,
        micro_batch_us=5_000,
        head_rate_ms=5.0,
        frame_times_us=sub.frame_times_us,
        frame_maps=maps,
    )
    res = run_clip_async(
        sub,
        backend,
        bundle.config,
        RealtimeOptions(micro_batch_us=5_000, head_rate_ms=5.0, max_speed=True),
    )
    assert m.events == res.counters["events_processed"] == sub.events.shape[0]
    assert m.update_macs == tuple(u["macs"] for u in res.updates)
    assert m.macs == res.macs > 0
    assert sum(m.update_is_frame) == res.counters["frames"] == 4
    assert sum(m.update_is_head_tick) >= res.counters["head_inter"] > 0
    # rows and messages reproduce every MAC of every layer
    for lay in m.layers:
        mats = sum((c.rows + c.messages) * c.c_in * c.c_out + c.lutbuild_macs for c in lay.convs)
        c_out = lay.convs[0].c_out
        assert mats + lay.skip_rows * lay.skip_c_in * c_out == lay.macs
    assert m.layers[0].convs[0].messages >= m.layers[0].convs[0].rows  # self edges at least
    # without frame maps the counts differ a little (value-dependent recomputation) but not much
    zero = measure_async_work(
        sub.events, backend.gnn, bundle.config.graph.window_us, frame_times_us=sub.frame_times_us
    )
    assert zero.macs == pytest.approx(m.macs, rel=0.05)
    with pytest.raises(InputError, match="no events"):
        measure_async_work(sub.events[:0], backend.gnn, 50_000)


def _measurement(events=1000, stream_s=0.5):
    """Hand-made counters for tiny_manifest()'s layers: rows 500 / (k + 1), 4 messages per row
    for conv_a, 3 for conv_b, 10 k lutbuild MACs in conv_b, a skip row per row."""
    layers = []
    for k, lay in enumerate(tiny_manifest()["graph"]["layers"]):
        rows, ci, co = 500 // (k + 1), lay["c_in"], lay["c_out"]
        convs = [ConvCounts("conv_a", ci, co, rows, 4 * rows, 0)]
        if "conv_b" in lay["convs"]:
            convs.append(ConvCounts("conv_b", co, co, rows, 3 * rows, 10 * k))
        skip_rows = rows if lay["skip"] else 0
        macs = (
            sum((c.rows + c.messages) * c.c_in * c.c_out + c.lutbuild_macs for c in convs)
            + skip_rows * ci * co
        )
        layers.append(AsyncLayerCounts(lay["name"], tuple(convs), skip_rows, ci, macs))
    n_up = 100
    return AsyncWorkMeasurement(
        events,
        stream_s,
        5_000,
        5.0,
        tuple(layers),
        (10,) * n_up,
        (7,) * n_up,
        (False,) * n_up,
        (True,) * n_up,
        "hand",
    )


def test_work_from_counters_by_hand():
    model = model_spec_from_manifest(tiny_manifest())
    m = _measurement()
    work = estimate_work(model, BudgetOptions(precision="int8", objects=3), async_work=m)
    conv1 = work.layers[0]
    assert conv1.nodes_per_event == pytest.approx(0.5)  # 500 rows / 1000 events
    assert conv1.degree == pytest.approx(4.0)
    assert conv1.macs_per_event == pytest.approx((500 + 2000) * 3 * 2 / 1000)
    # int8: messages x (c_in + 4 index bytes) + rows x (c_in + c_out)
    assert conv1.act_bytes_per_event == pytest.approx((2000 * (3 + 4) + 500 * (3 + 2)) / 1000)
    # layer2 (4 -> 3, two convs, skip): 250 rows
    l2 = work.layers[1]
    act2 = 1000 * (4 + 4) + 250 * (4 + 3) + 750 * (3 + 4) + 250 * (3 + 3) + 250 * 4
    assert l2.act_bytes_per_event == pytest.approx(act2 / 1000)
    assert l2.macs_per_event == pytest.approx(
        ((250 + 1000) * 12 + (250 + 750) * 9 + 10 + 250 * 12) / 1000
    )
    assert work.graph_macs_per_event == pytest.approx(m.macs_per_event)
    assert work.updates_per_s == pytest.approx(200.0)  # 100 updates in 0.5 s
    assert work.head_ticks_per_s == pytest.approx(200.0)
    assert work.work_source == "async counters" and work.mode == "async"
    with pytest.raises(InputError, match="asynchronous runtime"):
        estimate_work(model, BudgetOptions(mode="batch"), async_work=m)


def test_async_overhead_latency_and_max_rate_by_hand(tmp_path):
    model = model_spec_from_manifest(tiny_manifest())
    opts = BudgetOptions(objects=3, fps=10, micro_batch_ms=4.0, head_rate_ms=None)
    work = estimate_work(model, opts)
    assert work.updates_per_s == pytest.approx(250.0) and work.head_ticks_per_s == 0.0
    load = StreamLoad.fixed(1000.0, peak_rate=10_000.0)
    tops = 1e-4  # 1e8 ops/s: the normal load fits, the peak does not
    chip = _chip_with(
        tmp_path,
        tops,
        "[assumptions.update_overhead_us]\nvalue = 100.0\n"
        'unit = "us"\nnote = "n"\nassumption = true\n',
    )
    (row,) = evaluate_chip(chip, work, load, opts)
    peak = tops * 1e12
    g = 2 * 622 / 0.1 / peak  # graph utilisation per ev/s (tiny_manifest: 622 MACs/event)
    u0 = 2 * 11500 / 0.5 / peak + 250 * 100e-6  # frames + updates x overhead
    assert row["overhead_s_per_s"] == pytest.approx(0.025)
    assert row["utilisation"]["normal"] == pytest.approx(u0 + 1000 * g)
    mx = row["max_events_per_s"]
    assert mx["bound"] == "compute"
    assert mx["events_per_s"] == pytest.approx((1.0 - u0) / g)
    # at the max rate the utilisation is exactly the limit
    (at_max,) = evaluate_chip(chip, work, StreamLoad.fixed(mx["events_per_s"]), opts)
    assert at_max["utilisation"]["normal"] == pytest.approx(1.0)
    lat = row["latency"]
    frame_ms = 1e3 * 2 * 1150 / (0.5 * peak)
    update_ms = 0.1 + 1e3 * 2 * 1000 * 0.004 * 622 / (0.1 * peak)
    assert lat["unit"] == "micro-batch" and lat["period_ms"] == pytest.approx(4.0)
    assert lat["frame_ms"] == pytest.approx(frame_ms)
    assert lat["update_ms"]["normal"] == pytest.approx(update_ms)
    assert lat["mean_ms"]["normal"] == pytest.approx(2.0 + update_ms)
    assert lat["worst_ms"]["normal"] == pytest.approx(4.0 + update_ms + frame_ms)
    assert row["binding_utilisation"]["p99"] > 1 and lat["mean_ms"]["p99"] is None
    assert any("update_overhead_us 100 us" in a for a in row["assumptions"])
    # batch mode: one update per frame, no overhead term
    b = latency_estimate(
        estimate_work(model, BudgetOptions(objects=3, fps=10, mode="batch")),
        load,
        {"gather_efficiency": 0.1, "dense_efficiency": 0.5},
        tops,
        {"normal": 0.5, "p99": 0.5, "peak": 0.5},
    )
    assert b["unit"] == "frame" and b["period_ms"] == pytest.approx(100.0)
    assert b["update_ms"]["normal"] == pytest.approx(
        frame_ms + 1e3 * 2 * 1000 * 0.1 * 622 / (0.1 * peak)
    )
    # a fixed part above the limit leaves no sustainable rate
    none = max_event_rate(
        work, {"gather_efficiency": 0.1, "dense_efficiency": 1e-9}, tops, None, opts, 0.0
    )
    assert none["events_per_s"] == 0.0


def test_async_factor_is_used_for_the_gather_term(tmp_path):
    model = model_spec_from_manifest(tiny_manifest())
    work = estimate_work(model, BudgetOptions(objects=3, head_rate_ms=None))
    chip = _chip_with(
        tmp_path,
        1.0,
        "[assumptions.async_gather_efficiency]\nvalue = 0.05\n"
        'unit = "fraction"\nnote = "n"\nassumption = true\n',
    )
    (row,) = evaluate_chip(
        chip, work, StreamLoad.fixed(1e6), BudgetOptions(objects=3, head_rate_ms=None)
    )
    assert row["efficiency"]["gather"] == 0.05
    (batch,) = evaluate_chip(
        chip,
        estimate_work(model, BudgetOptions(objects=3, mode="batch")),
        StreamLoad.fixed(1e6),
        BudgetOptions(objects=3, mode="batch"),
    )
    assert batch["efficiency"]["gather"] == 0.1  # the batch runtime keeps gather_efficiency
    assert row["utilisation"]["normal"] > batch["utilisation"]["normal"]


def test_solve_overhead_two_points():
    # T = n * 0.5 ms + M / 2e9
    o, r = solve_overhead(50, 4_000_000_000, 50 * 5e-4 + 2.0, 40, 40_000_000, 40 * 5e-4 + 0.02)
    assert o == pytest.approx(5e-4) and r == pytest.approx(2e9)
    o, r = solve_overhead(50, 1_000_000, 1.0, 40, 1_000, 0.0)  # not physical: no overhead
    assert o == 0.0 and r == pytest.approx(1e6)


def test_measure_async_on_a_clip(tiny_bundle, sim_clip):
    from eventad.runtime.capacity.async_calibration import measure_async
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    clip = read_clip(sim_clip)
    graph, over = measure_async(
        load_bundle(tiny_bundle), clip.events, segment_us=100_000, singles=20
    )
    assert graph.name == "async_graph" and over.name == "update_overhead"
    assert graph.work > 0 and graph.rate > 0 and over.work == 20  # 100 ms / 5 ms updates
    assert over.seconds / over.work < 0.1  # under 100 ms per update
    with pytest.raises(InputError, match="at least"):
        measure_async(load_bundle(tiny_bundle), clip.events, segment_us=2_000_000)


def test_cli_profile_measure_async_on_a_clip(tiny_bundle, sim_clip, capsys):
    from eventad.cli import main

    assert (
        main(
            [
                "profile",
                str(tiny_bundle),
                "--chip",
                "jetson-agx-orin-64gb",
                "--events",
                str(sim_clip),
                "--measure-async",
                "--measure-seconds",
                "0.2",
                "--no-power-modes",
                "--json",
            ]
        )
        == 0
    )
    r = json.loads(capsys.readouterr().out)
    w = r["work"]
    assert w["mode"] == "async" and w["work_source"] == "async counters"
    assert w["async_counters"]["events"] > 0
    assert w["graph_macs_per_event"] == pytest.approx(w["async_counters"]["macs_per_event"])
    assert w["objects_source"].startswith("measured")
    from eventad.runtime.io.clip_folders import read_clip

    assert w["fps"] == read_clip(sim_clip).fps and "clip" in w["fps_source"]
    (row,) = r["chips"]
    assert row["latency"]["unit"] == "micro-batch" and row["max_events_per_s"]["events_per_s"] > 0
    assert any("async counters" in a for a in row["assumptions"])
    # the batch measurement and the async mode do not mix
    assert (
        main(
            [
                "profile",
                str(tiny_bundle),
                "--events",
                str(sim_clip),
                "--measure-async",
                "--mode",
                "batch",
            ]
        )
        == 2
    )
    assert main(["profile", str(tiny_bundle), "--measure-async"]) == 2


def test_bench_budget_reports_both_runtimes(tiny_bundle, sim_clip, capsys):
    """Runs the whole validation (small): keys, consistency, counters equal to the run's."""
    from eventad.cli import main

    assert (
        main(
            [
                "bench",
                "budget",
                "--configs",
                "tiny",
                "--bundle",
                f"tiny={tiny_bundle}",
                "--clip",
                str(sim_clip),
                "--frames",
                "3",
                "--quick-calibration",
                "--repeats",
                "2",
                "--json",
            ]
        )
        == 0
    )
    r = json.loads(capsys.readouterr().out)
    t = r["configs"]["tiny"]
    assert t["primary_mode"] == "async"
    for mode in ("batch", "async"):
        m = t[mode]
        assert m["predicted_events_per_s"] > 0 and m["measured_events_per_s"] > 0
        assert m["prediction_error"] == pytest.approx(
            m["predicted_events_per_s"] / m["measured_events_per_s"] - 1
        )
        assert m["predicted_events_per_s"] == pytest.approx(
            m["stream_ev_per_s"] / m["predicted_s_per_stream_s"]
        )
        assert len(m["errors"]) == 2 and m["prediction_error"] == min(m["errors"])  # median
    a = t["async"]
    assert a["counters_match_run"] and a["counted_macs"] == a["run_macs"] > 0
    assert t["prediction_error"] == a["prediction_error"]
    names = {x["name"] for x in t["host_profile"]["measurements"]}
    assert {"graph", "frame", "async_graph", "update_overhead"} <= names
    assert main(["bench", "budget", "--modes", "gpu"]) == 2
    assert main(["bench", "budget", "--repeats", "0"]) == 2


def test_cli_calibrate_with_a_clip_measures_the_async_runtime(
    tiny_bundle, sim_clip, tmp_path, capsys
):
    from eventad.cli import main

    out = tmp_path / "host-a.toml"
    assert (
        main(
            [
                "profile",
                "calibrate",
                "--out",
                str(out),
                "--bundle",
                str(tiny_bundle),
                "--clip",
                str(sim_clip),
                "--quick",
                "--json",
            ]
        )
        == 0
    )
    r = json.loads(capsys.readouterr().out)
    meas = {m["name"]: m for m in r["measurements"]}
    prof = load_profile(out)
    a = prof.assumption("async_gather_efficiency")
    assert a is not None and not a.assumption
    assert a.value == pytest.approx(
        min(1.0, meas["async_graph"]["rate_per_s"] / (prof.headline.value * 1e12)), rel=1e-4
    )
    o = prof.assumption("update_overhead_us")
    m = meas["update_overhead"]
    assert o.unit == "us" and o.value == pytest.approx(1e6 * m["seconds"] / m["work"], rel=1e-4)
    assert r["assumptions"]["async_gather_efficiency"] == pytest.approx(a.value)
    assert [x.split(":")[0] for x in r["not_measured"]] == ["frame_int8", "graph_int8"]
    # the host's async factor is relative to its fp32 peak: not applied at int8
    model = model_spec_from_manifest(tiny_manifest())
    opts = BudgetOptions(precision="int8", engine="total", objects=3)
    (row,) = evaluate_chip(prof, estimate_work(model, opts), StreamLoad.fixed(1e5), opts)
    assert row["efficiency"]["gather"] != pytest.approx(a.value)
    assert any("not used at int8" in n for n in row["assumptions"])
