"""The int8 bundle's graph.onnx (quantize/graph_qdq.py) against our int8 graph kernels.

Bound (`qdq_bound`). Both sides multiply the same integers: graph.onnx's MatMul reads
DQ(Q(x; s_x)) and DQ(W_q; s_w) with the s_x, W_q and s_w of the kernels (checked exactly by
`test_qdq_integers_are_the_kernels`), so a product differs only by float32 rounding of the
dequantised sums (onnxruntime's MatMulIntegerToFloat or DQ + float MatMul against our int32
sum rescaled once). What can differ by more is a code: a requantizer's input differs by that
rounding between the two sides, and where it lies at a rounding boundary (or below -127.5 s_x,
where QuantizeLinear saturates at -128 and the kernels at -127) the code moves by one, i.e.
the dequantised input moves by one quantization step s of that requantizer. A layer's output
then carries its inputs' step(s) forward; tests/tolerance.py's depth model (1-Lipschitz
nonlinearities, normalised weights of gain ~1) adds them up over the layers:

    |onnx_l - int8_l| <= sum_{k <= l} (s_a(k) + s_b(k))  +  2 f32_rtol(K, 3 (l + 1)) max|int8_l|

with s_a(k) the step of stage k's input x_in (conv_a and the skip share it), s_b(k) the step of
h = relu(S_a(x_in)) (conv_b's input); 0 for a part the bundle keeps float. The second term is
the float32 model of `tolerance.graph_rtol` (K = (max_neighbors 4 + 1) C_in + 1, three weights
per stage) for two float32 implementations (x2). The detection heads (float) add no step: det{s}
is bounded by its stage's steps with depth 3 (l + 1) + 4. Tiny config, two windows (the one the
ranges come from and another one).
"""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from eventad.export.exporter import synthetic_window
from eventad.export.graph_onnx import GRAPH_QDQ_OPS, write_graph_onnx
from eventad.quantize.graph_int8 import observed_network, quantize_graph
from eventad.quantize.graph_qdq import build_qdq_graph_onnx
from eventad.quantize.graph_shapes import ShapeRecorder, profile_shapes, shape_stats
from eventad.quantize.trt_check import check_onnx, trtexec_commands
from eventad.runtime.core.host import host_cpu
from eventad.runtime.graph.network import GraphNetwork
from eventad.runtime.graph.onnx_engine import OnnxGraphNetwork
from eventad.runtime.graph.onnx_inputs import graph_feeds, level_specs
from eventad.runtime.model.bundle import load_bundle
from tests.tolerance import EPS32, f32_rtol, max_abs_error

FLOAT_PARTS = ("graph.conv1.conv_b", "graph.layer2.skip", "graph.layer4.conv_a")


def _fmaps(cfg, rng):
    w = cfg.graph.widths
    sizes = [(64, 80), (32, 40), (16, 20), (8, 10), (4, 5)]
    return [rng.standard_normal((w[i + 1], *sizes[i])).astype(np.float32) for i in range(5)]


@pytest.fixture(scope="module")
def tiny_graph(tiny_bundle):
    """(fp32 arrays, fp32 graph meta, minmax ranges of window 0 {symmetric: ranges},
    [(events, maps)] x 2)."""
    b = load_bundle(tiny_bundle)
    arrays, meta = b.graph_arrays(), b.manifest["graph"]
    rng = np.random.default_rng(0)
    maps = _fmaps(b.config, rng)
    windows = [(synthetic_window(b.config, seed=s, n=n), maps) for s, n in ((3, 3000), (5, 2000))]
    obs, observers = observed_network(GraphNetwork.from_arrays(arrays, meta))
    obs.run(*windows[0])
    ranges = {
        sym: {k: o.value_range("minmax", sym) for k, o in observers.items()}
        for sym in (True, False)
    }
    return arrays, meta, ranges, windows


def _int8(tiny_graph, float_layers=(), per_channel=True, symmetric=True):
    arrays, meta, ranges, _ = tiny_graph
    return quantize_graph(
        arrays,
        meta,
        ranges[symmetric],
        float_layers=float_layers,
        per_channel=per_channel,
        symmetric=symmetric,
    )


def qdq_bound(meta: dict, level: int, ref: np.ndarray, det: bool = False) -> float:
    """The module docstring's bound for stage ``level``'s output (or the det head on it)."""
    steps = 0.0
    for layer in meta["layers"][: level + 1]:
        prec, quant = layer["precision"], layer["quant"]
        if "int8" in (prec.get("conv_a"), prec.get("skip")):
            steps += quant["conv_a" if prec.get("conv_a") == "int8" else "skip"]["act_scale"]
        if prec.get("conv_b") == "int8":
            steps += quant["conv_b"]["act_scale"]
    c_in = max(int(layer["c_in"]) for layer in meta["layers"])
    k = (int(meta["max_neighbors"]) * 4 + 1) * c_in + 1
    depth = 3 * (level + 1) + (4 if det else 0)
    scale = float(np.max(np.abs(ref), initial=0.0))
    return steps + 2 * f32_rtol(k, depth) * scale + 8 * EPS32


def _matmul_inputs(model: onnx.ModelProto) -> dict[str, tuple[onnx.NodeProto | None, ...]]:
    """MatMul output -> the nodes producing its two inputs (None: an initializer)."""
    producer = {o: n for n in model.graph.node for o in n.output}
    return {
        n.output[0]: tuple(producer.get(i) for i in n.input)
        for n in model.graph.node
        if n.op_type == "MatMul"
    }


@pytest.mark.parametrize(
    ("float_layers", "symmetric"),
    [((), True), (FLOAT_PARTS, True), ((), False)],
    ids=["all-int8", "some-float", "no-symmetric"],
)
@pytest.mark.parametrize("form", ["u8u8", "u8s8"])
def test_qdq_graph_onnx_agrees_with_int8_kernels(
    tiny_graph, tmp_path, monkeypatch, float_layers, symmetric, form
):
    """onnxruntime CPU (create_session: the u8 rewrite, weights too in u8u8) vs the numba int8
    kernels, every stage output and both detection maps, within `qdq_bound`; also with uint8
    activations (``--no-symmetric``: onnxruntime's own form, its Q/DQ left as they are)."""
    if form == "u8s8" and host_cpu().native_integer_form() != "u8s8":
        pytest.skip("onnxruntime's u8 x s8 kernels saturate on this host (docs/quantize.md)")
    monkeypatch.setenv("EVENTAD_INT8_FORM", form)
    q_arrays, q_meta = _int8(tiny_graph, float_layers, symmetric=symmetric)
    model, section, builder = build_qdq_graph_onnx(q_arrays, q_meta)
    path = tmp_path / "graph.onnx"
    write_graph_onnx(model, path)
    net8 = GraphNetwork.from_arrays(q_arrays, q_meta)
    onnx_net = OnnxGraphNetwork(net8, q_meta, path, providers="cpu")
    info = onnx_net.session.eventad_info
    n_int8 = len(builder.int8_matmuls)
    # 5 stages x (2 + 2 + 1) products; FLOAT_PARTS: root + LUT, the skip, root + kernels
    assert n_int8 == 25 - (2 + 1 + 2 if float_layers else 0)
    if symmetric or form == "u8u8":  # else nothing to rewrite: the file runs as written
        assert info.integer_form == form
        assert len(info.rewrite["skipped"]) == (0 if symmetric else 10)  # uint8 Q: as written
        assert info.rewrite["weights_rewritten"] == (n_int8 if form == "u8u8" else 0)
        assert not info.rewrite["weights_skipped"]
    for events, maps in tiny_graph[3]:
        ref, got = net8.run(events, maps), onnx_net.run(events, maps)
        for level, (r, g) in enumerate(zip(ref.stages, got.stages, strict=True)):
            err = max_abs_error(g.feats, r.feats)
            bound = qdq_bound(q_meta, level, r.feats)
            assert err <= bound, f"stage{level}: {err:.3g} > {bound:.3g}"
        for s, (r, g) in enumerate(zip(ref.det, got.det, strict=True)):
            err = max_abs_error(g, r)
            bound = qdq_bound(q_meta, 3 + s, r, det=True)
            assert err <= bound, f"det{s}: {err:.3g} > {bound:.3g}"
    assert section["precision"] == "int8"
    assert set(section["int8_parts"]).isdisjoint(p.removeprefix("graph.") for p in float_layers)


@pytest.mark.parametrize("per_channel", [True, False], ids=["per-channel", "per-tensor"])
def test_qdq_integers_are_the_kernels(tiny_graph, tmp_path, per_channel):
    """Every int8 MatMul reads DQ(Q(x)) with the part's act_scale and zero point 0, and DQ of
    graph.npz's own int8 codes with its scales (per output column, axis 1, or per tensor);
    float parts and the detection heads stay float MatMuls; every op is in the whitelist; and
    trt_check finds it TensorRT-ready."""
    q_arrays, q_meta = _int8(tiny_graph, FLOAT_PARTS, per_channel)
    model, _, builder = build_qdq_graph_onnx(q_arrays, q_meta)
    assert {n.op_type for n in model.graph.node} <= GRAPH_QDQ_OPS
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    acts = {
        f"{layer['name']}.{p}": q["act_scale"]
        for layer in q_meta["layers"]
        for p, q in layer["quant"].items()
    }
    inputs = _matmul_inputs(model)
    for key, out in builder.int8_matmuls.items():
        xdq, wdq = inputs[out]
        assert xdq.op_type == wdq.op_type == "DequantizeLinear", key
        part, leaf = builder.part_of(key)
        s_x = inits[xdq.input[1]]
        assert s_x.dtype == np.float32 and s_x == np.float32(acts[part]), key
        assert inits[xdq.input[2]].dtype == np.int8 and inits[xdq.input[2]] == 0
        codes, s_w, z_w = (inits[i] for i in wdq.input)
        q_name = {"root": "root_q", "lut": "lut_q", "kernel": "kernel_q", "weight": "weight_q"}
        scale_name = {"root": "root_scale", "weight": "weight_scale"}.get(leaf, "table_scale")
        ref_q = q_arrays[f"{part}.{q_name[leaf]}"]
        if leaf in ("lut", "kernel"):  # [.., C_in, C_out] -> [C_in, R C_out] as the builder does
            ref_q = ref_q.reshape(-1, *ref_q.shape[-2:]).transpose(1, 0, 2)
            ref_q = ref_q.reshape(ref_q.shape[0], -1)
        np.testing.assert_array_equal(codes, ref_q, err_msg=key)
        assert codes.dtype == np.int8 and not np.any(z_w)
        scale = q_arrays[f"{part}.{scale_name}"]
        if per_channel:
            axis = {a.name: a.i for a in wdq.attribute}["axis"]
            assert axis == 1 and s_w.shape == (codes.shape[1],)
            np.testing.assert_array_equal(s_w, np.tile(scale, codes.shape[1] // scale.size))
        else:
            assert s_w.shape == () and s_w == scale[0]
    float_mm = [o for o, (_, w) in inputs.items() if w is None]  # weight = an initializer
    n_gather = sum(f == "gather" for f in builder.formulations.values())  # x[src] @ LUT[offset]
    assert len(float_mm) == len(inputs) - len(builder.int8_matmuls) - n_gather > 0
    path = tmp_path / "graph.onnx"
    write_graph_onnx(model, path)
    chk = check_onnx(path, GRAPH_QDQ_OPS)
    assert chk.ok, chk.problems()
    # x_in and h per stage (x_in shared by conv_a and the skip); conv1's h is float
    assert chk.quantize_nodes == 2 * 5 - 1
    n = len(builder.int8_matmuls)
    assert (chk.per_channel_weights, chk.per_tensor_weights) == ((n, 0) if per_channel else (0, n))


def test_trt_check_flags_wrong_axis_and_unlisted_ops(tiny_graph, tmp_path):
    """A weight DQ on the input axis (axis 0) and an op outside the whitelist make the file not
    ready, each named; all-float parts give a float graph.onnx (precision fp32)."""
    q_arrays, q_meta = _int8(tiny_graph)
    model, _, builder = build_qdq_graph_onnx(q_arrays, q_meta)
    producer = {o: n for n in model.graph.node for o in n.output}
    mm = next(n for n in model.graph.node if n.output[0] in builder.int8_matmuls.values())
    wdq = producer[mm.input[1]]
    for a in wdq.attribute:
        if a.name == "axis":
            a.i = 0
    path = tmp_path / "bad.onnx"
    path.write_bytes(model.SerializeToString())
    chk = check_onnx(path, GRAPH_QDQ_OPS - {"Where"})
    assert not chk.ok and chk.bad_weight_axes == (wdq.name,)
    assert set(chk.unlisted_ops) == {"Where"}
    names = [f"graph.{layer['name']}.{p}" for layer in q_meta["layers"] for p in layer["quant"]]
    f_arrays, f_meta = _int8(tiny_graph, names)
    f_model, f_section, _ = build_qdq_graph_onnx(f_arrays, f_meta)
    assert f_section["precision"] == "fp32" and f_section["int8_parts"] == []
    assert not {"QuantizeLinear", "DequantizeLinear"} & set(f_section["ops"])


def test_shape_profile_is_the_feeds_of_the_windows(tiny_graph, tiny_bundle):
    """min 1, opt p50, max = the largest feed shapes of the windows (graph_feeds), every input;
    trtexec_commands writes the graph.onnx line from them, and none without shapes."""
    arrays, meta, _, windows = tiny_graph
    net = GraphNetwork.from_arrays(arrays, meta)
    rec = ShapeRecorder()
    feeds = []
    for events, maps in windows:
        graphs = net.structure(events)
        rec.add(graphs)
        p = net.params
        samples = net.image_samples(events, maps, graphs)
        feeds.append(
            graph_feeds(level_specs(meta), graphs, samples, p.width, p.height, meta["kernel_size"])
        )
    rec.add(net.structure(windows[0][0][:0]))  # an empty window is not measured
    stats = shape_stats(rec.windows)
    assert stats["windows"] == 2
    q_arrays, q_meta = _int8(tiny_graph)
    model, section, _ = build_qdq_graph_onnx(q_arrays, q_meta)
    prof = profile_shapes(model, stats)

    def largest(name: str) -> str:  # every axis: its largest size over the windows
        return "x".join(
            str(max(f[name].shape[a] for f in feeds)) for a in range(feeds[0][name].ndim)
        )

    want_max = ",".join(f"{i.name}:{largest(i.name)}" for i in model.graph.input)
    assert prof["max"] == want_max
    assert set(prof["dims"]["min"].values()) == {1}
    for d, v in prof["dims"]["opt"].items():  # p50 of two windows: their mean, rounded up
        a, b = (
            f[{"N": "pos", "S": "src", "R": "chunks", "P": "groups"}[d[0]] + d[1:]] for f in feeds
        )
        axis = 0 if d[0] in "NR" else 1
        assert v == int(np.ceil((a.shape[axis] + b.shape[axis]) / 2)), d
    manifest = load_bundle(tiny_bundle).manifest
    assert not [c for c in trtexec_commands(manifest, _profiles()) if c["file"] == "graph.onnx"]
    manifest = {**manifest, "graph_onnx": {**section, "shapes": prof}}
    lines = [
        c["command"] for c in trtexec_commands(manifest, _profiles()) if c["file"] == "graph.onnx"
    ]
    assert lines and all(
        "--int8 --fp16" in c and f"--maxShapes={want_max}" in c and "--minShapes=image0:1x" in c
        for c in lines
    )


def _profiles():
    from eventad.quantize.trt_check import all_profiles

    return all_profiles()
