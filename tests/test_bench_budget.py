"""`eventad bench budget` end to end on a small stream, at a sensor size other than the
simulator's default (the paper config's 213x160 broke it once), and its clip per config."""

from __future__ import annotations

import argparse
import json
import math
from types import SimpleNamespace

import pytest

from eventad.cli import main
from eventad.commands.bench_budget import MIN_SIM_FRAMES, _clips
from eventad.runtime.core.config import BUILTIN_CONFIGS, config_from_dict, load_config

SMALL = ["--frames", "2", "--sim-frames", str(MIN_SIM_FRAMES), "--quick-calibration"]


@pytest.fixture(scope="module")
def bundle_213(tmp_path_factory):
    """The tiny network on the paper config's 213x160 sensor (seeded random init)."""
    from eventad.export.exporter import export_bundle

    d = load_config("tiny").to_dict()
    d.update(name="tiny-213x160", sensor={"width": 213, "height": 160})
    out = tmp_path_factory.mktemp("bench-budget") / "bundle"
    export_bundle(config_from_dict(d, source="test"), out, seed=0)
    return out


def test_bench_budget_runs_at_the_bundles_sensor(bundle_213, capsys, tmp_path):
    argv = ["bench", "budget", "--configs", "small", "--bundle", f"small={bundle_213}", *SMALL]
    out = tmp_path / "results" / "budget.json"
    assert main([*argv, "--out", str(out), "--json", "--quiet"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == printed  # `make bench`'s file: the same result
    r = printed["configs"]["small"]
    assert r["sensor"] == "213x160" and r["clip_events"] > 0
    assert r["primary_mode"] == "async"
    for mode in ("batch", "async"):
        m = r[mode]
        assert m["frames"] == 2 and 0 < m["events"] < r["clip_events"], mode
        for key in ("predicted_events_per_s", "measured_events_per_s", "prediction_error"):
            assert math.isfinite(m[key]), (mode, key)
        assert m["predicted_events_per_s"] > 0 and m["measured_events_per_s"] > 0, mode
    assert r["async"]["counters_match_run"] is True  # the counted work is the run's


def test_every_builtin_config_gets_a_clip_at_its_own_sensor(tmp_path):
    bundles = {name: SimpleNamespace(config=load_config(name)) for name in BUILTIN_CONFIGS}
    args = argparse.Namespace(clip=None, sim_frames=MIN_SIM_FRAMES)
    clips = _clips(args, bundles, tmp_path)
    sizes = {(b.config.sensor.width, b.config.sensor.height) for b in bundles.values()}
    assert len(sizes) >= 2  # tiny (320x240) and the paper configs (213x160)
    for name, clip in clips.items():
        w, h = bundles[name].config.sensor.width, bundles[name].config.sensor.height
        assert (clip.width, clip.height) == (w, h), name
        ev = clip.events
        assert ev.size and int(ev["x"].max()) < w and int(ev["y"].max()) < h, name
        assert len(clip.frame_times_us) == MIN_SIM_FRAMES, name
    assert len({id(c) for c in clips.values()}) == len(sizes)  # one simulation per size


def test_clip_of_another_sensor_is_a_clear_error(bundle_213, tmp_path, capsys):
    from tests.test_quantize import _write_clip

    clip = _write_clip(tmp_path / "clip", "rush-out", 0)  # 320x240
    argv = ["bench", "budget", "--configs", "small", "--bundle", f"small={bundle_213}", *SMALL]
    assert main([*argv, "--clip", str(clip)]) == 2
    err = capsys.readouterr().err
    assert f"{clip / 'clip.json'}: sensor: clip sensor differs from config small's" in err
    assert "expected 213x160" in err and "got 320x240" in err
    assert main([*argv[:-3], "--sim-frames", "10"]) == 2
    assert "--sim-frames" in capsys.readouterr().err
