"""Host calibration: `eventad profile calibrate` writes a host profile that loads and validates."""

from __future__ import annotations

import json
import time
import tomllib
from datetime import UTC, datetime

import numpy as np
import pytest

from eventad.cli import main
from eventad.runtime.capacity.budget import select_compute
from eventad.runtime.capacity.chip_profiles import load_profile, profile_from_dict
from eventad.runtime.capacity.host_calibration import (
    CalibrateOptions,
    Measurement,
    calibrate,
    cpu_model,
    lut_graph,
    measure_lut,
    measure_lut_int8,
    profile_toml,
    write_host_profile,
)
from eventad.runtime.core.errors import InputError


def test_cli_quick_calibrate_writes_a_valid_host_profile(tmp_path, capsys):
    out = tmp_path / "my-host.toml"
    assert main(["profile", "calibrate", "--out", str(out), "--quick", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    prof = load_profile(out)  # validates the schema
    assert prof.kind == "host" and prof.name == "my-host"
    head = prof.headline
    assert (head.engine, head.precision, head.sparsity) == ("total", "fp32", "dense")
    assert head.figure.basis == "measured" and head.figure.unit == "TFLOPS"
    rates = {m["name"]: m["rate_per_s"] for m in result["measurements"]}
    assert head.value == pytest.approx(rates["dense"] / 1e12, rel=1e-5)
    assert prof.memory.bandwidth.value == pytest.approx(rates["bandwidth"] / 1e9, rel=1e-5)
    gather = prof.assumption("gather_efficiency")
    assert gather is not None and not gather.assumption
    # capped at 1 (runtime/capacity/host_calibration.py): the parallel LUT kernel can beat a
    # quick dense sample
    assert gather.value == pytest.approx(min(rates["lut"] / rates["dense"], 1.0), rel=1e-4)
    assert any(cpu_model() in n for n in prof.notes)
    assert any(datetime.now(UTC).strftime("%Y-%m-%d") in n for n in prof.notes)
    # the budget can use it: an fp32 dense figure on engine "total"
    sel = select_compute(prof, "fp32", "total")
    assert sel is not None and sel.figure.value == head.value


def test_profile_figures_follow_the_measurements(tmp_path):
    meas = [
        Measurement("dense", 2e11, 1.0, "mm"),
        Measurement("graph", 1e10, 1.0, "lut"),
        Measurement("bandwidth", 8e10, 2.0, "copy"),
        Measurement("frame", 3e11, 2.0, "onnx"),
    ]
    when = datetime(2026, 1, 2, 3, 4, tzinfo=UTC)
    prof = profile_from_dict(tomllib.loads(profile_toml("h1", meas, when)), "h1.toml", "h1")
    assert prof.headline.value == pytest.approx(0.2)  # max(2e11 matmul, 1.5e11 onnx) / 1e12
    assert prof.memory.bandwidth.value == pytest.approx(40.0)  # 8e10 bytes / 2 s
    assert prof.assumption("gather_efficiency").value == pytest.approx(0.05)
    assert prof.assumption("dense_efficiency").value == pytest.approx(0.75)
    assert prof.assumption("bandwidth_efficiency").value == 1.0
    assert "2026-01-02 03:04 UTC" in prof.source
    # onnx faster than the matmul: the peak is the best dense rate, efficiency stays <= 1
    meas[3] = Measurement("frame", 5e11, 1.0, "onnx")
    prof = profile_from_dict(tomllib.loads(profile_toml("h1", meas, when)), "h1.toml", "h1")
    assert prof.headline.value == pytest.approx(0.5)
    assert prof.assumption("dense_efficiency").value == pytest.approx(1.0)
    assert prof.assumption("gather_efficiency").value == pytest.approx(0.02)


def test_short_kernels_are_sampled_for_min_time():
    from eventad.runtime.capacity.host_calibration import _best

    calls = []
    assert _best(lambda: calls.append(1), repeats=3) > 0
    assert len(calls) == 1 + 3  # warm-up + repeats
    calls.clear()
    t = _best(lambda: (calls.append(1), time.sleep(0.002)), repeats=2, min_time_s=0.05)
    assert t >= 0.002 and len(calls) >= 1 + 0.05 / 0.01  # 2 ms calls: well over 2 samples


def test_lut_work_is_counted_as_the_budget_counts_it():
    m = measure_lut(nodes=100, degree=4, repeats=1)
    # synthetic 32 -> 32 LUT: 2 FLOPs x (4 messages + root) x 32 x 32 per node
    assert m.work == 2 * 100 * (4 + 1) * 32 * 32
    assert m.seconds > 0


@pytest.mark.parametrize("name", ["bad_name.toml", "Host.toml", "host.json"])
def test_bad_out_path_is_an_input_error(tmp_path, name):
    with pytest.raises(InputError, match="--out"):
        write_host_profile(tmp_path / name, [Measurement("dense", 1.0, 1.0, "x")])
    assert main(["profile", "calibrate", "--out", str(tmp_path / name), "--quick"]) == 2
    assert not (tmp_path / name).exists()


def test_bundle_calibration_counts_the_budget_work_of_the_window(tiny_bundle, rng):
    from eventad.runtime.capacity.budget import (
        BudgetOptions,
        estimate_work,
        measure_graph,
        model_spec_from_manifest,
    )
    from eventad.runtime.capacity.host_calibration import graph_runner
    from eventad.runtime.model.bundle import load_bundle
    from tests.conftest import random_events

    bundle = load_bundle(tiny_bundle)
    cfg = bundle.config
    window = random_events(rng, 3000, cfg.sensor.width, cfg.sensor.height)
    meas = {m.name: m for m in calibrate(CalibrateOptions.quick(), bundle, window)}
    # without an int8 bundle: the int8 matmul and a quantised copy of the bundle's LUT
    assert set(meas) == {"dense", "lut", "bandwidth", "frame", "graph", "dense_int8", "lut_int8"}
    assert meas["lut_int8"].work == meas["lut"].work
    assert "bundle conv1.conv_a quantised" in meas["lut_int8"].detail
    macs = bundle.manifest["macs"]
    assert meas["frame"].work == 2 * (macs["cnn_per_frame"] + 10 * macs["head_per_object"])
    # independent count: the window's own node/edge counts through the budget's work model
    counts = graph_runner(bundle, window)[1]
    names = ("conv1", "layer2", "layer3", "layer4", "layer5")
    g = measure_graph(
        3000, [counts[f"nodes.{n}"] for n in names], [counts[f"edges.{n}"] for n in names]
    )
    work = estimate_work(
        model_spec_from_manifest(bundle.manifest), BudgetOptions(precision="fp32"), g
    )
    assert meas["graph"].work == pytest.approx(2 * work.graph_macs_per_event * 3000)
    prof = profile_from_dict(
        tomllib.loads(profile_toml("h2", list(meas.values()))), "h2.toml", "h2"
    )
    peak = max(meas["dense"].rate, meas["frame"].rate)
    assert prof.assumption("gather_efficiency").value == pytest.approx(
        meas["graph"].rate / peak, rel=1e-4
    )  # the graph stage, not the LUT kernel
    assert "batch loop" in meas["frame"].detail


def test_profile_chart_is_a_png(tiny_bundle, tmp_path, capsys):
    out = tmp_path / "chart.png"
    assert (
        main(
            [
                "profile",
                str(tiny_bundle),
                "--chip",
                "paper-orin,jetson-tx2",
                "--chart",
                str(out),
                "--json",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out)["chart"] == str(out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["profile", str(tiny_bundle), "--chart", str(tmp_path / "c.jpg")]) == 2


# --------------------------------------------------------------------------- int8


def test_lut_graph_spreads_rows_within_the_radius():
    pos, src, dst = lut_graph(nodes=900, degree=8, radius=3)
    assert src.shape == dst.shape == (900 * 8,)
    np.testing.assert_array_equal(np.bincount(dst, minlength=900), np.full(900, 8))
    d = pos[src] - pos[dst]
    assert np.abs(d).max() == 3  # spatial neighbours within the LUT radius
    rows = np.bincount((d[:, 0] + 3) * 7 + d[:, 1] + 3, minlength=49)
    assert rows.min() > 0.5 * rows.mean()  # every LUT row is used, roughly evenly
    assert len(np.unique(pos, axis=0)) == 900  # one node per pixel


def _count_integer_products(monkeypatch) -> list[tuple]:
    """Record every integer product the runtime makes: the A-operand shape of onnxruntime's
    (IntegerMatmul), ("conv_rows", N) / ("integer_product", N) for runtime/graph/int8_kernels.py's."""
    from eventad.runtime.graph import int8_kernels
    from eventad.runtime.graph import int8_layers as int8

    calls: list[tuple] = []
    orig = int8.IntegerMatmul.__call__

    def counted(self, a, b, zp):
        calls.append(a.shape)
        return orig(self, a, b, zp)

    monkeypatch.setattr(int8.IntegerMatmul, "__call__", counted)
    for name in ("conv_rows", "integer_product"):
        fn = getattr(int8_kernels, name)

        def kernel(*args, _fn=fn, _name=name, **kw):
            out = _fn(*args, **kw)
            calls.append((_name, out.shape[0]))
            return out

        monkeypatch.setattr(int8_kernels, name, kernel)
    return calls


def test_synthetic_int8_lut_runs_the_int8_kernel(monkeypatch):
    calls = _count_integer_products(monkeypatch)
    m = measure_lut_int8(nodes=2000, degree=8, repeats=1)
    assert m.name == "lut_int8"
    assert m.work == 2 * 2000 * (8 + 1) * 32 * 32  # same count as the fp32 kernel
    assert m.work == measure_lut(nodes=2000, degree=8, repeats=1).work
    # 2 calls (warm-up + 1 timed), each: the root product and the edge messages of all 2000
    # nodes in one pass of the int8 LUT kernel (runtime/graph/int8_kernels.py), no onnxruntime product
    assert calls == [("conv_rows", 2000)] * 2
    assert "quantised (int8 per channel)" in m.detail


INT8_MEAS = [
    Measurement("dense", 2e11, 1.0, "mm"),
    Measurement("graph", 1e10, 1.0, "graph"),
    Measurement("bandwidth", 8e10, 2.0, "copy"),
    Measurement("frame", 3e11, 2.0, "onnx"),
    Measurement("dense_int8", 8e11, 1.0, "mmi"),
    Measurement("lut_int8", 2e10, 1.0, "lut8"),
    Measurement("frame_int8", 6e11, 2.0, "onnx8"),
    Measurement("graph_int8", 8e10, 1.0, "g8"),
    Measurement("async_graph", 3e10, 1.0, "async"),
    Measurement("update_overhead", 1000.0, 0.025, "1000 updates"),
]


def _profile(meas):
    when = datetime(2026, 1, 2, 3, 4, tzinfo=UTC)
    return profile_from_dict(tomllib.loads(profile_toml("h8", meas, when)), "h8.toml", "h8")


def test_int8_figures_and_factors_follow_the_measurements():
    prof = _profile(INT8_MEAS)
    # fp32 stays the headline: max(2e11 matmul, 1.5e11 onnx) FLOP/s
    assert prof.headline.label() == "total fp32 dense 0.2 TFLOPS"
    c8 = prof.find_compute("total", "int8", "dense")
    assert c8.label() == "total int8 dense 0.8 TOPS"  # max(8e11 mmi, 3e11 onnx) op/s
    assert c8.figure.basis == "measured" and "mmi" in c8.figure.source
    assert select_compute(prof, "int8", "total").figure is c8
    a = {x.key: x for x in prof.assumptions}
    assert set(a) == {
        "gather_efficiency",
        "dense_efficiency",
        "bandwidth_efficiency",
        "async_gather_efficiency",
        "update_overhead_us",
        "int8.gather_efficiency",
        "int8.dense_efficiency",
    }
    assert a["gather_efficiency"].value == pytest.approx(0.05)  # 1e10 / 2e11
    assert a["dense_efficiency"].value == pytest.approx(0.75)  # 1.5e11 / 2e11
    assert a["int8.gather_efficiency"].value == pytest.approx(0.1)  # graph_int8 8e10 / 8e11
    assert a["int8.dense_efficiency"].value == pytest.approx(0.375)  # 3e11 / 8e11
    assert a["async_gather_efficiency"].value == pytest.approx(0.15)  # 3e10 / 2e11 (fp32)
    assert a["update_overhead_us"].value == pytest.approx(25.0)  # 1e6 x 0.025 s / 1000
    assert a["update_overhead_us"].unit == "us"
    assert not any(x.assumption for x in a.values())
    assert "g8" in a["int8.gather_efficiency"].source
    assert "1000 updates" in a["update_overhead_us"].source
    # lookups with the precision: int8-scoped where measured, else the generic entry
    assert prof.assumption("gather_efficiency", "int8").value == pytest.approx(0.1)
    assert prof.assumption("gather_efficiency", "fp32").value == pytest.approx(0.05)
    assert prof.assumption("bandwidth_efficiency", "int8").value == 1.0
    assert prof.assumption("async_gather_efficiency", "int8").precision is None


def test_int8_factor_fallbacks_and_caps():
    by = {m.name: m for m in INT8_MEAS}
    # no graph_int8: the LUT kernel; frame_int8 faster than the matmul: it is the peak
    meas = [m for m in INT8_MEAS if m.name not in ("graph_int8", "async_graph", "update_overhead")]
    meas[meas.index(by["frame_int8"])] = Measurement("frame_int8", 2e12, 2.0, "onnx8")
    prof = _profile(meas)
    assert prof.find_compute("total", "int8", "dense").value == pytest.approx(1.0)  # 1e12 op/s
    assert prof.assumption("gather_efficiency", "int8").value == pytest.approx(0.02)  # 2e10/1e12
    assert prof.assumption("dense_efficiency", "int8").value == 1.0  # capped
    assert prof.assumption("async_gather_efficiency") is None
    assert prof.assumption("update_overhead_us") is None
    # a faster-than-peak asynchronous kernel is capped at 1 too
    prof = _profile([*meas, Measurement("async_graph", 9e11, 1.0, "async")])
    assert prof.assumption("async_gather_efficiency").value == 1.0
    # no int8 measurement at all: fp32 figures only, as before
    prof = _profile([by["dense"], by["bandwidth"]])
    assert [c.precision for c in prof.compute] == ["fp32"]
    assert all(a.precision is None for a in prof.assumptions)


def test_extra_measurements_are_appended():
    seen = []

    def extra():
        seen.append(True)
        return [
            Measurement("async_graph", 1e9, 1.0, "a"),
            Measurement("update_overhead", 10.0, 1e-4, "u"),
        ]

    opts = CalibrateOptions(matmul_n=64, nodes=200, degree=4, mib=1, objects=1, repeats=1)
    meas = calibrate(opts, extra=[extra])
    assert [m.name for m in meas] == [
        "dense",
        "lut",
        "bandwidth",
        "dense_int8",
        "lut_int8",
        "async_graph",
        "update_overhead",
    ]
    assert seen == [True]
    prof = _profile(meas)
    assert prof.assumption("update_overhead_us").value == pytest.approx(10.0)  # 1e6 x 1e-4 / 10


def test_fp32_bundle_as_int8_bundle_is_an_input_error(tiny_bundle):
    from eventad.runtime.model.bundle import load_bundle

    with pytest.raises(InputError, match=r"manifest\.json: precision: not an int8 bundle"):
        calibrate(CalibrateOptions.quick(), int8_bundle=load_bundle(tiny_bundle))


@pytest.fixture(scope="module")
def tiny_int8(tiny_bundle, tmp_path_factory):
    """(int8 bundle, clip): `eventad quantize` of the shared tiny bundle on one short
    simulated clip (15 frames at 10 fps; 4 calibration frames, 2 probe frames)."""
    import contextlib
    import io

    root = tmp_path_factory.mktemp("cal8")
    clip, out = root / "clip", root / "tiny-int8"
    with contextlib.redirect_stdout(io.StringIO()):
        assert (
            main(
                [
                    "simulate",
                    "--scenario",
                    "rush-out",
                    "--seed",
                    "0",
                    "--frames",
                    "15",
                    "--fps",
                    "10",
                    "--out",
                    str(clip),
                ]
            )
            == 0
        )
        assert (
            main(
                [
                    "quantize",
                    str(tiny_bundle),
                    "--calib",
                    str(clip),
                    "--out",
                    str(out),
                    "--calib-frames",
                    "4",
                    "--probe-frames",
                    "2",
                ]
            )
            == 0
        )
    return out, clip


def test_quick_calibration_times_the_int8_bundle(tiny_bundle, tiny_int8, monkeypatch):
    from eventad.runtime.capacity.budget import (
        BudgetOptions,
        estimate_work,
        measure_graph,
        model_spec_from_manifest,
    )
    from eventad.runtime.capacity.host_calibration import clip_window, graph_runner
    from eventad.runtime.graph import int8_layers as int8
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    b32, b8 = load_bundle(tiny_bundle), load_bundle(tiny_int8[0])
    assert set(b8.precision.values()) == {"int8"}
    net8 = b8.graph_network()  # the int8 layers the measurement must run
    assert all(
        isinstance(st.conv_a, int8.Int8SplineWeights)
        and isinstance(st.skip_weight, int8.Int8Linear)
        for st in net8.stages
    )
    conv = net8.stages[0].conv_a
    assert conv.mode == "lut"
    window = clip_window(read_clip(tiny_int8[1]).events, b8.manifest["graph"]["window_us"])
    assert window.size > 0
    calls = _count_integer_products(monkeypatch)
    opts = CalibrateOptions.quick()
    meas = calibrate(opts, b32, window, int8_bundle=b8)
    by = {m.name: m for m in meas}
    assert [m.name for m in meas] == [
        "dense",
        "lut",
        "bandwidth",
        "frame",
        "graph",
        "dense_int8",
        "lut_int8",
        "frame_int8",
        "graph_int8",
    ]
    assert len(calls) > 0 and (opts.matmul_n, opts.matmul_n) in calls  # the int8 matmul ran
    # hand counts: 2 n^3; 2 (d + 1) c C_out per node with the int8 conv1.conv_a's widths
    assert by["dense_int8"].work == 2 * 384**3
    _, c, co = conv.table_q.shape
    assert (c, co) == (19, 16)  # tiny conv1: 19 -> 16
    assert by["lut_int8"].work == 2 * 4000 * 17 * c * co
    assert "int8 bundle conv1.conv_a" in by["lut_int8"].detail
    macs = b8.manifest["macs"]
    assert by["frame_int8"].work == 2 * (macs["cnn_per_frame"] + 10 * macs["head_per_object"])
    assert "onnxruntime int8/int8" in by["frame_int8"].detail
    # the int8 graph stage: the budget's count for this window, the same model as fp32
    counts = graph_runner(b8, window)[1]
    names = ("conv1", "layer2", "layer3", "layer4", "layer5")
    g = measure_graph(
        int(window.size),
        [counts[f"nodes.{n}"] for n in names],
        [counts[f"edges.{n}"] for n in names],
    )
    work = estimate_work(model_spec_from_manifest(b8.manifest), BudgetOptions(precision="fp32"), g)
    assert by["graph_int8"].work == pytest.approx(2 * work.graph_macs_per_event * window.size)
    assert by["graph_int8"].work == by["graph"].work
    assert "graph.npz int8" in by["graph_int8"].detail
    calls.clear()
    graph_runner(b8, window)[0]()
    assert len(calls) >= 3 * len(names)  # each stage: two convs + the skip, in integers
    # the profile: int8 peak and the int8-scoped factors from these measurements
    prof = _profile(meas)
    peak8 = max(by["dense_int8"].rate, by["frame_int8"].rate)
    assert prof.find_compute("total", "int8", "dense").value == pytest.approx(
        peak8 / 1e12, rel=1e-5
    )
    assert prof.assumption("gather_efficiency", "int8").value == pytest.approx(
        min(by["graph_int8"].rate / peak8, 1.0), rel=1e-4
    )
    assert prof.assumption("dense_efficiency", "int8").value == pytest.approx(
        min(by["frame_int8"].rate / peak8, 1.0), rel=1e-4
    )
