"""ONNX export of the image branch and the anomaly head, checked against PyTorch before writing.

Every export goes to a temporary file next to the target (``eventad.runtime.core.atomic``), is
checked with ``onnx.checker``, run with onnxruntime (CPU) on non-trivial inputs and compared
with the PyTorch module in eval mode; only if every output's largest absolute difference is
``<= atol + rtol max|ref|`` (default: the export gate's rule, export/parity.py, rtol = 1024 eps32,
atol = 8 eps32; an explicit ``atol`` is an absolute bound instead) is the file renamed onto the
target. Otherwise ``ParityError``.

Export path (``method``): ``"dynamo"`` is ``torch.onnx.export(..., dynamo=True)`` (the default
since PyTorch 2.9), ``"legacy"`` is the TorchScript exporter (``dynamo=False``, deprecated);
``"auto"`` (default) tries dynamo first and falls back to legacy if the export raises or fails
parity; the dict returned names the path used and the failed attempts.
Checked on torch 2.13.0 + onnxruntime 1.32 (CPU), opset 18, against the defects reported in
shared/reference/deployment.md:
- ``nn.GRU``: both paths emit ONNX ``GRU`` with ``linear_before_reset=1`` and match PyTorch
  (about 5e-6 on a 2-layer GRU(64, 256)); the reported ``linear_before_reset=0`` defect does not
  reproduce. Our head does not use ``nn.GRU`` anyway: its GRU is plain matmuls, so the graph is
  Gemm/MatMul + Sigmoid/Tanh and quantizable everywhere.
- ResNet: both paths give the same graph (74 Conv, BN folded) and the same parity (about 1e-5
  on a well-conditioned ResNet-50); no wrong numbers or bias shapes seen.
Both paths pass; dynamo is preferred because it is the maintained one (legacy exports 3-25x
faster: 1.1 s vs 3.4 s for ResNet-50). Models are written as one file (``external_data=False``).

Note on parity with random weights: a random ResNet-50 whose BN gammas are all 1 but whose BN
running statistics were calibrated on data is badly conditioned (every residual branch adds at
full scale); PyTorch float32 itself then differs from float64 by about 3e-4 at layer4, so no
float32 runtime meets 1e-4 on it. Fresh init (BN identity) gives about 3e-5; trained-looking
weights (residual-branch gammas 0.3) about 8e-6. ``ParityError`` messages report the float32
noise floor (float32 vs float64 torch) to tell an export defect from an ill-conditioned net.

MACs (``count_macs``): one multiply-accumulate per weight use in Conv, ConvTranspose, MatMul
and Gemm (bias adds, activations and normalisation not counted), from onnx shape inference with
the symbolic dimensions fixed (default 1, i.e. per frame / per object).
``torch.utils.flop_counter.FlopCounterMode`` counts 2 FLOPs per MAC.
"""

from __future__ import annotations

import contextlib
import copy
import io
import logging
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from eventad.export.parity import PARITY_ATOL, PARITY_RTOL, ParityError
from eventad.runtime.core.atomic import atomic_path
from eventad.runtime.core.config import ModelConfig
from eventad.runtime.core.errors import InputError
from eventad.runtime.model.preprocess import preprocess_image

OPSET = 18
METHODS = ("auto", "dynamo", "legacy")
MAC_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm")
EXAMPLE_OBJECTS = 3  # export-time N: dynamo specialises sizes 0 and 1, so not 1


def smooth_frame(cfg: ModelConfig, seed: int = 0) -> Tensor:
    """A real-looking preprocessed frame ``[1, 3, H, W]``: smooth colour blobs plus fine noise.

    Low-resolution uniform noise (H/32 x W/32 cells) upsampled bilinearly, a horizontal
    gradient and 2% pixel noise, clipped to [0, 1] and quantised to a uint8 RGB frame, then the
    runtime's own preprocessing (`eventad.runtime.model.preprocess.preprocess_image`: channel order,
    resize, /255, mean/std), so the export is checked on exactly what the runtime feeds it.
    """
    im = cfg.image
    H, W = im.input_height, im.input_width
    g = torch.Generator().manual_seed(seed)
    low = torch.rand(1, 3, max(H // 32, 2), max(W // 32, 2), generator=g)
    img = F.interpolate(low, size=(H, W), mode="bilinear", align_corners=False)
    img = 0.8 * img + 0.2 * torch.linspace(0, 1, W).view(1, 1, 1, W)
    img = (img + 0.02 * torch.randn(1, 3, H, W, generator=g)).clamp(0, 1)
    rgb = (img[0].permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
    return torch.from_numpy(preprocess_image(rgb, im))


def export_cnn(
    image_branch: nn.Module,
    cfg: ModelConfig,
    path: str | Path,
    *,
    method: str = "auto",
    atol: float | None = None,
    opset: int = OPSET,
    seed: int = 0,
) -> dict[str, Any]:
    """Export the image branch: input ``frame [1,3,H,W]``, outputs fusion0..4, det0, det1.

    Parity: two ``smooth_frame`` inputs (seeds ``seed``, ``seed + 1``). Returns ``path``,
    ``method``, ``opset``, ``max_abs_error``, ``errors`` (per output), ``export_seconds``,
    ``check_seconds``, ``macs`` (per frame), ``outputs`` (shapes), ``attempts``, versions.
    """
    im = cfg.image
    shape = (1, 3, im.input_height, im.input_width)
    got = getattr(image_branch, "input_shape", None)
    if got is not None and tuple(got) != shape[1:]:
        raise InputError(
            "export_cnn",
            "",
            field="image_branch.input_shape",
            expected=f"{list(shape[1:])} (config '{cfg.name}')",
            got=list(got),
        )
    names = ("fusion0", "fusion1", "fusion2", "fusion3", "fusion4", "det0", "det1")
    frames = [smooth_frame(cfg, seed + i) for i in range(2)]
    cases = [{"frame": f} for f in frames]
    return _export_checked(
        image_branch,
        path,
        example=(frames[0],),
        input_names=("frame",),
        output_names=names,
        cases=cases,
        dynamic=None,
        method=method,
        atol=atol,
        opset=opset,
        mac_dims=None,
    )


def export_head(
    head: nn.Module,
    cfg: ModelConfig,
    path: str | Path,
    *,
    method: str = "auto",
    atol: float | None = None,
    opset: int = OPSET,
    seed: int = 0,
    sizes: Sequence[int] = (1, 3, 30),
    steps: int = 6,
) -> dict[str, Any]:
    """Export the anomaly head with N (objects) dynamic on every input and output.

    Inputs ``object_features [N,C]``, ``boxes [N,4]``, ``h_event [L,N,He]``, ``h_box [1,N,Hb]``;
    outputs ``risk [N]``, ``logits [N,2]`` (both logits: the published evaluation scores
    ``logits[:, 1]``), ``h_event_out``, ``h_box_out`` (the carried states: GRU outputs times the
    attention over the N objects, per layer; export/anomaly_head.py). Parity: one step at
    every N in ``sizes`` from random states, and a ``steps``-frame sequence at N = 5 from zero
    states where each side feeds its own output states back. Refuses a graph with an ONNX ``GRU``.
    ``macs`` is per object (N = 1).
    """
    a = cfg.anomaly
    C, L, He, Hb = cfg.object_feature_dim, a.event_layers, a.event_hidden, a.box_hidden
    g = torch.Generator().manual_seed(seed)

    def frame_inputs(n: int) -> tuple[Tensor, Tensor]:
        feats = torch.relu(torch.randn(n, C, generator=g))  # graph features come after ReLU
        xy = torch.rand(n, 2, generator=g)
        wh = 0.02 + 0.3 * torch.rand(n, 2, generator=g)
        return feats, torch.cat([xy, wh], 1)

    def states(n: int) -> tuple[Tensor, Tensor]:
        he = torch.rand(L, n, He, generator=g) * 2 - 1  # GRU states lie in (-1, 1)
        return he, torch.rand(1, n, Hb, generator=g) * 2 - 1

    in_names = ("object_features", "boxes", "h_event", "h_box")
    out_names = ("risk", "logits", "h_event_out", "h_box_out")
    cases = []
    for n in sizes:
        cases.append(dict(zip(in_names, (*frame_inputs(n), *states(n)), strict=True)))
    seq = [frame_inputs(5) for _ in range(steps)]
    example = (*frame_inputs(EXAMPLE_OBJECTS), *states(EXAMPLE_OBJECTS))
    dynamic = {
        "object_features": 0,
        "boxes": 0,
        "h_event": 1,
        "h_box": 1,
        "risk": 0,
        "logits": 0,
        "h_event_out": 1,
        "h_box_out": 1,
    }

    def sequence_error(
        run_onnx: Callable[[dict[str, np.ndarray]], list[np.ndarray]],
        run_torch: Callable[[dict[str, Tensor]], list[Tensor]],
    ) -> float:
        zeros = (torch.zeros(L, 5, He), torch.zeros(1, 5, Hb))
        st_t, st_o = zeros, tuple(z.numpy() for z in zeros)
        worst = 0.0
        for feats, boxes in seq:
            ref = run_torch(dict(zip(in_names, (feats, boxes, *st_t), strict=True)))
            out = run_onnx(dict(zip(in_names, (feats.numpy(), boxes.numpy(), *st_o), strict=True)))
            worst = max(worst, *(_max_abs(o, r) for o, r in zip(out, ref, strict=True)))
            st_t, st_o = tuple(ref[2:]), tuple(out[2:])
        return worst

    result = _export_checked(
        head,
        path,
        example=example,
        input_names=in_names,
        output_names=out_names,
        cases=cases,
        dynamic=dynamic,
        method=method,
        atol=atol,
        opset=opset,
        mac_dims={"N": 1},
        extra_check=sequence_error,
        forbid_ops=("GRU", "LSTM", "RNN"),
    )
    result["sizes"] = list(sizes)
    result["sequence_steps"] = steps
    return result


def macs_by_op(
    model: str | Path | onnx.ModelProto, dims: Mapping[str, int] | None = None
) -> dict[str, int]:
    """MACs per op type (``MAC_OPS``) of an ONNX model, symbolic dims fixed by ``dims`` (else 1).

    Conv: ``prod(Y) * prod(W.shape[1:])``; ConvTranspose: ``prod(X) * prod(W.shape[1:])``;
    MatMul: ``prod(Y) * K``; Gemm: ``M * N * K``.
    """
    source = "<model>" if isinstance(model, onnx.ModelProto) else str(model)
    if isinstance(model, onnx.ModelProto):
        proto = copy.deepcopy(model)
    else:
        if not Path(model).is_file():
            raise InputError(model, "no such ONNX file")
        proto = onnx.load(str(model), load_external_data=False)
    dims = dict(dims or {})
    init_names = {t.name for t in proto.graph.initializer}
    for vi in proto.graph.input:
        if vi.name in init_names:
            continue
        for d in vi.type.tensor_type.shape.dim:
            if not d.HasField("dim_value"):
                d.dim_value = int(dims.get(d.dim_param, 1))
    del proto.graph.value_info[:]
    for vi in proto.graph.output:
        vi.type.tensor_type.ClearField("shape")
    inferred = onnx.shape_inference.infer_shapes(proto, data_prop=True)
    shapes = _known_shapes(inferred.graph)

    def shape(name: str, node: onnx.NodeProto) -> list[int]:
        if name not in shapes:
            raise InputError(
                source,
                f"node {node.name!r} ({node.op_type}): shape of {name!r} "
                "unknown after shape inference",
            )
        return shapes[name]

    totals = dict.fromkeys(MAC_OPS, 0)
    for node in inferred.graph.node:
        op = node.op_type
        if op not in MAC_OPS:
            continue
        if op == "Conv":
            macs = _prod(shape(node.output[0], node)) * _prod(shape(node.input[1], node)[1:])
        elif op == "ConvTranspose":
            macs = _prod(shape(node.input[0], node)) * _prod(shape(node.input[1], node)[1:])
        elif op == "MatMul":
            a = shape(node.input[0], node)
            macs = _prod(shape(node.output[0], node)) * a[-1]
        else:  # Gemm
            a = shape(node.input[0], node)
            trans_a = any(at.name == "transA" and at.i for at in node.attribute)
            k = a[0] if trans_a else a[-1]
            macs = _prod(shape(node.output[0], node)) * k
        totals[op] += int(macs)
    return totals


def count_macs(model: str | Path | onnx.ModelProto, dims: Mapping[str, int] | None = None) -> int:
    """Total MACs (Conv, ConvTranspose, MatMul, Gemm) of one run; see ``macs_by_op``."""
    return sum(macs_by_op(model, dims).values())


# --- internals -----------------------------------------------------------------------------


def _prod(xs: Sequence[int]) -> int:
    out = 1
    for x in xs:
        out *= int(x)
    return out


def _known_shapes(graph: onnx.GraphProto) -> dict[str, list[int]]:
    shapes: dict[str, list[int]] = {}
    for t in graph.initializer:
        shapes[t.name] = list(t.dims)
    for vi in (*graph.input, *graph.value_info, *graph.output):
        tt = vi.type.tensor_type
        if tt.HasField("shape") and all(d.HasField("dim_value") for d in tt.shape.dim):
            shapes[vi.name] = [d.dim_value for d in tt.shape.dim]
    for node in graph.node:
        if node.op_type == "Constant":
            for at in node.attribute:
                if at.name == "value":
                    shapes[node.output[0]] = list(at.t.dims)
    return shapes


def _max_abs(a: np.ndarray, b: Tensor) -> float:
    ref = b.detach().numpy()
    if a.shape != ref.shape:
        return float("inf")
    return float(np.max(np.abs(a.astype(np.float64) - ref.astype(np.float64)), initial=0.0))


def _torch_export(
    module: nn.Module,
    example: tuple[Tensor, ...],
    path: Path,
    input_names: Sequence[str],
    output_names: Sequence[str],
    dynamic: Mapping[str, int] | None,
    use_dynamo: bool,
    opset: int,
) -> None:
    kwargs: dict[str, Any] = {}
    if use_dynamo:
        if dynamic:
            n = torch.export.Dim("N", min=1)
            # positional, so the forward's parameter names need not equal the input names
            kwargs["dynamic_shapes"] = tuple(
                {dynamic[k]: n} if k in dynamic else None for k in input_names
            )
        kwargs.update(external_data=False, verbose=False)
    elif dynamic:
        kwargs["dynamic_axes"] = {k: {ax: "N"} for k, ax in dynamic.items()}
    # Quiet: the legacy deprecation notice, dynamo's progress lines and its "torchvision is not
    # installed" notices (we use no torchvision ops).
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module,
                example,
                str(path),
                input_names=list(input_names),
                output_names=list(output_names),
                opset_version=opset,
                dynamo=use_dynamo,
                **kwargs,
            )
    finally:
        quiet.setLevel(level)


def _fp64_floor(
    module: nn.Module, cases: list[dict[str, Tensor]], refs: list[list[Tensor]]
) -> float:
    """Largest |float32 torch - float64 torch| over the cases: the float32 noise floor."""
    m64 = copy.deepcopy(module).double().eval()
    worst = 0.0
    with torch.no_grad():
        for case, ref in zip(cases, refs, strict=True):
            out = m64(*(v.double() for v in case.values()))
            diffs = [float((r.double() - o).abs().max()) for r, o in zip(ref, out, strict=True)]
            worst = max(worst, *diffs)
    return worst


def _export_checked(
    module: nn.Module,
    path: str | Path,
    *,
    example: tuple[Tensor, ...],
    input_names: Sequence[str],
    output_names: Sequence[str],
    cases: list[dict[str, Tensor]],
    dynamic: Mapping[str, int] | None,
    method: str,
    atol: float | None,
    opset: int,
    mac_dims: Mapping[str, int] | None,
    extra_check: Callable[..., float] | None = None,
    forbid_ops: Sequence[str] = (),
) -> dict[str, Any]:
    import onnxruntime as ort

    if method not in METHODS:
        raise InputError(
            "onnx export", "", field="method", expected=" | ".join(METHODS), got=repr(method)
        )
    order = ("dynamo", "legacy") if method == "auto" else (method,)
    was_training = module.training
    module.eval()
    attempts: list[dict[str, str]] = []
    try:
        with torch.no_grad():
            refs = [list(module(*case.values())) for case in cases]

        def run_torch(feed: dict[str, Tensor]) -> list[Tensor]:
            with torch.no_grad():
                return list(module(*feed.values()))

        for i, name in enumerate(order):
            last = i == len(order) - 1
            try:
                with atomic_path(path) as tmp:
                    t0 = time.perf_counter()
                    _torch_export(
                        module,
                        example,
                        tmp,
                        input_names,
                        output_names,
                        dynamic,
                        name == "dynamo",
                        opset,
                    )
                    t1 = time.perf_counter()
                    onnx.checker.check_model(str(tmp))
                    proto = onnx.load(str(tmp))
                    ops: dict[str, int] = {}
                    for node in proto.graph.node:
                        ops[node.op_type] = ops.get(node.op_type, 0) + 1
                    bad = sorted(set(ops) & set(forbid_ops))
                    if bad:
                        raise ParityError(
                            f"{name} export emitted {bad}; expected plain "
                            "MatMul/Gemm + Sigmoid/Tanh"
                        )
                    sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])

                    def run_onnx(feed: dict[str, np.ndarray], sess=sess) -> list[np.ndarray]:
                        return sess.run(list(output_names), feed)

                    errors = dict.fromkeys(output_names, 0.0)
                    scale = dict.fromkeys(output_names, 0.0)
                    for case, ref in zip(cases, refs, strict=True):
                        out = run_onnx({k: v.numpy() for k, v in case.items()})
                        for o_name, o, r in zip(output_names, out, ref, strict=True):
                            errors[o_name] = max(errors[o_name], _max_abs(o, r))
                            scale[o_name] = max(scale[o_name], float(r.abs().max()))
                    worst = max(errors.values())
                    seq_err = None
                    if extra_check is not None:
                        seq_err = extra_check(run_onnx, run_torch)
                        worst = max(worst, seq_err)
                    if atol is None:  # the export gate's rule per output (export/parity.py)
                        bounds = {k: PARITY_ATOL + PARITY_RTOL * v for k, v in scale.items()}
                        ok = all(errors[k] <= bounds[k] for k in errors) and (
                            seq_err is None or seq_err <= max(bounds.values())
                        )
                    else:
                        ok = worst <= atol
                    if not ok:
                        floor = _fp64_floor(module, cases, refs)
                        raise ParityError(
                            f"{name} export: max abs error {worst:.3g} over the bound "
                            f"{'atol + rtol max|ref|' if atol is None else f'{atol:g}'} (per output "
                            f"{ {k: float(f'{v:.3g}') for k, v in errors.items()} }, sequence "
                            f"{seq_err}); torch float32 itself differs from float64 by "
                            f"{floor:.3g}"
                        )
                    macs = count_macs(proto, mac_dims)
                    t2 = time.perf_counter()
            except Exception as exc:
                if last or isinstance(exc, InputError):
                    raise
                attempts.append({"method": name, "error": f"{type(exc).__name__}: {exc}"[:500]})
                continue
            shapes = {
                o.name: [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim]
                for o in (*proto.graph.input, *proto.graph.output)
            }
            result: dict[str, Any] = {
                "path": str(path),
                "method": name,
                "opset": opset,
                "atol": atol,
                "max_abs_error": worst,
                "errors": errors,
                "export_seconds": t1 - t0,
                "check_seconds": t2 - t1,
                "macs": macs,
                "shapes": shapes,
                "op_counts": ops,
                "attempts": attempts,
                "torch": torch.__version__,
                "onnx": onnx.__version__,
                "onnxruntime": ort.__version__,
                "bytes": Path(path).stat().st_size,
            }
            if seq_err is not None:
                result["sequence_max_abs_error"] = seq_err
            return result
        raise AssertionError("unreachable")  # pragma: no cover
    finally:
        module.train(was_training)
