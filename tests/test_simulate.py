"""`eventad simulate` / `eventad v2e` and the clip layout (sim/writer.py, runtime/io/clip_folders.py)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from eventad.cli import main
from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE, validate_events
from eventad.runtime.io.clip_folders import TRACKS_DTYPE, read_clip, read_dataset
from eventad.runtime.io.readers.npz import read_npz
from eventad.sim.scenarios import SCENARIOS, build_scene
from eventad.sim.writer import ClipOptions, dataset_plan, simulate_clip

SMALL = ["--frames", "30", "--fps", "15", "--width", "128", "--height", "96"]


def _simulate(capsys, out, *extra) -> dict:
    rc = main(["simulate", "--out", str(out), *SMALL, *extra, "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    return json.loads(captured.out)


@pytest.fixture(scope="module")
def rush_clip(tmp_path_factory):
    out = tmp_path_factory.mktemp("clips") / "rush"
    rc = main(["simulate", "--scenario", "rush-out", "--seed", "3", "--out", str(out), *SMALL])
    assert rc == 0
    return out


def test_cli_writes_a_valid_clip(tmp_path, capsys):
    out = tmp_path / "clip"
    result = _simulate(capsys, out, "--scenario", "rush-out", "--seed", "3")
    clip = read_clip(out)
    assert clip.n_frames == 30 and (clip.width, clip.height) == (128, 96) and clip.fps == 15.0
    assert np.array_equal(clip.frame_times_us, np.round(np.arange(30) * 1e6 / 15).astype(np.int64))
    img = clip.frame(29)
    assert img.dtype == np.uint8 and img.shape == (96, 128, 3) and img.std() > 5
    ev = clip.events
    assert ev.dtype == EVENT_DTYPE and ev.size == result["n_events"] > 1000
    validate_events(ev, 128, 96)
    assert ev["t"].min() > 0 and ev["t"].max() <= clip.frame_times_us[-1]
    assert set(np.unique(ev["p"]).tolist()) == {-1, 1}
    assert clip.tracks.dtype == TRACKS_DTYPE and clip.tracks.size == result["n_track_rows"] > 0
    assert set(np.unique(clip.tracks["t"]).tolist()) <= set(clip.frame_times_us.tolist())
    assert clip.meta["scenario"] == "rush-out" and clip.meta["classes"] == ["vehicle", "pedestrian"]
    assert clip.ground_truth == result["ground_truth"]
    rate = ev.size / ((clip.frame_times_us[-1] - clip.frame_times_us[0]) * 1e-6)
    # the summary rounds to 4 decimals (Mev/s): half a unit of the last place
    assert result["event_rate_mev_s"] == pytest.approx(rate / 1e6, rel=0, abs=0.5e-4 + 1e-12)


def test_same_seed_same_clip_different_seed_differs(tmp_path, capsys):
    _simulate(capsys, tmp_path / "a", "--scenario", "cut-in", "--seed", "5")
    _simulate(capsys, tmp_path / "b", "--scenario", "cut-in", "--seed", "5")
    _simulate(capsys, tmp_path / "c", "--scenario", "cut-in", "--seed", "6")
    a, b, c = (read_clip(tmp_path / n) for n in "abc")
    assert np.array_equal(a.events, b.events)
    assert np.array_equal(a.tracks, b.tracks)
    assert np.array_equal(a.frame(10), b.frame(10))
    assert a.ground_truth == b.ground_truth
    assert not np.array_equal(a.events[:1000], c.events[:1000])
    assert not np.array_equal(a.frame(10), c.frame(10))


def _rush_seeds() -> dict[str, int]:
    """The first seeds giving each rush-out variant (pedestrian behind a van, car at a corner)."""
    found: dict[str, int] = {}
    seed = 0
    while len(found) < 2:
        kind = build_scene("rush-out", seed, 3.0).details["risky"]
        found.setdefault(kind, seed)
        seed += 1
    return found


@pytest.mark.parametrize("variant", ["pedestrian", "vehicle"])
def test_rush_out_object_hidden_at_start_then_visible(variant):
    seed = _rush_seeds()[variant]
    clip = simulate_clip(ClipOptions("rush-out", seed, n_frames=30, fps=10, width=128, height=96))
    gt = clip.ground_truth
    (rid,) = gt["risky_track_ids"]
    rows = clip.tracks[clip.tracks["track_id"] == rid]
    assert rows.size > 0
    assert clip.frame_times_us[0] not in rows["t"]  # hidden behind the occluder at the start
    first_seen = int(rows["t"].min())
    assert first_seen > clip.frame_times_us[3]
    # the anomaly starts when it emerges, the closest approach comes later, inside the clip
    assert gt["anomaly_start_us"] == first_seen
    assert first_seen < gt["accident_us"] <= clip.clip_end_us
    assert gt["accident_us"] < gt["anomaly_end_us"] <= clip.clip_end_us
    # once out it grows in the image (it comes closer)
    area = rows["w"] * rows["h"]
    assert area.max() > 3 * area[0]
    cls = 1 if variant == "pedestrian" else 0
    assert np.all(rows["class_id"] == cls)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_boxes_inside_image_and_ground_truth_consistent(scenario):
    condition = {"normal": "glare", "cut-in": "low-light"}.get(scenario, "day")
    clip = simulate_clip(
        ClipOptions(scenario, 11, n_frames=32, fps=16, width=96, height=72, condition=condition)
    )
    tr = clip.tracks
    assert tr.size > 0
    assert np.all(tr["x"] >= 0) and np.all(tr["y"] >= 0)
    assert np.all(tr["x"] + tr["w"] <= 96) and np.all(tr["y"] + tr["h"] <= 72)
    assert np.all(tr["w"] > 0) and np.all(tr["h"] > 0)
    assert np.all((tr["track_id"] >= 1) & (tr["track_id"] <= 30))
    # one box per track per frame
    keys = tr["t"].astype(np.int64) * 100 + tr["track_id"]
    assert np.unique(keys).size == keys.size
    gt = clip.ground_truth
    if scenario == "normal":
        assert gt == {
            "risky_track_ids": [],
            "anomaly_start_us": None,
            "anomaly_end_us": None,
            "accident_us": None,
        }
    else:
        (rid,) = gt["risky_track_ids"]
        assert rid in tr["track_id"]
        assert 0 < gt["anomaly_start_us"] < gt["accident_us"] < gt["anomaly_end_us"]
        assert gt["anomaly_end_us"] <= clip.clip_end_us


def test_object_and_frame_labels_follow_the_rule(rush_clip):
    clip = read_clip(rush_clip)
    gt = clip.ground_truth
    (rid,) = gt["risky_track_ids"]
    s, e = gt["anomaly_start_us"], gt["anomaly_end_us"]
    other = next(int(i) for i in np.unique(clip.tracks["track_id"]) if i != rid)
    ids = np.array([rid, rid, rid, other, rid])
    t = np.array([s - 1, s, e - 1, s, e])
    assert clip.object_labels(ids, t).tolist() == [0, 1, 1, 0, 0]
    assert clip.object_labels([rid, other], s).tolist() == [1, 0]
    expected = [(1 if s <= ti < e else 0) for ti in clip.frame_times_us.tolist()]
    assert clip.frame_labels().tolist() == expected
    # boxes_at_frame returns the rows of that frame's timestamp
    i = int(np.flatnonzero(clip.frame_times_us >= s)[0])
    ids_i, boxes_i = clip.boxes_at_frame(i)
    assert rid in ids_i.tolist() and boxes_i.dtype == np.float32 and boxes_i.shape[1] == 4
    rows = clip.tracks[clip.tracks["t"] == clip.frame_times_us[i]]
    assert sorted(ids_i.tolist()) == sorted(rows["track_id"].tolist())


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--frames", "1"], "--frames"),
        (["--fps", "0"], "--fps"),
        (["--width", "8"], "--width"),
        (["--scenario", "cut-in", "--frames", "10"], "needs a longer clip"),
        (["--count", "3"], "--count"),
        (["--dataset", "--scenario", "normal"], "--scenario"),
        (["--dataset", "--count", "0"], "--count"),
        (["--seed", "-1"], "--seed"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(tmp_path, capsys, args, message):
    rc = main(["simulate", "--out", str(tmp_path / "x"), *args])
    err = capsys.readouterr().err
    assert rc == 2 and message in err
    assert not (tmp_path / "x").exists()


def test_unknown_choice_and_existing_out_exit_2(tmp_path, capsys, rush_clip):
    rc = main(["simulate", "--out", str(tmp_path / "x"), "--scenario", "bogus"])
    assert rc == 2 and "bogus" in capsys.readouterr().err
    rc = main(["simulate", "--out", str(rush_clip), *SMALL])
    assert rc == 2 and "already exists" in capsys.readouterr().err


def test_dataset_layout_and_mix(tmp_path, capsys):
    out = tmp_path / "ds"
    rc = main(
        [
            "simulate",
            "--dataset",
            "--count",
            "4",
            "--seed",
            "2",
            "--out",
            str(out),
            "--frames",
            "24",
            "--fps",
            "12",
            "--width",
            "64",
            "--height",
            "48",
            "--json",
        ]
    )
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    splits = read_dataset(out)
    assert sorted(splits) == ["test", "train", "val"]
    paths = [p for v in splits.values() for p in v]
    assert len(paths) == 4 and result["count"] == 4
    assert splits["val"] and splits["test"]
    scenarios = sorted(read_clip(p).meta["scenario"] for p in paths)
    assert scenarios == sorted(["normal", "rush-out", "normal", "cut-in"])
    for split, clips in splits.items():
        assert all(p.parent.name == split for p in clips)
    meta = json.loads((out / "dataset.json").read_text())
    assert {c["id"] for c in meta["clips"]} == {p.name for p in paths}


def test_dataset_plan_is_balanced():
    plan = dataset_plan(48, seed=0)
    sc = [p["scenario"] for p in plan]
    assert sc.count("normal") == 24 and sc.count("rush-out") == 12
    cond = [p["condition"] for p in plan]
    assert cond.count("day") == 24 and cond.count("low-light") == 12 and cond.count("glare") == 12
    for split in ("val", "test"):
        sub = [p["scenario"] for p in plan if p["split"] == split]
        assert "normal" in sub and "rush-out" in sub
    assert len({p["seed"] for p in plan}) == 48
    assert plan == dataset_plan(48, seed=0) and plan != dataset_plan(48, seed=1)


def test_read_clip_errors_name_file_and_field(tmp_path, rush_clip):
    def copy(name):
        dst = tmp_path / name
        shutil.copytree(rush_clip, dst)
        return dst

    c = copy("nojson")
    (c / "clip.json").unlink()
    with pytest.raises(InputError, match=r"clip\.json: no such file"):
        read_clip(c)
    c = copy("nofps")
    meta = json.loads((c / "clip.json").read_text())
    del meta["fps"]
    (c / "clip.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"clip\.json: fps: missing field"):
        read_clip(c)
    c = copy("badgt")
    meta = json.loads((c / "clip.json").read_text())
    meta["ground_truth"]["accident_us"] = "soon"
    (c / "clip.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"ground_truth\.accident_us"):
        read_clip(c)
    c = copy("frames")
    ts = c / "images" / "timestamps.txt"
    ts.write_text("\n".join(ts.read_text().split()[:-1]) + "\n")
    with pytest.raises(InputError, match=r"timestamps\.txt: n_frames: frame count"):
        read_clip(c)
    c = copy("tracks")
    np.save(c / "tracks.npy", np.zeros(3, dtype=[("t", "<u8"), ("x", "<f4")]))
    with pytest.raises(InputError, match=r"tracks\.npy: y"):
        read_clip(c)


def test_v2e_command_on_a_frame_folder(tmp_path, capsys, rush_clip):
    out = tmp_path / "ev.npz"
    rc = main(
        [
            "v2e",
            str(rush_clip / "images"),
            "--out",
            str(out),
            "--preset",
            "clean",
            "--pos-thres",
            "0.25",
            "--json",
        ]
    )
    result = json.loads(capsys.readouterr().out)
    assert rc == 0 and result["params"]["pos_thres"] == 0.25 and result["n_frames"] == 30
    ev = read_npz(out, 128, 96)
    assert ev.size == result["n_events"] > 0
    clip = read_clip(rush_clip)
    assert ev["t"].min() > clip.frame_times_us[0] and ev["t"].max() <= clip.frame_times_us[-1]
    # a higher threshold gives fewer events than the clip's (threshold 0.2, float frames)
    assert ev.size < clip.events.size
    # a folder without timestamps needs --fps
    frames = tmp_path / "frames"
    frames.mkdir()
    for p in sorted((rush_clip / "images").glob("*.png"))[:3]:
        shutil.copy(p, frames / p.name)
    rc = main(["v2e", str(frames), "--out", str(out)])
    assert rc == 2 and "--fps" in capsys.readouterr().err
    rc = main(["v2e", str(frames), "--out", str(out), "--fps", "15", "--refractory-us", "-5"])
    assert rc == 2 and "--refractory-us" in capsys.readouterr().err
    assert main(["v2e", str(frames), "--out", str(out), "--fps", "15"]) == 0
