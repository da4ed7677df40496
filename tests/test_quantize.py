"""`eventad quantize`: calibration, methods, TensorRT checks, fallback, CLI and bad input."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from eventad.cli import main
from eventad.quantize import accuracy, calibration, quantizer, trt_check
from eventad.quantize.graph_int8 import ActivationObserver, entropy_threshold
from eventad.quantize.options import QuantOptions
from eventad.runtime.core.errors import InputError
from eventad.runtime.loops.batch import OnnxBackend, run_clip
from eventad.runtime.model.bundle import load_bundle

EVENT_KEEP = 0.02  # thin the simulated events: keeps the graph fast in tests


def _write_clip(out: Path, scenario: str, seed: int, width: int = 320, height: int = 240):
    from eventad.sim import writer

    clip = writer.simulate_clip(
        writer.ClipOptions(
            scenario=scenario, seed=seed, n_frames=15, fps=10.0, width=width, height=height
        )
    )
    keep = np.random.default_rng(seed).random(clip.events.size) < EVENT_KEEP
    writer.write_clip(dataclasses.replace(clip, events=clip.events[keep]), out)
    return out


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """Four simulated clips (15 frames at 10 fps, 2% of the events): train 2, test 2."""
    root = tmp_path_factory.mktemp("qdata") / "ds"
    plan = {"train": [("rush-out", 0), ("normal", 1)], "test": [("rush-out", 2), ("normal", 3)]}
    splits: dict[str, list[str]] = {}
    for split, items in plan.items():
        for scenario, seed in items:
            rel = f"{split}/{scenario}-{seed}"
            _write_clip(root / rel, scenario, seed)
            splits.setdefault(split, []).append(rel)
    (root / "dataset.json").write_text(
        json.dumps({"format": "eventad-dataset", "format_version": 1, "splits": splits})
    )
    return root


@pytest.fixture(scope="session")
def int8_run(tiny_bundle, small_dataset, tmp_path_factory):
    """One `eventad quantize --json` run: (exit code, stdout JSON, output folder)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("q8") / "tiny-int8"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(
            [
                "quantize",
                str(tiny_bundle),
                "--calib",
                str(small_dataset),
                "--out",
                str(out),
                "--calib-frames",
                "6",
                "--probe-frames",
                "2",
                "--json",
            ]
        )
    return rc, json.loads(buf.getvalue()), out


# ---- calibration math ----------------------------------------------------------------------


def test_frame_plan_spreads_and_centres():
    plan = calibration.frame_plan([10, 3, 40], 20)
    counts = [c for _, c in plan]
    assert sum(counts) == 20 and counts[1] == 3  # the short clip gives all it has
    for (start, count), n in zip(plan, [10, 3, 40], strict=True):
        assert start >= 0 and start + count <= n
        assert abs((n - (start + count)) - start) <= 1  # centred
    with pytest.raises(ValueError):
        calibration.frame_plan([2, 2], 5)


def test_observer_ranges():
    rng = np.random.default_rng(0)
    x = rng.standard_normal(20000).astype(np.float32)
    obs = ActivationObserver(per_update=1 << 20)
    obs.update(x[:10000])
    obs.update(x[10000:])
    assert obs.value_range("minmax", True) == (-float(np.abs(x).max()), float(np.abs(x).max()))
    assert obs.value_range("minmax", False) == (float(x.min()), float(x.max()))
    lo, hi = obs.value_range("percentile", False, 99.0)
    assert hi == pytest.approx(float(np.percentile(x, 99.0)), rel=1e-6)
    assert lo == pytest.approx(float(np.percentile(x, 1.0)), rel=1e-6)


def test_entropy_threshold_clips_outliers_not_bulk():
    rng = np.random.default_rng(1)
    bulk = np.abs(rng.standard_normal(200000))
    t = entropy_threshold(np.concatenate([bulk, [200.0]]))
    assert 2.5 < t < 20.0  # far below the outlier, above the bulk of |N(0, 1)|
    u = rng.uniform(0, 1, 100000)
    assert entropy_threshold(u) > 0.9  # uniform data: nothing to clip


# ---- options and bad input ------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, flag",
    [
        ({"method": "kl"}, "--method"),
        ({"max_auc_drop": -0.1}, "--max-auc-drop"),
        ({"calib_frames": 1}, "--calib-frames"),
        ({"max_float_layers": -1}, "--max-float-layers"),
        ({"decide": "auc"}, "--decide"),
        ({"min_cosine": 0.0}, "--min-cosine"),
        ({"min_cosine": float("nan")}, "--min-cosine"),
        ({"bootstrap": 10}, "--bootstrap"),
    ],
)
def test_options_reject(kwargs, flag):
    with pytest.raises(InputError, match=flag):
        QuantOptions(**kwargs)


def _cli(args, capsys):
    rc = main(["quantize", *map(str, args)])
    return rc, capsys.readouterr().err


def test_cli_bad_inputs(tiny_bundle, small_dataset, tmp_path, capsys):
    out = tmp_path / "out"
    cases = [
        ([tiny_bundle, "--calib", small_dataset, "--out", out, "--method", "kl"], "--method"),
        ([tiny_bundle, "--calib", tmp_path / "nothing", "--out", out], "no such calibration"),
        (
            [tiny_bundle, "--calib", small_dataset, "--out", out, "--calib-frames", "500"],
            "too few frames",
        ),
        (
            [tiny_bundle, "--calib", small_dataset, "--out", out, "--eval-split", "train"],
            "must not be the calibration split",
        ),
        (
            [tiny_bundle, "--calib", small_dataset, "--out", out, "--eval-split", "val"],
            "--eval-split",
        ),
    ]
    for args, message in cases:
        rc, err = _cli(args, capsys)
        assert rc == 2, err
        assert message in err and err.count("\n") == 1
        assert not out.exists()


def test_cli_wrong_sensor(tiny_bundle, tmp_path, capsys):
    clip = _write_clip(tmp_path / "small-sensor", "normal", 5, width=160, height=120)
    out = tmp_path / "out"
    rc, err = _cli([tiny_bundle, "--calib", clip, "--out", out], capsys)
    assert rc == 2 and "sensor" in err and "320x240" in err and "160x120" in err
    assert not out.exists()


def test_cli_refuses_int8_bundle(int8_run, small_dataset, tmp_path, capsys):
    _, _, q8 = int8_run
    rc, err = _cli([q8, "--calib", small_dataset, "--out", tmp_path / "again"], capsys)
    assert rc == 2 and "fp32 bundle" in err and "precision" in err
    assert not (tmp_path / "again").exists()


# ---- the quantized bundle ------------------------------------------------------------------


def test_cli_writes_accurate_trt_ready_bundle(int8_run, tiny_bundle, small_dataset):
    rc, res, out = int8_run
    assert rc == 0
    report = json.loads((out / "quant_report.json").read_text())
    for key in (
        "auc_fp32",
        "auc_int8",
        "auc_drop",
        "ap_drop",
        "mtta_delta_s",
        "cosine",
        "size_bytes",
        "speedup",
        "float_layers",
    ):
        assert key in report and key in res
    assert report["auc_drop"] == pytest.approx(report["auc_fp32"] - report["auc_int8"])
    assert report["auc_drop"] <= 0.01 or report["float_layers"]
    assert set(report["cosine"]) == {"cnn", "head", "graph"}
    assert min(report["cosine"].values()) > 0.99
    assert set(report["speedup"]) == {"cnn", "head", "gnn"}
    for name, (a, b) in report["size_bytes"].items():
        if not name.startswith("graph."):  # the graph detection heads stay float: per array
            assert b < a / 2.5, name  # int8 weights: about 4x smaller
    g32, g8 = np.load(tiny_bundle / "graph.npz"), np.load(out / "graph.npz")
    pairs = [(k, k.removesuffix("_q")) for k in g8.files if k.endswith("_q")]
    assert pairs and all(k32 in g32.files for _, k32 in pairs)
    for k8, k32 in pairs:  # each int8 array: the same shape, 1 byte a weight instead of 4
        assert g8[k8].dtype == np.int8 and g8[k8].shape == g32[k32].shape, k8
    assert report["trt_ready"] and all(v["ok"] for v in report["trt"].values())
    assert report["head_gates"]["quantized_nonlinearities"] == []
    assert report["head_gates"]["int8_matmuls"] >= 10
    lines = [c["command"] for c in report["trtexec"] if c["file"] == "head.onnx"]
    assert lines and all("--int8" in c and "--maxShapes=object_features:30x32" in c for c in lines)
    assert any(c["device"] == "dla" for c in report["trtexec"])
    assert (out / "quant_report.md").read_text().startswith("# int8 quantization report")
    assert report["calibration"]["frames"] == 6 and report["calibration"]["split"] == "train"
    names = {row["name"] for row in report["layers"]}
    assert "graph.conv1.conv_a" in names and any(n.startswith("cnn.") for n in names)
    assert report["cpu"]["source"] in ("lscpu", "/proc/cpuinfo")


def test_int8_bundle_runs_in_the_runtime(int8_run, tiny_bundle, small_dataset):
    _, _, out = int8_run
    b8, b32 = load_bundle(out), load_bundle(tiny_bundle)
    assert b8.precision == {
        "cnn.onnx": "int8",
        "head.onnx": "int8",
        "graph.npz": "int8",
        "graph.onnx": "int8",
    }
    assert b8.manifest["quantization"]["symmetric"] is True
    for name in ("cnn.onnx", "head.onnx"):
        chk = trt_check.check_onnx(b8.file(name))
        assert chk.ok and chk.dequantize_nodes > 0
    from eventad.runtime.io.clip_folders import read_clip

    clip = calibration.ClipSlice(read_clip(small_dataset / "test" / "rush-out-2"), 5, 4)
    r8 = run_clip(clip, OnnxBackend(b8), b8.config)
    r32 = run_clip(clip, OnnxBackend(b32), b32.config)
    s8 = np.array([r["score"] for r in r8.rows])
    s32 = np.array([r["score"] for r in r32.rows])
    assert s8.shape == s32.shape and s8.size > 0
    assert np.max(np.abs(s8 - s32)) < 0.05
    assert not np.array_equal(s8, s32)


def test_int8_bundle_has_a_qdq_graph_onnx(int8_run, small_dataset):
    """graph.onnx of the int8 bundle: int8 in the manifest, TensorRT-ready with the graph op
    whitelist, trtexec lines with the calibration windows' shapes, in the report; it runs
    (create_session) and agrees with the bundle's int8 graph kernels (tests/test_graph_qdq.py's
    bound) on a held-out window."""
    from eventad.export.graph_onnx import GRAPH_QDQ_OPS
    from eventad.runtime.io.clip_folders import read_clip
    from tests.test_graph_qdq import qdq_bound
    from tests.tolerance import max_abs_error

    _, _, out = int8_run
    b8 = load_bundle(out)
    report = json.loads((out / "quant_report.json").read_text())
    assert b8.precision["graph.onnx"] == "int8"
    sec = b8.manifest["graph_onnx"]
    assert sec["precision"] == "int8" and len(sec["int8_parts"]) == 15
    assert set(sec["ops"]) <= GRAPH_QDQ_OPS and "QuantizeLinear" in sec["ops"]
    stats = sec["shape_stats"]
    assert 1 <= stats["windows"] <= report["calibration"]["frames"]
    for d, hi in stats["max"].items():
        assert 1 <= stats["p50"][d] <= stats["p99"][d] <= hi, d
        assert (
            sec["shapes"]["dims"]["max"][d] == hi
            and sec["shapes"]["dims"]["opt"][d] == (stats["p50"][d])
        )
    assert report["graph_onnx"]["shapes"] == sec["shapes"]
    assert report["trt"]["graph.onnx"]["ok"], report["trt"]["graph.onnx"]["problems"]
    assert report["trt"]["graph.onnx"]["per_channel_weights"] == 25
    lines = [c["command"] for c in report["trtexec"] if c["file"] == "graph.onnx"]
    assert lines and all(
        f"--maxShapes={sec['shapes']['max']}" in c and "--int8" in c for c in lines
    )
    md = (out / "quant_report.md").read_text()
    assert "graph.onnx: int8" in md and "| N0 |" in md
    clip = calibration.ClipSlice(read_clip(small_dataset / "test" / "rush-out-2"), 5, 1)
    rec = calibration.record(load_bundle(b8.path), [clip], keep_windows=1)
    events, maps = rec.windows[0]
    net8, onnx_net = b8.graph_network(), b8.graph_engine("onnx", providers="cpu")
    ref, got = net8.run(events, maps), onnx_net.run(events, maps)
    meta = b8.manifest["graph"]
    for level, (r, g) in enumerate(zip(ref.stages, got.stages, strict=True)):
        assert max_abs_error(g.feats, r.feats) <= qdq_bound(meta, level, r.feats), level


def test_int8_bundle_in_the_async_runtime_is_a_clear_error(int8_run, small_dataset, capsys):
    """The asynchronous runtime runs float32 graph layers: an int8 bundle is refused with one
    clear line (exit 2) naming the layers and what to do, not an AttributeError."""
    from eventad.cli import main
    from eventad.runtime.core.errors import InputError
    from eventad.runtime.incremental.reference import IncrementalGNN

    _, _, out = int8_run
    with pytest.raises(InputError, match=r"conv1\.conv_a.*are int8.*--mode batch"):
        IncrementalGNN(load_bundle(out).graph_network(), 50_000)
    clip = small_dataset / "test" / "rush-out-2"
    assert main(["run", str(out), str(clip), "--mode", "async", "--max-speed"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "graph.precision" in err and "--mode batch" in err


# ---- TensorRT readiness ---------------------------------------------------------------------


def _tiny_model(nodes, inits, inputs, outputs, path: Path) -> Path:
    graph = helper.make_graph(nodes, "g", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    onnx.save(model, str(path))
    return path


def test_trt_check_flags_forbidden_ops_and_zero_points(tmp_path):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 4])
    s = numpy_helper.from_array(np.array(0.1, np.float32), "s")
    zp8 = numpy_helper.from_array(np.array(0, np.int8), "zp8")
    ok = _tiny_model(
        [
            helper.make_node("QuantizeLinear", ["x", "s", "zp8"], ["q"], name="q"),
            helper.make_node("DequantizeLinear", ["q", "s", "zp8"], ["y"], name="dq"),
        ],
        [s, zp8],
        [x],
        [y],
        tmp_path / "ok.onnx",
    )
    assert trt_check.check_onnx(ok).ok
    zpu = numpy_helper.from_array(np.array(7, np.uint8), "zpu")
    bad = _tiny_model(
        [
            helper.make_node("DynamicQuantizeLinear", ["x"], ["q", "sc", "zq"], name="dyn"),
            helper.make_node("DequantizeLinear", ["q", "s", "zpu"], ["y"], name="dq"),
        ],
        [s, zpu],
        [x],
        [y],
        tmp_path / "bad.onnx",
    )
    chk = trt_check.check_onnx(bad)
    assert not chk.ok
    assert chk.forbidden_ops == {"DynamicQuantizeLinear": 1}
    assert chk.nonzero_zero_points == ("dq",) and chk.unsigned_zero_points == ("dq",)
    assert len(chk.problems()) == 3


def test_trtexec_lines_per_profile(tiny_bundle):
    m = load_bundle(tiny_bundle).manifest
    profiles = trt_check.all_profiles()
    cmds = trt_check.trtexec_commands(m, profiles, bundle="B")
    assert {c["profile"] for c in cmds} == {p.name for p in profiles}
    head = next(c for c in cmds if c["file"] == "head.onnx")["command"]
    assert "--minShapes=object_features:1x32,boxes:1x4,h_event:2x1x256,h_box:1x1x32" in head
    assert "--optShapes=object_features:8x32" in head
    tx2 = [c for c in cmds if c["profile"] == "jetson-tx2"]
    assert tx2 and all(c["note"] and "int8" in c["note"] for c in tx2)


# ---- the accuracy fallback ------------------------------------------------------------------


def test_fallback_search_order_and_failure():
    calls = []

    def evaluate(floats):  # binary fractions: exact
        calls.append(floats)
        return 0.375 - 0.125 * len(floats), {}

    res = accuracy.fallback_search(evaluate, ["a", "b", "c", "d"], 0.125)
    assert res.met and res.final.float_layers == ("a", "b")
    assert calls == [(), ("a",), ("a", "b")]
    assert [s.holds for s in res.steps] == [False, False, True]
    res = accuracy.fallback_search(evaluate, ["a", "b", "c"], 0.0)
    assert not res.met  # holds only once every layer is float: no int8 bundle left
    res = accuracy.fallback_search(evaluate, ["a", "b", "c"], 0.125, max_layers=1)
    assert not res.met and len(res.steps) == 2
    assert accuracy.rank_by_sensitivity({"x": 0.1, "y": 0.5, "z": 0.1}) == ["y", "x", "z"]


def _fake_evaluate(auc_fp32: float, cost: float, gain: float):
    """An evaluate_bundle stand-in: int8 AUC = fp32 - cost + gain x (float layers)."""

    def fake(bundle_dir, data, split, progress=None, engine=None):
        m = load_bundle(bundle_dir).manifest
        q = m.get("quantization")
        auc = auc_fp32 if q is None else auc_fp32 - cost + gain * len(q["float_layers"])
        return {
            "auc": auc,
            "ap": 0.5,
            "auc_frame": 0.5,
            "mtta_s": 1.0,
            "mresponse_s": 0.5,
            "fps": 10.0,
            "clips": [],
            "counts": {"n_clips": 2, "n_frames": 30, "n_objects": 10, "n_positive_objects": 2},
        }

    return fake


def test_fallback_returns_most_sensitive_layers_to_float(
    tiny_bundle, small_dataset, tmp_path, monkeypatch
):
    monkeypatch.setattr(quantizer, "_evaluate", _fake_evaluate(0.75, 0.375, 0.125))
    opts = QuantOptions(calib_frames=4, probe_frames=1, max_auc_drop=0.125, decide="end-to-end")
    out = tmp_path / "fb"
    report = quantizer.quantize_bundle(tiny_bundle, small_dataset, out, opts, log=lambda s: None)
    assert len(report["float_layers"]) == 2  # drop 0.375 - 2 x 0.125 <= 0.125
    rows = {r["name"]: r for r in report["layers"]}
    sens = {k: v["sensitivity"] for k, v in rows.items()}
    assert all(v is not None and v >= 0 for v in sens.values())
    ranked = accuracy.rank_by_sensitivity(sens)
    assert report["float_layers"] == ranked[:2]
    assert all(rows[n]["precision"] == "fp32" for n in report["float_layers"])
    assert report["fallback"]["needed"] and report["fallback"]["met"]
    assert report["auc_drop"] == 0.125
    q = load_bundle(out).manifest["quantization"]
    assert q["float_layers"] == sorted(report["float_layers"])


def test_fallback_that_never_holds_exits_2(
    tiny_bundle, small_dataset, tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(quantizer, "_evaluate", _fake_evaluate(0.75, 0.25, 0.0))
    out = tmp_path / "never"
    rc, err = _cli(
        [
            tiny_bundle,
            "--calib",
            small_dataset,
            "--out",
            out,
            "--calib-frames",
            "4",
            "--probe-frames",
            "1",
            "--max-float-layers",
            "0",
            "--decide",
            "end-to-end",
        ],
        capsys,
    )
    assert rc == 2 and "never held" in err
    assert not out.exists()
