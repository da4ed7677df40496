"""Inputs of `eventad run`: a simulated clip folder, or an events file with optional frames and boxes.

Every source satisfies eventad.runtime.pipeline.ClipSource. Without frames, windows are placed at
``fps`` over the event stream and the CNN sees a mid-grey frame ("events-only" mode); without
boxes, no object is scored (graph and detection still run).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from eventad.runtime.errors import InputError


@dataclass
class ArrayClip:
    """A clip held in memory: events, frame times, a frame loader and per-frame boxes."""

    width: int
    height: int
    events: np.ndarray
    frame_times_us: np.ndarray
    frame_paths: list[Path] | None = None
    boxes: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def frame(self, i: int) -> np.ndarray:
        if self.frame_paths is None:
            return np.full((self.height, self.width, 3), 128, np.uint8)
        img = cv2.imread(str(self.frame_paths[i]), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(self.frame_paths[i], "not a readable image")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def boxes_at_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.boxes.get(i, (np.zeros(0, np.int64), np.zeros((0, 4), np.float32)))


def boxes_by_frame(tracks: np.ndarray, frame_times_us: np.ndarray, source) -> dict:
    """Group a DSEC tracks array (t, x, y, w, h, ..., track_id) by the frame whose time equals t."""
    for f in ("t", "x", "y", "w", "h", "track_id"):
        if tracks.dtype.names is None or f not in tracks.dtype.names:
            raise InputError(source, "missing field", field=f,
                             expected="a DSEC tracks array (t, x, y, w, h, class_id, "
                                      "class_confidence, track_id)")
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    frame_idx = np.searchsorted(frame_times_us, tracks["t"].astype(np.int64))
    for i in np.unique(frame_idx):
        if i >= len(frame_times_us):
            continue
        sel = (frame_idx == i) & (tracks["t"].astype(np.int64) == frame_times_us[i])
        rows = tracks[sel]
        out[int(i)] = (rows["track_id"].astype(np.int64),
                       np.stack([rows["x"], rows["y"], rows["w"], rows["h"]], 1).astype(np.float32))
    return out


def read_timestamps(path: Path) -> np.ndarray:
    """One integer microsecond timestamp per line."""
    try:
        values = [int(v) for v in path.read_text().split()]
    except ValueError as exc:
        raise InputError(path, f"timestamps must be integers in microseconds ({exc})") from None
    t = np.asarray(values, dtype=np.int64)
    if t.size and np.any(np.diff(t) <= 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise InputError(path, f"line {i + 1}", field="t", expected="increasing timestamps",
                         got=int(t[i]))
    return t


def open_run_input(path: str | Path, *, width: int, height: int, frames: str | Path | None = None,
                   boxes: str | Path | None = None, fps: float = 20.0):
    """A ClipSource for `eventad run` (see module docstring)."""
    path = Path(path)
    if path.is_dir() and (path / "clip.json").is_file():
        from eventad.runtime.clip import read_clip

        clip = read_clip(path)
        if (clip.width, clip.height) != (width, height):
            raise InputError(path / "clip.json", "clip sensor differs from the bundle's",
                             field="sensor", expected=f"{width}x{height}",
                             got=f"{clip.width}x{clip.height}")
        return clip
    if not path.exists():
        raise InputError(path, "no such file or folder")
    from eventad.runtime.readers.npz import read_npz

    events = read_npz(path, width, height)
    frame_paths = None
    if frames is not None:
        fdir = Path(frames)
        ts = fdir / "timestamps.txt"
        if not ts.is_file():
            raise InputError(ts, "missing (one timestamp in microseconds per frame)")
        times = read_timestamps(ts)
        frame_paths = sorted(p for p in fdir.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if len(frame_paths) != len(times):
            raise InputError(fdir, "frame count differs from timestamps.txt", field="frames",
                             expected=str(len(times)), got=len(frame_paths))
    else:
        if events.size == 0:
            raise InputError(path, "no events and no frames: nothing to run")
        step = int(round(1e6 / fps))
        times = np.arange(int(events["t"][0]) + step, int(events["t"][-1]) + step, step, dtype=np.int64)
    box_map = {}
    if boxes is not None:
        bpath = Path(boxes)
        try:
            tracks = np.load(bpath, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(bpath, f"not a readable .npy tracks file ({exc})") from None
        box_map = boxes_by_frame(tracks, times, bpath)
    return ArrayClip(width, height, events, times, frame_paths, box_map)
