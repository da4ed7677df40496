"""checkpoint (or seeded random init) -> verified bundle.

Steps: build the reference model for the config; load the checkpoint (any supported layout);
export cnn.onnx and head.onnx (each checked with onnx.checker); bake the graph layers (LUT
checked per offset, <= 1e-6); then the parity gate (`eventad.export.parity`): every output of
cnn.onnx and head.onnx (onnxruntime) and of the numpy graph branch (on a synthetic event window)
against the float64 torch model, ``max|ours - ref| <= atol + rtol * max|ref|`` per output
(defaults ``PARITY_RTOL`` = 1024 eps32, ``PARITY_ATOL`` = 8 eps32; figures per output in the
manifest's ``parity_gate``; ``parity`` keeps the largest absolute error per part). A failure is
a ParityError naming the output and the figures. Everything is written to a temporary folder,
then the manifest with checksums, then renamed: any failure leaves nothing at the output path.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import torch

from eventad.export.bake import bake_graph
from eventad.export.checkpoint import Checkpoint, load_into
from eventad.export.graph_onnx import build_graph_onnx, write_graph_onnx
from eventad.export.model import EventADModel, TorchBackend, build_model, detection_map_sizes
from eventad.export.onnx_export import export_cnn, export_head, smooth_frame
from eventad.export.parity import PARITY_ATOL, PARITY_RTOL, ParityError, ParityReport, double_model
from eventad.runtime.core.config import ModelConfig
from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.graph.network import GraphNetwork
from eventad.runtime.graph.onnx_engine import OnnxGraphNetwork
from eventad.runtime.model.bundle import new_bundle, sha256_file

__all__ = ["PARITY_ATOL", "PARITY_RTOL", "ParityError", "export_bundle", "synthetic_window"]
HEAD_PARITY_SIZES = (1, 3, 30)  # objects per call: a single one, a few, max_objects


def synthetic_window(cfg: ModelConfig, seed: int = 0, n: int = 6000) -> np.ndarray:
    """A deterministic window of events from a few moving edges (for the graph parity check)."""
    rng = np.random.default_rng(seed)
    w, h, dur = cfg.sensor.width, cfg.sensor.height, cfg.graph.window_us
    t = np.sort(rng.integers(0, dur, n))
    k = rng.integers(0, 6, n)
    x0 = rng.uniform(0, w, 6)[k]
    vx = rng.uniform(-2e-3, 2e-3, 6)[k]  # px per us
    ev = np.empty(n, EVENT_DTYPE)
    ev["x"] = np.clip(np.rint(x0 + vx * t + rng.normal(0, 1.5, n)), 0, w - 1)
    ev["y"] = rng.integers(0, h, n)
    ev["t"] = t
    ev["p"] = np.where(vx > 0, 1, -1).astype(np.int8)
    return ev


def graph_parity(
    model: EventADModel,
    network: GraphNetwork,
    report: ParityReport,
    model64: EventADModel,
    seed: int = 0,
    onnx_network: OnnxGraphNetwork | None = None,
) -> None:
    """The numpy graph branch (float32) vs the float64 torch graph branch on a synthetic window,
    and graph.onnx in onnxruntime (``onnx_network``, outputs ``graph_onnx.*``) likewise.

    Both get the same image maps (the float64 model's, rounded to float32 for ours), so the
    figures are the graph branch's own. Outputs: ``graph.scale1``, ``graph.scale2`` (node
    features of layer4/layer5) and ``graph.det{0,1}`` (the graph head's maps).
    """
    cfg = model.cfg
    ref = TorchBackend(model64)
    maps64, _ = ref.image(smooth_frame(cfg, seed).double().numpy())
    maps32 = [m.astype(np.float32) for m in maps64]
    events = synthetic_window(cfg, seed)
    t_out = ref.graph(events, maps64)
    engines = [("graph", network)] + (
        [] if onnx_network is None else [("graph_onnx", onnx_network)]
    )
    for part, net in engines:
        n_out = net.run(events, maps32)
        report.add(f"{part}.scale1", n_out.scale1.feats, t_out.scale1.feats)
        report.add(f"{part}.scale2", n_out.scale2.feats, t_out.scale2.feats)
        for i, (a, b) in enumerate(zip(n_out.det, t_out.det, strict=True)):
            report.add(f"{part}.det{i}", a, b)


def cnn_parity(path: Path, model64: EventADModel, report: ParityReport, seeds=(0, 1)) -> None:
    """cnn.onnx (onnxruntime, float32) vs the float64 image branch on ``smooth_frame`` inputs."""
    sess = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    for seed in seeds:
        frame = smooth_frame(model64.cfg, seed)
        ours = sess.run(names, {sess.get_inputs()[0].name: frame.numpy()})
        with torch.no_grad():
            ref = model64.image(frame.double())
        for name, a, b in zip(names, ours, ref, strict=True):
            report.add(f"cnn.{name}", a, b.numpy())


def head_parity(path: Path, model64: EventADModel, report: ParityReport, seed: int = 0) -> None:
    """head.onnx vs the float64 anomaly head: ReLU features, boxes in [0,1], states in (-1,1)."""
    cfg = model64.cfg
    a = cfg.anomaly
    sess = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    in_names = [i.name for i in sess.get_inputs()]
    out_names = [o.name for o in sess.get_outputs()]
    g = torch.Generator().manual_seed(seed)
    for n in HEAD_PARITY_SIZES:
        feats = torch.relu(torch.randn(n, cfg.object_feature_dim, generator=g))
        boxes = torch.cat(
            [torch.rand(n, 2, generator=g), 0.02 + 0.3 * torch.rand(n, 2, generator=g)], 1
        )
        h_ev = torch.rand(a.event_layers, n, a.event_hidden, generator=g) * 2 - 1
        h_box = torch.rand(1, n, a.box_hidden, generator=g) * 2 - 1
        inputs = (feats, boxes, h_ev, h_box)
        ours = sess.run(out_names, {k: v.numpy() for k, v in zip(in_names, inputs, strict=True)})
        with torch.no_grad():
            ref = model64.anomaly(*(v.double() for v in inputs))
        for name, o, r in zip(out_names, ours, ref, strict=True):
            report.add(f"head.{name}", o, r.numpy())


def export_bundle(
    cfg: ModelConfig,
    out: str | Path,
    *,
    checkpoint: str | Path | Checkpoint | None = None,
    seed: int | None = None,
    overwrite: bool = False,
    log: Callable[[str], None] = lambda s: None,
    parity_rtol: float = PARITY_RTOL,
    parity_atol: float = PARITY_ATOL,
    config_report: dict | None = None,
) -> dict:
    """Write a bundle for ``cfg`` from ``checkpoint`` (or random init with ``seed``); returns the
    manifest. ``config_report`` (how the config was inferred / overridden) goes into
    ``source``."""
    t_start = time.perf_counter()
    model = build_model(cfg, seed=0 if seed is None else seed)
    source: dict = {"checkpoint": None, "random_init_seed": seed}
    if checkpoint is not None:
        report = load_into(model, checkpoint)
        model.eval()
        ck_path = checkpoint.path if isinstance(checkpoint, Checkpoint) else Path(checkpoint)
        source = {
            "checkpoint": str(ck_path),
            "sha256": sha256_file(ck_path),
            "layout": report.layout,
            "load_report": report.to_dict(),
        }
        if config_report is not None:
            source["config"] = config_report
        log(
            f"loaded {ck_path} ({report.layout}): {len(report.matched)} matched, "
            f"{len(report.missing)} missing, {len(report.unexpected)} unexpected, "
            f"{len(report.ignored)} ignored"
        )
    det_maps = detection_map_sizes(cfg)
    with new_bundle(out, overwrite=overwrite) as draft:
        log("exporting cnn.onnx ...")
        # the exporters' own float32 checks are superseded by the gate below (float64 reference)
        cnn = export_cnn(model.image, cfg, draft.path("cnn.onnx"), atol=math.inf)
        log(f"  cnn exported ({cnn['method']})")
        log("exporting head.onnx ...")
        head = export_head(model.anomaly, cfg, draft.path("head.onnx"), atol=math.inf)
        log(f"  head exported ({head['method']})")
        log("baking graph layers ...")
        arrays, graph_meta = bake_graph(model.graph, model.graph_head, cfg, det_maps)
        with open(draft.path("graph.npz"), "wb") as fh:
            np.savez(fh, **arrays)
        network = GraphNetwork.from_arrays(arrays, graph_meta)
        log("building graph.onnx ...")
        graph_model, graph_onnx = build_graph_onnx(arrays, graph_meta)
        write_graph_onnx(graph_model, draft.path("graph.onnx"))
        onnx_network = OnnxGraphNetwork(
            network, graph_meta, draft.path("graph.onnx"), providers="cpu"
        )
        log(f"parity gate vs float64 torch (rtol {parity_rtol:.3g}, atol {parity_atol:.3g}) ...")
        gate = ParityReport(parity_rtol, parity_atol)
        model64 = double_model(model)
        cnn_parity(draft.path("cnn.onnx"), model64, gate)
        head_parity(draft.path("head.onnx"), model64, gate)
        graph_parity(model, network, gate, model64, onnx_network=onnx_network)
        for o in gate.outputs:
            log(
                f"  {o.name:18s} max abs error {o.max_abs_error:.2e} (max|ref| "
                f"{o.max_abs_ref:.3g}, bound {o.bound:.2e}) {'ok' if o.ok else 'FAIL'}"
            )
        gate.raise_if_failed()
        g_err = gate.worst("graph")
        log(f"  LUT max error {graph_meta['lut_max_error']:.2e}")
        a = cfg.anomaly
        draft.manifest.update(
            {
                "config": cfg.to_dict(),
                "sensor": {"width": cfg.sensor.width, "height": cfg.sensor.height},
                "frame": {
                    "input": "frame",
                    "layout": "NCHW",
                    "color": cfg.image.channel_order.upper(),  # runtime/model/preprocess.py
                    "height": cfg.image.input_height,
                    "width": cfg.image.input_width,
                    "resize": f"cv2.INTER_{'CUBIC' if cfg.image.resize == 'cubic' else 'LINEAR'}",
                    "scale": 1 / 255,
                    "mean": list(cfg.image.mean),
                    "std": list(cfg.image.std),
                },
                "graph": graph_meta,
                "graph_onnx": graph_onnx,
                "cnn": {
                    "file": "cnn.onnx",
                    "inputs": {"frame": [1, 3, cfg.image.input_height, cfg.image.input_width]},
                    "outputs": cnn["shapes"],
                    "method": cnn["method"],
                    "opset": cnn["opset"],
                },
                "head": {
                    "file": "head.onnx",
                    "inputs": {
                        "object_features": ["N", cfg.object_feature_dim],
                        "boxes": ["N", 4],
                        "h_event": [a.event_layers, "N", a.event_hidden],
                        "h_box": [1, "N", a.box_hidden],
                    },
                    "outputs": {
                        "risk": ["N"],
                        "logits": ["N", 2],
                        "h_event_out": [a.event_layers, "N", a.event_hidden],
                        "h_box_out": [1, "N", a.box_hidden],
                    },
                    "method": head["method"],
                    "opset": head["opset"],
                },
                "parity": {
                    "cnn": gate.worst("cnn"),
                    "head": gate.worst("head"),
                    "graph": g_err,
                    "graph_onnx": gate.worst("graph_onnx"),
                    "lut": graph_meta["lut_max_error"],
                },
                "parity_gate": gate.to_dict(),
                "macs": {"cnn_per_frame": int(cnn["macs"]), "head_per_object": int(head["macs"])},
                "tools": {
                    "torch": torch.__version__,
                    "onnx": onnx.__version__,
                    "onnxruntime": onnxruntime.__version__,
                },
                "source": source,
            }
        )
    manifest = draft.manifest
    manifest["export_seconds"] = time.perf_counter() - t_start
    return manifest
