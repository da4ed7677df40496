"""DoTA- and ROL-layout dataset folders read in place by `eventad eval --data`
(eventad.runtime.io.dataset_layouts). The fixtures are written here from our simulator: each video is a
simulated clip whose frames, events and boxes are stored the way the dataset stores them
(boxes at the dataset's annotation size, 1280x720 for DoTA and 1080x720 for ROL), so what the
reader gives back can be checked against the simulated clip itself.

Box tolerance: the readers store x, y, w, h as float32 at the annotation size (one rounding)
and the clip scales them to the frame size in float64 and rounds to float32 again (a second
rounding); with scale factors >= 1/4 each rounding moves a coordinate by at most half a float32
ulp of the annotation value <= 2 ulps of the frame value, so |error| <= 2 * spacing(value) is
the bound checked (1/4 and 1/2 are exact: DoTA's x and w come back bit for bit).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from eventad.cli import main
from eventad.runtime.core.errors import InputError
from eventad.runtime.eval.evaluate import evaluate_bundle, scored_rows
from eventad.runtime.io.dataset_layouts import detect_layout, split_items
from eventad.runtime.io.readers.npz import write_npz

EVENT_KEEP = 0.02
PLAN = [("rush-out", 0), ("normal", 1), ("cut-in", 2)]
DOTA_W, DOTA_H, ROL_W, ROL_H = 1280, 720, 1080, 720


def _simulate(scenario: str, seed: int, fps: float):
    from eventad.sim import writer

    n = int(round(1.5 * fps))
    clip = writer.simulate_clip(
        writer.ClipOptions(scenario=scenario, seed=seed, n_frames=n, fps=fps)
    )
    keep = np.random.default_rng(seed).random(clip.events.size) < EVENT_KEEP
    return dataclasses.replace(clip, events=clip.events[keep])


def _write_frames(folder: Path, frames) -> None:
    folder.mkdir(parents=True)
    for i, f in enumerate(frames):
        assert cv2.imwrite(str(folder / f"{i:06d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))


def _frame_window(clip) -> tuple[int, int]:
    """The anomaly window as frame indices [s, e) (0, 0 for a normal clip)."""
    gt, t = clip.ground_truth, clip.frame_times_us
    if gt["anomaly_start_us"] is None:
        return 0, 0
    s = int(np.searchsorted(t, gt["anomaly_start_us"], "left"))
    e = int(np.searchsorted(t, gt["anomaly_end_us"], "left"))
    return s, e


def _boxes_by_frame(clip) -> list[list[tuple[int, float, float, float, float]]]:
    out = []
    for t in clip.frame_times_us:
        rows = clip.tracks[clip.tracks["t"] == np.uint64(t)]
        out.append(
            [
                (int(r["track_id"]), float(r["x"]), float(r["y"]), float(r["w"]), float(r["h"]))
                for r in rows
            ]
        )
    return out


@pytest.fixture(scope="module")
def sims():
    return {
        "dota": [_simulate(sc, seed, 10.0) for sc, seed in PLAN],
        "rol": [_simulate(sc, seed, 20.0) for sc, seed in PLAN],
    }


@pytest.fixture(scope="module")
def dota_dir(tmp_path_factory, sims) -> Path:
    root = tmp_path_factory.mktemp("dota") / "DoTA"
    (root / "annotations").mkdir(parents=True)
    sx, sy = DOTA_W / 320, DOTA_H / 240
    meta, names = {}, []
    for k, clip in enumerate(sims["dota"]):
        name = f"vid_{k:03d}"
        names.append(name)
        _write_frames(root / "frames" / name / "images", clip.frames)
        labels = [
            {
                "frame_id": i,
                "objects": [
                    {
                        "obj_track_id": tid,
                        "bbox": [x * sx, y * sy, (x + w) * sx, (y + h) * sy],
                        "category": "car",
                    }
                    for tid, x, y, w, h in rows
                ],
            }
            for i, rows in enumerate(_boxes_by_frame(clip))
        ]
        (root / "annotations" / f"{name}.json").write_text(
            json.dumps({"video_name": name, "num_frames": len(clip.frames), "labels": labels})
        )
        s, e = _frame_window(clip)
        meta[name] = {"anomaly_start": s, "anomaly_end": e, "num_frames": len(clip.frames)}
        write_npz(root / "events" / f"{name}.npz", clip.events, width=320, height=240)
    (root / "metadata_val.json").write_text(json.dumps(meta))
    (root / "val_split.txt").write_text("\n".join(names) + "\n")
    (root / "train_split.txt").write_text("")
    return root


@pytest.fixture(scope="module")
def rol_dir(tmp_path_factory, sims) -> Path:
    root = tmp_path_factory.mktemp("rol") / "ROL"
    (root / "annotations").mkdir(parents=True)
    sx, sy = ROL_W / 320, ROL_H / 240
    names = []
    for k, clip in enumerate(sims["rol"]):
        name = f"{k + 1:06d}"
        names.append(name)
        _write_frames(root / "frames" / name, clip.frames)
        by_frame = _boxes_by_frame(clip)
        det = np.zeros((len(by_frame), 30, 6), np.float64)
        for i, rows in enumerate(by_frame):
            for j, (tid, x, y, w, h) in enumerate(rows):
                det[i, j] = (tid, x * sx, y * sy, (x + w) * sx, (y + h) * sy, 1)
        gt = clip.ground_truth
        toa = -1
        if gt["accident_us"] is not None:
            toa = int(np.searchsorted(clip.frame_times_us, gt["accident_us"], "left"))
        np.savez(
            root / "annotations" / f"{name}.npz",
            det=det,
            toa=np.array([toa]),
            risky_ids=np.array(gt["risky_track_ids"], np.int64),
        )
        write_npz(root / "events" / f"{name}.npz", clip.events, width=320, height=240)
    (root / "test.txt").write_text("\n".join(names) + "\n")
    return root


def _check_clip(c, sim, ann_w: int, ann_h: int) -> None:
    assert (c.width, c.height) == (320, 240)
    np.testing.assert_array_equal(c.frame_times_us, sim.frame_times_us)
    np.testing.assert_array_equal(c.events, sim.events)
    np.testing.assert_array_equal(c.frame(1), sim.frames[1])
    for i, rows in enumerate(_boxes_by_frame(sim)):
        ids, boxes = c.boxes_at_frame(i)
        assert ids.tolist() == [r[0] for r in rows]
        want = np.array([r[1:] for r in rows], np.float32).reshape(-1, 4)
        bound = 2 * np.spacing(np.abs(want))
        assert np.all(np.abs(boxes - want) <= bound), i
    assert c.ground_truth["risky_track_ids"] or sim.ground_truth["risky_track_ids"] == []


def test_dota_folder_is_read_in_place(dota_dir, sims):
    assert detect_layout(dota_dir) == "dota"
    items = split_items(dota_dir, "test")  # DoTA evaluates on val: test -> val
    assert [n for n, _ in items] == ["vid_000", "vid_001", "vid_002"]
    assert split_items(dota_dir, "val") == items
    for (_, ref), sim in zip(items, sims["dota"], strict=True):
        c = pickle.loads(pickle.dumps(ref)).load()  # Ray ships refs: they must pickle
        _check_clip(c, sim, DOTA_W, DOTA_H)
        s, e = _frame_window(sim)
        if e > s:  # window = the frame times of [s, e); DoTA: risky = tracks boxed inside
            assert c.ground_truth["anomaly_start_us"] == int(sim.frame_times_us[s])
            assert c.ground_truth["accident_us"] == int(sim.frame_times_us[s])
        else:
            assert c.ground_truth["anomaly_start_us"] is None
    with pytest.raises(InputError, match="train_split.txt|no clips"):
        split_items(dota_dir, "train")
    with pytest.raises(InputError, match="splits here"):
        split_items(dota_dir, "nosuch")


def test_rol_folder_is_read_in_place(rol_dir, sims):
    assert detect_layout(rol_dir) == "rol"
    items = split_items(rol_dir, "test")
    assert [n for n, _ in items] == ["000001", "000002", "000003"]
    for (_, ref), sim in zip(items, sims["rol"], strict=True):
        c = ref.load()
        _check_clip(c, sim, ROL_W, ROL_H)
        assert c.ground_truth["risky_track_ids"] == sim.ground_truth["risky_track_ids"]


def _keys(result: dict) -> list:
    return [(clip, tid, t) for clip, tid, t, _, _ in scored_rows(result)]


def test_eval_cli_on_dota_and_rol_folders(tiny_bundle, dota_dir, rol_dir, sims, tmp_path):
    from eventad.sim import writer

    for layout, root in (("dota", dota_dir), ("rol", rol_dir)):
        buf = io.StringIO()
        run_dir = tmp_path / f"run-{layout}"
        with contextlib.redirect_stdout(buf):
            rc = main(
                ["eval", str(tiny_bundle), "--data", str(root), "--quiet", "--json"]
                + ["--out", str(run_dir)]
            )
        assert rc == 0, buf.getvalue()
        r = json.loads(buf.getvalue())
        assert r["dataset_layout"] == layout and r["counts"]["n_clips"] == 3
        assert r["clips_failed"] == []
        # the same videos in our own layout: the same objects are scored at the same times
        ours = tmp_path / f"ours-{layout}"
        rels = []
        for (name, _), sim in zip(split_items(root, "test"), sims[layout], strict=True):
            writer.write_clip(sim, ours / "test" / name)
            rels.append(f"test/{name}")
        (ours / "dataset.json").write_text(
            json.dumps({"format": "eventad-dataset", "format_version": 1, "splits": {"test": rels}})
        )
        ref = evaluate_bundle(tiny_bundle, ours, "test")
        clips = json.loads((run_dir / "clips.json").read_text())
        assert _keys({"clips": clips}) == _keys(ref)


def test_missing_events_name_the_v2e_command(tiny_bundle, dota_dir, tmp_path):
    import shutil

    root = tmp_path / "DoTA-noev"
    shutil.copytree(dota_dir, root)
    shutil.rmtree(root / "events")
    with pytest.raises(InputError, match="eventad v2e"):
        evaluate_bundle(tiny_bundle, root, "val")


def test_not_a_dataset_folder(tmp_path):
    with pytest.raises(InputError, match="not a dataset folder"):
        detect_layout(tmp_path)
    with pytest.raises(InputError, match="no such dataset folder"):
        detect_layout(tmp_path / "absent")
