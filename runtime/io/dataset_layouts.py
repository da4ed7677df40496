"""Dataset folders that `eventad eval --data DIR` reads in place: ours, DoTA and ROL.

`detect_layout(DIR)`: ``"eventad"`` when DIR holds ``dataset.json`` (docs/data.md);
``"dota"`` when it holds ``annotations/`` and a ``metadata_*.json`` or ``*_split.txt`` (the
layout the DoTA release unpacks to); ``"rol"`` when it holds ``annotations/*.npz`` (or
``annotations/<split>/*.npz``). `split_items(DIR, split)` lists a split's clips, in the split
file's order, as (name, item): a clip folder for ours, a `VideoRef` for DoTA / ROL, whose
``load()`` gives a clip with the interface `eventad.runtime.eval.evaluate` needs.

DoTA (``fps`` 10, annotations at 1280x720)::

    DIR/annotations/<video>.json          objects json (`annotation_from_dota`)
    DIR/metadata_<split>.json             anomaly_start / anomaly_end / num_frames per video
    DIR/<split>_split.txt                 one video name per line (train, val)
    DIR/frames/<video>/images/*.jpg       RGB frames (or frames/<video>/*.jpg)
    DIR/events/<video>.npz | .h5          events of those frames (see below)

``--split test`` on DoTA reads ``val`` when there is no test split (DoTA's evaluation split).

ROL (``fps`` 20, annotations at 1080x720)::

    DIR/annotations/<clip>.npz            det [T, 30, 6] (+ toa, risky_ids; `annotation_from_rol`)
    DIR/<split>.txt or <split>_split.txt  one clip name per line; without it every npz of
                                          annotations/<split>/ (sorted) is the split
    DIR/frames/<clip>/*.jpg | *.png       RGB frames
    DIR/events/<clip>.npz | .h5           events of those frames

Events: DoTA and ROL are RGB datasets; EventAD simulates their events with v2e. The events of
each video are made once with our emulator, ``eventad v2e DIR/frames/<video>[/images] --fps F
--out DIR/events/<video>.npz`` (docs/simulator.md), and read here with the event readers (any
format `open_events` knows). A missing events file is an InputError naming that command.

Size: the frames (and so the events) must be at the bundle's sensor size; boxes are given at
the dataset's annotation size and are scaled to the frames' size, x' = x * W_frame / W_ann
(likewise y, w, h), computed in float64, stored float32. numpy + OpenCV only.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.io.clip_folders import read_rgb, risky_labels, split_paths

LAYOUTS = ("eventad", "dota", "rol")
EVENT_SUFFIXES = (".npz", ".h5", ".hdf5", ".npy", ".dat", ".aedat4", ".txt")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def detect_layout(root: str | Path) -> str:
    """ "eventad", "dota" or "rol" (module docstring); InputError for anything else."""
    root = Path(root)
    if root.is_file() and root.name == "dataset.json" or (root / "dataset.json").is_file():
        return "eventad"
    ann = root / "annotations"
    if ann.is_dir():
        if any(root.glob("metadata_*.json")) or any(ann.glob("*.json")):
            return "dota"
        if any(ann.glob("*.npz")) or any(ann.glob("*/*.npz")):
            return "rol"
    if not root.exists():
        raise InputError(root, "no such dataset folder", field="--data")
    raise InputError(
        root,
        "not a dataset folder",
        field="--data",
        expected="dataset.json (eventad simulate --dataset), a DoTA folder (annotations/*.json "
        "+ metadata_<split>.json) or a ROL folder (annotations/*.npz)",
    )


@dataclass(frozen=True)
class VideoRef:
    """One DoTA / ROL video: where its annotation, frames and events are (picklable: Ray
    ships refs, workers read the files)."""

    layout: str
    name: str
    root: str
    annotation: str
    frames: str
    events: str | None
    metadata: str | None = None

    def load(self, *, sort_events: bool = False) -> AnnotatedClip:
        """The video as a clip; ``sort_events`` sorts its events stably by t when read."""
        from eventad.runtime.io import annotations as A

        if self.layout == "dota":
            ann = A.annotation_from_dota(self.annotation, self.metadata, video=self.name)
        else:
            ann = A.annotation_from_rol(self.annotation)
        return AnnotatedClip(self, ann, sort_events=sort_events)


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _frames_dir(root: Path, name: str) -> Path:
    for d in (root / "frames" / name / "images", root / "frames" / name):
        if d.is_dir() and _image_files(d):
            return d
    return root / "frames" / name


def _events_file(root: Path, name: str) -> Path | None:
    return next(
        (
            root / "events" / f"{name}{s}"
            for s in EVENT_SUFFIXES
            if (root / "events" / f"{name}{s}").is_file()
        ),
        None,
    )


class AnnotatedClip:
    """A DoTA / ROL video as a clip: frames from its image folder, events from its events
    file, boxes and ground truth from its annotation (scaled to the frame size)."""

    def __init__(self, ref: VideoRef, ann: Any, *, sort_events: bool = False) -> None:
        import cv2

        self.ref, self.ann = ref, ann
        self.sort_events = sort_events
        self.path = Path(ref.frames)
        self.frame_paths = _image_files(self.path) if self.path.is_dir() else []
        if not self.frame_paths:
            raise InputError(self.path, "no frames", field="frames", expected="*.jpg or *.png")
        if len(self.frame_paths) != ann.n_frames:
            raise InputError(
                self.path,
                "frame count differs from the annotation",
                field="frames",
                expected=f"{ann.n_frames} images ({ref.annotation})",
                got=len(self.frame_paths),
            )
        first = cv2.imread(str(self.frame_paths[0]), cv2.IMREAD_COLOR)
        if first is None:
            raise InputError(self.frame_paths[0], "not a readable image")
        self.height, self.width = (int(v) for v in first.shape[:2])
        self.fps = float(ann.fps)
        self.frame_times_us = np.asarray(ann.frame_times_us, dtype=np.int64)
        self.sx = self.width / ann.width
        self.sy = self.height / ann.height
        win = ann.anomaly_window_us
        self.ground_truth = {
            "risky_track_ids": [int(i) for i in ann.risky_track_ids],
            "anomaly_start_us": None if win is None else int(win[0]),
            "anomaly_end_us": None if win is None else int(win[1]),
            "accident_us": ann.accident_us,
        }

    @property
    def n_frames(self) -> int:
        return len(self.frame_paths)

    @cached_property
    def events(self) -> np.ndarray:
        """EVENT_DTYPE [N] of the events file (read once, on first use)."""
        if self.ref.events is None:
            root = Path(self.ref.root)
            raise InputError(
                root / "events" / f"{self.ref.name}.npz",
                "no events for this video (DoTA / ROL are RGB datasets)",
                field="events",
                expected=f"the v2e events: eventad v2e {self.path} --fps {self.fps:g} --out "
                f"{root / 'events' / (self.ref.name + '.npz')}",
            )
        from eventad.runtime.io.readers import open_events

        src = open_events(self.ref.events, self.width, self.height)
        return src.read_all(sort_events=self.sort_events)

    def frame(self, i: int) -> np.ndarray:
        """Frame ``i`` as RGB uint8 [H, W, 3]."""
        return read_rgb(self.frame_paths[i], self.width, self.height)

    def boxes_at_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(track ids int64 [N], boxes float32 [N, 4] x, y, w, h at the frame size)."""
        ids, b = self.ann.boxes_at_frame(i)
        scale = np.array([self.sx, self.sy, self.sx, self.sy], dtype=np.float64)
        return ids.astype(np.int64), (b.astype(np.float64) * scale).astype(np.float32)

    def object_labels(self, track_ids, t_us) -> np.ndarray:
        """1 where the track is risky and t lies in the anomaly window (int64 [N])."""
        return risky_labels(self.ground_truth, track_ids, t_us)


def _read_names(path: Path) -> list[str]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read the split file ({exc})") from None
    names = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    return [Path(n).stem if n.endswith((".json", ".npz")) else n for n in names]


def _split_file(root: Path, split: str, layout: str) -> tuple[str, Path | None]:
    """(split actually read, its split file or None)."""
    for s in (split, "val") if layout == "dota" and split == "test" else (split,):
        for f in (root / f"{s}_split.txt", root / f"{s}.txt"):
            if f.is_file():
                return s, f
    return split, None


def _available(root: Path) -> str:
    found = sorted({p.name.removesuffix(".txt").removesuffix("_split") for p in root.glob("*.txt")})
    return ", ".join(found) or "none"


def split_items(root: str | Path, split: str) -> list[tuple[str, Any]]:
    """The clips of ``split`` of a dataset folder as (name, item), in the split's order:
    item = clip folder (ours) or `VideoRef` (DoTA, ROL)."""
    root = Path(root)
    layout = detect_layout(root)
    if layout == "eventad":
        return [(Path(p).name, p) for p in split_paths(root, split)]
    used, split_file = _split_file(root, split, layout)
    ann_dir = root / "annotations"
    if split_file is not None:
        names = _read_names(split_file)
    elif layout == "rol" and (ann_dir / split).is_dir():
        names = [p.stem for p in sorted((ann_dir / split).glob("*.npz"))]
    else:
        raise InputError(
            root,
            "no split file",
            field="split",
            expected=f"{split}_split.txt or {split}.txt (splits here: {_available(root)})",
            got=repr(split),
        )
    if not names:
        raise InputError(split_file or root, f"split {used!r} has no clips", field="split")
    meta = root / f"metadata_{used}.json"
    items = []
    for name in names:
        if layout == "dota":
            ann = ann_dir / f"{name}.json"
        else:
            ann = next(
                (
                    p
                    for p in (ann_dir / f"{name}.npz", ann_dir / used / f"{name}.npz")
                    if p.is_file()
                ),
                ann_dir / f"{name}.npz",
            )
        if not ann.is_file():
            raise InputError(
                split_file or root, f"no annotation {ann} for clip {name!r}", field="split"
            )
        ev = _events_file(root, name)
        items.append(
            (
                name,
                VideoRef(
                    layout,
                    name,
                    str(root),
                    str(ann),
                    str(_frames_dir(root, name)),
                    None if ev is None else str(ev),
                    str(meta) if layout == "dota" and meta.is_file() else None,
                ),
            )
        )
    return items
