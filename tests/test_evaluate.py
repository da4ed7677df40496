"""Tests of eventad.runtime.eval.evaluate: the runtime loop over clips -> the paper's table.

The reference for every number is computed independently here: scores straight from
`run_clip` on the same bundle, scikit-learn for AUC / AP, frames and wall time summed by hand.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score

from eventad.runtime.core.errors import InputError
from eventad.runtime.eval.evaluate import (
    EvaluateOptions,
    clip_scores,
    evaluate_bundle,
    read_run,
    summary_of,
    write_run,
)
from eventad.runtime.eval.metrics import EvalOptions
from eventad.runtime.io.clip_folders import split_paths
from eventad.runtime.loops.batch import OnnxBackend, run_clip
from eventad.runtime.model.bundle import load_bundle
from tests.conftest import synthetic_clip

RISKY = 2


class LabelledClip:
    """A conftest synthetic clip with the `eventad.runtime.io.clip_folders.Clip` extras: fps, ground
    truth and object labels (docs/data.md rule). With ``rush``, the risky track's box grows
    and moves fast inside the anomaly window (a learnable box signal)."""

    def __init__(
        self, n_frames: int = 6, seed: int = 0, anomaly: bool = True, rush: bool = False, path=None
    ) -> None:
        self.base = synthetic_clip(n_frames=n_frames, seed=seed)
        self.width, self.height = self.base.width, self.base.height
        self.events = self.base.events
        self.frame_times_us = self.base.frame_times_us
        self.fps = 20.0
        self.path = path
        t = self.frame_times_us
        mid = int(t[len(t) // 2])
        self.ground_truth = {
            "risky_track_ids": [RISKY] if anomaly else [],
            "anomaly_start_us": mid if anomaly else None,
            "anomaly_end_us": int(t[-1]) + 50_000 if anomaly else None,
            "accident_us": int(t[-2]) if anomaly else None,
        }
        self.rush = rush

    def frame(self, i: int) -> np.ndarray:
        return self.base.frame(i)

    def boxes_at_frame(self, i: int):
        ids, boxes = self.base.boxes_at_frame(i)
        boxes = boxes.copy()
        t = int(self.frame_times_us[i])
        start = self.ground_truth["anomaly_start_us"]
        if self.rush and start is not None and t >= start:
            k = int(np.flatnonzero(ids == RISKY)[0])
            boxes[k] = [boxes[k, 0] - 10.0 * (t - start) / 50_000, 60.0, 60.0, 120.0]
        return ids, boxes

    def object_labels(self, track_ids, t_us) -> np.ndarray:
        ids = np.asarray(track_ids, dtype=np.int64)
        gt = self.ground_truth
        if gt["anomaly_start_us"] is None:
            return np.zeros(ids.shape, np.int64)
        inside = gt["anomaly_start_us"] <= t_us < gt["anomaly_end_us"]
        return (np.isin(ids, gt["risky_track_ids"]) & inside).astype(np.int64)


@pytest.fixture(scope="module")
def clips():
    return [
        LabelledClip(n_frames=5, seed=0),
        LabelledClip(n_frames=5, seed=1, anomaly=False),
        LabelledClip(n_frames=6, seed=2),
    ]


@pytest.fixture(scope="module")
def result(tiny_bundle, clips):
    return evaluate_bundle(tiny_bundle, None, "test", EvaluateOptions(threads=1), clips=clips)


def test_table_keys_and_counts(result, clips):
    for key in ("auc", "ap", "auc_frame", "mtta_s", "fps", "mresponse_s", "events_per_s"):
        assert key in result
    c = result["counts"]
    assert c["n_clips"] == 3
    assert c["n_positive_clips"] == 2
    assert c["n_frames"] == sum(len(x.frame_times_us) for x in clips)
    assert c["n_objects"] == 3 * c["n_frames"]  # three tracks in every frame
    labels = [x.object_labels([1, 2, 3], int(t)) for x in clips for t in x.frame_times_us]
    assert c["n_positive_objects"] == int(np.sum(labels))


def test_scores_are_the_runtime_scores_and_auc_matches_sklearn(tiny_bundle, result, clips):
    bundle = load_bundle(tiny_bundle)
    backend = OnnxBackend(bundle, threads=1)
    y, s = [], []
    for clip, series in zip(clips, result["clips"], strict=True):
        res = run_clip(clip, backend, bundle.config)
        for row in res.rows:
            tr = series["tracks"][str(row["track_id"])]
            k = tr["t_us"].index(row["t_us"])
            assert tr["score"][k] == row["score"]  # exactly as produced, run to run
            y.append(int(clip.object_labels([row["track_id"]], row["t_us"])[0]))
            s.append(row["score"])
    assert result["auc"] == pytest.approx(roc_auc_score(y, s), abs=1e-12)
    assert result["ap"] == pytest.approx(average_precision_score(y, s), abs=1e-12)


def test_fps_is_frames_over_loop_wall_time(result):
    series = result["clips"]
    frames = sum(c["frames"] for c in series)
    wall = sum(c["wall_s"] for c in series)
    assert result["fps"] == pytest.approx(frames / wall, rel=1e-12)
    events = sum(c["events"] for c in series)
    assert result["events_per_s"] == pytest.approx(events / wall, rel=1e-12)
    assert result["counts"]["n_events"] == events


def test_latency_is_measured_per_frame(result):
    samples = result["latency_samples_ms"]
    n = result["counts"]["n_frames"]
    assert all(len(samples[s]) == n for s in ("preprocess", "cnn", "graph", "head", "total"))
    total = np.asarray(samples["total"])
    assert np.all(total > 0)
    assert result["latency_ms"]["total"]["p50"] == pytest.approx(np.percentile(total, 50))
    # each clip's T_inference is that clip's mean total latency (us)
    start = 0
    for c in result["clips"]:
        mine = total[start : start + c["frames"]]
        assert c["latency_us"] == pytest.approx(mine.mean() * 1e3)
        start += c["frames"]


def test_clip_scores_labels_and_window(tiny_bundle, clips):
    bundle = load_bundle(tiny_bundle)
    clip = clips[0]
    res = run_clip(clip, OnnxBackend(bundle, threads=1), bundle.config)
    cs = clip_scores(clip, res, "c0")
    gt = clip.ground_truth
    assert cs.anomaly_start_us == gt["anomaly_start_us"]
    assert cs.accident_us == gt["accident_us"]
    for t, objs in zip(cs.frame_times_us, cs.objects, strict=True):
        for tid, _, lab in objs:
            want = int(tid == RISKY and gt["anomaly_start_us"] <= t < gt["anomaly_end_us"])
            assert lab == want


def test_options_forms(tiny_bundle, clips):
    r = evaluate_bundle(
        tiny_bundle, None, clips=clips[:1], options={"frame_style": "dota", "sweep": False}
    )
    assert r["metrics"]["auc_frame_style"] == "dota"
    assert "mtta_sweep_s" not in r["metrics"]
    r2 = evaluate_bundle(
        tiny_bundle, None, clips=clips[:1], options=EvalOptions(mtta_threshold=0.9)
    )
    assert r2["metrics"]["mtta_threshold"] == 0.9
    assert r2["auc"] == r["auc"]  # metric options do not change the object scores
    with pytest.raises(InputError, match="options"):
        evaluate_bundle(tiny_bundle, None, clips=clips, options=3)
    with pytest.raises(InputError, match="threads"):
        EvaluateOptions(threads=0)


def test_run_folder_round_trip(tmp_path, result):
    run = write_run(result, tmp_path / "run")
    back = read_run(run)
    assert back["auc"] == result["auc"]
    assert back["clips"] == json.loads(json.dumps(result["clips"]))
    assert back["latency_samples_ms"]["total"] == result["latency_samples_ms"]["total"]
    rows = [json.loads(x) for x in (run / "scores.jsonl").read_text().splitlines()]
    assert len(rows) == result["counts"]["n_objects"]
    assert {r["label"] for r in rows} == {0, 1}
    assert "clips" not in summary_of(result)
    with pytest.raises(InputError, match="already exists"):
        write_run(result, run)
    with pytest.raises(InputError, match="not an evaluation run"):
        read_run(tmp_path)


def test_missing_split_and_dataset(tmp_path):
    with pytest.raises(InputError):
        split_paths(tmp_path, "test")
    (tmp_path / "dataset.json").write_text(
        json.dumps({"format": "eventad-dataset", "format_version": 1, "splits": {"train": []}})
    )
    with pytest.raises(InputError, match="no such split"):
        split_paths(tmp_path, "test")
    with pytest.raises(InputError, match="no clips"):
        split_paths(tmp_path, "train")


# --------------------------------------------------------------------------------------------
# published-code fidelity (issue 12): which objects are scored, both logits, --score logit
# --------------------------------------------------------------------------------------------

EPS32 = float(np.finfo(np.float32).eps)


class RelabelledClip(LabelledClip):
    """A LabelledClip whose boxes carry other track ids (and optionally no events at all)."""

    def __init__(self, ids, *, events: bool = True, **kw) -> None:
        super().__init__(**kw)
        self.ids = np.asarray(ids, np.int64)
        if not events:
            self.events = self.events[:0]

    def boxes_at_frame(self, i: int):
        _, boxes = super().boxes_at_frame(i)
        return self.ids, boxes


def test_rows_carry_logits_prob_and_the_chosen_score(tiny_bundle, clips):
    bundle = load_bundle(tiny_bundle)
    backend = OnnxBackend(bundle, threads=1)
    rp = run_clip(clips[0], backend, bundle.config, score="prob").rows
    rl = run_clip(clips[0], backend, bundle.config, score="logit").rows
    assert len(rp) == len(rl) > 0
    for a, b in zip(rp, rl, strict=True):
        assert a["logits"] == b["logits"] and a["prob"] == b["prob"]  # deterministic run
        assert len(a["logits"]) == 2
        assert a["score"] == a["prob"]
        assert b["score"] == b["logits"][1]  # the published evaluation's raw logit
        l0, l1 = a["logits"]
        # float32 softmax in head.onnx vs float64 here: a few eps32 of a value < 1
        assert a["prob"] == pytest.approx(1 / (1 + np.exp(l0 - l1)), abs=4 * EPS32)
    with pytest.raises(InputError, match="score"):
        run_clip(clips[0], backend, bundle.config, score="softmax")


def test_scored_ids_and_non_zero_features(tiny_bundle):
    bundle = load_bundle(tiny_bundle)
    backend = OnnxBackend(bundle, threads=1)
    cfg = bundle.config
    clip = RelabelledClip([31, 0, 7], n_frames=3)
    res = run_clip(clip, backend, cfg, published_eval=True)
    assert {r["track_id"] for r in res.rows} == {7}  # published: ids outside 1..30 never scored
    assert all(f["objects"] == 1 and f["boxes"] == 3 for f in res.frames)
    res = run_clip(clip, backend, cfg)  # deployment default: every positive id
    assert {r["track_id"] for r in res.rows} == {7, 31}
    assert all(f["objects"] == 2 and f["boxes"] == 3 for f in res.frames)
    # shuffled ids: forward visits them ascending
    res = run_clip(RelabelledClip([3, 1, 2], n_frames=2), backend, cfg)
    assert [r["track_id"] for r in res.rows] == [1, 2, 3, 1, 2, 3]
    # no events -> no nodes -> zero features -> nothing is scored, no state is created
    res = run_clip(RelabelledClip([1, 2, 3], events=False, n_frames=2), backend, cfg)
    assert res.rows == [] and all(f["objects"] == 0 for f in res.frames)


def test_reset_every_forgets_track_states(tiny_bundle, clips):
    bundle = load_bundle(tiny_bundle)
    backend = OnnxBackend(bundle, threads=1)
    cfg = bundle.config
    clip = clips[2]  # 6 frames
    base = run_clip(clip, backend, cfg).rows
    same = run_clip(clip, backend, cfg, reset_every=len(clip.frame_times_us)).rows
    assert [r["logits"] for r in same] == [r["logits"] for r in base]
    one = run_clip(clip, backend, cfg, reset_every=1).rows  # every frame from zero states
    two = run_clip(clip, backend, cfg, reset_every=2).rows
    for a, b, c in zip(base, one, two, strict=True):
        if a["frame"] == 0:
            assert a["logits"] == b["logits"]  # frame 0 starts from zeros in every mode
        if a["frame"] % 2 == 0:
            assert c["logits"] == b["logits"]  # reset before frames 0, 2, 4
    assert any(a["logits"] != b["logits"] for a, b in zip(base, one, strict=True))
    with pytest.raises(InputError, match="reset_every"):
        run_clip(clip, backend, cfg, reset_every=0)


def test_logit_scoring_metrics_equal_decisions_on_raw_logits(tiny_bundle, clips):
    bundle = load_bundle(tiny_bundle)
    backend = OnnxBackend(bundle, threads=1)
    rows = [run_clip(c, backend, bundle.config, score="logit").rows for c in clips]
    logits = np.array([r["score"] for rr in rows for r in rr])
    # a threshold inside the observed logits (EvalOptions takes thresholds in [0, 1])
    inside = logits[(logits >= 0) & (logits <= 1)]
    th = float(np.median(inside)) if inside.size else 0.5
    opts = EvaluateOptions(threads=1, score="logit", metrics=EvalOptions(mtta_threshold=th))
    r = evaluate_bundle(tiny_bundle, None, "test", opts, clips=clips)
    y = [
        int(c.object_labels([x["track_id"]], x["t_us"])[0])
        for c, rr in zip(clips, rows)
        for x in rr
    ]
    assert r["score"] == "logit"
    assert r["auc"] == pytest.approx(roc_auc_score(y, logits), abs=1e-12)
    assert r["ap"] == pytest.approx(average_precision_score(y, logits), abs=1e-12)
    for rr, series in zip(rows, r["clips"], strict=True):
        # first alarm by hand: the first frame whose max raw logit is >= th
        best: dict[int, float] = {}
        for x in rr:
            best[x["t_us"]] = max(best.get(x["t_us"], -np.inf), x["score"])
        alarms = [t for t in sorted(best) if best[t] >= th]
        assert series["first_alarm_us"] == (alarms[0] if alarms else None)
    with pytest.raises(InputError, match="score"):
        EvaluateOptions(score="logits")
    with pytest.raises(InputError, match="DoTA"):
        EvaluateOptions(score="logit", metrics=EvalOptions(frame_style="dota"))


def test_logit_thresholds_map_exactly_through_sigmoid(clips):
    """Rows with raw logits straddling 0.5: every `>= 0.5` decision in metric space is the raw
    logit's, and ranks are kept (fabricated rows, so the logits cover both sides)."""
    from eventad.runtime.eval.evaluate import clip_series, metric_options, metric_score
    from eventad.runtime.loops.batch import ClipResult

    clip = clips[0]
    rng = np.random.default_rng(0)
    res = ClipResult()
    for i, t in enumerate(clip.frame_times_us.tolist()):
        for k in (1, 2, 3):
            res.rows.append({"t_us": t, "frame": i, "track_id": k, "score": rng.uniform(-3, 3)})
    res.rows[4]["score"] = 0.5  # exactly at the threshold: an alarm (>=)
    opt = metric_options(EvalOptions(mtta_threshold=0.5), "logit")
    cs = clip_scores(clip, res, "c", "logit")
    series = clip_series(clip, cs, res, None, opt.mtta_threshold)
    best: dict[int, float] = {}
    for x in res.rows:
        best[x["t_us"]] = max(best.get(x["t_us"], -np.inf), x["score"])
    alarms = [t for t in sorted(best) if best[t] >= 0.5]
    assert series["first_alarm_us"] == alarms[0]
    got = [s for objs in cs.objects for _, s, _ in objs]
    raw = [x["score"] for x in res.rows]
    assert np.array_equal(np.argsort(got, kind="stable"), np.argsort(raw, kind="stable"))
    assert all((g >= opt.mtta_threshold) == (r >= 0.5) for g, r in zip(got, raw, strict=True))
    base = EvalOptions().mresponse_thresholds
    assert opt.mresponse_thresholds == tuple(1 / (1 + np.exp(-t)) for t in base)
    assert metric_score(0.3, "prob") == 0.3


def test_cli_run_score_logit_writes_both_logits(tiny_bundle, tmp_path, capsys):
    from eventad.cli import main
    from eventad.sim.writer import ClipOptions, simulate_clip, write_clip

    clip = write_clip(
        simulate_clip(ClipOptions(scenario="normal", seed=0, n_frames=3)), tmp_path / "c"
    )
    out = {}
    for mode in ("prob", "logit"):
        path = tmp_path / f"{mode}.jsonl"
        argv = ["run", str(tiny_bundle), str(clip), "--out", str(path), "--score", mode, "--json"]
        assert main(argv) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["score"] == mode
        out[mode] = [json.loads(x) for x in path.read_text().splitlines()]
    assert len(out["prob"]) == len(out["logit"]) > 0
    for a, b in zip(out["prob"], out["logit"], strict=True):
        assert a["logits"] == b["logits"] and len(a["logits"]) == 2
        assert a["score"] == a["prob"] and b["score"] == b["logits"][1]
    assert main(["run", str(tiny_bundle), str(clip), "--score", "softmax"]) == 2
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    assert "--score {prob,logit}" in capsys.readouterr().out
