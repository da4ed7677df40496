"""Int8 graph layers in the runtime (runtime/graph/int8_layers.py): integer products, quantisers, layers.

Tolerances (issue 11, tests/tolerance.py): quantiser round trips are half a step plus the
float32 rounding of the dequantised value (a few eps32 x its magnitude). The int8 layers sum
integers exactly; their float32 references (the float layer on dequantised operands) carry the
dot-product bound ``4 eps32 sqrt(K) sum|terms|`` per output, with ``sum|terms|`` computed by
the same layer on absolute operands, plus a few eps32 x |ref| for the int8 path's rescaling.
"""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from eventad.export.exporter import synthetic_window
from eventad.quantize.graph_int8 import graph_layer_names, observed_network, quantize_graph
from eventad.runtime.core import host
from eventad.runtime.graph import int8_layers as int8
from eventad.runtime.graph.network import GraphNetwork, SplineWeights, spline_conv
from eventad.runtime.model.bundle import load_bundle
from tests.tolerance import EPS32, f32_dot_bound


def _fmaps(cfg, rng):
    """Fusion maps of the right channel counts (the graph only samples them)."""
    w = cfg.graph.widths
    sizes = [(64, 80), (32, 40), (16, 20), (8, 10), (4, 5)]
    return [rng.standard_normal((w[i + 1], *sizes[i])).astype(np.float32) for i in range(5)]


# ---- integer product ---------------------------------------------------------------------


@pytest.mark.parametrize("form", ["u8s8", "u8u8"])
def test_matmul_model_is_valid_onnx(form):
    model = onnx.load_model_from_string(int8.matmul_integer_model(form))
    onnx.checker.check_model(model, full_check=True)
    node = model.graph.node[0]
    assert node.op_type == "MatMulInteger"
    u8, s8 = onnx.TensorProto.UINT8, onnx.TensorProto.INT8
    expected = [u8, s8, u8] if form == "u8s8" else [u8, u8, u8, u8]
    assert [i.type.tensor_type.elem_type for i in model.graph.input] == expected
    assert list(node.input) == [i.name for i in model.graph.input]
    assert model.graph.output[0].type.tensor_type.elem_type == onnx.TensorProto.INT32


@pytest.mark.parametrize(
    ("engine", "form"), [("onnxruntime", "u8s8"), ("onnxruntime", "u8u8"), ("numpy", None)]
)
@pytest.mark.parametrize("zp", [0, 128, 37])
def test_integer_matmul_is_exact(engine, form, zp):
    """Each forced path against an int64 reference, full-range codes (u8s8 only where the
    host's u8 x s8 kernels are exact: runtime/core/host.py; u8u8 and numpy on every host)."""
    if form == "u8s8" and host.host_cpu().native_integer_form() != "u8s8":
        pytest.skip(
            "onnxruntime's u8 x s8 kernel saturates on x86 without VNNI (runtime/core/host.py)"
        )
    rng = np.random.default_rng(zp)
    a = rng.integers(0, 256, (57, 130)).astype(np.uint8)
    b = rng.integers(-127, 128, (130, 45)).astype(np.int8)
    ref = (a.astype(np.int64) - zp) @ b.astype(np.int64)
    mm = int8.IntegerMatmul(engine, form=form)
    got = mm(a, b, zp)
    assert got.dtype == np.int32 and mm.engine == engine
    np.testing.assert_array_equal(got, ref)
    assert mm(a[:0], b, zp).shape == (0, 45)


def test_integer_matmul_form_follows_the_host_and_the_environment(monkeypatch):
    monkeypatch.delenv(host.FORM_ENV, raising=False)
    assert int8.IntegerMatmul("numpy").form == host.host_cpu().native_integer_form()
    monkeypatch.setenv(host.FORM_ENV, "u8u8")
    assert int8.IntegerMatmul("numpy").form == "u8u8"
    monkeypatch.setenv(host.FORM_ENV, "s8s8")
    with pytest.raises(ValueError, match="EVENTAD_INT8_FORM 's8s8'"):
        int8.IntegerMatmul("numpy")


def test_process_engine_is_probed_exact():
    eng = int8.integer_matmul()
    assert eng.engine in ("onnxruntime", "numpy")
    a = np.array([[255, 0, 255]], np.uint8)
    b = np.array([[127], [-127], [127]], np.int8)
    assert int(eng(a, b, 128)[0, 0]) == 127 * 127 + 128 * 127 + 127 * 127


# ---- quantisers --------------------------------------------------------------------------


def test_act_quant_symmetric_round_trip_and_saturation():
    q = int8.ActQuant(0.05, 0, "int8")
    x = np.linspace(-6.35, 6.35, 1001).astype(np.float32)
    back = q.dequantize(q.codes(x))
    # half a step, plus code * scale rounded to float32 (<= eps32 / 2 x 6.35; x4 margin)
    assert np.max(np.abs(back - x)) <= 0.025 + 2 * EPS32 * 6.35
    assert q.code_zero_point == 128
    sat = q.dequantize(q.codes(np.array([100.0, -100.0], np.float32)))
    np.testing.assert_allclose(sat, [6.35, -6.35], rtol=EPS32, atol=0)  # one float32 product
    assert q.codes(np.zeros(3))[0] == 128  # the int8 value 0


def test_act_quant_asymmetric():
    q = int8.ActQuant(0.1, 20, "uint8")
    x = np.array([-2.0, 0.0, 23.5, 30.0], np.float32)
    # (code - zero point) is exact; one float32 product of size <= 23.5: eps32 / 2 x 23.5 (x2)
    np.testing.assert_allclose(
        q.dequantize(q.codes(x)), [-2.0, 0.0, 23.5, 23.5], rtol=0, atol=EPS32 * 23.5
    )
    with pytest.raises(ValueError):
        int8.ActQuant(0.1, 3, "int8")
    with pytest.raises(ValueError):
        int8.ActQuant(0.0, 0, "int8")


@pytest.mark.parametrize("per_channel", [True, False])
def test_quantize_weight_error_bound(per_channel):
    rng = np.random.default_rng(3)
    w = rng.standard_normal((5, 7, 6)).astype(np.float32) * np.array([1, 10, 0.1, 3, 0, 2])
    wq, s = int8.quantize_weight(w, per_channel)
    assert wq.dtype == np.int8 and s.shape == ((6,) if per_channel else (1,))
    err = np.abs(wq.astype(np.float32) * s - w)
    # half a step; the float32 product and difference round by <= eps32 / 2 of |w| + s each
    assert np.all(err <= s / 2 + EPS32 * (np.abs(w) + s))
    assert np.abs(wq).max() == 127
    if per_channel:
        assert np.all(wq[..., 4] == 0)  # the all-zero channel stays zero


# ---- layers ------------------------------------------------------------------------------


def _dequantized_reference(w: int8.Int8SplineWeights) -> SplineWeights:
    """The float layer whose weights are the int8 layer's dequantised weights."""
    return SplineWeights(
        w.root_q.astype(np.float32) * w.root_scale,
        w.bias,
        w.mode,
        w.table_q.astype(np.float32) * w.table_scale,
        w.radius,
        w.max_offset,
        w.kernel_size,
    )


@pytest.mark.parametrize("stage", [0, 2])  # conv1: mode lut; layer3: mode kernel
@pytest.mark.parametrize("dtype", ["int8", "uint8"])
def test_int8_spline_conv_equals_float_on_dequantised_operands(tiny_bundle, stage, dtype):
    """int8 x int8 with int32 sums == float conv of the dequantised x and weights."""
    b = load_bundle(tiny_bundle)
    net = b.graph_network()
    cfg = b.config
    st = net.stages[stage]
    fw = st.conv_a
    rng = np.random.default_rng(stage)
    n, c_in = 300, fw.root.shape[0]
    x = (rng.standard_normal((n, c_in)) * 2).astype(np.float32)
    pos = rng.integers(0, [cfg.sensor.width, cfg.sensor.height], (n, 2))
    e = 2000
    dst = rng.integers(0, n, e)
    src = np.clip(dst + rng.integers(-20, 20, e), 0, n - 1)
    rq, rs = int8.quantize_weight(fw.root)
    tq, ts = int8.quantize_weight(fw.table)
    act = (
        int8.ActQuant(float(np.abs(x).max()) / 127, 0, "int8")
        if dtype == "int8"
        else int8.ActQuant(
            float(np.ptp(x)) / 255, int(np.rint(-x.min() / (np.ptp(x) / 255))), "uint8"
        )
    )
    w8 = int8.Int8SplineWeights(
        rq, rs, fw.bias, fw.mode, tq, ts, fw.radius, fw.max_offset, fw.kernel_size, act
    )
    got = spline_conv(x, pos, src, dst, w8, cfg.sensor.width, cfg.sensor.height)  # dispatch
    ref = spline_conv(
        act.dequantize(act.codes(x)),
        pos,
        src,
        dst,
        _dequantized_reference(w8),
        cfg.sensor.width,
        cfg.sensor.height,
    )
    assert got.dtype == np.float32 and got.shape == ref.shape
    # ref's float32 dot products: K = (in-degree x basis terms per edge + 1 root) x c_in + bias,
    # sum|terms| = the same conv on |x| and |weights| (basis values are >= 0)
    w_abs = _dequantized_reference(w8)
    w_abs = SplineWeights(
        np.abs(w_abs.root), np.abs(w_abs.bias), w_abs.mode, np.abs(w_abs.table),
        w_abs.radius, w_abs.max_offset, w_abs.kernel_size,
    )  # fmt: skip
    terms = spline_conv(
        np.abs(act.dequantize(act.codes(x))), pos, src, dst, w_abs, cfg.sensor.width,
        cfg.sensor.height,
    )  # fmt: skip
    k = (int(np.bincount(dst, minlength=n).max()) * 4 + 1) * c_in + 1
    bound = f32_dot_bound(k, terms) + 4 * EPS32 * np.abs(ref)
    assert np.all(np.abs(got - ref) <= bound)
    plain = spline_conv(x, pos, src, dst, fw, cfg.sensor.width, cfg.sensor.height)
    # it really is quantised: the int8 result leaves the float32 rounding bound of the fp32 one
    assert np.any(np.abs(got - plain) > bound)


def test_int8_linear_is_used_by_matmul_operator():
    rng = np.random.default_rng(5)
    w = rng.standard_normal((12, 9)).astype(np.float32)
    x = rng.uniform(-1, 1, (40, 12)).astype(np.float32)
    wq, ws = int8.quantize_weight(w)
    act = int8.ActQuant(1 / 127, 0, "int8")
    lin = int8.Int8Linear(wq, ws, act)
    got = x @ lin
    xq, wf = act.dequantize(act.codes(x)), wq.astype(np.float32) * ws
    ref = xq @ wf
    # ref: 12-term float32 dot products; got: exact integer sums, rescaled (a few eps32 |ref|)
    bound = f32_dot_bound(12, np.abs(xq) @ np.abs(wf)) + 4 * EPS32 * np.abs(ref)
    assert np.all(np.abs(got - ref) <= bound)


def _ranges(net, events, maps):
    obs_net, observers = observed_network(net)
    obs_net.run(events, maps)
    return {k: o.value_range("minmax", True) for k, o in observers.items()}


def test_int8_network_from_arrays(tiny_bundle):
    """The runtime builds int8 stages from int8 arrays; all-float equals fp32 bit for bit."""
    b = load_bundle(tiny_bundle)
    cfg = b.config
    arrays, meta = b.graph_arrays(), b.manifest["graph"]
    net = GraphNetwork.from_arrays(arrays, meta)
    rng = np.random.default_rng(0)
    events = synthetic_window(cfg, seed=3, n=3000)
    maps = _fmaps(cfg, rng)
    ranges = _ranges(net, events, maps)
    q_arrays, q_meta = quantize_graph(arrays, meta, ranges)
    assert q_meta["precision"] == "int8"
    assert q_arrays["conv1.conv_a.lut_q"].dtype == np.int8
    assert "conv1.conv_a.lut" not in q_arrays and "layer2.conv_a.kernel" not in q_arrays
    net8 = GraphNetwork.from_arrays(q_arrays, q_meta)
    assert isinstance(net8.stages[0].conv_a, int8.Int8SplineWeights)
    assert isinstance(net8.stages[0].skip_weight, int8.Int8Linear)
    ref, got = net.run(events, maps), net8.run(events, maps)
    for a, c in ((ref.scale2.feats, got.scale2.feats), (ref.det[0], got.det[0])):
        cos = float(np.sum(a * c) / (np.linalg.norm(a) * np.linalg.norm(c)))
        assert cos > 0.995
    f_arrays, f_meta = quantize_graph(arrays, meta, ranges, float_layers=graph_layer_names(meta))
    assert f_meta["precision"] == "fp32"
    same = GraphNetwork.from_arrays(f_arrays, f_meta).run(events, maps)
    np.testing.assert_array_equal(same.scale2.feats, ref.scale2.feats)


def test_edge_cache_follows_the_graph(tiny_bundle):
    """Alternating graphs through one int8 LUT layer: each result equals a fresh computation."""
    b = load_bundle(tiny_bundle)
    fw = b.graph_network().stages[0].conv_a
    rng = np.random.default_rng(9)
    rq, rs = int8.quantize_weight(fw.root)
    tq, ts = int8.quantize_weight(fw.table)
    w8 = int8.Int8SplineWeights(
        rq,
        rs,
        fw.bias,
        "lut",
        tq,
        ts,
        fw.radius,
        fw.max_offset,
        fw.kernel_size,
        int8.ActQuant(0.02, 0, "int8"),
    )
    graphs = []
    for _ in range(2):
        pos = rng.integers(0, 60, (200, 2))
        dst = rng.integers(0, 200, 1500)
        graphs.append((pos, rng.integers(0, 200, 1500), dst))
    x = rng.uniform(-1, 1, (200, fw.root.shape[0])).astype(np.float32)
    fresh = []
    for pos, src, dst in graphs:
        int8.clear_edge_caches()
        fresh.append(w8.apply(x, pos, src, dst, 320, 240))
    assert not np.allclose(fresh[0], fresh[1])
    for k in (0, 1, 0, 1):
        np.testing.assert_array_equal(w8.apply(x, *graphs[k], 320, 240), fresh[k])
