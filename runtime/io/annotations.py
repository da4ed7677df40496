"""Per-clip boxes and anomaly ground truth: one type, `ClipAnnotation`, and its readers.

`ClipAnnotation` holds the frame times [T] (int64 us), every box of the clip as a BOX_DTYPE
row (frame i4, t i8 us, track_id i4, x, y, w, h f4 pixels with (x, y) the top-left corner,
class_id i2, -1 = unknown), the risky track ids, the anomaly window [start, end) in us and the
accident time. Object label (metrics, training): a box is positive when its track is risky and
its t lies in the anomaly window.

Readers (docs/readers.md has the exact layouts):
- `annotation_from_clip_dir` - our simulated clip (clip.json + tracks.npy + images/timestamps.txt);
- `annotation_from_dsec_tracks` / `annotation_from_eventad_dir` - DSEC ``tracks.npy``;
- `annotation_from_rol` - ROL per-clip ``.npz`` with detections [T, 30, 6];
- `annotation_from_dota` - DoTA per-video objects json + metadata json.
Arrays are loaded with ``allow_pickle=False``; every failure is an InputError.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.jsonfile import read_json
from eventad.runtime.io.readers.npz import LOAD_ERRORS, load_npy

BOX_DTYPE = np.dtype(
    [
        ("frame", "<i4"),
        ("t", "<i8"),
        ("track_id", "<i4"),
        ("x", "<f4"),
        ("y", "<f4"),
        ("w", "<f4"),
        ("h", "<f4"),
        ("class_id", "<i2"),
    ]
)
DSEC_TRACKS_FIELDS = ("t", "x", "y", "w", "h", "class_id", "class_confidence", "track_id")
ROL_FPS, ROL_WIDTH, ROL_HEIGHT = 20.0, 1080, 720
DOTA_FPS, DOTA_WIDTH, DOTA_HEIGHT = 10.0, 1280, 720
# DoTA object categories -> class ids (used when an object has no integer "category ID")
DOTA_CATEGORIES = (
    "person",
    "car",
    "truck",
    "bus",
    "motorcycle",
    "bicycle",
    "rider",
    "train",
    "traffic light",
    "traffic sign",
    "other",
)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class ClipAnnotation:
    """Boxes and anomaly ground truth of one clip (see the module docstring).

    ``fps`` frames/s, ``width``/``height`` pixels of the box coordinates, ``frame_times_us``
    [T] int64 strictly increasing, ``boxes`` BOX_DTYPE sorted by frame (stable),
    ``anomaly_window_us`` (start inclusive, end exclusive) or None, ``accident_us`` or None.
    """

    fps: float
    width: int
    height: int
    frame_times_us: np.ndarray
    boxes: np.ndarray
    risky_track_ids: tuple[int, ...] = ()
    anomaly_window_us: tuple[int, int] | None = None
    accident_us: int | None = None
    source: str = field(default="<annotation>", compare=False)

    def __post_init__(self) -> None:
        src = self.source
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise InputError(src, "", field="fps", expected="> 0", got=self.fps)
        for name in ("width", "height"):
            v = getattr(self, name)
            if not (isinstance(v, int | np.integer) and v > 0):
                raise InputError(src, "", field=name, expected="a positive integer", got=v)
        ft = np.asarray(self.frame_times_us)
        if ft.ndim != 1 or ft.dtype.kind not in "iu":
            raise InputError(
                src,
                "",
                field="frame_times_us",
                expected="[T] integers",
                got=f"dtype {ft.dtype}, shape {ft.shape}",
            )
        ft = ft.astype(np.int64)
        if ft.size > 1 and int(np.diff(ft).min()) <= 0:
            raise InputError(src, "", field="frame_times_us", expected="strictly increasing")
        b = np.asarray(self.boxes)
        if b.dtype != BOX_DTYPE or b.ndim != 1:
            raise InputError(src, "", field="boxes", expected=f"[N] {BOX_DTYPE}", got=b.dtype)
        if b.size:
            fr = b["frame"]
            if int(fr.min()) < 0 or int(fr.max()) >= len(ft):
                raise InputError(
                    src,
                    "",
                    field="boxes.frame",
                    expected=f"0..{len(ft) - 1}",
                    got=f"{int(fr.min())}..{int(fr.max())}",
                )
            coords = np.stack([b["x"], b["y"], b["w"], b["h"]])
            if not np.isfinite(coords).all():
                raise InputError(src, "", field="boxes", expected="finite x, y, w, h")
            b = b[np.argsort(fr, kind="stable")]
        win = self.anomaly_window_us
        if win is not None:
            win = (int(win[0]), int(win[1]))
            if win[1] < win[0]:
                raise InputError(
                    src, "", field="anomaly_window_us", expected="start <= end", got=win
                )
        object.__setattr__(self, "frame_times_us", _frozen(ft))
        object.__setattr__(self, "boxes", _frozen(b))
        object.__setattr__(
            self, "risky_track_ids", tuple(sorted({int(i) for i in self.risky_track_ids}))
        )
        object.__setattr__(self, "anomaly_window_us", win)
        object.__setattr__(
            self, "accident_us", None if self.accident_us is None else int(self.accident_us)
        )
        object.__setattr__(self, "fps", float(self.fps))

    @property
    def n_frames(self) -> int:
        return len(self.frame_times_us)

    def boxes_at_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(track_ids [N] int32, boxes [N, 4] float32 as x, y, w, h) of frame ``i``."""
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame {i} outside 0..{self.n_frames - 1}")
        fr = self.boxes["frame"]
        a, b = np.searchsorted(fr, i, "left"), np.searchsorted(fr, i, "right")
        rows = self.boxes[a:b]
        xywh = np.stack([rows["x"], rows["y"], rows["w"], rows["h"]], axis=1).astype(np.float32)
        return rows["track_id"].astype(np.int32), xywh.reshape(-1, 4)

    def object_labels(self) -> np.ndarray:
        """[N] int8 per box: 1 when its track is risky and start <= t < end, else 0."""
        if self.anomaly_window_us is None or not self.risky_track_ids:
            return np.zeros(len(self.boxes), dtype=np.int8)
        s, e = self.anomaly_window_us
        t = self.boxes["t"]
        risky = np.isin(self.boxes["track_id"], np.array(self.risky_track_ids, dtype=np.int64))
        return (risky & (t >= s) & (t < e)).astype(np.int8)

    def frame_labels(self) -> np.ndarray:
        """[T] int8 per frame: 1 when start <= frame time < end (DoTA-style frame labels)."""
        if self.anomaly_window_us is None:
            return np.zeros(self.n_frames, dtype=np.int8)
        s, e = self.anomaly_window_us
        ft = self.frame_times_us
        return ((ft >= s) & (ft < e)).astype(np.int8)


# -- helpers ------------------------------------------------------------------------------------
def make_boxes(frame, t, track_id, x, y, w, h, class_id) -> np.ndarray:
    """Pack columns into a BOX_DTYPE array."""
    frame = np.asarray(frame)
    out = np.empty(frame.shape[0], dtype=BOX_DTYPE)
    for name, col in (
        ("frame", frame),
        ("t", t),
        ("track_id", track_id),
        ("x", x),
        ("y", y),
        ("w", w),
        ("h", h),
        ("class_id", class_id),
    ):
        out[name] = col
    return out


def frame_times_from_fps(n_frames: int, fps: float, t0_us: int = 0) -> np.ndarray:
    """t_i = t0 + round(i * 1e6 / fps), [n_frames] int64."""
    return t0_us + np.round(np.arange(n_frames) * (1e6 / fps)).astype(np.int64)


def match_frames(t_us: np.ndarray, frame_times_us: np.ndarray, source: str | Path) -> np.ndarray:
    """Index of the nearest frame for each time; an error when one is more than half a frame
    interval (the smallest) away from every frame."""
    ft = np.asarray(frame_times_us, dtype=np.int64)
    t = np.asarray(t_us, dtype=np.int64)
    if t.size == 0:
        return np.zeros(0, dtype=np.int32)
    if ft.size == 0:
        raise InputError(
            source, "boxes but no frames", field="frame_times_us", expected="at least one frame"
        )
    i = np.clip(np.searchsorted(ft, t), 1, max(len(ft) - 1, 1))
    if len(ft) == 1:
        idx = np.zeros(len(t), dtype=np.int64)
        tol = 0
    else:
        left = ft[i - 1]
        right = ft[np.minimum(i, len(ft) - 1)]
        idx = np.where(np.abs(t - left) <= np.abs(right - t), i - 1, i)
        tol = int(np.diff(ft).min()) // 2
    dist = np.abs(t - ft[idx])
    bad = np.flatnonzero(dist > tol)
    if bad.size:
        k = int(bad[0])
        raise InputError(
            source,
            f"box {k} is at no frame time",
            field="t",
            expected=f"within {tol} us of a frame timestamp",
            got=int(t[k]),
        )
    return idx.astype(np.int32)


def _get(d: Any, key: str, source: Path, kind: type | tuple[type, ...], what: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise InputError(source, "missing key", field=key, expected=what)
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, kind):
        raise InputError(source, "", field=key, expected=what, got=repr(v)[:60])
    return v


# -- DSEC tracks / EventAD ----------------------------------------------------------------------
def read_dsec_tracks(path: str | Path) -> np.ndarray:
    """DSEC ``tracks.npy`` (structured: t, x, y, w, h, class_id, class_confidence, track_id)."""
    path = Path(path)
    arr = load_npy(path)
    names = arr.dtype.names or ()
    missing = [f for f in DSEC_TRACKS_FIELDS if f not in names]
    if arr.ndim != 1 or missing:
        raise InputError(
            path,
            "",
            field=missing[0] if missing else "tracks",
            expected="[N] structured array with fields " + ", ".join(DSEC_TRACKS_FIELDS),
            got=f"dtype {arr.dtype}, shape {arr.shape}",
        )
    for f in ("t", "class_id", "track_id"):
        if arr[f].dtype.kind not in "iu":
            raise InputError(path, "", field=f, expected="integers", got=arr[f].dtype)
    for f in ("x", "y", "w", "h"):
        if arr[f].dtype.kind not in "fiu":
            raise InputError(path, "", field=f, expected="numbers (pixels)", got=arr[f].dtype)
    if arr.size and (
        int(arr["t"].max()) > np.iinfo(np.int64).max
        or int(arr["track_id"].max()) > np.iinfo(np.int32).max
        or int(arr["class_id"].max()) > np.iinfo(np.int16).max
    ):
        raise InputError(
            path,
            "values out of range",
            field="t/track_id/class_id",
            expected="t < 2**63, track_id < 2**31, class_id < 2**15",
        )
    return arr


def annotation_from_dsec_tracks(
    tracks: str | Path | np.ndarray,
    frame_times_us: np.ndarray,
    *,
    width: int = 640,
    height: int = 480,
    fps: float | None = None,
    risky_track_ids: tuple[int, ...] = (),
    anomaly_window_us: tuple[int, int] | None = None,
    accident_us: int | None = None,
    source: str | Path | None = None,
) -> ClipAnnotation:
    """A ClipAnnotation from DSEC tracks; each box goes to the frame nearest its t.

    ``fps`` defaults to 1e6 / median frame interval."""
    if isinstance(tracks, str | Path):
        source = source or tracks
        tracks = read_dsec_tracks(tracks)
    src = str(source or "<tracks>")
    ft = np.asarray(frame_times_us, dtype=np.int64)
    if fps is None:
        if ft.size < 2:
            raise InputError(src, "cannot infer the frame rate from < 2 frames", field="fps")
        fps = 1e6 / float(np.median(np.diff(ft)))
    t = tracks["t"].astype(np.int64)
    frame = match_frames(t, ft, src)
    boxes = make_boxes(
        frame,
        t,
        tracks["track_id"],
        tracks["x"],
        tracks["y"],
        tracks["w"],
        tracks["h"],
        tracks["class_id"],
    )
    return ClipAnnotation(
        fps,
        width,
        height,
        ft,
        boxes,
        tuple(risky_track_ids),
        anomaly_window_us,
        accident_us,
        source=src,
    )


def annotation_from_eventad_dir(path: str | Path, **kw: Any) -> ClipAnnotation:
    """EventAD/DSEC per-video folder: images/timestamps.txt + object_detections/left/tracks.npy.

    The sensor size is taken from the first image unless ``width``/``height`` are given;
    other keywords go to `annotation_from_dsec_tracks`."""
    from eventad.runtime.io.frames import ImageFolderFrames, find_image_folder

    path = Path(path)
    frames = ImageFolderFrames(*find_image_folder(path))
    kw.setdefault("width", frames.width)
    kw.setdefault("height", frames.height)
    tracks = path / "object_detections" / "left" / "tracks.npy"
    return annotation_from_dsec_tracks(tracks, frames.timestamps_us, **kw)


# -- simulated clip -----------------------------------------------------------------------------
def annotation_from_clip_dir(path: str | Path) -> ClipAnnotation:
    """Our simulated clip (docs/data.md): clip.json + tracks.npy (+ images/timestamps.txt)."""
    from eventad.runtime.io.frames import read_timestamps

    path = Path(path)
    meta_path = path / "clip.json"
    meta = read_json(meta_path)
    fps = float(_get(meta, "fps", meta_path, (int, float), "frames per second"))
    sensor = _get(meta, "sensor", meta_path, dict, '{"width": W, "height": H}')
    width = _get(sensor, "width", meta_path, int, "an integer")
    height = _get(sensor, "height", meta_path, int, "an integer")
    n_frames = _get(meta, "n_frames", meta_path, int, "an integer")
    gt = _get(meta, "ground_truth", meta_path, dict, "an object")
    risky = _get(gt, "risky_track_ids", meta_path, list, "a list of track ids")
    if not all(isinstance(i, int) and not isinstance(i, bool) for i in risky):
        raise InputError(meta_path, "", field="risky_track_ids", expected="integers", got=risky)

    def opt_int(key: str) -> int | None:
        v = gt.get(key)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            raise InputError(
                meta_path,
                "",
                field=f"ground_truth.{key}",
                expected="an integer (us) or null",
                got=repr(v)[:40],
            )
        return v

    start, end = opt_int("anomaly_start_us"), opt_int("anomaly_end_us")
    if (start is None) != (end is None):
        raise InputError(meta_path, "give both or neither", field="anomaly_start_us/end_us")
    ts_path = path / "images" / "timestamps.txt"
    ft = read_timestamps(ts_path) if ts_path.is_file() else frame_times_from_fps(n_frames, fps)
    if len(ft) != n_frames:
        raise InputError(ts_path, "", field="lines", expected=f"n_frames = {n_frames}", got=len(ft))
    return annotation_from_dsec_tracks(
        path / "tracks.npy",
        ft,
        width=width,
        height=height,
        fps=fps,
        risky_track_ids=tuple(risky),
        anomaly_window_us=None if start is None else (start, end),
        accident_us=opt_int("accident_us"),
        source=path,
    )


# -- ROL --------------------------------------------------------------------------------------
def annotation_from_rol(
    path: str | Path,
    *,
    fps: float = ROL_FPS,
    width: int = ROL_WIDTH,
    height: int = ROL_HEIGHT,
    sixth_column: str = "class",
) -> ClipAnnotation:
    """ROL per-clip ``.npz``: ``det`` (or ``detection``) [T, 30, 6] rows
    (track_id, x1, y1, x2, y2, c) with track_id 0 = empty slot; optional ``toa`` (0-based
    accident frame; outside 0..T-1 = none) and ``risky_ids`` / ``risky_track_ids``.

    ``sixth_column``: "class" (c is the class id) or "risky" (c is 1 for the risky object:
    risky ids = tracks with c = 1, class unknown). The anomaly window is the whole clip when
    there is a risky track (ROL labels objects, not frames), else None.
    """
    path = Path(path)
    if sixth_column not in ("class", "risky"):
        raise ValueError("sixth_column must be 'class' or 'risky'")
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise InputError(path, "", expected="an .npz archive", got="a .npy array")
            key = "det" if "det" in z.files else "detection" if "detection" in z.files else None
            if key is None:
                raise InputError(
                    path,
                    "missing array",
                    field="det",
                    expected="'det' or 'detection' [T, 30, 6]",
                    got=z.files,
                )
            det = z[key]
            toa = z["toa"] if "toa" in z.files else None
            rkey = next((k for k in ("risky_ids", "risky_track_ids") if k in z.files), None)
            risky_arr = z[rkey] if rkey else None
    except InputError:
        raise
    except LOAD_ERRORS as exc:
        raise InputError(path, f"not a readable .npz file ({exc})") from None
    if det.ndim != 3 or det.shape[2] != 6 or det.dtype.kind not in "fiu":
        raise InputError(
            path,
            "",
            field="det",
            expected="numbers of shape [T, N, 6]",
            got=f"dtype {det.dtype}, shape {det.shape}",
        )
    det = det.astype(np.float64)
    if not np.isfinite(det).all():
        raise InputError(path, "", field="det", expected="finite numbers")
    T = det.shape[0]
    ft = frame_times_from_fps(T, fps)
    fr, slot = np.nonzero(det[:, :, 0] != 0)
    rows = det[fr, slot]
    tid = rows[:, 0]
    if np.any(tid != np.round(tid)) or np.any(np.abs(tid) > np.iinfo(np.int32).max):
        raise InputError(path, "", field="det[..., 0]", expected="integer track ids")
    c6 = rows[:, 5]
    x1, y1, x2, y2 = rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4]
    if sixth_column == "class":
        if np.any(c6 != np.round(c6)) or np.any(np.abs(c6) > np.iinfo(np.int16).max):
            raise InputError(path, "", field="det[..., 5]", expected="integer class ids")
        cls = c6.astype(np.int16)
        risky: set[int] = set()
    else:
        cls = np.full(len(rows), -1, dtype=np.int16)
        risky = {int(i) for i in tid[c6 == 1]}
    if risky_arr is not None:
        r = np.asarray(risky_arr).reshape(-1)
        if r.dtype.kind not in "iuf" or (r.size and np.any(r != np.round(r))):
            raise InputError(path, "", field=rkey, expected="integer track ids", got=r.dtype)
        risky |= {int(i) for i in r}
    accident = None
    if toa is not None:
        ta = np.asarray(toa).reshape(-1)
        if ta.size < 1 or ta.dtype.kind not in "iuf" or not np.isfinite(ta[0]):
            raise InputError(path, "", field="toa", expected="a frame index", got=ta[:3])
        k = int(ta[0])
        if 0 <= k < T:
            accident = int(ft[k])
    window = None
    if risky and T:
        window = (int(ft[0]), int(ft[-1]) + round(1e6 / fps))
    boxes = make_boxes(fr, ft[fr], tid.astype(np.int32), x1, y1, x2 - x1, y2 - y1, cls)
    return ClipAnnotation(
        fps, width, height, ft, boxes, tuple(sorted(risky)), window, accident, source=str(path)
    )


# -- DoTA -------------------------------------------------------------------------------------
def _dota_class(obj: dict, source: Path) -> int:
    cid = obj.get("category ID")
    if isinstance(cid, int) and not isinstance(cid, bool) and abs(cid) < 2**15:
        return cid
    name = obj.get("category")
    if isinstance(name, str) and name.lower() in DOTA_CATEGORIES:
        return DOTA_CATEGORIES.index(name.lower())
    return -1


def annotation_from_dota(
    objects_json: str | Path,
    metadata_json: str | Path | None = None,
    *,
    video: str | None = None,
    fps: float = DOTA_FPS,
    width: int = DOTA_WIDTH,
    height: int = DOTA_HEIGHT,
) -> ClipAnnotation:
    """DoTA: a per-video objects json ({"num_frames", "labels": [{"frame_id", "objects":
    [{"obj_track_id", "bbox": [x1, y1, x2, y2], "category"}]}]}) and the metadata json
    ({video: {"anomaly_start", "anomaly_end", "num_frames", ...}}; frame indices, 0-based, end
    exclusive). Without ``metadata_json`` the anomaly keys are read from the objects json.

    ``video`` (default: the objects json's "video_name", else its file stem) picks the metadata
    entry. Risky tracks: every track with a box inside the anomaly window (DoTA annotates only
    the objects taking part in the anomaly); accident_us = the anomaly start time.
    """
    obj_path = Path(objects_json)
    doc = read_json(obj_path, want_object=False)
    if not isinstance(doc, dict):
        raise InputError(obj_path, "", expected="a JSON object", got=type(doc).__name__)
    labels = _get(doc, "labels", obj_path, list, "a list of per-frame entries")
    name = (
        video
        or (doc.get("video_name") if isinstance(doc.get("video_name"), str) else None)
        or obj_path.stem
    )
    if metadata_json is not None:
        meta_path = Path(metadata_json)
        meta_doc = read_json(meta_path)
        meta = _get(meta_doc, name, meta_path, dict, f"an entry for video '{name}'")
    else:
        meta_path, meta = obj_path, doc
    n_frames = _get(meta, "num_frames", meta_path, int, "an integer")
    if not 1 <= n_frames <= 10**7:
        raise InputError(meta_path, "", field="num_frames", expected="1..10^7", got=n_frames)
    a_start = _get(meta, "anomaly_start", meta_path, int, "a frame index")
    a_end = _get(meta, "anomaly_end", meta_path, int, "a frame index (exclusive)")
    if not 0 <= a_start <= a_end <= n_frames:
        raise InputError(
            meta_path,
            "",
            field="anomaly_start/anomaly_end",
            expected=f"0 <= start <= end <= num_frames = {n_frames}",
            got=(a_start, a_end),
        )
    ft = frame_times_from_fps(n_frames, fps)
    cols: list[tuple[int, int, float, float, float, float, int]] = []
    for pos, entry in enumerate(labels):
        if not isinstance(entry, dict):
            raise InputError(obj_path, "", field=f"labels[{pos}]", expected="an object")
        fid = entry.get("frame_id", pos)
        if isinstance(fid, bool) or not isinstance(fid, int) or not 0 <= fid < n_frames:
            raise InputError(
                obj_path,
                "",
                field=f"labels[{pos}].frame_id",
                expected=f"0..{n_frames - 1}",
                got=repr(fid)[:40],
            )
        objs = entry.get("objects", [])
        if not isinstance(objs, list):
            raise InputError(obj_path, "", field=f"labels[{pos}].objects", expected="a list")
        for j, o in enumerate(objs):
            where = f"labels[{pos}].objects[{j}]"
            tid = _get(o, "obj_track_id", obj_path, int, f"{where}: an integer track id")
            bbox = _get(o, "bbox", obj_path, list, f"{where}: [x1, y1, x2, y2]")
            if len(bbox) != 4 or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)
                for v in bbox
            ):
                raise InputError(
                    obj_path,
                    "",
                    field=f"{where}.bbox",
                    expected="4 finite numbers",
                    got=repr(bbox)[:60],
                )
            if abs(tid) > np.iinfo(np.int32).max:
                raise InputError(
                    obj_path,
                    "",
                    field=f"{where}.obj_track_id",
                    expected="a 32-bit integer",
                    got=tid,
                )
            x1, y1, x2, y2 = (float(v) for v in bbox)
            cols.append((fid, tid, x1, y1, x2 - x1, y2 - y1, _dota_class(o, obj_path)))
    arr = np.array(cols, dtype=np.float64).reshape(-1, 7)
    frame = arr[:, 0].astype(np.int32)
    boxes = make_boxes(
        frame, ft[frame], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4], arr[:, 5], arr[:, 6]
    )
    period = round(1e6 / fps)
    t_start = int(ft[a_start]) if a_start < n_frames else int(ft[-1]) + period
    t_end = int(ft[a_end]) if a_end < n_frames else int(ft[-1]) + period
    window = (t_start, t_end) if a_end > a_start else None
    in_win = (boxes["frame"] >= a_start) & (boxes["frame"] < a_end)
    risky = tuple(sorted({int(i) for i in boxes["track_id"][in_win]}))
    accident = t_start if window else None
    return ClipAnnotation(
        fps, width, height, ft, boxes, risky, window, accident, source=str(obj_path)
    )
