"""The batch runtime: one pass per RGB frame over the events of the window before it.

Per frame i at time t_i:
 1. CNN on the preprocessed frame -> 5 fusion maps + 2 detection maps;
 2. events of (t_i - window_us, t_i] -> event graph and pooled graphs (runtime/graph/network.py);
 3. graph layers (LUT) -> stage-4/5 node features; detection = CNN maps + graph maps;
 4. per tracked box (ids 1..max_objects), an object feature from the stage-5 nodes
    (runtime/model/object_features.py, EventAD's ``_process_bbox``); zero features are not scored;
 5. one step of the anomaly head over the frame's scored objects (ids ascending); the attended
    hidden states are carried per track id (runtime/model/track_states.py, EventAD's ``forward``).
Rows (JSONL): one per scored object: ``score`` (``prob`` = softmax(logits)[1] by default, or the
raw ``logit`` = logits[1] the published evaluation uses), ``prob`` and ``logits`` [2].
The loop is written once; a backend supplies the three models (onnxruntime here, torch in
eventad.export.reference), so the runtime and the reference are compared on identical inputs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from eventad.runtime.core.atomic import atomic_path
from eventad.runtime.core.config import ModelConfig
from eventad.runtime.core.errors import InputError
from eventad.runtime.graph.detection_maps import decode_detections
from eventad.runtime.graph.network import GraphOutput, GraphState
from eventad.runtime.model.object_features import frame_objects, node_xy
from eventad.runtime.model.preprocess import preprocess_image
from eventad.runtime.model.track_states import (
    PUBLISHED_TEST_BATCH,
    TrackStates,
    check_score_mode,
    score_rows,
)

STAGES = ("preprocess", "cnn", "graph", "objects", "head", "total", "period")


class Backend(Protocol):
    """The three models of a bundle, on numpy arrays."""

    def image(self, frame: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """[1, 3, H, W] -> (5 fusion maps [C, h, w], 2 CNN detection maps [5 + nc, h, w])."""

    def graph(
        self, events: np.ndarray, fusion_maps: list[np.ndarray], batch: np.ndarray | None = None
    ) -> GraphOutput:
        """Events of a window -> graph outputs. With ``batch`` (frame index per event), several
        windows as one published-style batch; the maps are then [B, C, h, w]. A backend that
        also has ``structure(events, batch)`` gets it back as ``graph(..., structure=)``: the
        loop builds the next chunk's structure beside this chunk's features."""

    def head(
        self, feats: np.ndarray, boxes: np.ndarray, h_event: np.ndarray, h_box: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One anomaly-head step: risk [N], logits [N, 2], carried (attended) h_event'
        [L, N, He], h_box' [1, N, Hb]."""


class ClipSource(Protocol):
    """What the loop reads from a clip (eventad.runtime.io.clip_folders.Clip satisfies it)."""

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
        """Per-object per-frame scores as JSON lines (t_us, frame, track_id, box, score, prob,
        logits)."""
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
    score: str = "prob",
    reset_every: int | None = None,
    published_eval: bool = False,
    pipeline: bool = True,
) -> ClipResult:
    """Run the loop over every frame of ``clip``; see the module docstring.

    ``score``: ``"prob"`` or ``"logit"`` (the row's ``score``). ``reset_every = k`` forgets every
    track's state before frames 0, k, 2k, ... (k = 6: EventAD's test script, head_state.py).
    ``published_eval`` reproduces the published test script (docs/config.md): frames go through
    the graph in batches of 6 (``PUBLISHED_TEST_BATCH``, one pooled structure, so a frame's
    newest-event voxel merges into the next frame's), the head state resets every batch, and
    only track ids 1..max_objects are scored. Default: one frame at a time, one continuous
    stream, any positive track id (the ``max_objects`` lowest of a frame).

    ``pipeline``: preprocess, CNN and graph structure of the next frame (batch) run on a second
    thread while this one's graph features, objects and head run (onnxruntime and the numba
    kernels release the GIL), so the frame period approaches the slowest stage instead of the
    sum. The arithmetic is the same either way, so the rows are identical; latency ``total`` is
    then measured from the start of a frame's preprocessing to the end of its head step (waiting
    included), ``graph`` is the structure's time plus the features', and ``period`` is the wall
    time between consecutive frames' results."""
    check_score_mode(score)
    if reset_every is not None and (not isinstance(reset_every, int) or reset_every < 1):
        raise InputError("reset_every", "", expected="None or an integer >= 1", got=reset_every)
    chunk = PUBLISHED_TEST_BATCH if published_eval else 1
    if published_eval and reset_every is None:
        reset_every = PUBLISHED_TEST_BATCH
    res = ClipResult()
    img = cfg.image
    times = np.asarray(clip.frame_times_us, dtype=np.int64)
    states = TrackStates.from_config(cfg)
    chunks = [list(range(i0, min(i0 + chunk, len(times)))) for i0 in range(0, len(times), chunk)]

    def prepare(frames: list[int]) -> tuple[list, Prepared]:
        """Preprocess + CNN of a chunk, and its graph structure where the backend builds it
        apart from the features (`Prepared`)."""
        t0 = time.perf_counter()
        inputs = [preprocess_image(clip.frame(i), img) for i in frames]
        t1 = time.perf_counter()
        images = [backend.image(x) for x in inputs]
        t2 = time.perf_counter()
        windows = frame_windows(clip.events, times, frames, cfg.graph.window_us)
        structure = chunk_structure(backend, windows)
        return images, Prepared(t0, t1, t2, windows, structure, time.perf_counter() - t2)

    start_all = time.perf_counter()
    last_done = start_all
    prepared = _one_ahead(prepare, chunks) if pipeline else map(prepare, chunks)
    for frames, (images, stamps) in zip(chunks, prepared, strict=True):
        last_done = _frames_step(
            clip,
            backend,
            cfg,
            res,
            states,
            images,
            stamps,
            last_done,
            times=times,
            frames=frames,
            decode=decode,
            score=score,
            reset_every=reset_every,
            published_eval=published_eval,
            progress=progress,
        )
    res.wall_s = time.perf_counter() - start_all
    return res


def _one_ahead(fn: Callable, items: list) -> Iterator:
    """``fn(item)`` for each item in order, item k+1's call running on a second thread while
    the caller works on item k's result; an exception surfaces when its result is taken."""
    with ThreadPoolExecutor(1, thread_name_prefix="eventad-cnn") as ex:
        ahead = ex.submit(fn, items[0]) if items else None
        for k in range(len(items)):
            result = ahead.result()
            if k + 1 < len(items):
                ahead = ex.submit(fn, items[k + 1])
            yield result


def _frames_step(
    clip: ClipSource,
    backend: Backend,
    cfg: ModelConfig,
    res: ClipResult,
    states: TrackStates,
    images: list,
    stamps: Prepared,
    last_done: float,
    *,
    times: np.ndarray,
    frames: list[int],
    decode: bool,
    score: str,
    reset_every: int | None,
    published_eval: bool,
    progress: Callable[[int, int], None] | None,
) -> float:
    """Graph, objects, head and rows of one chunk of frames whose CNN outputs are ``images``;
    appends to ``res`` and returns the time the chunk finished."""
    a = cfg.anomaly
    width, height = cfg.sensor.width, cfg.sensor.height
    t0, t1, t_cnn = stamps.t_preprocess, stamps.t_cnn, stamps.t_cnn_end  # maybe the other thread
    t2 = time.perf_counter()  # the graph starts now (after waiting for the CNN, if pipelined)
    n = len(frames)
    windows = stamps.windows
    if n == 1:
        outs = [graph_with(backend, windows[0], images[0][0], stamps.structure)]
    else:
        outs = batched_graph(backend, windows, [m for m, _ in images], stamps.structure)
    t3 = time.perf_counter()
    for b, i in enumerate(frames):
        if reset_every is not None and i % reset_every == 0:
            states.reset()
        gout, det_cnn, window = outs[b], images[b][1], windows[b]
        t3b = time.perf_counter()
        ids, boxes = clip.boxes_at_frame(i)
        ids = np.asarray(ids, dtype=np.int64)
        last = gout.scale2
        objs = frame_objects(
            node_xy(last.pos, width, height),
            last.feats,
            np.asarray(boxes, np.float64).reshape(-1, 4),
            ids,
            width,
            height,
            a.max_objects,
            a.nearest_nodes,
            published_ids=published_eval,
        )
        t4 = time.perf_counter()
        scores = states.step(backend.head, objs, width, height)
        t5 = time.perf_counter()
        n_det = 0
        if decode:
            det = decode_detections([c + gm for c, gm in zip(det_cnn, gout.det)], width, height)
            n_det = int(det.shape[0])
        res.rows.extend(score_rows(scores, int(times[i]), i, score))
        res.frames.append(
            {
                "frame": i,
                "t_us": int(times[i]),
                "events": int(window.shape[0]),
                "objects": len(objs),
                "boxes": int(ids.size),
                "detections": n_det,
                "counts": gout.counts,
            }
        )
        res.events += int(window.shape[0])
        shared = {  # a batch's preprocessing, CNN and graph time, shared by its frames
            "preprocess": (t1 - t0) / n,
            "cnn": (t_cnn - t1) / n,
            "graph": (t3 - t2 + stamps.structure_s) / n,  # structure (maybe ahead) + features
        }
        lat = {**shared, "objects": t4 - t3b, "head": t5 - t4}
        done = time.perf_counter()
        lat["total"] = (t3 - t0) / n + (done - t3b)  # waiting for the CNN included
        lat["period"] = done - last_done
        last_done = done
        for s_, v in lat.items():
            res.latency_ms[s_].append(v * 1e3)
        if progress:
            progress(i + 1, len(times))
    return last_done


@dataclass(frozen=True)
class Prepared:
    """What the one-ahead step made for a chunk of frames: time stamps (preprocess start, CNN
    start, CNN end; perf_counter s), the frames' event windows, their graph structure (None
    where the backend builds it with the features) and how long the structure took (s)."""

    t_preprocess: float
    t_cnn: float
    t_cnn_end: float
    windows: list[np.ndarray]
    structure: list | None
    structure_s: float


def frame_windows(
    events: np.ndarray, times: np.ndarray, frames: list[int], window_us: int
) -> list[np.ndarray]:
    """The events of (t_i - window_us, t_i] for each frame i (time-sorted events)."""
    ev_t = events["t"]
    out = []
    for i in frames:
        lo = np.searchsorted(ev_t, times[i] - window_us, side="right")
        hi = np.searchsorted(ev_t, times[i], side="right")
        out.append(events[lo:hi])
    return out


def chunk_structure(backend: Backend, windows: list[np.ndarray]) -> list | None:
    """The graph structure of a chunk's windows (one window, or one batch of several) by the
    backend's ``structure`` (None if it has none: it builds the structure in ``graph``)."""
    structure = getattr(backend, "structure", None)
    if structure is None:
        return None
    if len(windows) == 1:
        return structure(windows[0])
    return structure(np.concatenate(windows), window_batch(windows))


def window_batch(windows: list[np.ndarray]) -> np.ndarray:
    """Frame index of each event of the concatenated windows, int64."""
    return np.repeat(np.arange(len(windows), dtype=np.int64), [len(w) for w in windows])


def graph_with(backend: Backend, events, fusion_maps, structure, batch=None) -> GraphOutput:
    """``backend.graph`` with a prepared structure where there is one."""
    if structure is None:
        if batch is None:
            return backend.graph(events, fusion_maps)
        return backend.graph(events, fusion_maps, batch=batch)
    return backend.graph(events, fusion_maps, batch=batch, structure=structure)


def batched_graph(
    backend: Backend,
    windows: list[np.ndarray],
    maps: list[list[np.ndarray]],
    structure: list | None = None,
) -> list[GraphOutput]:
    """Several frame windows as one graph batch (the published test script), split per frame.

    ``maps[b]``: frame b's 5 fusion maps [C, h, w]. Per-frame outputs keep the nodes whose
    ``batch`` is b (a node merged across frames belongs to its last member's frame, as in DAGr).
    ``structure``: the batch's (`chunk_structure`), or None to build it here."""
    events = np.concatenate(windows)
    batch = window_batch(windows)
    stacked = [np.stack([m[level] for m in maps]) for level in range(len(maps[0]))]
    out = graph_with(backend, events, stacked, structure, batch=batch)
    per_frame = []
    for b, w in enumerate(windows):

        def pick(state: GraphState, b: int = b) -> GraphState:
            keep = np.flatnonzero(state.batch == b)
            return GraphState(
                state.pos[keep],
                state.feats[keep],
                state.src[:0],
                state.dst[:0],
                state.pos_norm[keep],
                state.batch[keep],
            )

        det = [d[b] if d.ndim == 4 else d for d in out.det]
        counts = {"events": int(w.shape[0]), "batch_frames": len(windows)}
        per_frame.append(GraphOutput(pick(out.scale1), pick(out.scale2), det, counts))
    return per_frame


class OnnxBackend:
    """onnxruntime sessions for cnn.onnx and head.onnx; the graph layers on numba (numpy
    runtime) or, with ``graph_engine="onnx"``, graph.onnx in onnxruntime."""

    def __init__(
        self, bundle, threads: int | None = None, providers=None, graph_engine: str = "numba"
    ) -> None:
        """``providers``: runtime/onnx/sessions.py spec or ProviderChoice (None: the process default,
        CPU unless ``--providers`` set it); int8 QDQ files get the CPU rewrite there.
        ``graph_engine``: "numba" or "onnx" (`Bundle.graph_engine`); the structure is numpy
        either way, and ``gnn`` stays the numpy GraphNetwork (the async loop's)."""
        from eventad.runtime.onnx.sessions import create_session

        kw = {"threads": threads, "providers": providers}
        self.cnn = create_session(bundle.file("cnn.onnx"), **kw)
        self.head_sess = create_session(bundle.file("head.onnx"), **kw)
        self.gnn = bundle.graph_network()
        self.graph_engine = graph_engine
        self.graph_branch = (
            self.gnn if graph_engine == "numba" else bundle.graph_engine(graph_engine, **kw)
        )
        self._cnn_out = [o.name for o in self.cnn.get_outputs()]

    def image(self, frame):
        outs = dict(zip(self._cnn_out, self.cnn.run(None, {"frame": frame})))
        maps = [outs[f"fusion{i}"][0] for i in range(5)]
        det = [outs[f"det{i}"][0] for i in range(2)]
        return maps, det

    def structure(self, events, batch=None):
        """The window's (or batch's) per-stage graphs (numpy; runs beside the features)."""
        return self.gnn.structure(events, batch)

    def graph(self, events, fusion_maps, batch=None, structure=None):
        if structure is None and batch is not None:
            structure = self.gnn.structure(events, batch)
        return self.graph_branch.run(events, fusion_maps, structure)

    def head(self, feats, boxes, h_event, h_box):
        risk, logits, he, hb = self.head_sess.run(
            ["risk", "logits", "h_event_out", "h_box_out"],
            {"object_features": feats, "boxes": boxes, "h_event": h_event, "h_box": h_box},
        )
        return risk, logits, he, hb
