"""Long commands show progress on stderr in every output mode (``--json`` too); ``--quiet``
silences it; stdout stays one JSON object; summaries carry wall time per stage."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from eventad.cli import main
from eventad.runtime.core.progress import Progress


def test_progress_bar_callback_write_and_stages(capsys):
    p = Progress()
    b = p.bar(3, "work", "clip")
    for _ in range(3):
        b.update(1)
    b.close()
    cb = p.callback("cb", "frame")
    for i in range(1, 5):
        cb(i, 4, f"f{i}")
    p.write("a line")
    with p.stage("s"):
        time.sleep(0.01)
    with p.stage("s"):  # accumulates
        time.sleep(0.01)
    out, err = capsys.readouterr()
    assert out == ""
    assert "work" in err and "3/3" in err and "cb" in err and "4/4" in err and "a line" in err
    assert p.elapsed["s"] >= 0.02

    q = Progress.off()
    q.bar(2, "x").update(2)
    q.callback("y")(1, 1)
    q.write("nothing")
    with q.stage("t"):
        pass
    out, err = capsys.readouterr()
    assert out == "" and err == ""
    assert "t" in q.elapsed  # stages are timed even when quiet


def test_simulate_json_progress_on_stderr_and_quiet(tmp_path, capsys):
    args = ["simulate", "--frames", "4", "--fps", "2", "--width", "64", "--height", "48"]
    args += ["--json"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    out, err = capsys.readouterr()
    res = json.loads(out)  # stdout: exactly one JSON object
    assert res["kind"] == "clip" and set(res["stage_s"]) == {"simulate", "write"}
    assert "simulate" in err and "4/4" in err
    assert main([*args, "--out", str(tmp_path / "b"), "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["kind"] == "clip" and err == ""


def test_subprocess_streams_are_separate(tmp_path):
    """A real process: the bar on fd 2, one JSON line on fd 1."""
    cmd = [sys.executable, "-m", "eventad", "simulate", "--frames", "3", "--fps", "2"]
    cmd += ["--width", "64", "--height", "48", "--json", "--out", str(tmp_path / "c")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=True)
    assert len(r.stdout.strip().splitlines()) == 1 and json.loads(r.stdout)["kind"] == "clip"
    assert "simulate" in r.stderr and "3/3" in r.stderr


@pytest.fixture(scope="module")
def pdata(tmp_path_factory) -> Path:
    """Two small clips: train (normal), test (rush-out: risky and other objects)."""
    from tests.test_quantize import _write_clip

    root = tmp_path_factory.mktemp("pdata") / "ds"
    _write_clip(root / "train/a", "normal", 1)
    _write_clip(root / "test/b", "rush-out", 2)
    (root / "dataset.json").write_text(
        json.dumps(
            {
                "format": "eventad-dataset",
                "format_version": 1,
                "splits": {"train": ["train/a"], "test": ["test/b"]},
            }
        )
    )
    return root


def test_eval_progress_json_and_quiet(tiny_bundle, pdata, capsys):
    args = ["eval", str(tiny_bundle), "--data", str(pdata), "--json"]
    assert main(args) == 0
    out, err = capsys.readouterr()
    res = json.loads(out)
    assert "eval" in err and "1/1" in err
    assert res["elapsed_s"]["evaluate"] > 0
    assert main([*args, "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["counts"]["n_clips"] == 1 and err == ""


def test_quantize_progress_json_and_quiet(tiny_bundle, pdata, tmp_path, capsys):
    args = ["quantize", str(tiny_bundle), "--calib", str(pdata), "--calib-frames", "4"]
    args += ["--probe-frames", "1", "--json"]
    assert main([*args, "--out", str(tmp_path / "q1")]) == 0
    out, err = capsys.readouterr()
    res = json.loads(out)
    for what in ("calibration", "4/4", "eval fp32", "eval int8", "1/1", "comparing outputs"):
        assert what in err, what
    stages = res["elapsed_s"]
    for stage in ("calibration", "probe", "quantize", "evaluate_fp32", "evaluate_int8"):
        assert stages[stage] >= 0, stage
    assert stages["total"] >= sum(v for k, v in stages.items() if k != "total") - 0.01
    assert res["auc_drop_ci"]["n_clips"] == 1 and res["auc_drop_ci"]["lo"] is None
    assert res["fallback"]["decided_by"] == "per-output"  # one clip: nothing to resolve with
    assert main([*args, "--out", str(tmp_path / "q2"), "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["precision"] and err == ""
