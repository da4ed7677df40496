"""Inputs of `eventad run`: a simulated clip folder, or any event file the readers know with
optional frames (image folder with timestamps, or a video) and boxes (DSEC ``tracks.npy``).

Every source satisfies eventad.runtime.loops.batch.ClipSource. Without frames, windows are placed at
``fps`` over the event stream and the CNN sees a mid-grey frame ("events-only" mode); without
boxes, no object is scored (graph and detection still run).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eventad.runtime.core.errors import InputError


@dataclass
class ArrayClip:
    """A clip held in memory: events, frame times, a frame reader and per-frame boxes."""

    width: int
    height: int
    events: np.ndarray
    frame_times_us: np.ndarray
    frames: object | None = None  # eventad.runtime.io.frames source with .read(i), or None
    boxes: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def frame(self, i: int) -> np.ndarray:
        if self.frames is None:
            return np.full((self.height, self.width, 3), 128, np.uint8)
        return self.frames.read(i)

    def boxes_at_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.boxes.get(i, (np.zeros(0, np.int64), np.zeros((0, 4), np.float32)))


class _SequentialFrames:
    """Index access over a video decoded front to back (the run loop reads frames in order)."""

    def __init__(self, video) -> None:
        self._it = iter(video)
        self._next = 0
        self.timestamps_us = np.array(
            [video.t0_us + round(i * 1e6 / video.fps) for i in range(len(video))], dtype=np.int64
        )

    def read(self, i: int) -> np.ndarray:
        if i != self._next:
            raise InputError(
                "--frames",
                "video frames can only be read in order",
                field="frame",
                expected=str(self._next),
                got=i,
            )
        try:
            _, rgb = next(self._it)
        except StopIteration:
            raise InputError(
                "--frames", "the video has fewer frames than its header says", field="frame", got=i
            ) from None
        self._next += 1
        return rgb


def open_run_input(
    path: str | Path,
    *,
    width: int,
    height: int,
    frames: str | Path | None = None,
    boxes: str | Path | None = None,
    fps: float = 20.0,
    sort_events: bool = False,
):
    """A ClipSource for `eventad run` (see module docstring). Events whose timestamps go
    backwards are an InputError, unless ``sort_events`` (sorted stably by t)."""
    path = Path(path)
    if path.is_dir() and (path / "clip.json").is_file():
        from eventad.runtime.io.clip_folders import read_clip

        clip = read_clip(path, sort_events=sort_events)
        if (clip.width, clip.height) != (width, height):
            raise InputError(
                path / "clip.json",
                "clip sensor differs from the bundle's",
                field="sensor",
                expected=f"{width}x{height}",
                got=f"{clip.width}x{clip.height}",
            )
        return clip
    if not path.exists():
        raise InputError(path, "no such file or folder")
    from eventad.runtime.io.readers import open_events

    events = open_events(path, width, height).read_all(sort_events=sort_events)
    frame_source = None
    if frames is not None:
        from eventad.runtime.io.frames import open_frames

        frame_source = open_frames(frames, fps=fps)
        if frame_source.timestamps_us is None:  # a video: decoded in order, times from its fps
            frame_source = _SequentialFrames(frame_source)
        times = np.asarray(frame_source.timestamps_us, dtype=np.int64)
    else:
        if events.size == 0:
            raise InputError(path, "no events and no frames: nothing to run")
        step = int(round(1e6 / fps))
        times = np.arange(
            int(events["t"][0]) + step, int(events["t"][-1]) + step, step, dtype=np.int64
        )
    box_map: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    if boxes is not None:
        from eventad.runtime.io.annotations import annotation_from_dsec_tracks

        ann = annotation_from_dsec_tracks(boxes, times, width=width, height=height, fps=fps)
        box_map = {i: ann.boxes_at_frame(i) for i in range(len(times))}
    return ArrayClip(width, height, events, times, frame_source, box_map)
