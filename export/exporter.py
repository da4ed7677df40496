"""checkpoint (or seeded random init) -> verified bundle.

Steps: build the reference model for the config; load the checkpoint (any supported layout);
export cnn.onnx and head.onnx (each checked with onnx.checker and against torch, <= 1e-4); bake
the graph layers (LUT checked per offset, <= 1e-6) and check the numpy graph branch against torch
on a synthetic event window (<= 1e-4); write everything to a temporary folder, then the manifest
with checksums, then rename. Any failure leaves nothing at the output path.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import torch

from eventad.export.bake import bake_graph
from eventad.export.checkpoint import load_into
from eventad.export.model import EventADModel, TorchBackend, build_model, detection_map_sizes
from eventad.export.onnx_export import ParityError, export_cnn, export_head, smooth_frame
from eventad.runtime.bundle import new_bundle, sha256_file
from eventad.runtime.config import ModelConfig
from eventad.runtime.events import EVENT_DTYPE
from eventad.runtime.gnn import GraphNetwork

PARITY_ATOL = 1e-4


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


def graph_parity(model: EventADModel, network: GraphNetwork, seed: int = 0) -> float:
    """Max abs difference between the numpy graph branch and torch on a synthetic window."""
    cfg = model.cfg
    ref = TorchBackend(model)
    maps, _ = ref.image(smooth_frame(cfg, seed).numpy())
    events = synthetic_window(cfg, seed)
    t_out = ref.graph(events, maps)
    n_out = network.run(events, maps)
    worst = 0.0
    for a, b in (
        (n_out.scale1.feats, t_out.scale1.feats),
        (n_out.scale2.feats, t_out.scale2.feats),
        *zip(n_out.det, t_out.det),
    ):
        if a.shape != b.shape:
            raise ParityError(f"graph parity: shape {a.shape} vs torch {b.shape}")
        worst = max(worst, float(np.max(np.abs(a.astype(np.float64) - b), initial=0.0)))
    return worst


def export_bundle(
    cfg: ModelConfig,
    out: str | Path,
    *,
    checkpoint: str | Path | None = None,
    seed: int | None = None,
    overwrite: bool = False,
    log: Callable[[str], None] = lambda s: None,
) -> dict:
    """Write a bundle for ``cfg`` from ``checkpoint`` (or random init with ``seed``); returns the manifest."""
    t_start = time.perf_counter()
    model = build_model(cfg, seed=0 if seed is None else seed)
    source: dict = {"checkpoint": None, "random_init_seed": seed}
    if checkpoint is not None:
        report = load_into(model, checkpoint)
        model.eval()
        source = {
            "checkpoint": str(checkpoint),
            "sha256": sha256_file(Path(checkpoint)),
            "layout": report.layout,
            "load_report": report.to_dict(),
        }
        log(
            f"loaded {checkpoint} ({report.layout}): {len(report.matched)} matched, "
            f"{len(report.missing)} missing, {len(report.unexpected)} unexpected"
        )
    det_maps = detection_map_sizes(cfg)
    with new_bundle(out, overwrite=overwrite) as draft:
        log("exporting cnn.onnx ...")
        cnn = export_cnn(model.image, cfg, draft.path("cnn.onnx"))
        log(f"  cnn parity {cnn['max_abs_error']:.2e} ({cnn['method']})")
        log("exporting head.onnx ...")
        head = export_head(model.anomaly, cfg, draft.path("head.onnx"))
        log(f"  head parity {head['max_abs_error']:.2e} ({head['method']})")
        log("baking graph layers ...")
        arrays, graph_meta = bake_graph(model.graph, model.graph_head, cfg, det_maps)
        with open(draft.path("graph.npz"), "wb") as fh:
            np.savez(fh, **arrays)
        network = GraphNetwork.from_arrays(arrays, graph_meta)
        g_err = graph_parity(model, network)
        if g_err > PARITY_ATOL:
            raise ParityError(f"graph parity {g_err:.3g} > {PARITY_ATOL}")
        log(f"  graph parity {g_err:.2e}, LUT max error {graph_meta['lut_max_error']:.2e}")
        a = cfg.anomaly
        draft.manifest.update(
            {
                "config": cfg.to_dict(),
                "sensor": {"width": cfg.sensor.width, "height": cfg.sensor.height},
                "frame": {
                    "input": "frame",
                    "layout": "NCHW",
                    "color": "RGB",
                    "height": cfg.image.input_height,
                    "width": cfg.image.input_width,
                    "resize": "bilinear (cv2.INTER_LINEAR)",
                    "scale": 1 / 255,
                    "mean": list(cfg.image.mean),
                    "std": list(cfg.image.std),
                },
                "graph": graph_meta,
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
                    "cnn": cnn["max_abs_error"],
                    "head": head["max_abs_error"],
                    "graph": g_err,
                    "lut": graph_meta["lut_max_error"],
                },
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
