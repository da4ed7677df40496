"""ONNX export: parity with torch (both export paths) at the configs' sizes (paper: 160x213),
dynamic N, no GRU op, MAC counting. Against the published outputs: tests/test_golden_cnn.py.

Tolerances (issue 11, tests/tolerance.py): onnxruntime's float32 outputs are compared with the
same module in float64 (``deepcopy(m).double()``), per output, ``max|ort - ref64| <= atol + rtol
* max|ref64|`` with ``rtol = weights_rtol(module) = 4 eps32 sqrt(K) depth``: K the widest
reduction (conv fan-in or matmul width), depth the number of weight layers (an upper bound of the
longest chain; times the steps for the recurrent head). The export's own check (onnxruntime vs torch float32)
is run with ``atol=inf`` and its per-output errors are bounded the same way, twice over (two
float32 implementations). A transposed conv kernel fails the bound (test_cnn_bound_catches_...).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper
from torch.utils.flop_counter import FlopCounterMode

from eventad.export import onnx_export
from eventad.export.anomaly_head import AnomalyHead
from eventad.export.image import BasicBlock, Bottleneck, ImageBranch, resnet_map_sizes
from eventad.export.onnx_export import (
    ParityError,
    count_macs,
    export_cnn,
    export_head,
    macs_by_op,
)
from eventad.runtime.core.config import ModelConfig, load_config
from eventad.runtime.core.errors import InputError
from eventad.runtime.model.preprocess import preprocess_image
from tests.tolerance import EPS32, assert_close_max, weights_rtol

CNN_OUTPUTS = ["fusion0", "fusion1", "fusion2", "fusion3", "fusion4", "det0", "det1"]
HEAD_INPUTS = ["object_features", "boxes", "h_event", "h_box"]
HEAD_OUTPUTS = ["risk", "logits", "h_event_out", "h_box_out"]


def road_image(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    """A synthetic uint8 RGB road scene: sky/road gradient, lane marks, two boxes, noise."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2] = (150, 190, 235)
    img[h // 2 :] = (90, 90, 95)
    cv2.line(img, (w // 2, h // 2), (w // 2 - 40, h - 1), (240, 240, 240), 3)
    cv2.rectangle(img, (60, 120), (120, 170), (200, 30, 30), -1)
    cv2.rectangle(img, (200, 110), (230, 180), (30, 120, 200), -1)
    noise = rng.integers(-8, 9, img.shape)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def trained_like(cfg: ModelConfig, seed: int = 0) -> ImageBranch:
    """A randomly initialised branch with trained-looking BN: small residual-branch gammas
    (trained ResNets have them; all-ones makes a chaotic, badly conditioned net) and
    non-trivial running statistics, so BN folding is exercised."""
    torch.manual_seed(seed)
    m = ImageBranch(cfg)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                c = mod.num_features
                mod.running_mean.copy_(0.1 * torch.randn(c, generator=g))
                mod.running_var.copy_(0.5 + torch.rand(c, generator=g))
                mod.weight.copy_(0.8 + 0.4 * torch.rand(c, generator=g))
                mod.bias.copy_(0.1 * torch.randn(c, generator=g))
        for mod in m.modules():
            last = (
                mod.bn3
                if isinstance(mod, Bottleneck)
                else (mod.bn2 if isinstance(mod, BasicBlock) else None)
            )
            if last is not None:
                last.weight.mul_(0.3)
    return m.eval()


def _check_against_float64(module: torch.nn.Module, got, feed: tuple, rtol: float) -> None:
    """Each output of ``got`` (onnxruntime) against ``module`` in float64 on ``feed``."""
    m64 = copy.deepcopy(module).double().eval()
    with torch.no_grad():
        want = m64(*(torch.as_tensor(np.asarray(f)).double() for f in feed))
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        assert g.shape == tuple(w.shape)
        assert_close_max(g, w.numpy(), rtol=rtol, what=f"output {i}")


def _cnn_export_bounds(m: torch.nn.Module, cfg: ModelConfig, rtol: float) -> dict[str, float]:
    """Bounds for export_cnn's own per-output errors (onnxruntime vs torch float32 on its two
    ``smooth_frame`` inputs): twice one float32 implementation's bound."""
    with torch.no_grad():
        refs = [m(onnx_export.smooth_frame(cfg, i)) for i in range(2)]
    return {
        name: 2 * (8 * EPS32 + rtol * max(float(r[j].abs().max()) for r in refs))
        for j, name in enumerate(CNN_OUTPUTS)
    }


def _dims(vi: onnx.ValueInfoProto) -> list:
    return [d.dim_param or d.dim_value for d in vi.type.tensor_type.shape.dim]


def _torch_macs(module: torch.nn.Module, args: tuple) -> int:
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        module(*args)
    return fc.get_total_flops() // 2  # FlopCounterMode counts 2 FLOPs per MAC


@pytest.fixture(scope="module")
def tiny_cnn(tmp_path_factory: pytest.TempPathFactory) -> tuple[ImageBranch, dict]:
    cfg = load_config("tiny")
    m = trained_like(cfg)
    out = tmp_path_factory.mktemp("cnn") / "cnn.onnx"
    return m, export_cnn(m, cfg, out, method="dynamo")


@pytest.mark.parametrize("method", ["dynamo", "legacy"])
def test_cnn_tiny_parity(method: str, tiny_cnn, tmp_path: Path) -> None:
    cfg = load_config("tiny")
    if method == "dynamo":
        m, res = tiny_cnn
        path = Path(res["path"])
    else:
        m = trained_like(cfg)
        path = tmp_path / "cnn.onnx"
        res = export_cnn(m, cfg, path, method=method, atol=math.inf)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["cnn.onnx"]  # no temp left
    assert res["method"] == method and res["opset"] >= 17
    assert set(res["errors"]) == set(CNN_OUTPUTS)
    rtol = weights_rtol(m)
    for name, bound in _cnn_export_bounds(m, cfg, rtol).items():
        assert res["errors"][name] <= bound, name
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == ["frame"]
    assert _dims(model.graph.input[0]) == [1, 3, 128, 160]
    assert [o.name for o in model.graph.output] == CNN_OUTPUTS
    # independent check on a synthetic road image through the runtime's preprocessing
    x = preprocess_image(road_image(), cfg.image)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(CNN_OUTPUTS, {"frame": x})
    _check_against_float64(m, got, (x,), rtol)
    assert float(np.abs(got[5]).max()) > 0.1  # a non-trivial output


def test_cnn_bound_catches_a_transposed_kernel() -> None:
    """The derived bound is tight enough for a real defect: one 3x3 kernel transposed (kh <-> kw)
    moves some output past ``rtol * max|ref|``."""
    cfg = load_config("tiny")
    m = trained_like(cfg)
    rtol = weights_rtol(m)
    bad = copy.deepcopy(m)
    conv = next(
        c for c in bad.modules() if isinstance(c, torch.nn.Conv2d) and c.kernel_size == (3, 3)
    )
    with torch.no_grad():
        conv.weight.copy_(conv.weight.transpose(2, 3).clone())
    x = preprocess_image(road_image(), cfg.image)
    with torch.no_grad():
        got = [o.numpy() for o in bad(torch.from_numpy(x))]
    with pytest.raises(AssertionError, match="max abs error"):
        _check_against_float64(m, got, (x,), rtol)


def _extra_macs(cfg: ModelConfig) -> int:
    """MACs outside the ResNet trunk, counted by hand: fusion 1x1 convs on the five hooked maps,
    output_dconv 1x1 convs on layer3/4, and the YOLOX head on the detection maps (stem 1x1,
    2 x cnn_convs 3x3 per scale, 1x1 preds to 4 + 1 + K)."""
    im, d = cfg.image, cfg.detection
    sizes = resnet_map_sizes(im.input_height, im.input_width)
    area = [h * w for h, w in sizes]
    chans = im.stage_channels
    total = sum(c * cfg.graph.widths[i + 1] * a for i, (c, a) in enumerate(zip(chans, area)))
    total += sum(chans[3 + s] * im.output_width * area[3 + s] for s in range(2))
    for h, w in cfg.detection_maps:
        a = h * w
        total += im.output_width * d.cnn_width * a
        total += 2 * d.cnn_convs * d.cnn_width * d.cnn_width * 9 * a
        total += d.cnn_width * (5 + d.num_classes) * a
    return total


@pytest.mark.slow
def test_cnn_paper_parity_and_macs(tmp_path: Path) -> None:
    cfg = load_config("paper")
    m = trained_like(cfg)
    res = export_cnn(m, cfg, tmp_path / "cnn.onnx", atol=math.inf)
    assert res["method"] in ("dynamo", "legacy")
    for name, bound in _cnn_export_bounds(m, cfg, weights_rtol(m)).items():
        assert res["errors"][name] <= bound, name
    assert res["shapes"]["frame"] == [1, 3, 160, 213]  # EventAD's 213x160, not a multiple of 32
    assert res["shapes"]["fusion0"] == [1, 16, 80, 107]
    assert res["shapes"]["det0"] == [1, 7, 10, 14]
    assert res["shapes"]["det1"] == [1, 7, 5, 7]
    x = torch.zeros(1, 3, 160, 213)
    assert res["macs"] == _torch_macs(m, (x,))
    # the trunk (torch's own count) plus the hand-counted fusion / dconv / head convs
    assert res["macs"] == _torch_macs(m.resnet, (x,)) + _extra_macs(cfg)
    # a ResNet-50 trunk is 4.09 GMACs at 224x224 (torchvision); conv cost scales with map area
    trunk = _torch_macs(m.resnet, (x,))
    assert abs(trunk - 4.09e9 * (160 * 213) / (224 * 224)) <= 0.05 * trunk


@pytest.mark.parametrize("name", ["tiny", "paper"])
def test_export_example_frame_is_the_runtime_preprocessing(name: str) -> None:
    """smooth_frame goes through runtime/model/preprocess.py (the one place the normalisation lives):
    it is a quantised uint8 frame / 255 in BGR order for the published mean 0 / std 1."""
    cfg = load_config(name)
    x = onnx_export.smooth_frame(cfg, 3).numpy()
    assert x.shape == (1, 3, cfg.image.input_height, cfg.image.input_width)
    u8 = x * 255.0
    # a whole number of LSBs: float32 k/255 has relative error <= eps32/2, and * 255 in float32
    # adds another eps32/2 relative: |u8 - k| <= 255 * eps32 = 3.0e-5
    np.testing.assert_allclose(u8, np.rint(u8), rtol=0, atol=255 * EPS32)
    assert x.min() >= 0.0 and x.max() <= 1.0


def test_tiny_detection_maps_are_resized_in_onnx(tiny_cnn) -> None:
    """tiny: layer3/4 (8x10, 4x5) are resized (nearest) to the pool3/pool4 grids in the ONNX."""
    _, res = tiny_cnn
    assert res["shapes"]["det0"] == [1, 7, 10, 14]
    assert res["shapes"]["det1"] == [1, 7, 5, 7]
    assert res["op_counts"].get("Resize", 0) == 2


def test_cnn_macs_match_flop_counter(tiny_cnn) -> None:
    m, res = tiny_cnn
    want = _torch_macs(m, (torch.zeros(1, 3, 128, 160),))
    assert abs(count_macs(res["path"]) - want) <= 0.02 * want
    assert res["macs"] == count_macs(res["path"])
    assert macs_by_op(res["path"])["Conv"] == res["macs"]


def test_parity_failure_raises_and_writes_nothing(tmp_path: Path) -> None:
    cfg = load_config("tiny")
    m = trained_like(cfg)
    target = tmp_path / "cnn.onnx"
    with pytest.raises(ParityError, match="max abs error.*float32 itself differs"):
        export_cnn(m, cfg, target, method="legacy", atol=0.0)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="method"):
        export_cnn(m, cfg, target, method="onnx")


def _head(cfg: ModelConfig) -> AnomalyHead:
    torch.manual_seed(0)
    head = AnomalyHead(cfg)
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for p in head.parameters():  # non-zero biases; everything else keeps its init scale
            if p.dim() == 1:
                p.copy_(0.2 * torch.randn(p.shape, generator=g))
    return head.train()  # export must switch to eval (dropout off) and restore


def _head_inputs(cfg: ModelConfig, n: int = 7, steps: int = 3) -> list[tuple]:
    """``steps`` frames of ``n`` objects: ReLU'd features, boxes in [0, 1)."""
    torch.manual_seed(1)
    C = cfg.object_feature_dim
    return [(torch.relu(torch.randn(n, C)), torch.rand(n, 4)) for _ in range(steps)]


def _head_float64(head: AnomalyHead, cfg: ModelConfig) -> list[list[np.ndarray]]:
    """The head in float64 over `_head_inputs`, its own states fed back (from zero states)."""
    m64 = copy.deepcopy(head).double().eval()
    he, hb = (s.double() for s in head.initial_state(7))
    outs = []
    with torch.no_grad():
        for f, b in _head_inputs(cfg):
            want = m64(f.double(), b.double(), he, hb)
            he, hb = want[2], want[3]
            outs.append([w.numpy() for w in want])
    return outs


def _head_export_bound(head: AnomalyHead, cfg: ModelConfig) -> float:
    """Bound for export_head's own check (onnxruntime vs torch float32, worst over its cases and
    its 6-step sequence): twice ``atol + rtol * M`` with rtol over 6 steps and M the largest
    output magnitude of the float64 head on `_head_inputs` (the same input distributions:
    ReLU'd normal features, uniform boxes, states in (-1, 1))."""
    m = max(float(np.abs(w).max()) for step in _head_float64(head, cfg) for w in step)
    return 2 * (8 * EPS32 + weights_rtol(head, steps=6) * m)


@pytest.mark.parametrize(
    ("name", "method"), [("tiny", "dynamo"), ("tiny", "legacy"), ("paper", "auto")]
)
def test_head_export(name: str, method: str, tmp_path: Path) -> None:
    cfg = load_config(name)
    head = _head(cfg)
    path = tmp_path / "head.onnx"
    res = export_head(head, cfg, path, method=method, atol=math.inf)
    assert head.training  # restored
    bound = _head_export_bound(head, cfg)
    assert res["max_abs_error"] <= bound and res["sequence_max_abs_error"] <= bound
    assert res["sizes"] == [1, 3, 30]
    model = onnx.load(str(path))
    ops = {n.op_type for n in model.graph.node}
    assert "GRU" not in ops and "LSTM" not in ops
    assert {"Sigmoid", "Tanh"} <= ops and ops & {"MatMul", "Gemm"}
    assert [i.name for i in model.graph.input] == HEAD_INPUTS
    assert [o.name for o in model.graph.output] == HEAD_OUTPUTS
    a = cfg.anomaly
    C = cfg.object_feature_dim
    shapes = {v.name: _dims(v) for v in (*model.graph.input, *model.graph.output)}
    assert shapes["object_features"][1] == C and shapes["h_box_out"][2] == a.box_hidden
    for key, axis in (
        ("object_features", 0),
        ("boxes", 0),
        ("h_event", 1),
        ("h_box", 1),
        ("risk", 0),
        ("logits", 0),
        ("h_event_out", 1),
        ("h_box_out", 1),
    ):
        assert isinstance(shapes[key][axis], str), key  # symbolic N
    # an N not used by the export's own checks, three frames fed back, against float64
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rtol = weights_rtol(head, steps=3)
    he_o, hb_o = (s.numpy() for s in head.initial_state(7))
    for (f, b), want in zip(_head_inputs(cfg), _head_float64(head, cfg), strict=True):
        got = sess.run(
            HEAD_OUTPUTS,
            {"object_features": f.numpy(), "boxes": b.numpy(), "h_event": he_o, "h_box": hb_o},
        )
        for g_, w, o_name in zip(got, want, HEAD_OUTPUTS, strict=True):
            assert g_.shape == w.shape
            assert_close_max(g_, w, rtol=rtol, what=o_name)
        he_o, hb_o = got[2], got[3]
    assert np.abs(he_o).max() > 0.05  # the state actually evolved
    want_macs = _torch_macs(head, (torch.zeros(1, C), torch.zeros(1, 4), *head.initial_state(1)))
    assert abs(res["macs"] - want_macs) <= 0.02 * want_macs


def test_count_macs_on_hand_built_graph() -> None:
    """Conv, ConvTranspose (grouped), MatMul (batched), Gemm (transA) with MACs by hand."""
    rng = np.random.default_rng(0)

    def init(name: str, shape: tuple[int, ...]) -> onnx.TensorProto:
        return helper.make_tensor(
            name, TensorProto.FLOAT, shape, rng.standard_normal(shape).astype(np.float32).ravel()
        )

    nodes = [
        helper.make_node("Conv", ["x", "w1"], ["c"], strides=[2, 2], pads=[1, 1, 1, 1]),
        helper.make_node("ConvTranspose", ["c", "w2"], ["d"], group=2, strides=[2, 2]),
        helper.make_node("MatMul", ["d", "m"], ["e"]),
        helper.make_node("Gemm", ["a", "g"], ["y"], transA=1),
    ]
    graph = helper.make_graph(
        nodes,
        "macs",
        [
            helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 4, 16, 16]),
            helper.make_tensor_value_info("a", TensorProto.FLOAT, [10, 6]),
        ],
        [
            helper.make_tensor_value_info("e", TensorProto.FLOAT, ["B", 6, 16, 5]),
            helper.make_tensor_value_info("y", TensorProto.FLOAT, [6, 7]),
        ],
        [
            init("w1", (8, 4, 3, 3)),
            init("w2", (8, 3, 2, 2)),
            init("m", (16, 5)),
            init("g", (10, 7)),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    conv = 8 * 8 * 8 * (4 * 3 * 3)  # Y [B,8,8,8], per output 4*3*3
    convt = (8 * 8 * 8) * (3 * 2 * 2)  # X [B,8,8,8]; Y [B,6,16,16]
    matmul = (6 * 16 * 5) * 16  # [B,6,16,16] @ [16,5]
    gemm = 6 * 7 * 10  # A^T [6,10] @ [10,7]
    got = macs_by_op(model)
    assert got == {"Conv": conv, "ConvTranspose": convt, "MatMul": matmul, "Gemm": gemm}
    got3 = macs_by_op(model, {"B": 3})
    assert got3["Conv"] == 3 * conv and got3["Gemm"] == gemm
    assert count_macs(model) == conv + convt + matmul + gemm
    with pytest.raises(InputError, match="no such ONNX file"):
        count_macs("/nonexistent/model.onnx")


def test_auto_falls_back_to_legacy(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    real = onnx_export._torch_export

    def broken_dynamo(*args, **kwargs):
        if args[6]:  # use_dynamo
            raise RuntimeError("simulated dynamo failure")
        return real(*args, **kwargs)

    monkeypatch.setattr(onnx_export, "_torch_export", broken_dynamo)
    cfg = load_config("tiny")
    head = _head(cfg)
    res = export_head(head, cfg, tmp_path / "head.onnx", method="auto", atol=math.inf)
    assert res["method"] == "legacy"
    assert [a["method"] for a in res["attempts"]] == ["dynamo"]
    assert "simulated dynamo failure" in res["attempts"][0]["error"]
    assert res["max_abs_error"] <= _head_export_bound(head, cfg)


class _TorchGRUHead(torch.nn.Module):
    """The head with its event state computed by nn.GRU: exports to an ONNX GRU op."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.inner = AnomalyHead(cfg)
        a = cfg.anomaly
        self.gru = torch.nn.GRU(cfg.object_feature_dim, a.event_hidden, a.event_layers)

    def forward(self, f, b, he, hb):
        risk, logits, _, hb2 = self.inner(f, b, he, hb)
        _, he2 = self.gru(f[None], he)
        return risk, logits, he2, hb2


def test_head_export_refuses_onnx_gru_op(tmp_path: Path) -> None:
    cfg = load_config("tiny")
    torch.manual_seed(0)
    with pytest.raises(ParityError, match="GRU"):
        export_head(_TorchGRUHead(cfg), cfg, tmp_path / "head.onnx", method="legacy")
    assert list(tmp_path.iterdir()) == []
