"""runtime/onnx/sessions.py + runtime/onnx/qdq_cpu_rewrite.py: the in-memory CPU rewrite of
symmetric int8 QDQ.

The model under test is built here with onnx.helper (a small conv net: conv-relu, conv + skip
add, relu, maxpool, 1x1 conv, flatten, gemm) and quantized by onnxruntime.quantization in the
form `eventad quantize` writes by default (QDQ, symmetric int8 activations, per-channel int8
weights), so these tests do not depend on the model code. The independent reference for the
rewritten file is the `onnx` package's own parser (the rewrite itself edits protobuf bytes).
"""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from eventad.runtime.onnx.qdq_cpu_rewrite import (  # noqa: E402
    check_same_grid,
    encode_message,
    parse_message,
    rewrite_activation_qdq,
)
from eventad.runtime.onnx.sessions import create_session, session_info  # noqa: E402

HW = 24


def _float_model(seed: int = 0, c: int = 8) -> onnx.ModelProto:
    rng = np.random.default_rng(seed)

    def w(name: str, *shape: int):
        return numpy_helper.from_array((rng.standard_normal(shape) * 0.3).astype(np.float32), name)

    inits = [
        w("w1", c, 3, 3, 3),
        w("b1", c),
        w("w2", c, c, 3, 3),
        w("b2", c),
        w("w3", 2 * c, c, 1, 1),
        w("b3", 2 * c),
        w("wg", 2 * c * (HW // 2) ** 2, 10),
        w("bg", 10),
    ]
    n = helper.make_node
    nodes = [
        n("Conv", ["x", "w1", "b1"], ["c1"], pads=[1, 1, 1, 1]),
        n("Relu", ["c1"], ["r1"]),
        n("Conv", ["r1", "w2", "b2"], ["c2"], pads=[1, 1, 1, 1]),
        n("Add", ["c2", "r1"], ["a2"]),
        n("Relu", ["a2"], ["r2"]),
        n("MaxPool", ["r2"], ["p2"], kernel_shape=[2, 2], strides=[2, 2]),
        n("Conv", ["p2", "w3", "b3"], ["y"]),
        n("Flatten", ["y"], ["f"]),
        n("Gemm", ["f", "wg", "bg"], ["z"]),
    ]
    g = helper.make_graph(
        nodes,
        "net",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, HW, HW])],
        [
            helper.make_tensor_value_info("y", TensorProto.FLOAT, None),
            helper.make_tensor_value_info("z", TensorProto.FLOAT, None),
        ],
        inits,
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m


def _inputs(k: int, seed: int = 100) -> list[dict[str, np.ndarray]]:
    return [
        {"x": np.random.default_rng(seed + i).standard_normal((1, 3, HW, HW)).astype(np.float32)}
        for i in range(k)
    ]


@pytest.fixture(scope="module")
def s8_path(tmp_path_factory):
    """The float model quantized as `eventad quantize` does by default: QDQ, symmetric int8."""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter(_inputs(4, seed=0))

        def get_next(self):
            return next(self.it, None)

    d = tmp_path_factory.mktemp("qdq")
    onnx.save(_float_model(), d / "f.onnx")
    quantize_static(
        str(d / "f.onnx"),
        str(d / "s8.onnx"),
        Reader(),
        quant_format=QuantFormat.QDQ,
        per_channel=True,
        activation_type=QuantType.QInt8,
        weight_type=QuantType.QInt8,
        extra_options={"ActivationSymmetric": True, "WeightSymmetric": True},
    )
    return d / "s8.onnx"


def _zero_points(m: onnx.ModelProto) -> dict[str, onnx.TensorProto]:
    return {i.name: i for i in m.graph.initializer}


def test_wire_codec_round_trips_byte_for_byte(s8_path):
    data = s8_path.read_bytes()
    assert encode_message(parse_message(data)) == data


def test_rewrite_moves_every_activation_pair_and_nothing_else(s8_path):
    data = s8_path.read_bytes()
    new, report = rewrite_activation_qdq(data, fold=False)
    old_m, new_m = onnx.load_from_string(data), onnx.load_from_string(new)
    onnx.checker.check_model(new_m, full_check=True)
    old_i, new_i = _zero_points(old_m), _zero_points(new_m)
    assert [n.op_type for n in old_m.graph.node] == [n.op_type for n in new_m.graph.node]
    n_q = sum(n.op_type == "QuantizeLinear" for n in old_m.graph.node)
    assert report.quantize_nodes == n_q and len(report.rewritten) == n_q and not report.skipped
    activation_dq = 0
    for a, b in zip(old_m.graph.node, new_m.graph.node, strict=True):
        assert list(a.output) == list(b.output)
        assert a.input[:2] == b.input[:2]  # data and scale unchanged
        if a.op_type not in ("QuantizeLinear", "DequantizeLinear"):
            assert list(a.input) == list(b.input)
            continue
        za, zb = old_i.get(a.input[2]), new_i.get(b.input[2])
        is_weight = a.op_type == "DequantizeLinear" and a.input[0] in old_i
        if is_weight or za.data_type != TensorProto.INT8:  # weights, int32 biases: untouched
            assert b.input[2] == a.input[2]
            assert numpy_helper.to_array(new_i[b.input[0]]).tobytes() == (
                numpy_helper.to_array(old_i[a.input[0]]).tobytes()
            )
            continue
        activation_dq += a.op_type == "DequantizeLinear"
        assert zb.data_type == TensorProto.UINT8
        va, vb = numpy_helper.to_array(za).astype(int), numpy_helper.to_array(zb).astype(int)
        np.testing.assert_array_equal(vb, va + 128)
    assert activation_dq == report.dequantize_rewritten == n_q
    # the rewritten model is onnxruntime's asymmetric form: quantize/trt_check rejects it
    from eventad.quantize.trt_check import check_onnx

    tmp = s8_path.with_name("rewritten.onnx")
    tmp.write_bytes(new)
    assert not check_onnx(tmp).ok


def test_dequantized_values_identical_on_every_code(s8_path):
    """(q - z) s == ((q + 128) - (z + 128)) s for all 256 int8 codes, every scale in the file."""
    m = onnx.load(s8_path)
    inits = _zero_points(m)
    n = 0
    for node in m.graph.node:
        if node.op_type != "QuantizeLinear":
            continue
        s = float(numpy_helper.to_array(inits[node.input[1]]))
        z = numpy_helper.to_array(inits[node.input[2]]).astype(np.int64)
        n += check_same_grid(z, z + 128, s)
        q = np.arange(-128, 128)
        u = (q + 128).astype(np.uint8)
        np.testing.assert_array_equal(
            (q - z).astype(np.float32) * np.float32(s),
            (u.astype(np.int64) - (z + 128)).astype(np.float32) * np.float32(s),
        )
    assert n == 256 * sum(nd.op_type == "QuantizeLinear" for nd in m.graph.node)
    with pytest.raises(AssertionError):
        check_same_grid(np.array([0]), np.array([127]))  # a wrong shift is caught


def test_weights_rewrite_moves_every_weight_to_uint8_with_the_same_integers(s8_path):
    data = s8_path.read_bytes()
    new, report = rewrite_activation_qdq(data, fold=False, weights_uint8=True)
    old_m, new_m = onnx.load_from_string(data), onnx.load_from_string(new)
    onnx.checker.check_model(new_m, full_check=True)
    old_i, new_i = _zero_points(old_m), _zero_points(new_m)
    weights = 0
    for a, b in zip(old_m.graph.node, new_m.graph.node, strict=True):
        if a.op_type != "DequantizeLinear" or a.input[0] not in old_i:
            continue
        wa, wb = (numpy_helper.to_array(i[n.input[0]]) for i, n in ((old_i, a), (new_i, b)))
        za, zb = (numpy_helper.to_array(i[n.input[2]]) for i, n in ((old_i, a), (new_i, b)))
        if wa.dtype != np.int8:  # int32 biases stay
            assert b.input[0] == a.input[0]
            continue
        weights += 1
        assert wb.dtype == np.uint8 and zb.dtype == np.uint8 and wb.shape == wa.shape
        # the same integers w - z: both shifted by 128 (zero points per channel or scalar)
        np.testing.assert_array_equal(wb.astype(int) - 128, wa.astype(int))
        np.testing.assert_array_equal(zb.astype(int) - 128, za.astype(int))
        assert a.input[0] not in new_i  # the int8 original is gone
    assert weights == report.weights_rewritten > 0 and not report.weights_skipped


@pytest.mark.parametrize("form", ["u8s8", "u8u8"])
def test_outputs_exact_without_optimisations_and_within_a_step_with(s8_path, form):
    """Unoptimised, the rewritten file runs the same float ops on identical values as the
    original: equal bits. Optimised, onnxruntime fuses Q/DQ into integer kernels; exact integer
    sums leave only the rounding of one requantization: within one step of each output's grid
    (its scale s_out) of the unoptimised reference. u8s8 only where the host's u8 x s8 kernels
    are exact (runtime/core/host.py); u8u8 on every host."""
    from eventad.runtime.core.host import host_cpu

    if form == "u8s8" and host_cpu().native_integer_form() != "u8s8":
        pytest.skip(
            "onnxruntime's u8 x s8 kernel saturates on x86 without VNNI (runtime/core/host.py)"
        )
    feeds = _inputs(3)
    ref = create_session(s8_path, cpu_qdq_rewrite=False, optimize=False)
    new = create_session(s8_path, optimize=False, integer_form=form)
    info = session_info(new)
    assert info.rewrite is not None and session_info(ref).rewrite is None
    assert info.integer_form == form and (info.rewrite["weights_rewritten"] > 0) == (form == "u8u8")
    for f in feeds:
        for a, b in zip(ref.run(None, f), new.run(None, f), strict=True):
            np.testing.assert_array_equal(a, b)  # same float ops on identical values
    m = onnx.load(s8_path)
    inits = _zero_points(m)
    step = {}
    for node in m.graph.node:
        if node.op_type == "DequantizeLinear" and node.output[0] in ("y", "z"):
            step[node.output[0]] = float(numpy_helper.to_array(inits[node.input[1]]))
    names = [o.name for o in ref.get_outputs()]
    opt_new = create_session(s8_path, integer_form=form)
    for f in feeds:
        for name, a, b in zip(names, ref.run(None, f), opt_new.run(None, f), strict=True):
            assert np.abs(a - b).max() <= step[name] * (1 + 1e-6), name


def test_host_form_is_the_default(s8_path, monkeypatch):
    from eventad.runtime.core.host import FORM_ENV, host_cpu

    monkeypatch.delenv(FORM_ENV, raising=False)
    assert session_info(create_session(s8_path)).integer_form == host_cpu().native_integer_form()
    monkeypatch.setenv(FORM_ENV, "u8u8")
    assert session_info(create_session(s8_path)).integer_form == "u8u8"


def test_rewritten_outputs_identical_across_thread_counts(s8_path):
    one, two = create_session(s8_path, threads=1), create_session(s8_path, threads=2)
    for f in _inputs(3):
        for a, b in zip(one.run(None, f), two.run(None, f), strict=True):
            np.testing.assert_array_equal(a, b)


def test_stored_file_untouched_and_trt_ready(s8_path):
    from eventad.quantize.trt_check import check_onnx

    before = s8_path.read_bytes()
    create_session(s8_path)
    assert s8_path.read_bytes() == before
    assert check_onnx(s8_path).ok


def test_float_model_and_non_cpu_choice_are_not_rewritten(tmp_path, s8_path):
    from eventad.runtime.onnx.sessions import ProviderChoice

    onnx.save(_float_model(), tmp_path / "f.onnx")
    assert session_info(create_session(tmp_path / "f.onnx")).rewrite is None
    data = (tmp_path / "f.onnx").read_bytes()
    assert rewrite_activation_qdq(data)[0] is data
    # a choice whose first provider is not the CPU one keeps TensorRT's form (sessions can
    # only be built with available providers here, so the decision is checked on the choice)
    gpu_first = ProviderChoice(
        ("CUDAExecutionProvider", "CPUExecutionProvider"),
        ("CUDAExecutionProvider", "CPUExecutionProvider"),
        ("CUDAExecutionProvider", "CPUExecutionProvider"),
    )
    assert gpu_first.primary != "CPUExecutionProvider"


def test_environment_switch_disables_the_rewrite(s8_path, monkeypatch):
    monkeypatch.setenv("EVENTAD_CPU_QDQ_REWRITE", "0")
    assert session_info(create_session(s8_path)).rewrite is None
    assert session_info(create_session(s8_path, cpu_qdq_rewrite=True)).rewrite is not None


def test_pairs_that_cannot_be_moved_are_skipped():
    """A Q whose output also feeds a non-DQ node, and a Q without a zero point, stay as they are
    (the model still runs and gives the original's outputs exactly)."""
    n = helper.make_node
    zp = numpy_helper.from_array(np.array(0, np.int8), "zp")
    sc = numpy_helper.from_array(np.array(0.05, np.float32), "sc")
    nodes = [
        n("QuantizeLinear", ["x", "sc", "zp"], ["q1"], name="q_shared"),
        n("DequantizeLinear", ["q1", "sc", "zp"], ["d1"]),
        n("Identity", ["q1"], ["q1_copy"]),
        n("QuantizeLinear", ["d1", "sc"], ["q2"], name="q_nozp"),
        n("DequantizeLinear", ["q2", "sc"], ["y"]),
        n("QuantizeLinear", ["x", "sc", "zp"], ["q3"], name="q_ok"),
        n("DequantizeLinear", ["q3", "sc", "zp"], ["y3"]),
    ]
    g = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4])],
        [
            helper.make_tensor_value_info("y", TensorProto.FLOAT, [4]),
            helper.make_tensor_value_info("q1_copy", TensorProto.INT8, [4]),
            helper.make_tensor_value_info("y3", TensorProto.FLOAT, [4]),
        ],
        [zp, sc],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    data = m.SerializeToString()
    new, report = rewrite_activation_qdq(data)
    assert set(report.skipped) == {"q_shared", "q_nozp"} and report.rewritten == ["q_ok"]
    new_m = onnx.load_from_string(new)
    onnx.checker.check_model(new_m, full_check=True)
    assert {i.name for i in new_m.graph.initializer} == {"zp", "sc", "zp_u8"}  # zp still used
    x = {"x": np.array([-10.0, -0.026, 0.024, 7.0], np.float32)}  # saturating and rounding
    a = create_session(data, cpu_qdq_rewrite=False).run(None, x)
    b = create_session(new, cpu_qdq_rewrite=False).run(None, x)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)


def _single_op_model(op: str, scale: float, **attrs) -> bytes:
    """q (uint8 [1, 2, 16, 16]) -> DQ(s, 128) -> op -> Q(s, 128) -> codes, as the rewrite sees
    it after moving a symmetric pair to uint8."""
    n = helper.make_node
    inits = [
        numpy_helper.from_array(np.array(scale, np.float32), "s"),
        numpy_helper.from_array(np.array(128, np.uint8), "z"),
    ]
    g = helper.make_graph(
        [
            n("DequantizeLinear", ["q", "s", "z"], ["d"]),
            n(op, ["d"], ["r"], **attrs),
            n("QuantizeLinear", ["r", "s", "z"], ["y"]),
        ],
        "g",
        [helper.make_tensor_value_info("q", TensorProto.UINT8, [1, 2, 16, 16])],
        [helper.make_tensor_value_info("y", TensorProto.UINT8, [1, 2, 16, 16])],
        inits,
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m.SerializeToString()


def test_relu_and_maxpool_on_codes_equal_the_float_chain_on_every_code(s8_path):
    """The folds (Clip for DQ -> Relu -> Q, Cast -> MaxPool -> Cast for DQ -> MaxPool -> Q) are
    checked against the unfused float chain on all 256 codes (and random pooling windows), for
    scales across the float32 range that calibration produces."""
    data = s8_path.read_bytes()
    folded, rep = rewrite_activation_qdq(data)
    m = onnx.load_from_string(folded)
    onnx.checker.check_model(m, full_check=True)
    ops = [nd.op_type for nd in m.graph.node]
    assert rep.relu_folded == 2 and ops.count("Relu") == 0 and ops.count("Clip") == 2
    assert rep.maxpool_on_codes == 1 and ops.count("Cast") == 2 and ops.count("MaxPool") == 1
    rng = np.random.default_rng(3)
    codes = np.arange(256, dtype=np.uint8)
    q = np.concatenate([codes, rng.integers(0, 256, 2 * 256 - 256, dtype=np.uint8)])
    q = q[: 2 * 16 * 16].reshape(1, 2, 16, 16)  # every code once in channel 0
    for scale in (1e-6, 3.7e-3, 0.0137, 0.5, 1.0, 97.3):
        for op, attrs in (("Relu", {}), ("MaxPool", {"kernel_shape": [3, 3], "pads": [1] * 4})):
            chain = _single_op_model(op, scale, **attrs)  # the unfused float chain
            ref = create_session(chain, cpu_qdq_rewrite=False, optimize=False).run(None, {"q": q})
            fq = _fold_chain(chain)
            got = create_session(fq, cpu_qdq_rewrite=False, optimize=False).run(None, {"q": q})
            np.testing.assert_array_equal(ref[0], got[0])


def _fold_chain(chain: bytes) -> bytes:
    """The `_fold_code_ops` pass applied to a uint8 DQ -> op -> Q chain (the form it meets
    after the zero-point rewrite): its nodes and initializers fed in as the rewrite does."""
    from eventad.runtime.onnx import qdq_cpu_rewrite as qc

    top = qc.parse_message(chain)
    gi = next(k for k, (n, wt, _) in enumerate(top) if n == 7)
    graph = qc.parse_message(top[gi][2])
    nodes = {k: qc.parse_message(v) for k, (n, _wt, v) in enumerate(graph) if n == 1}
    inits = {}
    for k, (n, _wt, v) in enumerate(graph):
        if n == 5:
            f = qc.parse_message(v)
            inits[qc._first_string(f, 8)] = (k, f)
    consumers: dict[str, list[int]] = {}
    for k, nd in nodes.items():
        for name in qc._strings(nd, 1):
            consumers.setdefault(name, []).append(k)
    new_inits = {"z": qc.encode_message(inits["z"][1])}  # the uint8 zero point, as made
    changed: dict = {}
    removed, gone, pooled, relu_q = qc._fold_code_ops(
        nodes, changed, inits, {"q", "y"}, consumers, new_inits
    )
    assert removed or pooled or relu_q
    out = []
    for k, (n, wt, v) in enumerate(graph):
        if k in removed:
            continue
        out.append((n, wt, qc.encode_message(changed[k]) if k in changed else v))
    out += [(5, 2, b) for name, b in new_inits.items() if name != "z"]
    top[gi] = (7, 2, qc.encode_message(out))
    return qc.encode_message(top)


def test_relu_before_a_quantize_equals_quantize_then_clip():
    """x -> Relu -> Q(s, 128)  ==  x -> Q -> Clip(128, 255), on a float sweep that covers every
    code, the half-way points between codes (round half to even), zero, negatives and values
    beyond saturation."""
    n = helper.make_node
    for scale in (1e-6, 3.7e-3, 0.0137, 0.5, 97.3):
        k = np.arange(-300, 300, dtype=np.float64)
        x = np.concatenate([k, k + 0.5, k + 0.25, [-0.0, 0.0, 1e-30, -1e-30]]) * scale
        x = x.astype(np.float32)
        x = np.pad(x, (0, 2 * 16 * 64 - x.size)).reshape(1, 2, 16, 64)
        inits = [
            numpy_helper.from_array(np.array(scale, np.float32), "s"),
            numpy_helper.from_array(np.array(128, np.uint8), "z"),
        ]
        g = helper.make_graph(
            [n("Relu", ["x"], ["r"]), n("QuantizeLinear", ["r", "s", "z"], ["y"])],
            "g",
            [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 16, 64])],
            [helper.make_tensor_value_info("y", TensorProto.UINT8, [1, 2, 16, 64])],
            inits,
        )
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        m.ir_version = 8
        chain = m.SerializeToString()
        folded = _fold_chain(chain)
        ops = [nd.op_type for nd in onnx.load_from_string(folded).graph.node]
        assert ops == ["QuantizeLinear", "Clip"]
        ref = create_session(chain, cpu_qdq_rewrite=False, optimize=False).run(None, {"x": x})
        got = create_session(folded, cpu_qdq_rewrite=False, optimize=False).run(None, {"x": x})
        np.testing.assert_array_equal(ref[0], got[0])
