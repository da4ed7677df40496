"""The simulated-clip layout (docs/data.md): read a clip folder or a dataset folder.

numpy + OpenCV only. A clip holds ``clip.json`` (metadata and ground truth), ``events.npz``
(EVENT_DTYPE), ``images/%06d.png`` with ``images/timestamps.txt`` (microseconds) and
``tracks.npy`` (DSEC tracks layout, ``TRACKS_DTYPE``). Every problem is an InputError naming the
file and the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.jsonfile import read_json
from eventad.runtime.io.frames import read_timestamps
from eventad.runtime.io.readers.npz import load_npy, read_npz

CLIP_FORMAT = "eventad-clip"
DATASET_FORMAT = "eventad-dataset"
FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")

TRACKS_DTYPE = np.dtype(
    [
        ("t", "<u8"),
        ("x", "<f4"),
        ("y", "<f4"),
        ("w", "<f4"),
        ("h", "<f4"),
        ("class_id", "u1"),
        ("class_confidence", "<f4"),
        ("track_id", "<u4"),
    ]
)

_GT_TIMES = ("anomaly_start_us", "anomaly_end_us", "accident_us")


@dataclass(frozen=True, eq=False)
class Clip:
    """A simulated clip, loaded (frames are read on demand by ``frame(i)``).

    ``frame_times_us``: int64 [T]; ``events``: EVENT_DTYPE [N] sorted by t; ``tracks``:
    TRACKS_DTYPE [M] (one row per visible object per frame, ``t`` = that frame's timestamp);
    ``ground_truth``: risky_track_ids (list of int), anomaly_start_us, anomaly_end_us,
    accident_us (int, or None when the clip has no risky object).
    """

    path: Path
    meta: dict[str, Any]
    width: int
    height: int
    fps: float
    frame_times_us: np.ndarray
    frame_paths: list[Path]
    events: np.ndarray
    tracks: np.ndarray
    ground_truth: dict[str, Any]

    @property
    def n_frames(self) -> int:
        return len(self.frame_paths)

    @property
    def classes(self) -> list[str]:
        return list(self.meta.get("classes", []))

    def frame(self, i: int) -> np.ndarray:
        """Frame ``i`` as RGB uint8 [H, W, 3]."""
        if not 0 <= i < self.n_frames:
            raise InputError(
                self.path, "", field="frame index", expected=f"0..{self.n_frames - 1}", got=i
            )
        return read_rgb(self.frame_paths[i], self.width, self.height)

    def boxes_at_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Visible objects of frame ``i``.

        Returns (track_ids int64 [N], boxes float32 [N, 4] as x, y, w, h in pixels).
        """
        if not 0 <= i < self.n_frames:
            raise InputError(
                self.path, "", field="frame index", expected=f"0..{self.n_frames - 1}", got=i
            )
        rows = self.tracks[self.tracks["t"] == np.uint64(self.frame_times_us[i])]
        boxes = np.stack([rows["x"], rows["y"], rows["w"], rows["h"]], axis=1).astype(np.float32)
        return rows["track_id"].astype(np.int64), boxes.reshape(-1, 4)

    def object_labels(self, track_ids, t_us) -> np.ndarray:
        """1 where the track is risky and ``t_us`` lies in [anomaly_start_us, anomaly_end_us).

        ``t_us``: one time for all ids, or one per id. Returns int64 [N].
        """
        return risky_labels(self.ground_truth, track_ids, t_us)

    def frame_labels(self) -> np.ndarray:
        """Per-frame anomaly labels (int64 [T]): 1 inside [anomaly_start_us, anomaly_end_us)."""
        gt = self.ground_truth
        if gt["anomaly_start_us"] is None:
            return np.zeros(self.n_frames, dtype=np.int64)
        t = self.frame_times_us
        return ((t >= gt["anomaly_start_us"]) & (t < gt["anomaly_end_us"])).astype(np.int64)


def _field(data: dict, key: str, kinds: tuple, source: Path, prefix: str = "") -> Any:
    name = f"{prefix}{key}"
    if key not in data:
        raise InputError(source, "missing field", field=name)
    value = data[key]
    if isinstance(value, bool) and bool not in kinds:
        raise InputError(source, "", field=name, expected=_kind_names(kinds), got=repr(value))
    if not isinstance(value, kinds):
        raise InputError(source, "", field=name, expected=_kind_names(kinds), got=repr(value))
    return value


def _kind_names(kinds: tuple) -> str:
    names = {
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "an object",
        type(None): "null",
    }
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def _ground_truth(meta: dict, source: Path) -> dict[str, Any]:
    gt = _field(meta, "ground_truth", (dict,), source)
    ids = _field(gt, "risky_track_ids", (list,), source, "ground_truth.")
    for i, v in enumerate(ids):
        if isinstance(v, bool) or not isinstance(v, int):
            raise InputError(
                source,
                "",
                field=f"ground_truth.risky_track_ids[{i}]",
                expected="an integer",
                got=repr(v),
            )
    out: dict[str, Any] = {"risky_track_ids": [int(v) for v in ids]}
    for key in _GT_TIMES:
        out[key] = _field(gt, key, (int, type(None)), source, "ground_truth.")
    if ids and (out["anomaly_start_us"] is None or out["anomaly_end_us"] is None):
        raise InputError(
            source,
            "risky tracks need an anomaly interval",
            field="ground_truth.anomaly_start_us",
            expected="an integer",
            got=None,
        )
    if (
        out["anomaly_start_us"] is not None
        and out["anomaly_end_us"] is not None
        and out["anomaly_end_us"] < out["anomaly_start_us"]
    ):
        raise InputError(
            source,
            "",
            field="ground_truth.anomaly_end_us",
            expected=f">= anomaly_start_us ({out['anomaly_start_us']})",
            got=out["anomaly_end_us"],
        )
    return out


def _timestamps(path: Path, n_frames: int) -> np.ndarray:
    if not path.is_file():
        raise InputError(path, "no such file")
    t = read_timestamps(path)
    if t.size != n_frames:
        raise InputError(
            path,
            "frame count does not match clip.json",
            field="n_frames",
            expected=f"{n_frames} timestamps",
            got=t.size,
        )
    return t


def _tracks(path: Path, width: int, height: int) -> np.ndarray:
    arr = load_npy(path)
    names = arr.dtype.names or ()
    missing = [n for n in TRACKS_DTYPE.names if n not in names]
    if missing or arr.ndim != 1:
        raise InputError(
            path,
            "",
            field=missing[0] if missing else "tracks",
            expected="a 1-D structured array with the DSEC tracks fields "
            f"{list(TRACKS_DTYPE.names)}",
            got=f"fields {list(names)}",
        )
    out = np.empty(arr.shape[0], dtype=TRACKS_DTYPE)
    for n in TRACKS_DTYPE.names:
        out[n] = arr[n]
    if out.size:
        for key, limit in (("x", width), ("y", height)):
            size = "w" if key == "x" else "h"
            lo, hi = out[key], out[key] + out[size]
            bad = np.flatnonzero((lo < 0) | (hi > limit + 1e-3) | (out[size] <= 0))
            if bad.size:
                i = int(bad[0])
                raise InputError(
                    path,
                    f"box {i} outside the {width}x{height} image",
                    field=key,
                    expected=f"0 <= {key} and {key} + {size} <= {limit}",
                    got=f"{float(lo[i])}..{float(hi[i])}",
                )
    return out


def read_clip(path: str | Path, *, sort_events: bool = False) -> Clip:
    """Read the clip folder ``path`` (layout in docs/data.md); ``sort_events`` sorts events
    whose timestamps go backwards (stably by t) instead of refusing them."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "no such clip folder")
    meta_path = path / "clip.json"
    meta = read_json(meta_path)
    fmt = _field(meta, "format", (str,), meta_path)
    if fmt != CLIP_FORMAT:
        raise InputError(meta_path, "", field="format", expected=repr(CLIP_FORMAT), got=repr(fmt))
    version = _field(meta, "format_version", (int,), meta_path)
    if version != FORMAT_VERSION:
        raise InputError(
            meta_path, "", field="format_version", expected=str(FORMAT_VERSION), got=version
        )
    fps = float(_field(meta, "fps", (int, float), meta_path))
    if not math.isfinite(fps) or fps <= 0:
        raise InputError(meta_path, "", field="fps", expected="> 0", got=fps)
    sensor = _field(meta, "sensor", (dict,), meta_path)
    width = _field(sensor, "width", (int,), meta_path, "sensor.")
    height = _field(sensor, "height", (int,), meta_path, "sensor.")
    if width <= 0 or height <= 0:
        raise InputError(
            meta_path, "", field="sensor", expected="width, height > 0", got=f"{width}x{height}"
        )
    n_frames = _field(meta, "n_frames", (int,), meta_path)
    if n_frames < 1:
        raise InputError(meta_path, "", field="n_frames", expected=">= 1", got=n_frames)
    gt = _ground_truth(meta, meta_path)
    times = _timestamps(path / "images" / "timestamps.txt", n_frames)
    frame_paths = [path / "images" / f"{i:06d}.png" for i in range(n_frames)]
    missing = next((p for p in frame_paths if not p.is_file()), None)
    if missing is not None:
        raise InputError(
            missing, f"no such frame (clip.json n_frames = {n_frames})", field="images"
        )
    events = read_npz(path / "events.npz", width, height, sort_events=sort_events)
    tracks = _tracks(path / "tracks.npy", width, height)
    return Clip(
        path=path,
        meta=meta,
        width=width,
        height=height,
        fps=fps,
        frame_times_us=times,
        frame_paths=frame_paths,
        events=events,
        tracks=tracks,
        ground_truth=gt,
    )


def read_dataset(path: str | Path) -> dict[str, list[Path]]:
    """Read ``dataset.json`` of a dataset folder: split name -> list of clip folders."""
    path = Path(path)
    meta_path = path / "dataset.json" if path.is_dir() or not path.suffix else path
    root = meta_path.parent
    meta = read_json(meta_path)
    fmt = _field(meta, "format", (str,), meta_path)
    if fmt != DATASET_FORMAT:
        raise InputError(
            meta_path, "", field="format", expected=repr(DATASET_FORMAT), got=repr(fmt)
        )
    splits = _field(meta, "splits", (dict,), meta_path)
    out: dict[str, list[Path]] = {}
    for name, entries in splits.items():
        if not isinstance(entries, list):
            raise InputError(
                meta_path,
                "",
                field=f"splits.{name}",
                expected="a list of clip paths",
                got=type(entries).__name__,
            )
        clips = []
        for i, rel in enumerate(entries):
            if not isinstance(rel, str):
                raise InputError(
                    meta_path,
                    "",
                    field=f"splits.{name}[{i}]",
                    expected="a relative path",
                    got=repr(rel),
                )
            clip_dir = root / rel
            if not (clip_dir / "clip.json").is_file():
                raise InputError(
                    meta_path,
                    f"clip folder {clip_dir} has no clip.json",
                    field=f"splits.{name}[{i}]",
                )
            clips.append(clip_dir)
        out[name] = clips
    return out


def split_paths(dataset_dir: str | Path, split: str) -> list[Path]:
    """Clip folders of one split of a dataset written by `eventad simulate --dataset`."""
    splits = read_dataset(dataset_dir)
    if split not in splits:
        raise InputError(
            dataset_dir,
            "no such split",
            field="split",
            expected=" or ".join(sorted(splits)) or "a split",
            got=repr(split),
        )
    paths = [Path(p) for p in splits[split]]
    if not paths:
        raise InputError(dataset_dir, f"split {split!r} has no clips", field="split")
    return paths


def read_rgb(path: str | Path, width: int, height: int) -> np.ndarray:
    """An image file as RGB uint8 [height, width, 3]; InputError if unreadable or another size."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "not a readable image")
    if img.shape[:2] != (height, width):
        raise InputError(
            path,
            "",
            field="size",
            expected=f"{width}x{height}",
            got=f"{img.shape[1]}x{img.shape[0]}",
        )
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def risky_labels(ground_truth: dict, track_ids, t_us) -> np.ndarray:
    """1 where the track is one of ``risky_track_ids`` and ``t_us`` lies in [anomaly_start_us,
    anomaly_end_us) of ``ground_truth``; ``t_us`` one time for all ids or one per id; int64 [N]."""
    ids = np.asarray(track_ids, dtype=np.int64).reshape(-1)
    t = np.broadcast_to(np.asarray(t_us, dtype=np.int64), ids.shape)
    gt = ground_truth
    if gt["anomaly_start_us"] is None or not gt["risky_track_ids"]:
        return np.zeros(ids.shape, dtype=np.int64)
    risky = np.isin(ids, np.asarray(gt["risky_track_ids"], dtype=np.int64))
    inside = (t >= gt["anomaly_start_us"]) & (t < gt["anomaly_end_us"])
    return (risky & inside).astype(np.int64)
