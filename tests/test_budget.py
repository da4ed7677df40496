"""Rate statistics, the budget model's arithmetic and verdicts, and `eventad profile`."""

from __future__ import annotations

import copy
import dataclasses
import json
import math

import numpy as np
import pytest

from eventad.cli import main
from eventad.runtime.capacity.budget import (
    DEFAULT_CPU_PARALLEL_FRACTION,
    BudgetOptions,
    StreamLoad,
    budget_report,
    estimate_work,
    evaluate_chip,
    measure_event_graph,
    measure_graph,
    model_spec_from_manifest,
    paper_reference,
    select_compute,
    verdict,
)
from eventad.runtime.capacity.chip_profiles import load_profile
from eventad.runtime.capacity.stream_rates import RateAccumulator, event_rate_stats
from eventad.runtime.core.config import load_config
from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import make_events
from eventad.runtime.io.readers.npz import write_npz

# --------------------------------------------------------------------------- rate statistics


def _percentile(sorted_values, q):
    """Linear interpolation between order statistics (written out, not numpy's)."""
    pos = q / 100 * (len(sorted_values) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (pos - lo) * (sorted_values[hi] - sorted_values[lo])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rate_stats_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(500, 3000))
    # bursty: a uniform background plus a dense burst, with gaps (empty windows)
    t = (
        np.concatenate(
            [
                rng.integers(0, 400_000, n),
                rng.integers(150_000, 160_000, n // 2),
                rng.integers(700_000, 705_000, 50),
            ]
        )
        + 12_345
    )
    t.sort()
    w = 10_000
    s = event_rate_stats(t, window_us=w)
    t0, t1 = int(t[0]), int(t[-1])
    counts = []
    start = t0
    while start <= t1:  # windows [start, start + w) aligned on the first event
        counts.append(sum(1 for v in t.tolist() if start <= v < start + w))
        start += w
    rates = sorted(c * 1e6 / w for c in counts)
    assert s.n_events == t.size and s.n_windows == len(counts)
    assert s.duration_s == pytest.approx((t1 - t0) / 1e6)
    assert s.mean_ev_per_s == pytest.approx(t.size / ((t1 - t0) / 1e6))
    assert s.peak_ev_per_s == pytest.approx(rates[-1])
    assert s.p50_ev_per_s == pytest.approx(_percentile(rates, 50))
    assert s.p99_ev_per_s == pytest.approx(_percentile(rates, 99))
    assert rates[0] == 0  # the gap before the late burst is counted as empty windows


def test_accumulator_over_slices_equals_whole_stream():
    rng = np.random.default_rng(7)
    t = np.sort(rng.integers(0, 2_000_000, 20_000))
    whole = event_rate_stats(t, window_us=5_000)
    acc = RateAccumulator(window_us=5_000)
    cuts = np.sort(rng.integers(0, t.size, 9))
    for part in np.split(t, cuts):  # includes empty slices and cuts inside a window
        acc.update(part)
    assert acc.result() == whole


@pytest.mark.parametrize(
    ("slices", "match"),
    [
        ([np.array([5, 3])], r"backwards at index 1 \(t\[0\] = 5 us > t\[1\] = 3 us\)"),
        ([np.array([5, 9]), np.array([8])], r"backwards at index 2 \(t\[1\] = 9 us > t\[2\] = 8"),
        ([np.array([], dtype=np.int64)], "no events"),
        ([np.array([4, 4, 4])], "one timestamp"),
        ([np.array([0.5, 1.0])], "integer"),
    ],
)
def test_rate_stats_errors(slices, match):
    acc = RateAccumulator(source="ev.npz")
    with pytest.raises(InputError, match=match):
        for s in slices:
            acc.update(s)
        acc.result()


def test_bad_window_is_an_error():
    with pytest.raises(InputError, match="window_us"):
        RateAccumulator(window_us=0)


# --------------------------------------------------------------------------- fixtures


def tiny_manifest() -> dict:
    """A hand-sized manifest; expected MACs are worked out by hand in the tests below."""
    cfg = load_config("tiny").to_dict()  # spline degree 1, kernel_size 5, sensor 320x240
    layers = [
        {
            "name": "conv1",
            "c_in": 3,
            "c_out": 2,
            "convs": ["conv_a"],
            "skip": False,
            "pool": {"grid": [4, 3], "reduce": "max"},
            "mode": "lut",
            "lut_radius": 1,
        },
        {
            "name": "layer2",
            "c_in": 4,
            "c_out": 3,
            "convs": ["conv_a", "conv_b"],
            "skip": True,
            "pool": {"grid": [2, 2], "reduce": "max"},
            "mode": "lut",
            "lut_radius": 1,
        },
        {
            "name": "layer3",
            "c_in": 5,
            "c_out": 2,
            "convs": ["conv_a", "conv_b"],
            "skip": True,
            "pool": {"grid": [2, 1], "reduce": "max"},
            "mode": "kernel",
            "lut_radius": 0,
        },
        {
            "name": "layer4",
            "c_in": 2,
            "c_out": 2,
            "convs": ["conv_a"],
            "skip": False,
            "pool": {"grid": [1, 1], "reduce": "mean"},
            "mode": "lut",
            "lut_radius": 1,
        },
        {
            "name": "layer5",
            "c_in": 2,
            "c_out": 1,
            "convs": ["conv_a", "conv_b"],
            "skip": True,
            "pool": None,
            "mode": "lut",
            "lut_radius": 1,
        },
    ]
    return {
        "config": cfg,
        "graph": {"layers": layers, "max_neighbors": 4, "window_us": 50_000},
        "macs": {"cnn_per_frame": 1000, "head_per_object": 50},
        "precision": {"cnn.onnx": "fp32", "head.onnx": "fp32", "graph.npz": "fp32"},
    }


# MACs per node, degree 4, worked by hand:
#   conv1  3->2 lut:      msgs 4*3*2 = 24, root 3*2 = 6                         -> 30
#   layer2 4->3 lut:      a: 4*4*3 + 4*3 = 60; b: 4*3*3 + 3*3 = 45; skip 12      -> 117
#   layer3 5->2 kernel:   K*K = 25 kernels per node, then 4 basis products per edge:
#                         a: 25*5*2 + 4*4*2 + 10 = 292; b: 25*2*2 + 4*4*2 + 4 = 136; skip 10 -> 438
#   layer4 2->2 lut:      4*2*2 + 4                                              -> 20
#   layer5 2->1 lut:      a: 4*2*1 + 2 = 10; b: 4*1*1 + 1 = 5; skip 2           -> 17
HAND_MACS_PER_NODE = [30, 117, 438, 20, 17]


def test_work_per_node_by_hand():
    model = model_spec_from_manifest(tiny_manifest())
    work = estimate_work(model, BudgetOptions())
    assert [lw.macs_per_node for lw in work.layers] == HAND_MACS_PER_NODE
    assert work.graph_macs_per_event == 622  # one node per event per layer by default
    assert work.frame_macs == 1000 + 50 * 10
    assert "max_neighbors" in work.degree_source


def test_work_with_node_ratios_degree_and_objects():
    model = model_spec_from_manifest(tiny_manifest())
    ratios = (1.0, 0.5, 0.25, 0.1, 0.1)
    work = estimate_work(model, BudgetOptions(nodes_per_event=ratios, objects=3))
    assert work.graph_macs_per_event == pytest.approx(30 + 58.5 + 109.5 + 2 + 1.7)
    assert work.frame_macs == 1150
    # degree 2 everywhere: conv1 = 2*3*2 + 6 = 18; layer4 = 2*2*2 + 4 = 12
    w2 = estimate_work(model, BudgetOptions(degree=2.0))
    assert [w2.layers[0].macs_per_node, w2.layers[3].macs_per_node] == [18, 12]


def test_measured_graph_sets_degree_and_ratios():
    g = measure_graph(100, [100, 50, 20, 10, 5], [400, 100, 60, 10, 5], source="g")
    assert g.degree == (4.0, 2.0, 3.0, 1.0, 1.0)
    assert g.nodes_per_event == (1.0, 0.5, 0.2, 0.1, 0.05)
    work = estimate_work(model_spec_from_manifest(tiny_manifest()), BudgetOptions(), g)
    # layer2 at degree 2: a: 2*4*3 + 12 = 36; b: 2*3*3 + 9 = 27; skip 12 -> 75, x 0.5
    assert work.layers[1].macs_per_event == pytest.approx(37.5)
    assert work.degree_source.startswith("measured")


def test_measure_event_graph_by_hand():
    """tiny config: radius 4 px, gate 10 ms, window 50 ms, pool grids 56x40, 28x20, 14x10, 7x5."""
    # three events on one pixel (edges: 1 + 2 + 3 with self edges), one 10 px away (self only),
    # and a late event that opens a second, incomplete window (not measured)
    ev = make_events([100, 100, 100, 110, 5], [100] * 5, [0, 10, 20, 30, 200_000], [1] * 5)
    m = tiny_manifest()
    # the manifest's own pools are used: with its 4x3 first grid both pixels share an (x, y)
    # voxel, but the window's newest event (t/T = 1.0) has a t voxel of its own (DAGr,
    # runtime/graph/voxel_pooling.py) at every pool: 2 nodes
    assert measure_event_graph(ev, m).nodes_per_event == (1.0, 0.5, 0.5, 0.5, 0.5)
    for lay, grid in zip(
        m["graph"]["layers"], [[56, 40], [28, 20], [14, 10], [7, 5]], strict=False
    ):
        lay["pool"]["grid"] = grid
    g = measure_event_graph(ev, m, source="ev")
    # pool1: x 100 -> voxel 17, x 110 (the newest, t voxel 1) -> 19 (2 nodes, no edges left
    # once self loops go); pool2: 8 and 9; pool3 and pool4: one (x, y) voxel, but t voxels 0
    # and 1 (2 nodes each)
    assert g.degree == (7 / 4, 0.0, 0.0, 0.0, 0.0)
    assert g.nodes_per_event == (1.0, 0.5, 0.5, 0.5, 0.5)
    assert g.window_us == 50_000 and "1 windows" in g.source
    model = model_spec_from_manifest(m)
    w20 = estimate_work(model, BudgetOptions(fps=20, mode="batch"), g)
    w40 = estimate_work(model, BudgetOptions(fps=40, mode="batch"), g)
    with pytest.raises(InputError, match="batch runtime"):  # batch windows != async work
        estimate_work(model, BudgetOptions(fps=20, mode="async"), g)
    assert w20.passes_per_event == 1.0 and w40.passes_per_event == 2.0
    assert w40.graph_macs_per_event == pytest.approx(2 * w20.graph_macs_per_event)
    # conv1 at degree 1.75: 1.75*3*2 + 6 = 16.5; layer2 at degree 0: root 12 + 9, skip 12 -> 33
    assert w20.layers[0].macs_per_event == pytest.approx(16.5)
    assert w20.layers[1].macs_per_event == pytest.approx(0.5 * 33)


def test_bytes_by_hand_int8():
    work = estimate_work(model_spec_from_manifest(tiny_manifest()), BudgetOptions())
    conv1, layer2, layer3 = work.layers[:3]
    # per conv: (d*c + c + c_out) bytes + 4 bytes per edge index
    assert conv1.act_bytes_per_event == (4 * 3 + 3 + 2) + 4 * 4  # 33
    assert layer2.act_bytes_per_event == (16 + 4 + 3 + 16) + (12 + 3 + 3 + 16) + 4  # 77
    # resident weights: lut radius 1 -> 9 offsets + root per conv; kernel 5x5 -> 25 + root
    assert conv1.weight_bytes == (9 + 1) * 6
    assert layer3.weight_bytes == (25 + 1) * 10 + (25 + 1) * 4 + 10
    # kernel mode: own c + z write 25*C_out + 4 z rows per edge + output + indices
    assert layer3.act_bytes_per_event == ((5 + 50 + 32 + 2 + 16) + (2 + 50 + 32 + 2 + 16) + 5)
    # per message: one LUT row per edge + the root (kernel mode: all kernels once per node)
    assert conv1.weight_bytes_per_event_no_reuse == (4 + 1) * 6
    assert layer3.weight_bytes_per_event_no_reuse == layer3.weight_bytes
    fp32 = estimate_work(model_spec_from_manifest(tiny_manifest()), BudgetOptions(precision="fp32"))
    assert fp32.layers[0].weight_bytes == 4 * conv1.weight_bytes


def test_paper_config_graph_macs():
    """The paper widths (19->16, 82->64, 130->64 x3) at 16 neighbours, one node per layer."""
    cfg = load_config("paper")
    m = tiny_manifest()
    m["config"] = cfg.to_dict()
    for lay, (ci, co) in zip(m["graph"]["layers"], cfg.layer_io(), strict=True):
        lay.update(c_in=ci, c_out=co, mode="lut")
    m["graph"]["layers"][3].update(convs=["conv_a", "conv_b"], skip=True)
    m["graph"]["max_neighbors"] = 16
    work = estimate_work(model_spec_from_manifest(m), BudgetOptions())
    conv1 = 16 * 19 * 16 + 19 * 16
    layer2 = (16 * 82 * 64 + 82 * 64) + (16 * 64 * 64 + 64 * 64) + 82 * 64
    deep = (16 * 130 * 64 + 130 * 64) + (16 * 64 * 64 + 64 * 64) + 130 * 64
    assert work.graph_macs_per_event == conv1 + layer2 + 3 * deep == 827_440


# --------------------------------------------------------------------------- chips, verdicts

CHIP = """\
schema = 1
name = "test-chip"
display_name = "Test chip"
kind = "module"
status = "released"
source = "test"

[[compute]]
engine = "gpu"
precision = "int8"
sparsity = "dense"
value = {tops}
unit = "TOPS"
basis = "vendor-peak"
source = "test"

[memory.bandwidth]
value = {gbps}
unit = "GB/s"
basis = "vendor-peak"
source = "test"

[assumptions.gather_efficiency]
value = 0.1
unit = "fraction"
assumption = true
note = "t"

[assumptions.dense_efficiency]
value = 0.5
unit = "fraction"
assumption = true
note = "t"

[assumptions.bandwidth_efficiency]
value = 0.5
unit = "fraction"
assumption = true
note = "t"
"""


def _chip(tmp_path, tops, gbps=1000.0):
    path = tmp_path / "test-chip.toml"
    path.write_text(CHIP.format(tops=tops, gbps=gbps))
    return load_profile(path)


@pytest.mark.parametrize(
    ("u_normal", "u_peak", "limit", "expected"),
    [
        (0.5, 0.9, 1.0, "fits"),
        (0.5, 1.0, 1.0, "fits"),  # the limit itself fits
        (0.5, 1.0001, 1.0, "fits normal only"),
        (1.0, 3.0, 1.0, "fits normal only"),
        (1.01, 3.0, 1.0, "does not fit"),
        (0.7, 0.9, 0.8, "fits normal only"),
        (0.81, 0.9, 0.8, "does not fit"),
    ],
)
def test_verdict_thresholds(u_normal, u_peak, limit, expected):
    assert verdict(u_normal, u_peak, limit) == expected


def test_required_tops_by_hand(tmp_path):
    opts = BudgetOptions(fps=10, objects=3, head_rate_ms=None)  # frames only: no head ticks
    work = estimate_work(model_spec_from_manifest(tiny_manifest()), opts)
    load = StreamLoad.fixed(1000.0, peak_rate=4000.0)
    # frame MACs/s = (1000 + 50*3) * 10 = 11500; graph MACs/s = 622 * rate
    normal_ops = 2 * (622 * 1000 + 11500)
    normal_peak_eq = 2 * (622 * 1000 / 0.1 + 11500 / 0.5)
    peak_eq_4k = 2 * (622 * 4000 / 0.1 + 11500 / 0.5)
    # choose the chip so that normal uses exactly 40 % and the peak does not fit
    tops = normal_peak_eq / 0.4 / 1e12
    (row,) = evaluate_chip(_chip(tmp_path, tops), work, load, opts)
    assert row["required_tops"]["normal"] == pytest.approx(normal_ops / 1e12)
    assert row["required_peak_tops"]["normal"] == pytest.approx(normal_peak_eq / 1e12)
    assert row["utilisation"]["normal"] == pytest.approx(0.4)
    assert row["utilisation"]["p99"] == pytest.approx(peak_eq_4k / normal_peak_eq * 0.4)
    assert row["verdict"] == "fits normal only" and row["bound"] == "compute"
    assert row["engine"] == "gpu" and row["available_tops"] == pytest.approx(tops)
    (big,) = evaluate_chip(_chip(tmp_path, 1.0), work, load, opts)
    assert big["verdict"] == "fits"
    (small,) = evaluate_chip(_chip(tmp_path, tops / 10), work, load, opts)
    assert small["verdict"] == "does not fit"


def test_bandwidth_can_bind(tmp_path):
    opts = BudgetOptions()
    work = estimate_work(model_spec_from_manifest(tiny_manifest()), opts)
    load = StreamLoad.fixed(1e6)
    act = sum(lw.act_bytes_per_event for lw in work.layers)
    weights = sum(lw.weight_bytes for lw in work.layers)
    need_gbps = (1e6 * act + 20 * weights) / 1e9
    (row,) = evaluate_chip(_chip(tmp_path, 1000.0, gbps=need_gbps), work, load, opts)
    bw = row["bandwidth"]
    assert bw["required_gbps"]["normal"] == pytest.approx(need_gbps)
    assert bw["usable_gbps"] == pytest.approx(need_gbps * 0.5)
    assert bw["utilisation"]["normal"] == pytest.approx(2.0)
    assert row["bound"] == "bandwidth" and row["verdict"] == "does not fit"
    no_reuse = (1e6 * (act + sum(lw.weight_bytes_per_event_no_reuse for lw in work.layers))) / 1e9
    assert bw["required_gbps_per_message"]["normal"] == pytest.approx(no_reuse)


def test_selection_rules():
    orin = load_profile("jetson-agx-orin-64gb")
    sel = select_compute(orin, "int8")
    assert (sel.figure.engine, sel.figure.value, sel.note) == ("gpu", 85, None)
    assert select_compute(orin, "int8", engine="total").figure.value == 137.5
    assert select_compute(orin, "int8", mode="15W").figure.value == 7
    assert select_compute(orin, "fp16") is None  # FP16 tensor peaks are not published
    paper = select_compute(load_profile("paper-orin"), "int8")
    assert paper.figure.value == 254 and "paper" in paper.note
    xavier = select_compute(load_profile("jetson-agx-xavier"), "int8")
    assert xavier.figure.value == 32 and "dense or sparse" in xavier.note
    assert select_compute(load_profile("jetson-agx-thor"), "int8") is None


def test_rows_per_power_mode_and_unknown_verdict():
    work = estimate_work(model_spec_from_manifest(tiny_manifest()), BudgetOptions())
    rows = evaluate_chip(
        load_profile("jetson-agx-orin-64gb"), work, StreamLoad.paper(), BudgetOptions()
    )
    assert [r["power_mode"] for r in rows] == [None, "MAXN", "50W", "30W", "15W"]
    assert [r["available_tops"] for r in rows] == [85, 85.5, 54.5, 20.5, 7]
    assert rows[4]["watts"] == 15
    (thor,) = evaluate_chip(
        load_profile("jetson-agx-thor"), work, StreamLoad.paper(), BudgetOptions()
    )
    assert thor["verdict"] == "unknown" and thor["available_tops"] is None
    assert any("no int8 figure" in a for a in thor["assumptions"])


def test_report_notes_assumptions_and_precision_mismatch():
    r = budget_report(tiny_manifest(), StreamLoad.paper(), [load_profile("paper-atlan")])
    (row,) = r["chips"]
    text = " | ".join(row["assumptions"])
    assert "cancelled" in text
    assert "gather_efficiency 0.1: profile (assumption)" in text
    assert "graph.npz is fp32" in text
    assert "max_neighbors" in text


def test_paper_reference():
    ref = paper_reference()
    assert ref["required_tflops"]["peak"] == pytest.approx(87.32)
    assert ref["required_tflops"]["normal"] == pytest.approx(8.732e6 * 560e3 / 1e12)
    assert ref["available_tops"] == 254
    assert ref["utilisation"]["peak"] == pytest.approx(87.32 / 254)


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda m: m["graph"]["layers"][1].pop("c_in"), "graph.layers[1].c_in"),
        (lambda m: m["graph"]["layers"][2].update(convs=["conv_b"]), "graph.layers[2].convs"),
        (lambda m: m["graph"]["layers"][0].update(skip=1), "graph.layers[0].skip"),
        (lambda m: m["graph"]["layers"][0].update(c_out=True), "graph.layers[0].c_out"),
        (lambda m: m["graph"]["layers"][4].update(mode="dense"), "graph.layers[4].mode"),
        (lambda m: m["graph"]["layers"].pop(), "graph.layers"),
        (lambda m: m["macs"].pop("head_per_object"), "macs.head_per_object"),
        (lambda m: m["precision"].update({"cnn.onnx": "int4"}), "precision.cnn.onnx"),
    ],
)
def test_manifest_errors_name_the_key(edit, key):
    m = copy.deepcopy(tiny_manifest())
    edit(m)
    with pytest.raises(InputError) as exc:
        model_spec_from_manifest(m, source="B/manifest.json")
    assert str(exc.value).startswith(f"B/manifest.json: {key}"), str(exc.value)


def test_bad_options():
    with pytest.raises(InputError, match="--precision"):
        BudgetOptions(precision="int4").check()
    with pytest.raises(InputError, match="--peak-rate"):
        StreamLoad.fixed(10.0, peak_rate=5.0)


# --------------------------------------------------------------------------- CLI


@pytest.fixture
def bundle(tmp_path):
    from eventad.runtime.model.bundle import new_bundle

    folder = tmp_path / "bundle"
    m = tiny_manifest()
    with new_bundle(folder) as draft:  # profile verifies every file: placeholders, checksummed
        for name, prec in m.pop("precision").items():
            draft.path(name, prec).write_bytes(name.encode())
        draft.manifest.update(m, sensor=m["config"]["sensor"], frame={}, cnn={}, head={})
        draft.manifest["parity"] = {}
    return folder


def _run_json(capsys, *argv):
    code = main(["profile", *argv, "--json"])
    out = capsys.readouterr()
    return code, (json.loads(out.out) if code == 0 else out.err)


def test_cli_json_shape(capsys, bundle):
    code, r = _run_json(
        capsys,
        str(bundle),
        "--chip",
        "jetson-agx-orin-64gb,paper-orin",
        "--rate",
        "1e6",
        "--fps",
        "10",
        "--objects",
        "3",
    )
    assert code == 0
    assert set(r) >= {"stream", "work", "chips", "paper_reference"}
    assert r["stream"]["load"]["normal_ev_per_s"] == 1e6
    assert r["work"]["graph_macs_per_event"] == 622 and r["work"]["frame_macs"] == 1150
    assert [c["name"] for c in r["chips"]] == ["jetson-agx-orin-64gb"] * 5 + ["paper-orin"]
    for c in r["chips"]:
        assert {
            "name",
            "required_tops",
            "available_tops",
            "utilisation",
            "verdict",
            "assumptions",
            "bandwidth",
            "power_mode",
        } <= set(c)
        assert set(c["required_tops"]) == {"normal", "p99", "peak"}
        assert c["verdict"] in ("fits", "fits normal only", "does not fit", "unknown")
    assert r["paper_reference"]["required_tflops"]["peak"] == pytest.approx(87.32)


def test_cli_events_file(capsys, bundle, tmp_path):
    rng = np.random.default_rng(3)
    n = 5000
    t = np.sort(rng.integers(0, 500_000, n))
    ev = make_events(
        rng.integers(0, 320, n), rng.integers(0, 240, n), t, np.where(rng.random(n) < 0.5, -1, 1)
    )
    path = tmp_path / "ev.npz"
    write_npz(path, ev)
    code, r = _run_json(
        capsys,
        str(bundle),
        "--chip",
        "jetson-orin-nano-4gb",
        "--events",
        str(path),
        "--precision",
        "fp32",
        "--no-power-modes",
        "--measure-graph",
    )
    assert code == 0
    assert r["work"]["degree_source"].startswith(f"measured ({path}")
    assert r["work"]["layers"][0]["nodes_per_event"] == 1.0
    stats = event_rate_stats(t)
    assert r["stream"]["stats"]["n_events"] == n
    assert r["stream"]["load"]["p99_ev_per_s"] == pytest.approx(stats.p99_ev_per_s)
    (row,) = r["chips"]
    assert row["precision"] == "fp32" and row["available_tops"] == 0.64


def test_cli_list_and_human(capsys, bundle):
    code, r = _run_json(capsys, "--list")
    assert code == 0 and len(r["profiles"]) == 15
    assert main(["profile", str(bundle), "--chip", "paper-orin"]) == 0
    out = capsys.readouterr().out
    assert "verdict" in out and "paper-orin" in out and "87.32 TFLOPs" in out


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--chip", "no-such-chip"], "unknown chip profile 'no-such-chip'"),
        (["--peak-rate", "5"], "--peak-rate"),
        (["--rate", "-3"], "--rate"),
        (["--measure-graph"], "--measure-graph"),
    ],
)
def test_cli_exit_2(capsys, bundle, argv, match):
    code, err = _run_json(capsys, str(bundle), *argv)
    assert code == 2 and match in err


def test_cli_missing_bundle(capsys, tmp_path):
    code, err = _run_json(capsys, str(tmp_path / "nope"))
    assert code == 2 and "no such bundle folder" in err
    code, err = _run_json(capsys)
    assert code == 2 and "--list" in err


# --------------------------------------------------------------------------- engines per stage

CPU_BLOCK = """
[[compute]]
engine = "cpu"
precision = "int8"
sparsity = "dense"
cores = {cores}
value = {cpu_tops}
unit = "TOPS"
basis = "derived"
derivation = "test"
source = "test"

[assumptions.cpu_gather_efficiency]
value = 0.02
unit = "fraction"
assumption = true
note = "t"
"""


def _split_chip(tmp_path, tops, cpu_tops, gbps=1000.0, cores=1, extra=""):
    path = tmp_path / "test-chip.toml"
    path.write_text(
        CHIP.format(tops=tops, gbps=gbps) + CPU_BLOCK.format(cpu_tops=cpu_tops, cores=cores) + extra
    )
    return load_profile(path)


def test_graph_on_cpu_cnn_on_gpu_by_hand(tmp_path):
    """Each engine's utilisation on its own peak; the larger binds (they run side by side)."""
    opts = BudgetOptions(fps=10, objects=3, head_rate_ms=None, mode="batch")
    work = estimate_work(model_spec_from_manifest(tiny_manifest()), opts)
    load = StreamLoad.fixed(1000.0, peak_rate=4000.0)
    gpu, cpu = 1e-7, 2e-4  # TOPS: 1e5 and 2e8 ops/s
    (row,) = evaluate_chip(_split_chip(tmp_path, gpu, cpu), work, load, opts)
    u_gpu = 2 * 11500 / 0.5 / (gpu * 1e12)  # frames: (1000 + 3 x 50) x 10 MACs/s
    u_cpu = {lvl: 2 * 622 * r / 0.02 / (cpu * 1e12) for lvl, r in (("normal", 1e3), ("p99", 4e3))}
    assert row["stages"] == {"graph": "cpu", "cnn": "gpu", "head": "gpu"}
    assert row["graph_engine"] == "cpu" and row["engine"] == "gpu"
    assert row["efficiency"]["gather"] == 0.02  # the cpu factor, not gather_efficiency
    assert row["engines"]["gpu"]["utilisation"]["normal"] == pytest.approx(u_gpu)
    assert row["engines"]["cpu"]["utilisation"]["p99"] == pytest.approx(u_cpu["p99"])
    for lvl in ("normal", "p99"):
        assert row["utilisation"][lvl] == pytest.approx(max(u_gpu, u_cpu[lvl]))
    assert u_cpu["normal"] < u_gpu < u_cpu["p99"]  # gpu binds at normal, cpu at p99
    assert row["binds"] == "cpu compute (graph)"
    assert any("graph stage: on cpu" in a for a in row["assumptions"])
    assert any("cpu_gather_efficiency 0.02" in a for a in row["assumptions"])
    assert not any(a.startswith("gather_efficiency") for a in row["assumptions"])
    # max rate: the cpu's R at the limit (the gpu's fixed part is below it)
    mx = row["max_events_per_s"]
    assert mx["events_per_s"] == pytest.approx((cpu * 1e12) * 0.02 / (2 * 622))
    # latency: the graph term on the cpu peak, the frame on the gpu
    lat = row["latency"]
    assert lat["frame_ms"] == pytest.approx(1e3 * 2 * 1150 / (0.5 * gpu * 1e12))
    graph_ms = 1e3 * 2 * 1e3 * 0.1 * 622 / (0.02 * cpu * 1e12)
    assert lat["update_ms"]["normal"] == pytest.approx(lat["frame_ms"] + graph_ms)
    # a gpu whose fixed frame work alone exceeds the limit sustains no rate at all
    (slow,) = evaluate_chip(_split_chip(tmp_path, gpu / 1e3, cpu), work, load, opts)
    assert slow["max_events_per_s"]["events_per_s"] == 0.0
    assert slow["binds"] == "gpu compute (cnn + head)"


PARALLEL_FRACTION = """
[assumptions.cpu_parallel_fraction]
value = 0.8
unit = "fraction"
assumption = true
note = "t"
"""


def test_cpu_graph_stage_scales_by_amdahl(tmp_path):
    """n cores at parallel share p give S = 1 / ((1 - p) + p / n) of one core, not n: the graph
    utilisation is the one-core-per-share figure divided by S / n; p from the CLI option, else
    the profile, else the budget default."""
    opts = BudgetOptions(fps=10, objects=3, head_rate_ms=None, mode="batch")
    work = estimate_work(model_spec_from_manifest(tiny_manifest()), opts)
    load = StreamLoad.fixed(1000.0, peak_rate=4000.0)
    cpu = 2e-4
    linear = 2 * 622 * 1e3 / 0.02 / (cpu * 1e12)  # every core fully used (the old view)
    cases = [  # (profile extra, option p, expected p)
        ("", None, DEFAULT_CPU_PARALLEL_FRACTION),
        (PARALLEL_FRACTION, None, 0.8),
        (PARALLEL_FRACTION, 0.5, 0.5),
        ("", 1.0, 1.0),
    ]
    for extra, p_opt, p in cases:
        chip = _split_chip(tmp_path, 1e-3, cpu, cores=4, extra=extra)
        o = dataclasses.replace(opts, cpu_parallel_fraction=p_opt).check()
        (row,) = evaluate_chip(chip, work, load, o)
        speedup = 1 / ((1 - p) + p / 4)
        sc = row["engines"]["cpu"]["scaling"]
        assert sc["cores"] == 4 and sc["parallel_fraction"] == pytest.approx(p)
        assert sc["speedup"] == pytest.approx(speedup)
        assert row["engines"]["cpu"]["usable_tops"] == pytest.approx(cpu * speedup / 4)
        assert row["engines"]["cpu"]["available_tops"] == pytest.approx(cpu)
        u = row["engines"]["cpu"]["utilisation"]["normal"]
        assert u == pytest.approx(linear * 4 / speedup)
        assert row["max_events_per_s"]["events_per_s"] == pytest.approx(
            cpu * speedup / 4 * 1e12 * 0.02 / (2 * 622)
        )
        assert any(f"Amdahl p = {p:g} over 4 cores" in a for a in row["assumptions"])
    with pytest.raises(InputError, match="--cpu-parallel-fraction"):
        BudgetOptions(cpu_parallel_fraction=1.5).check()


def test_cpu_figure_needs_its_cores(tmp_path):
    path = tmp_path / "test-chip.toml"
    text = CHIP.format(tops=1e-3, gbps=1e3) + CPU_BLOCK.format(cpu_tops=1e-4, cores=4)
    path.write_text(text.replace("cores = 4\n", ""))
    with pytest.raises(InputError, match=r"cores.*number of CPU cores"):
        load_profile(path)
    path.write_text(text.replace("cores = 4", "cores = 0"))
    with pytest.raises(InputError, match=r"cores.*integer >= 1"):
        load_profile(path)


def test_graph_engine_gpu_is_the_single_engine_view(tmp_path):
    opts = BudgetOptions(fps=10, objects=3, head_rate_ms=None, graph_engine="gpu")
    work = estimate_work(model_spec_from_manifest(tiny_manifest()), opts)
    load = StreamLoad.fixed(1000.0)
    (row,) = evaluate_chip(_split_chip(tmp_path, 1e-4, 2e-4), work, load, opts)
    # a profile without a cpu figure keeps the single-engine view even with graph_engine cpu
    cpu_opts = BudgetOptions(fps=10, objects=3, head_rate_ms=None)
    (plain,) = evaluate_chip(_chip(tmp_path, 1e-4), work, load, cpu_opts)
    expect = 2 * (622 * 1000 / 0.1 + 11500 / 0.5) / (1e-4 * 1e12)
    for r in (row, plain):
        assert r["stages"] == {"graph": "gpu", "cnn": "gpu", "head": "gpu"}
        assert r["utilisation"]["normal"] == pytest.approx(expect)
        assert r["binds"] == "gpu compute (graph + cnn + head)"
    assert any("--graph-engine gpu" in a for a in row["assumptions"])
    assert any("no dense int8 cpu figure" in a for a in plain["assumptions"])
    with pytest.raises(InputError, match="--graph-engine"):
        BudgetOptions(graph_engine="dla").check()


def test_shipped_rows_name_the_engine_per_stage():
    work = estimate_work(model_spec_from_manifest(tiny_manifest()), BudgetOptions())
    for name in ("jetson-agx-orin-64gb", "jetson-orin-nano-4gb", "drive-agx-orin"):
        for r in evaluate_chip(load_profile(name), work, StreamLoad.paper(), BudgetOptions()):
            assert r["stages"]["graph"] == "cpu" and r["stages"]["cnn"] in ("gpu", "total")
            assert r["engines"]["cpu"]["available_tops"] == pytest.approx(
                load_profile(name).find_compute("cpu", "int8", "dense").value
            )
            assert r["binds"]
    (paper,) = evaluate_chip(load_profile("paper-orin"), work, StreamLoad.paper(), BudgetOptions())
    assert paper["stages"] == {"graph": "total", "cnn": "total", "head": "total"}
    # DLA for the CNN/head, CPU for the graph
    (dla, *_) = evaluate_chip(
        load_profile("jetson-agx-orin-64gb"),
        work,
        StreamLoad.paper(),
        BudgetOptions(engine="dla"),
    )
    assert dla["stages"] == {"graph": "cpu", "cnn": "dla", "head": "dla"}


def test_cli_cpu_parallel_fraction(capsys, bundle):
    base = ["profile", str(bundle), "--chip", "jetson-agx-orin-64gb", "--rate", "1e5", "--json"]
    got = {}
    for p in ("0.5", "1"):
        assert main([*base, "--cpu-parallel-fraction", p]) == 0
        got[p] = json.loads(capsys.readouterr().out)["chips"][0]["engines"]["cpu"]
    assert got["1"]["scaling"]["speedup"] == pytest.approx(12)
    assert got["0.5"]["scaling"]["speedup"] == pytest.approx(1 / (0.5 + 0.5 / 12))
    ratio = got["0.5"]["utilisation"]["normal"] / got["1"]["utilisation"]["normal"]
    assert ratio == pytest.approx(12 * (0.5 + 0.5 / 12))
    assert main([*base, "--cpu-parallel-fraction", "2"]) == 2


def test_cli_graph_engine(capsys, bundle):
    base = ["profile", str(bundle), "--chip", "jetson-agx-orin-64gb", "--rate", "1e5", "--json"]
    assert main(base) == 0
    cpu = json.loads(capsys.readouterr().out)
    assert main([*base, "--graph-engine", "gpu"]) == 0
    gpu = json.loads(capsys.readouterr().out)
    assert cpu["options"]["graph_engine"] == "cpu" and gpu["options"]["graph_engine"] == "gpu"
    assert cpu["chips"][0]["stages"]["graph"] == "cpu"
    assert gpu["chips"][0]["stages"]["graph"] == "cpu + gpu"  # structure cpu, features gpu
    assert main([*base, "--graph-engine", "dla"]) == 2
    assert main([*base[:-1], "--wide"]) == 0  # the engines per stage: a column of --wide
    assert "graph / cnn+head" in capsys.readouterr().out
