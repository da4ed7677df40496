"""Host calibration: `eventad profile calibrate` writes a host profile that loads and validates."""

from __future__ import annotations

import json
import tomllib
from datetime import UTC, datetime

import pytest

from eventad.cli import main
from eventad.runtime.budget import select_compute
from eventad.runtime.calibrate import (
    Measurement,
    cpu_model,
    measure_lut,
    profile_toml,
    write_host_profile,
)
from eventad.runtime.errors import InputError
from eventad.runtime.profiles import load_profile, profile_from_dict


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
    assert gather.value == pytest.approx(rates["lut"] / rates["dense"], rel=1e-4)
    assert any(cpu_model() in n for n in prof.notes)
    assert any(datetime.now(UTC).strftime("%Y-%m-%d") in n for n in prof.notes)
    # the budget can use it: an fp32 dense figure on engine "total"
    sel = select_compute(prof, "fp32", "total")
    assert sel is not None and sel.figure.value == head.value


def test_profile_figures_follow_the_measurements(tmp_path):
    meas = [Measurement("dense", 2e11, 1.0, "mm"), Measurement("graph", 1e10, 1.0, "lut"),
            Measurement("bandwidth", 8e10, 2.0, "copy"), Measurement("frame", 3e11, 2.0, "onnx")]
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
    from eventad.runtime.budget import (
        BudgetOptions,
        estimate_work,
        measure_graph,
        model_spec_from_manifest,
    )
    from eventad.runtime.bundle import load_bundle
    from eventad.runtime.calibrate import CalibrateOptions, calibrate, graph_runner
    from tests.conftest import random_events

    bundle = load_bundle(tiny_bundle)
    cfg = bundle.config
    window = random_events(rng, 3000, cfg.sensor.width, cfg.sensor.height)
    meas = {m.name: m for m in calibrate(CalibrateOptions.quick(), bundle, window)}
    assert set(meas) == {"dense", "lut", "bandwidth", "frame", "graph"}
    macs = bundle.manifest["macs"]
    assert meas["frame"].work == 2 * (macs["cnn_per_frame"] + 10 * macs["head_per_object"])
    # independent count: the window's own node/edge counts through the budget's work model
    counts = graph_runner(bundle, window)[1]
    names = ("conv1", "layer2", "layer3", "layer4", "layer5")
    g = measure_graph(3000, [counts[f"nodes.{n}"] for n in names],
                      [counts[f"edges.{n}"] for n in names])
    work = estimate_work(model_spec_from_manifest(bundle.manifest),
                         BudgetOptions(precision="fp32"), g)
    assert meas["graph"].work == pytest.approx(2 * work.graph_macs_per_event * 3000)
    prof = profile_from_dict(tomllib.loads(profile_toml("h2", list(meas.values()))),
                             "h2.toml", "h2")
    peak = max(meas["dense"].rate, meas["frame"].rate)
    assert prof.assumption("gather_efficiency").value == pytest.approx(
        meas["graph"].rate / peak, rel=1e-4)  # the graph stage, not the LUT kernel
    assert "batch loop" in meas["frame"].detail


def test_profile_chart_is_a_png(tiny_bundle, tmp_path, capsys):
    out = tmp_path / "chart.png"
    assert main(["profile", str(tiny_bundle), "--chip", "paper-orin,jetson-tx2",
                 "--chart", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["chart"] == str(out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["profile", str(tiny_bundle), "--chart", str(tmp_path / "c.jpg")]) == 2
