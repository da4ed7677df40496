"""The batch runtime: one pass per RGB frame over the events of the window before it.

Per frame i at time t_i:
 1. CNN on the preprocessed frame -> 5 fusion maps + 2 detection maps;
 2. events of (t_i - window_us, t_i] -> event graph and pooled graphs (runtime/gnn.py);
 3. graph layers (LUT) -> stage-4/5 node features; detection = CNN maps + graph maps;
 4. per tracked box, an object feature from the stage-5 nodes (runtime/objects.py);
 5. one step of the anomaly head per track, hidden states carried per track id.
The loop is written once; a backend supplies the three models (onnxruntime here, torch in
eventad.export.reference), so the runtime and the reference are compared on identical inputs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from eventad.runtime.atomic import atomic_path
from eventad.runtime.config import ModelConfig
from eventad.runtime.detection import decode_detections
from eventad.runtime.gnn import GraphOutput
from eventad.runtime.objects import normalised_boxes, object_feature_weights
from eventad.runtime.preprocess import preprocess_frame

STAGES = ("preprocess", "cnn", "graph", "objects", "head", "total")


class Backend(Protocol):
    """The three models of a bundle, on numpy arrays."""

    def image(self, frame: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """[1, 3, H, W] -> (5 fusion maps [C, h, w], 2 CNN detection maps [5 + nc, h, w])."""

    def graph(self, events: np.ndarray, fusion_maps: list[np.ndarray]) -> GraphOutput:
        """Events of a window -> graph outputs."""

    def head(
        self, feats: np.ndarray, boxes: np.ndarray, h_event: np.ndarray, h_box: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One anomaly-head step: risk [N], h_event' [L, N, He], h_box' [1, N, Hb]."""


class ClipSource(Protocol):
    """What the loop reads from a clip (eventad.runtime.clip.Clip satisfies it)."""

    width: int
    height: int
    frame_times_us: np.ndarray
    events: np.ndarray

    def frame(self, i: int) -> np.ndarray: ...

    def boxes_at_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass
class ClipResult:
    """Scores and timings of one clip."""

    rows: list[dict] = field(default_factory=list)  # one per object per frame
    frames: list[dict] = field(default_factory=list)  # one per frame: counts, detections
    latency_ms: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGES})
    wall_s: float = 0.0
    events: int = 0

    def summary(self) -> dict:
        """events_per_s, frames_per_s and latency_ms {stage: {p50, p99, mean}}."""
        n = len(self.frames)
        lat = {
            s: {
                "p50": float(np.percentile(v, 50)),
                "p99": float(np.percentile(v, 99)),
                "mean": float(np.mean(v)),
            }
            for s, v in self.latency_ms.items()
            if v
        }
        return {
            "frames": n,
            "objects": len(self.rows),
            "events": self.events,
            "wall_s": self.wall_s,
            "events_per_s": self.events / self.wall_s if self.wall_s else 0.0,
            "frames_per_s": n / self.wall_s if self.wall_s else 0.0,
            "latency_ms": lat,
        }

    def write_jsonl(self, path: str | Path) -> None:
        """Per-object per-frame scores as JSON lines (t_us, frame, track_id, box, score)."""
        with atomic_path(path) as tmp, open(tmp, "w") as fh:
            for row in self.rows:
                fh.write(json.dumps(row) + "\n")


def run_clip(
    clip: ClipSource,
    backend: Backend,
    cfg: ModelConfig,
    *,
    progress: Callable[[int, int], None] | None = None,
    decode: bool = True,
) -> ClipResult:
    """Run the loop over every frame of ``clip``; see the module docstring."""
    res = ClipResult()
    g, img, a = cfg.graph, cfg.image, cfg.anomaly
    width, height = cfg.sensor.width, cfg.sensor.height
    times = np.asarray(clip.frame_times_us, dtype=np.int64)
    ev_t = clip.events["t"]
    states: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    zero_event = np.zeros((a.event_layers, 1, a.event_hidden), np.float32)
    zero_box = np.zeros((1, 1, a.box_hidden), np.float32)
    start_all = time.perf_counter()
    for i, t_frame in enumerate(times):
        lat: dict[str, float] = {}
        t0 = time.perf_counter()
        x = preprocess_frame(clip.frame(i), img.input_height, img.input_width, img.mean, img.std)
        t1 = time.perf_counter()
        maps, det_cnn = backend.image(x)
        t2 = time.perf_counter()
        lo = np.searchsorted(ev_t, t_frame - g.window_us, side="right")
        hi = np.searchsorted(ev_t, t_frame, side="right")
        window = clip.events[lo:hi]
        gout = backend.graph(window, maps)
        t3 = time.perf_counter()
        ids, boxes = clip.boxes_at_frame(i)
        ids = np.asarray(ids, dtype=np.int64)
        feats = np.zeros((len(ids), cfg.object_feature_dim), np.float32)
        if len(ids):
            wts = object_feature_weights(gout.scale2.pos, boxes, a.nearest_nodes)
            feats = (wts @ gout.scale2.feats.astype(np.float64)).astype(np.float32)
        t4 = time.perf_counter()
        risk = np.zeros(0, np.float32)
        if len(ids):
            he = np.concatenate(
                [states.get(int(k), (zero_event, zero_box))[0] for k in ids], axis=1
            )
            hb = np.concatenate(
                [states.get(int(k), (zero_event, zero_box))[1] for k in ids], axis=1
            )
            risk, he, hb = backend.head(feats, normalised_boxes(boxes, width, height), he, hb)
            for j, k in enumerate(ids):
                states[int(k)] = (he[:, j : j + 1], hb[:, j : j + 1])
        t5 = time.perf_counter()
        n_det = 0
        if decode:
            det = decode_detections([c + gm for c, gm in zip(det_cnn, gout.det)], width, height)
            n_det = int(det.shape[0])
        for j, k in enumerate(ids):
            res.rows.append(
                {
                    "t_us": int(t_frame),
                    "frame": i,
                    "track_id": int(k),
                    "box": [round(float(v), 3) for v in boxes[j]],
                    "score": float(risk[j]),
                }
            )
        res.frames.append(
            {
                "frame": i,
                "t_us": int(t_frame),
                "events": int(window.shape[0]),
                "objects": len(ids),
                "detections": n_det,
                "counts": gout.counts,
            }
        )
        res.events += int(window.shape[0])
        lat.update(
            preprocess=t1 - t0,
            cnn=t2 - t1,
            graph=t3 - t2,
            objects=t4 - t3,
            head=t5 - t4,
            total=time.perf_counter() - t0,
        )
        for s, v in lat.items():
            res.latency_ms[s].append(v * 1e3)
        if progress:
            progress(i + 1, len(times))
    res.wall_s = time.perf_counter() - start_all
    return res


class OnnxBackend:
    """onnxruntime sessions for cnn.onnx and head.onnx, numpy for the graph layers."""

    def __init__(self, bundle, threads: int | None = None) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = threads
        so.log_severity_level = 3
        prov = ["CPUExecutionProvider"]
        self.cnn = ort.InferenceSession(str(bundle.file("cnn.onnx")), so, providers=prov)
        self.head_sess = ort.InferenceSession(str(bundle.file("head.onnx")), so, providers=prov)
        self.gnn = bundle.graph_network()
        self._cnn_out = [o.name for o in self.cnn.get_outputs()]

    def image(self, frame):
        outs = dict(zip(self._cnn_out, self.cnn.run(None, {"frame": frame})))
        maps = [outs[f"fusion{i}"][0] for i in range(5)]
        det = [outs[f"det{i}"][0] for i in range(2)]
        return maps, det

    def graph(self, events, fusion_maps):
        return self.gnn.run(events, fusion_maps)

    def head(self, feats, boxes, h_event, h_box):
        risk, _logits, he, hb = self.head_sess.run(
            ["risk", "logits", "h_event_out", "h_box_out"],
            {"object_features": feats, "boxes": boxes, "h_event": h_event, "h_box": h_box},
        )
        return risk, he, hb
