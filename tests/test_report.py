"""Tests of `eventad report` (eventad.reporting) and the train -> export -> eval -> report chain.

Run folders are built with the runtime's own metric code from hand-made score series, so the
numbers the report must show are known; the figures are checked as PNG files (size, and the
colours of the risky-object line and the anomaly window actually being drawn).
"""

from __future__ import annotations

import json
import re

import matplotlib.image as mpimg
import numpy as np
import pytest

from eventad.cli import main
from eventad.reporting import plots
from eventad.reporting.build import write_report
from eventad.runtime.core.errors import InputError
from eventad.runtime.eval.evaluate import clip_series, write_run
from eventad.runtime.eval.metrics import ClipScores, evaluate_clips, throughput
from eventad.runtime.loops.batch import STAGES, ClipResult
from tests._capacity import hand_made_budget
from tests.test_budget import bundle  # noqa: F401 (fixture)

FPS = 20.0


def _clip(name: str, anomaly: bool, rng: np.random.Generator, shift: float):
    """A 3 s clip with three tracks; the risky one (track 2) rises inside the window."""
    times = np.arange(60) * 50_000 + 50_000
    start, end, acc = (1_500_000, 2_900_000, 2_600_000) if anomaly else (None, None, None)
    objects = []
    rows = []
    for i, t in enumerate(times):
        objs = []
        for tid in (1, 2, 3):
            if tid == 3 and i < 20:
                continue  # track 3 appears later
            base = 0.15 + 0.05 * rng.random()
            risky = anomaly and tid == 2 and t >= start
            score = min(1.0, base + (0.7 * (t - start) / 1e6 if risky else 0.0) + shift)
            label = int(anomaly and tid == 2 and start <= t < end)
            objs.append((tid, float(score), label))
            rows.append({"t_us": int(t), "frame": i, "track_id": tid, "score": float(score)})
        objects.append(objs)
    res = ClipResult(
        rows=rows,
        frames=[{"frame": i} for i in range(60)],
        latency_ms={s: list(rng.gamma(4.0, 2.0, 60) + 1) for s in STAGES},
        wall_s=1.5,
        events=600_000,
    )
    cs = ClipScores(
        name,
        times,
        objects,
        FPS,
        start,
        end,
        acc,
        latency_us=float(np.mean(res.latency_ms["total"]) * 1e3),
    )
    return cs, res


class _GT:
    def __init__(self, anomaly: bool):
        self.ground_truth = {
            "risky_track_ids": [2] if anomaly else [],
            "anomaly_start_us": 1_500_000 if anomaly else None,
            "anomaly_end_us": 2_900_000 if anomaly else None,
            "accident_us": 2_600_000 if anomaly else None,
        }


def fake_result(precision: str, shift: float = 0.0, seed: int = 0) -> dict:
    """What evaluate_bundle returns, from hand-made series and the runtime's metrics."""
    rng = np.random.default_rng(seed)
    records, series, samples = [], [], {s: [] for s in STAGES}
    for k, anomaly in enumerate((True, False, True, False)):
        cs, res = _clip(f"{k:05d}-{'rush-out' if anomaly else 'normal'}", anomaly, rng, shift)
        records.append(cs)
        series.append(clip_series(_GT(anomaly), cs, res, None, 0.5))
        for s in STAGES:
            samples[s] += res.latency_ms[s]
    table = evaluate_clips(records)
    thr = throughput(240, 6.0, 2_400_000)
    lat = {
        s: {
            "p50": float(np.percentile(v, 50)),
            "p90": float(np.percentile(v, 90)),
            "p99": float(np.percentile(v, 99)),
            "mean": float(np.mean(v)),
            "max": float(np.max(v)),
            "n": len(v),
        }
        for s, v in samples.items()
    }
    counts = {
        k: table[k]
        for k in ("n_clips", "n_positive_clips", "n_frames", "n_objects", "n_positive_objects")
    }
    return {
        "auc": table["auc"],
        "ap": table["ap"],
        "auc_frame": table["auc_frame"],
        "mtta_s": table["mtta_s"],
        "fps": thr.fps,
        "mresponse_s": table["mresponse_s"],
        "events_per_s": thr.events_per_s,
        "counts": counts,
        "metrics": table,
        "throughput": thr.as_dict(),
        "latency_ms": lat,
        "latency_samples_ms": samples,
        "clips": series,
        "bundle": {
            "path": f"/b/{precision}",
            "config": "tiny",
            "precision": precision,
            "source": None,
        },
        "dataset": "/data",
        "split": "test",
    }


PROFILE = hand_made_budget()

TRAIN = {
    "checkpoint": "ck.pt",
    "config": "tiny",
    "seed": 0,
    "best_epoch": 2,
    "best_val_auc": 0.8,
    "trained": ["anomaly"],
    "feature_seconds": 10.0,
    "train_seconds": 2.0,
    "splits": {"train": {"clips": 3, "frames": 180, "objects": 400, "positive_objects": 30}},
    "history": [
        {
            "epoch": e,
            "train_loss": 0.5 / e,
            "val_loss": 0.6 / e,
            "val_auc": 0.6 + 0.1 * e,
            "val_ap": 0.3,
        }
        for e in (1, 2, 3)
    ],
}


def _png_ok(path) -> np.ndarray:
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 150 and img.shape[1] > 300, img.shape
    return img


def _has_colour(img: np.ndarray, hex_colour: str, tol: float = 0.06) -> bool:
    rgb = np.array([int(hex_colour[i : i + 2], 16) / 255 for i in (1, 3, 5)])
    return bool(np.any(np.all(np.abs(img[..., :3] - rgb) < tol, axis=-1)))


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    root = tmp_path_factory.mktemp("single")
    result = fake_result("fp32")
    write_run(result, root / "run")
    (root / "run" / "profile.json").write_text(json.dumps(PROFILE))
    (root / "run" / "train.json").write_text(json.dumps(TRAIN))
    out = write_report(root / "run", root / "report")
    return result, out, root


def test_single_run_report(single):
    result, out, root = single
    md = (root / "report" / "report.md").read_text()
    html = (root / "report" / "report.html").read_text()
    for key in ("auc", "ap", "auc_frame", "mresponse_s"):
        assert f"{result[key]:.3f}" in md
    assert f"{result['fps']:.2f}" in md
    assert set(out["images"]) == {"risk_1_1.png", "latency.png", "capacity.png", "training.png"}
    for name in out["images"]:
        _png_ok(root / "report" / name)
        assert f"]({name})" in md
        assert f'src="{name}"' in html
    assert re.findall(r'src="([^"]+)"', html) == out["images"]
    assert "chip-a [15W]" in md and "fits at p99 load: DRAM bandwidth at 93 %" in md
    assert "The paper's own analysis rows" in md.split("paper-x")[0]  # set apart
    assert "vs" not in md.split("## Risk")[0].split("## Results")[1].split("|")[0]
    assert html.startswith("<!DOCTYPE html>") and html.rstrip().endswith("</html>")


def test_risk_figure_draws_risky_line_and_window(single, tmp_path):
    result, _, root = single
    img = _png_ok(root / "report" / "risk_1_1.png")
    assert _has_colour(img, plots.RISKY)
    normal = [c for c in result["clips"] if c["anomaly_start_us"] is None]
    plots.plot_risk(normal[:1], tmp_path / "n.png")
    img_n = _png_ok(tmp_path / "n.png")
    assert not _has_colour(img_n, plots.RISKY, tol=0.02)  # no risky object, no accident line


def test_fp32_vs_int8_side_by_side(tmp_path):
    write_run(fake_result("fp32"), tmp_path / "runs" / "fp32")
    int8 = fake_result("int8", shift=0.02, seed=0)
    write_run(int8, tmp_path / "runs" / "int8")
    out = write_report(tmp_path / "runs", tmp_path / "rep")
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "## fp32 vs int8" in md
    assert "compare_1_scores.png" in out["images"] and "compare_1_series.png" in out["images"]
    for name in out["images"]:
        _png_ok(tmp_path / "rep" / name)
    # every object's int8 score is fp32 + 0.02 (capped at 1): the report states the max
    assert "max |difference| 0.02" in md
    assert [r["label"] for r in out["runs"]] == ["fp32", "int8"]
    assert "No chip profile" in md


def test_bad_inputs(tmp_path, single):
    with pytest.raises(InputError, match="no evaluation run"):
        write_report(tmp_path, tmp_path / "r")
    with pytest.raises(InputError, match="already exists"):
        write_report(single[2] / "run", single[2] / "report")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "summary.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        write_report(tmp_path / "bad", tmp_path / "r2")


def test_report_cli(single, tmp_path, capsys):
    rc = main(["report", str(single[2] / "run"), "--out", str(tmp_path / "cli"), "--json"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert (tmp_path / "cli" / "report.html").is_file()
    assert r["profile"].endswith("profile.json") and r["training"].endswith("train.json")
    assert main(["report", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2


def test_report_capacity_options(single, tmp_path, capsys, bundle):  # noqa: F811
    run = str(single[2] / "run")
    other = hand_made_budget()
    other["chips"] = other["chips"][:1]
    other["chips"][0]["name"] = "chip-z"
    (tmp_path / "z.json").write_text(json.dumps(other))
    argv = ["report", run, "--out", str(tmp_path / "p"), "--profile", str(tmp_path / "z.json")]
    assert main([*argv, "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    md = (tmp_path / "p" / "report.md").read_text()
    assert "chip-z" in md and "chip-a" not in md  # the given profile, not RUN_DIR's
    assert r["profile"] == f"`{tmp_path / 'z.json'}`" and "capacity.png" in r["images"]
    # --capacity BUNDLE: the budget computed now, for the chips asked
    cap = ["report", run, "--out", str(tmp_path / "c"), "--capacity", str(bundle)]
    assert main([*cap, "--chip", "jetson-orin-nano-8gb", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    md = (tmp_path / "c" / "report.md").read_text()
    assert "jetson-orin-nano-8gb [MAXN Super]" in md and "chip-a" not in md
    assert "eventad profile" in r["profile"] and "capacity.png" in r["images"]
    _png_ok(tmp_path / "c" / "capacity.png")
    # errors: one line, exit 2, naming the file or the option
    (tmp_path / "bad.json").write_text(json.dumps({"chips": [{"name": "x"}], "stream": {}}))
    bad = ["report", run, "--out", str(tmp_path / "b"), "--profile", str(tmp_path / "bad.json")]
    assert main(bad) == 2
    assert "bad.json: chips[0].verdict: missing key" in capsys.readouterr().err
    assert main(["report", run, "--out", str(tmp_path / "b"), "--chip", "all"]) == 2
    assert "--chip: only valid together with --capacity" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


CONFIG_SMALL = """
name = "tiny-160"
[sensor]
width = 160
height = 120
[image]
arch = "resnet18"
base_width = 16
input_height = 64
input_width = 96
mean = [0.0, 0.0, 0.0]
std = [1.0, 1.0, 1.0]
resize = "cubic"
channel_order = "bgr"
conv1_hook = "conv"
output_width = 64
[graph]
widths = [1, 16, 64, 32, 32, 32]
radius = 0.02
time_window_us = 1_000_000
max_neighbors = 16
fifo_depth = 128
kernel_size = 5
degree = 1
pool_grids = [[28, 20], [14, 10], [7, 5], [4, 3]]
window_us = 50_000
lut_max_bytes = 4_194_304
[detection]
num_classes = 2
cnn_width = 32
cnn_convs = 1
graph_width = 32
[anomaly]
event_hidden = 64
event_layers = 2
box_hidden = 32
fusion_hidden = 64
dropout = 0.3
max_objects = 30
nearest_nodes = 5
"""


def test_cli_chain_train_export_eval_report(tmp_path, capsys):
    """simulate -> train (twice: cached features, same weights) -> export -> eval -> report."""
    import torch

    from eventad.export.checkpoint import read_checkpoint_file

    cfg = tmp_path / "small.toml"
    cfg.write_text(CONFIG_SMALL)
    data = tmp_path / "data"
    assert (
        main(
            [
                "simulate",
                "--dataset",
                "--count",
                "4",
                "--frames",
                "8",
                "--fps",
                "5",
                "--width",
                "160",
                "--height",
                "120",
                "--seed",
                "3",
                "--out",
                str(data),
                "--json",
            ]
        )
        == 0
    )
    capsys.readouterr()
    ck = tmp_path / "ck.pt"
    train = [
        "train",
        "--config",
        str(cfg),
        "--data",
        str(data),
        "--out",
        str(ck),
        "--epochs",
        "2",
        "--workers",
        "1",
        "--cache",
        str(tmp_path / "cache"),
        "--quiet",
        "--json",
    ]
    assert main(train) == 0
    r1 = json.loads(capsys.readouterr().out)
    assert [h["epoch"] for h in r1["history"]] == [1, 2]
    assert r1["splits"]["train"]["positive_objects"] > 0
    assert (
        len(list((tmp_path / "cache").iterdir()))
        == r1["splits"]["train"]["clips"] + r1["splits"]["val"]["clips"]
    )
    first = read_checkpoint_file(ck)["state_dict"]
    assert main(train) == 2  # exists without --force
    capsys.readouterr()
    assert main([*train, "--force"]) == 0
    capsys.readouterr()
    second = read_checkpoint_file(ck)["state_dict"]
    assert all(torch.equal(first[k], second[k]) for k in first)  # deterministic, from cache
    assert (
        main(["export", str(ck), "--config", str(cfg), "--out", str(tmp_path / "b"), "--json"]) == 0
    )
    capsys.readouterr()
    run = tmp_path / "run"
    assert (
        main(
            [
                "eval",
                str(tmp_path / "b"),
                "--data",
                str(data),
                "--split",
                "train",
                "--threads",
                "1",
                "--out",
                str(run),
                "--json",
            ]
        )
        == 0
    )
    ev = json.loads(capsys.readouterr().out)
    for key in ("auc", "ap", "auc_frame", "mtta_s", "fps", "mresponse_s"):
        assert key in ev
    assert 0.0 <= ev["auc"] <= 1.0 and ev["fps"] > 0
    assert ev["counts"]["n_clips"] == r1["splits"]["train"]["clips"]
    assert main(["eval", str(tmp_path / "b"), "--data", str(data), "--split", "nope"]) == 2
    (run / "train.json").write_text(json.dumps(r1))
    assert main(["report", str(run), "--out", str(tmp_path / "rep"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert "training.png" in rep["images"]
