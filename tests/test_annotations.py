"""Clip annotations: the ClipAnnotation type and its readers (simulated clip, DSEC tracks,
EventAD folder, ROL, DoTA), each against files written by hand, plus fuzzing."""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from eventad.runtime.core.errors import InputError
from eventad.runtime.io.annotations import (
    BOX_DTYPE,
    ClipAnnotation,
    annotation_from_clip_dir,
    annotation_from_dota,
    annotation_from_dsec_tracks,
    annotation_from_eventad_dir,
    annotation_from_rol,
    make_boxes,
    read_dsec_tracks,
)
from tests.tolerance import EPS32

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
FUZZ = settings(
    max_examples=int(os.environ.get("EVENTAD_FUZZ_EXAMPLES", "50")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def tracks_by_hand(frame_times, per_frame=3, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = []
    for t in frame_times:
        for k in range(per_frame):
            rows.append((t, *rng.uniform(0, 100, 4), k % 2, 0.9, k + 1))
    return np.array(rows, dtype=TRACKS_DTYPE)


def write_clip(
    d: Path, *, fps=20.0, n=10, risky=(2,), start=150_000, end=300_000, accident=250_000
) -> np.ndarray:
    times = (np.arange(n) * 50_000 + 1_000).astype(np.int64)
    (d / "images").mkdir(parents=True)
    (d / "images" / "timestamps.txt").write_text("".join(f"{t}\n" for t in times))
    tracks = tracks_by_hand(times)
    np.save(d / "tracks.npy", tracks)
    gt = {
        "risky_track_ids": list(risky),
        "anomaly_start_us": start,
        "anomaly_end_us": end,
        "accident_us": accident,
    }
    (d / "clip.json").write_text(
        json.dumps(
            {
                "format": "eventad-clip",
                "format_version": 1,
                "fps": fps,
                "n_frames": n,
                "sensor": {"width": 320, "height": 240},
                "ground_truth": gt,
            }
        )
    )
    return tracks


# -- the type ---------------------------------------------------------------------------------
def test_clip_annotation_labels_and_frames():
    ft = np.array([0, 100, 200, 300], np.int64)
    boxes = make_boxes(
        [2, 0, 1, 1, 3],
        [200, 0, 100, 100, 300],
        [7, 7, 7, 8, 7],
        [1, 2, 3, 4, 5],
        [0] * 5,
        [10] * 5,
        [10] * 5,
        [0] * 5,
    )
    ann = ClipAnnotation(10.0, 64, 48, ft, boxes, (7,), (100, 300), 250)
    assert list(ann.boxes["frame"]) == [0, 1, 1, 2, 3]  # sorted by frame, stable
    ids, xywh = ann.boxes_at_frame(1)
    np.testing.assert_array_equal(ids, [7, 8])
    np.testing.assert_array_equal(xywh[:, 0], [3, 4])
    assert xywh.shape == (2, 4) and xywh.dtype == np.float32
    ids, xywh = ann.boxes_at_frame(3)
    assert list(ids) == [7]
    # labels: risky track 7, t in [100, 300): frames 1 and 2 only (start in, end out)
    np.testing.assert_array_equal(ann.object_labels(), [0, 1, 0, 1, 0])
    np.testing.assert_array_equal(ann.frame_labels(), [0, 1, 1, 0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        ann.fps = 5.0
    with pytest.raises(ValueError):
        ann.boxes["x"][0] = 99.0  # arrays are read-only
    empty = ClipAnnotation(10.0, 64, 48, ft, np.zeros(0, BOX_DTYPE))
    assert empty.boxes_at_frame(0)[1].shape == (0, 4)
    assert len(empty.object_labels()) == 0


@pytest.mark.parametrize(
    "bad",
    [
        dict(fps=0.0),
        dict(width=0),
        dict(frame_times_us=np.array([0, 0])),
        dict(boxes="frame out of range"),
        dict(anomaly_window_us=(5, 1)),
    ],
)
def test_clip_annotation_rejects_bad_values(bad):
    kw = dict(
        fps=10.0, width=4, height=4, frame_times_us=np.array([0, 10]), boxes=np.zeros(0, BOX_DTYPE)
    )
    if "boxes" in bad:
        b = np.zeros(1, BOX_DTYPE)
        b["frame"] = 5
        bad = {"boxes": b}
    kw.update(bad)
    with pytest.raises(InputError):
        ClipAnnotation(**kw)


# -- simulated clip / DSEC / EventAD ------------------------------------------------------------
def test_clip_dir(tmp_path):
    tracks = write_clip(tmp_path)
    ann = annotation_from_clip_dir(tmp_path)
    assert (ann.width, ann.height, ann.fps, ann.n_frames) == (320, 240, 20.0, 10)
    assert ann.risky_track_ids == (2,) and ann.accident_us == 250_000
    assert ann.anomaly_window_us == (150_000, 300_000)
    t = tracks["t"].astype(np.int64)
    expected = (tracks["track_id"] == 2) & (t >= 150_000) & (t < 300_000)
    np.testing.assert_array_equal(ann.object_labels(), expected.astype(np.int8))
    ids, xywh = ann.boxes_at_frame(4)
    rows = tracks[t == 4 * 50_000 + 1_000]
    np.testing.assert_array_equal(ids, rows["track_id"])
    np.testing.assert_allclose(xywh, np.stack([rows["x"], rows["y"], rows["w"], rows["h"]], 1))


def test_clip_dir_without_timestamps_and_normal_clip(tmp_path):
    write_clip(tmp_path, risky=(), start=None, end=None, accident=None)
    (tmp_path / "images" / "timestamps.txt").unlink()
    tracks = tracks_by_hand(np.arange(10) * 50_000)
    np.save(tmp_path / "tracks.npy", tracks)
    ann = annotation_from_clip_dir(tmp_path)
    np.testing.assert_array_equal(ann.frame_times_us, np.arange(10) * 50_000)
    assert ann.anomaly_window_us is None and ann.accident_us is None
    assert ann.object_labels().sum() == 0


def test_dsec_tracks_frame_matching(tmp_path):
    ft = np.array([0, 50_000, 100_000], np.int64)
    tracks = tracks_by_hand(ft)
    tracks["t"][1] += 20_000  # still nearest to frame 0 within half a frame
    np.save(tmp_path / "tracks.npy", tracks)
    ann = annotation_from_dsec_tracks(tmp_path / "tracks.npy", ft)
    assert ann.fps == pytest.approx(20.0) and (ann.width, ann.height) == (640, 480)
    assert list(ann.boxes["frame"]) == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    tracks["t"][4] = 180_000  # 80 ms after the last frame
    np.save(tmp_path / "bad.npy", tracks)
    with pytest.raises(InputError, match="no frame time"):
        annotation_from_dsec_tracks(tmp_path / "bad.npy", ft)
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError):
        read_dsec_tracks(tmp_path / "obj.npy")
    np.save(tmp_path / "plain.npy", np.zeros((3, 8)))
    with pytest.raises(InputError, match="class_id|t"):
        read_dsec_tracks(tmp_path / "plain.npy")


def test_eventad_dir(tmp_path):
    times = np.array([10, 50_010, 100_010], np.int64)
    img_dir = tmp_path / "images" / "left" / "distorted"
    img_dir.mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(img_dir / f"{i:06d}.png"), np.zeros((12, 16, 3), np.uint8))
    (tmp_path / "images" / "timestamps.txt").write_text("\n".join(map(str, times)) + "\n")
    (tmp_path / "object_detections" / "left").mkdir(parents=True)
    np.save(tmp_path / "object_detections" / "left" / "tracks.npy", tracks_by_hand(times))
    ann = annotation_from_eventad_dir(tmp_path)
    assert (ann.width, ann.height, ann.n_frames) == (16, 12, 3)
    assert ann.risky_track_ids == () and ann.object_labels().sum() == 0


# -- ROL ------------------------------------------------------------------------------------
def rol_det(T=100, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    det = np.zeros((T, 30, 6), np.float32)
    for f in range(T):
        for slot, tid in enumerate((3, 5, 9)[: 1 + f % 3]):
            x1, y1 = rng.uniform(0, 900), rng.uniform(0, 600)
            det[f, slot] = (tid, x1, y1, x1 + 40, y1 + 30, tid % 2)
    return det


def test_rol(tmp_path):
    det = rol_det()
    np.savez(tmp_path / "000001.npz", det=det, toa=np.array([90]), risky_ids=np.array([5]))
    ann = annotation_from_rol(tmp_path / "000001.npz")
    assert (ann.fps, ann.width, ann.height, ann.n_frames) == (20.0, 1080, 720, 100)
    assert ann.accident_us == 90 * 50_000 and ann.risky_track_ids == (5,)
    assert ann.anomaly_window_us == (0, 100 * 50_000)
    n_expected = sum(1 + f % 3 for f in range(100))
    assert len(ann.boxes) == n_expected
    ids, xywh = ann.boxes_at_frame(2)
    np.testing.assert_array_equal(ids, [3, 5, 9])
    # float32 corners < 1080 px: x1 + 40 and the difference each round by <= eps32 / 2 x 1080
    np.testing.assert_allclose(xywh[:, 2:], [[40, 30]] * 3, rtol=0, atol=4 * EPS32 * 1080)
    np.testing.assert_allclose(xywh[:, 0], det[2, :3, 1])
    np.testing.assert_array_equal(ann.object_labels(), (ann.boxes["track_id"] == 5).astype(int))
    assert set(ann.boxes["class_id"]) == {1}  # 3, 5, 9 are odd


def test_rol_sixth_column_risky_and_negative_clip(tmp_path):
    det = rol_det(T=20)
    det[:, :, 5] = 0
    det[det[:, :, 0] == 9, 5] = 1
    np.savez(tmp_path / "a.npz", detection=det, toa=np.array([200]))
    ann = annotation_from_rol(tmp_path / "a.npz", sixth_column="risky")
    assert ann.risky_track_ids == (9,) and ann.accident_us is None
    assert (ann.boxes["class_id"] == -1).all()
    det[:, :, 5] = 0
    np.savez(tmp_path / "b.npz", det=det)
    neg = annotation_from_rol(tmp_path / "b.npz", sixth_column="risky")
    assert neg.risky_track_ids == () and neg.anomaly_window_us is None
    np.savez(tmp_path / "c.npz", det=det[:, :, :5])
    with pytest.raises(InputError, match="det"):
        annotation_from_rol(tmp_path / "c.npz")


# -- DoTA -----------------------------------------------------------------------------------
def write_dota(d: Path, n=30, start=10, end=20) -> tuple[Path, Path]:
    labels = []
    for f in range(n):
        objs = [{"obj_track_id": 1, "bbox": [10 + f, 20, 60 + f, 80], "category": "car"}]
        if start <= f < end + 3:
            objs.append(
                {
                    "obj_track_id": 4,
                    "bbox": [100, 100, 150, 130],
                    "category": "person",
                    "category ID": 7,
                    "trunc": False,
                }
            )
        labels.append({"frame_id": f, "image_path": f"images/{f:06d}.jpg", "objects": objs})
    obj = d / "abc_001.json"
    obj.write_text(json.dumps({"video_name": "abc_001", "num_frames": n, "labels": labels}))
    meta = d / "metadata_val.json"
    meta.write_text(
        json.dumps(
            {
                "abc_001": {
                    "video_start": 100,
                    "video_end": 100 + n - 1,
                    "anomaly_start": start,
                    "anomaly_end": end,
                    "anomaly_class": "pedestrian",
                    "num_frames": n,
                    "subset": "val",
                }
            }
        )
    )
    return obj, meta


def test_dota(tmp_path):
    obj, meta = write_dota(tmp_path)
    ann = annotation_from_dota(obj, meta)
    assert (ann.fps, ann.width, ann.height, ann.n_frames) == (10.0, 1280, 720, 30)
    assert ann.anomaly_window_us == (1_000_000, 2_000_000) and ann.accident_us == 1_000_000
    assert ann.risky_track_ids == (1, 4)  # tracks with a box in [start, end)
    fl = ann.frame_labels()
    assert fl.sum() == 10 and fl[10] == 1 and fl[19] == 1 and fl[20] == 0
    ids, xywh = ann.boxes_at_frame(12)
    np.testing.assert_array_equal(ids, [1, 4])
    np.testing.assert_allclose(xywh[0], [22, 20, 50, 60])
    assert list(ann.boxes["class_id"][ann.boxes["track_id"] == 4][:1]) == [7]
    assert ann.boxes["class_id"][0] == 1  # "car" by name
    lab = ann.object_labels()
    inwin = (ann.boxes["frame"] >= 10) & (ann.boxes["frame"] < 20)
    np.testing.assert_array_equal(lab, inwin.astype(np.int8))
    with pytest.raises(InputError, match="abc_002"):
        annotation_from_dota(obj, meta, video="abc_002")


# -- fuzz -----------------------------------------------------------------------------------
JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-5, 50)
    | st.floats(allow_nan=False)
    | st.text(max_size=5),
    lambda c: (
        st.lists(c, max_size=4)
        | st.dictionaries(
            st.sampled_from(
                [
                    "labels",
                    "objects",
                    "frame_id",
                    "obj_track_id",
                    "bbox",
                    "category",
                    "num_frames",
                    "anomaly_start",
                    "anomaly_end",
                    "video_name",
                    "x",
                ]
            ),
            c,
            max_size=5,
        )
    ),
    max_leaves=25,
)


@FUZZ
@given(doc=JSON, meta=JSON, use_meta=st.booleans())
def test_fuzz_dota(doc, meta, use_meta):
    with tempfile.TemporaryDirectory() as d:
        a, b = Path(d) / "v.json", Path(d) / "m.json"
        a.write_text(json.dumps(doc))
        b.write_text(json.dumps({"v": meta}))
        try:
            ann = annotation_from_dota(a, b if use_meta else None)
            assert len(ann.object_labels()) == len(ann.boxes)
        except InputError:
            pass


@FUZZ
@given(
    shape=st.sampled_from([(5, 30, 6), (0, 30, 6), (3, 2, 6), (4, 6), (2, 3, 7)]),
    scale=st.sampled_from([1, 1e3, 1e12, np.inf]),
    key=st.sampled_from(["det", "detection", "x"]),
    toa=st.none() | st.floats(allow_nan=True) | st.integers(-5, 10),
    risky=st.none() | st.lists(st.integers(-3, 2**40), max_size=3),
    mode=st.sampled_from(["class", "risky"]),
    seed=st.integers(0, 99),
)
def test_fuzz_rol(shape, scale, key, toa, risky, mode, seed):
    rng = np.random.default_rng(seed)
    with np.errstate(invalid="ignore"):
        det = np.round(rng.normal(0, 3, shape)) * scale
    arrays = {key: det}
    if toa is not None:
        arrays["toa"] = np.array([toa])
    if risky is not None:
        arrays["risky_ids"] = np.array(risky, dtype=np.float64)
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "r.npz"
        with np.errstate(invalid="ignore", over="ignore"):
            np.savez(f, **arrays)
        try:
            ann = annotation_from_rol(f, sixth_column=mode)
            assert ann.object_labels().shape == (len(ann.boxes),)
        except InputError:
            pass


@FUZZ
@given(
    fields=st.lists(
        st.sampled_from(["t", "x", "y", "w", "h", "class_id", "class_confidence", "track_id", "z"]),
        unique=True,
        max_size=9,
    ),
    dt=st.sampled_from(["<u8", "<i4", "<f4", "<f8", "u1", "?"]),
    n=st.integers(0, 20),
    big=st.booleans(),
    seed=st.integers(0, 99),
    corrupt=st.integers(0, 300),
)
def test_fuzz_dsec_tracks(fields, dt, n, big, seed, corrupt):
    rng = np.random.default_rng(seed)
    arr = np.zeros(n, dtype=[(f, dt) for f in fields]) if fields else np.zeros(n)
    for f in fields:
        with np.errstate(invalid="ignore", over="ignore"):
            arr[f] = rng.integers(0, 2**62 if big else 3, n)
    ft = np.array([0, 1, 2], np.int64)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "tracks.npy"
        np.save(p, arr)
        if corrupt:
            data = bytearray(p.read_bytes())
            data[corrupt % len(data)] ^= 0xFF
            p.write_bytes(bytes(data[: max(corrupt, 10)]))
        try:
            ann = annotation_from_dsec_tracks(p, ft)
            assert len(ann.boxes) == n
        except InputError:
            pass
