"""`eventad run` inputs beyond a clip folder: an events file with frames and boxes, events only."""

from __future__ import annotations

import json
import shutil

import numpy as np

from eventad.cli import main


def _make_clip(tmp_path):
    out = tmp_path / "clip"
    assert (
        main(
            ["simulate", "--scenario", "normal", "--seed", "1", "--frames", "8", "--out", str(out)]
        )
        == 0
    )
    return out


def test_events_file_with_frames_and_boxes_equals_clip_run(tiny_bundle, tmp_path, capsys):
    clip = _make_clip(tmp_path)
    capsys.readouterr()
    assert (
        main(["run", str(tiny_bundle), str(clip), "--out", str(tmp_path / "a.jsonl"), "--json"])
        == 0
    )
    a = [json.loads(x) for x in (tmp_path / "a.jsonl").read_text().splitlines()]
    # the same data as loose files: events .npz, an image folder with timestamps, tracks.npy
    shutil.copytree(clip / "images", tmp_path / "frames")
    assert (
        main(
            [
                "run",
                str(tiny_bundle),
                str(clip / "events.npz"),
                "--frames",
                str(tmp_path / "frames"),
                "--boxes",
                str(clip / "tracks.npy"),
                "--out",
                str(tmp_path / "b.jsonl"),
                "--json",
            ]
        )
        == 0
    )
    b = [json.loads(x) for x in (tmp_path / "b.jsonl").read_text().splitlines()]
    assert len(a) == len(b) > 0
    assert [(r["frame"], r["track_id"]) for r in a] == [(r["frame"], r["track_id"]) for r in b]
    # the same bytes through the same kernels: the same scores, bit for bit
    np.testing.assert_array_equal([r["score"] for r in a], [r["score"] for r in b])


def test_events_only_mode(tiny_bundle, tmp_path, capsys):
    clip = _make_clip(tmp_path)
    capsys.readouterr()
    assert main(["run", str(tiny_bundle), str(clip / "events.npz"), "--fps", "20", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] >= 6 and summary["objects"] == 0 and summary["events"] > 0
    assert set(summary["latency_ms"]) >= {"cnn", "graph", "head", "total"}


def test_events_outside_bundle_sensor(tiny_bundle, tmp_path, capsys):
    from eventad.runtime.core.events import EVENT_DTYPE

    ev = np.zeros(3, EVENT_DTYPE)
    ev["x"] = [1, 2, 400]
    ev["t"] = [1, 2, 3]
    ev["p"] = 1
    np.savez(tmp_path / "ev.npz", events=ev)
    assert main(["run", str(tiny_bundle), str(tmp_path / "ev.npz")]) == 2
    err = capsys.readouterr().err
    assert "ev.npz" in err and "x" in err and "320x240" in err
