"""Calibration data from real clips, through the runtime's readers and loop.

``--calib DATA`` is a simulated clip folder (``clip.json``) or a dataset folder
(``dataset.json``, docs/data.md). Calibration uses a dataset's ``train`` split (``val`` when
there is no train split), never the held-out evaluation split. Frames are read by
`eventad.runtime.io.clip_folders.read_clip`, preprocessed by
`eventad.runtime.model.preprocess` and run through `eventad.runtime.loops.batch.run_clip` with
the fp32 bundle, so every model sees exactly the inputs the runtime gives it:
- cnn.onnx: the preprocessed frames ``[1, 3, H, W]``;
- head.onnx: the object features, boxes and recurrent states of every frame with objects (the
  states come from running the frames in order);
- graph layers: the inputs of every fp32 spline convolution on the frames' event windows
  (`eventad.quantize.graph_int8.ActivationObserver`), and the sizes of graph.onnx's inputs
  for every window (`eventad.quantize.graph_shapes`: trtexec's shape profile).
Frames per clip: ``calib_frames`` spread evenly over the clips, each clip's share a contiguous
block centred in the clip (hidden states start at zero at the block's first frame, as at the
start of a clip).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from onnxruntime.quantization import CalibrationDataReader

from eventad.runtime.core.errors import InputError
from eventad.runtime.loops.batch import OnnxBackend, run_clip
from eventad.runtime.model.bundle import Bundle

CALIB_SPLITS = ("train", "val")


# --------------------------------------------------------------------------------------------
# clips
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DataSource:
    """What ``--calib DATA`` named: the calibration clips and, for a dataset, its split paths."""

    path: Path
    kind: str  # "clip" | "dataset"
    calib_paths: tuple[Path, ...]
    splits: dict[str, list[Path]] = field(default_factory=dict)
    calib_split: str | None = None


def open_data(path: str | Path) -> DataSource:
    """Resolve ``--calib DATA`` (a clip folder or a dataset folder)."""
    from eventad.runtime.io.clip_folders import read_dataset

    path = Path(path)
    if not path.exists():
        raise InputError(
            path, "no such calibration data (a clip folder or a dataset folder)", field="--calib"
        )
    if (path / "clip.json").is_file():
        return DataSource(path, "clip", (path,))
    if (path / "dataset.json").is_file():
        splits = read_dataset(path)
        for name in CALIB_SPLITS:
            if splits.get(name):
                return DataSource(path, "dataset", tuple(splits[name]), splits, name)
        raise InputError(
            path / "dataset.json",
            "no calibration clips",
            field="splits",
            expected="a non-empty 'train' or 'val' split",
            got=sorted(k for k, v in splits.items() if v),
        )
    raise InputError(
        path, "not a clip folder (clip.json) or a dataset folder (dataset.json)", field="--calib"
    )


def read_clips(paths: Sequence[Path], width: int, height: int) -> list:
    """Read clip folders; a clip whose sensor differs from ``width x height`` is an error."""
    from eventad.runtime.io.clip_folders import read_clip

    clips = []
    for p in paths:
        clip = read_clip(p)
        if (clip.width, clip.height) != (width, height):
            raise InputError(
                Path(p) / "clip.json",
                "clip sensor differs from the bundle's",
                field="sensor",
                expected=f"{width}x{height}",
                got=f"{clip.width}x{clip.height}",
            )
        clips.append(clip)
    return clips


class ClipSlice:
    """Frames ``start .. start + count - 1`` of a clip, as a clip (events and labels shared).

    Satisfies the pipeline's ClipSource and the attributes `evaluate_bundle` reads (fps,
    ground_truth, object_labels, path).
    """

    def __init__(self, clip: Any, start: int, count: int) -> None:
        n = len(clip.frame_times_us)
        if not (start >= 0 and count >= 1 and start + count <= n):
            raise ValueError(f"frames {start}..{start + count - 1} outside 0..{n - 1}")
        self.clip, self.start, self.count = clip, start, count
        self.width, self.height = clip.width, clip.height
        self.events = clip.events
        self.frame_times_us = np.asarray(clip.frame_times_us, np.int64)[start : start + count]
        self.fps = float(getattr(clip, "fps", 20.0))
        self.ground_truth = getattr(clip, "ground_truth", None)
        self.path = getattr(clip, "path", None)

    @property
    def n_frames(self) -> int:
        return self.count

    def frame(self, i: int) -> np.ndarray:
        return self.clip.frame(self.start + i)

    def boxes_at_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.clip.boxes_at_frame(self.start + i)

    def object_labels(self, track_ids, t_us) -> np.ndarray:
        return self.clip.object_labels(track_ids, t_us)


def frame_plan(lengths: Sequence[int], total: int) -> list[tuple[int, int]]:
    """(start, count) per clip: ``total`` frames spread evenly, each share centred in its clip.

    A clip shorter than its share gives all its frames and the rest move to the longer clips.
    Raises ValueError when the clips hold fewer than ``total`` frames together.
    """
    if sum(lengths) < total:
        raise ValueError(f"{sum(lengths)} frames < {total}")
    counts = [0] * len(lengths)
    left = total
    open_ = [i for i, n in enumerate(lengths) if n > 0]
    while left > 0:
        share = max(1, left // len(open_))
        for i in list(open_):
            take = min(share, lengths[i] - counts[i], left)
            counts[i] += take
            left -= take
            if counts[i] == lengths[i]:
                open_.remove(i)
            if left == 0:
                break
    return [((n - c) // 2, c) for n, c in zip(lengths, counts, strict=True)]


def slices(
    clips: Sequence[Any], total: int, source: str | Path, flag: str = "--calib-frames"
) -> list[ClipSlice]:
    """``total`` frames of ``clips`` as ClipSlices (InputError when there are too few)."""
    lengths = [len(c.frame_times_us) for c in clips]
    if sum(lengths) < total:
        raise InputError(
            source,
            "too few frames for calibration",
            field=flag,
            expected=f"at least {total} frames in {len(clips)} clip(s)",
            got=sum(lengths),
        )
    return [
        ClipSlice(c, s, n)
        for c, (s, n) in zip(clips, frame_plan(lengths, total), strict=True)
        if n > 0
    ]


# --------------------------------------------------------------------------------------------
# recording the fp32 runtime's inputs
# --------------------------------------------------------------------------------------------


@dataclass
class Recording:
    """Model inputs seen by the fp32 runtime loop (and the graph observers, if any)."""

    frames: list[np.ndarray] = field(default_factory=list)  # [1, 3, H, W] float32
    head_feeds: list[dict[str, np.ndarray]] = field(default_factory=list)
    windows: list[tuple[np.ndarray, list[np.ndarray]]] = field(default_factory=list)
    observers: dict[str, Any] = field(default_factory=dict)
    clips: list[dict[str, Any]] = field(default_factory=list)
    graph_dims: list[dict[str, int]] = field(default_factory=list)  # graph.onnx's, per window

    @property
    def n_frames(self) -> int:
        return len(self.frames)


class RecordingBackend:
    """An fp32 OnnxBackend that keeps every model input (graph: up to ``keep_windows``)."""

    def __init__(
        self,
        base: OnnxBackend,
        recording: Recording,
        graph_network=None,
        keep_windows: int = 8,
        shapes=None,
    ) -> None:
        """``shapes``: a `graph_shapes.ShapeRecorder` that also measures every window's
        graph.onnx input sizes into ``recording.graph_dims`` (None: not measured)."""
        self.base, self.rec, self.keep = base, recording, keep_windows
        self.gnn = graph_network if graph_network is not None else base.gnn
        self.shapes = shapes
        if shapes is not None:
            recording.graph_dims = shapes.windows  # filled as windows arrive

    def image(self, frame):
        self.rec.frames.append(frame.copy())
        return self.base.image(frame)

    def graph(self, events, fusion_maps):
        if len(self.rec.windows) < self.keep:
            self.rec.windows.append((events.copy(), [m.copy() for m in fusion_maps]))
        if self.shapes is None:
            return self.gnn.run(events, fusion_maps)
        graphs = self.gnn.structure(events)
        self.shapes.add(graphs)
        return self.gnn.run(events, fusion_maps, graphs)

    def head(self, feats, boxes, h_event, h_box):
        self.rec.head_feeds.append(
            {
                "object_features": feats.copy(),
                "boxes": boxes.copy(),
                "h_event": h_event.copy(),
                "h_box": h_box.copy(),
            }
        )
        return self.base.head(feats, boxes, h_event, h_box)


def record(
    bundle: Bundle,
    clip_slices: Sequence[ClipSlice],
    *,
    observe_graph: bool = False,
    keep_windows: int = 8,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    graph_shapes: bool = False,
) -> Recording:
    """Run the fp32 bundle's loop over ``clip_slices`` and keep the models' inputs
    (``graph_shapes``: also graph.onnx's input sizes of every window, ``graph_dims``).

    ``progress(done, total)`` after every frame (``total``: frames of all slices).
    """
    from eventad.quantize.graph_int8 import observed_network
    from eventad.quantize.graph_shapes import ShapeRecorder

    base = OnnxBackend(bundle)
    rec = Recording()
    net = None
    if observe_graph:
        net, rec.observers = observed_network(base.gnn, seed=seed)
    shapes = ShapeRecorder() if graph_shapes else None
    backend = RecordingBackend(base, rec, net, keep_windows, shapes)
    cfg = bundle.config
    total = sum(sl.count for sl in clip_slices)
    done = 0
    for sl in clip_slices:
        step = None
        if progress is not None:

            def step(i: int, n: int, base: int = done) -> None:
                progress(base + i, total)

        run_clip(sl, backend, cfg, decode=False, progress=step)
        done += sl.count
        rec.clips.append(
            {"clip": str(sl.path) if sl.path else None, "start": sl.start, "frames": sl.count}
        )
    return rec


# --------------------------------------------------------------------------------------------
# onnxruntime calibration readers
# --------------------------------------------------------------------------------------------


class FeedReader(CalibrationDataReader):
    """An onnxruntime CalibrationDataReader over recorded feeds (``get_next`` -> dict | None)."""

    def __init__(self, feeds: Sequence[dict[str, np.ndarray]]) -> None:
        self._feeds = list(feeds)
        self._it: Iterator[dict[str, np.ndarray]] = iter(self._feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)

    def rewind(self) -> None:
        self._it = iter(self._feeds)

    def set_range(self, start_index: int, end_index: int) -> None:
        """Serve feeds ``start_index .. end_index - 1`` next (onnxruntime's strided calibration)."""
        self._it = iter(self._feeds[start_index:end_index])

    def __len__(self) -> int:
        return len(self._feeds)


def frame_reader(rec: Recording, input_name: str = "frame") -> FeedReader:
    """Calibration frames for cnn.onnx."""
    return FeedReader([{input_name: f} for f in rec.frames])


def head_reader(rec: Recording) -> FeedReader:
    """Calibration steps for head.onnx (only frames with objects)."""
    return FeedReader(rec.head_feeds)
