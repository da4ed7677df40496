"""Tests of eventad.runtime.eval.metrics.

Ranking metrics (AUC, AP, AUC-Frame) are compared with scikit-learn, the independent reference,
to 1e-12 on random and heavily tied scores. mTTA and mResponse are checked on small clips whose
answers are worked out by hand in the comments.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from sklearn.metrics import average_precision_score, roc_auc_score

from eventad.runtime.core.errors import InputError
from eventad.runtime.eval.metrics import (
    MRESPONSE_THRESHOLDS,
    ClipScores,
    EvalOptions,
    auc_frame_dota,
    auc_frame_rol,
    average_precision,
    evaluate_clips,
    frame_time_us,
    frame_times_us,
    frames_dota,
    frames_rol,
    mresponse,
    mtta,
    mtta_sweep,
    object_ap,
    object_auc,
    positive_probability,
    roc_auc,
    sweep_thresholds,
    throughput,
)

TOL = 1e-12


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------


def _scores(rng: np.random.Generator, n: int, ties: str) -> np.ndarray:
    """Scores in [0, 1]: continuous, rounded to 1 or 0 decimals (heavy ties), or 4 levels."""
    s = rng.random(n)
    if ties == "round1":
        return np.round(s, 1)
    if ties == "round0":
        return np.round(s, 0)
    if ties == "levels":
        return rng.integers(0, 4, n) / 3.0
    return s


def _raw_clip(rng: np.random.Generator, name: str, ties: str, n_frames: int = 12) -> dict:
    """A random clip as plain Python lists (the reference side reads these, not ClipScores)."""
    fps = 10.0
    times = [frame_time_us(i, fps) for i in range(n_frames)]
    objects = []
    for _ in range(n_frames):
        k = int(rng.integers(0, 4))  # 0 objects happens: empty frames
        ids = rng.choice(30, size=k, replace=False)
        sc = _scores(rng, k, ties)
        lab = rng.random(k) < 0.3
        objects.append([(int(i), float(s), int(b)) for i, s, b in zip(ids, sc, lab, strict=True)])
    a = int(rng.integers(0, n_frames - 2))
    b = int(rng.integers(a + 1, n_frames + 1))
    return {
        "clip_id": name,
        "frame_times_us": times,
        "objects": objects,
        "fps": fps,
        "anomaly_start_us": frame_time_us(a, fps),
        "anomaly_end_us": frame_time_us(b, fps),
        "accident_us": frame_time_us(min(a + 1, n_frames - 1), fps),
    }


def _random_clips(seed: int, ties: str, n_clips: int = 8) -> tuple[list[dict], list[ClipScores]]:
    rng = np.random.default_rng(seed)
    raws = [_raw_clip(rng, f"c{i}", ties) for i in range(n_clips)]
    return raws, [ClipScores(**copy.deepcopy(r)) for r in raws]


def _clip(name, scores_per_frame, *, fps=10.0, times=None, **kw) -> ClipScores:
    """A clip whose frame f holds one object per score (track ids 1.., label 0)."""
    if times is None:
        times = [frame_time_us(i, fps) for i in range(len(scores_per_frame))]
    objects = [[(k + 1, s, 0) for k, s in enumerate(fr)] for fr in scores_per_frame]
    return ClipScores(name, times, objects, fps, **kw)


TIES = ["continuous", "round1", "round0", "levels"]


# ------------------------------------------------------------------------------------------
# AUC and AP against scikit-learn
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ties", TIES)
@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("n", [2, 7, 100, 2000])
def test_auc_ap_match_sklearn_fixed_seeds(seed: int, ties: str, n: int) -> None:
    rng = np.random.default_rng(1000 * seed + n)
    y = rng.integers(0, 2, n)
    y[0], y[-1] = 0, 1  # both classes
    s = _scores(rng, n, ties)
    assert abs(roc_auc(y, s) - roc_auc_score(y, s)) <= TOL
    assert abs(average_precision(y, s) - average_precision_score(y, s)) <= TOL


@settings(max_examples=200, derandomize=True, deadline=None, database=None)
@given(
    st.lists(
        st.tuples(
            st.booleans(),
            st.one_of(
                st.sampled_from([0.0, 0.25, 0.5, 1.0]), st.floats(-1e6, 1e6, allow_nan=False)
            ),
        ),
        min_size=2,
        max_size=60,
    )
)
def test_auc_ap_match_sklearn_hypothesis(pairs: list[tuple[bool, float]]) -> None:
    y = np.array([p[0] for p in pairs], dtype=int)
    s = np.array([p[1] for p in pairs])
    assume(0 < y.sum() < y.size)
    assert abs(roc_auc(y, s) - roc_auc_score(y, s)) <= TOL
    assert abs(average_precision(y, s) - average_precision_score(y, s)) <= TOL


def test_auc_ap_small_hand_cases() -> None:
    # all tied: the ROC curve is the diagonal, AUC 0.5
    assert roc_auc([0, 1], [0.5, 0.5]) == 0.5
    # AP, scores (0.9, 0.9, 0.1), labels (1, 0, 1): threshold 0.9 -> TP 1, FP 1, P = 1/2, dR = 1/2;
    # threshold 0.1 -> TP 2, FP 1, P = 2/3, dR = 1/2. AP = 1/4 + 1/3 = 7/12.
    assert average_precision([1, 0, 1], [0.9, 0.9, 0.1]) == pytest.approx(7 / 12, abs=TOL)
    # AUC of the same: pairs (pos, neg) = (0.9 vs 0.9) tie 1/2, (0.1 vs 0.9) 0 -> 1/4
    assert roc_auc([1, 0, 1], [0.9, 0.9, 0.1]) == pytest.approx(0.25, abs=TOL)


def test_inputs_are_not_modified() -> None:
    rng = np.random.default_rng(3)
    y = rng.integers(0, 2, 50).astype(np.int32)
    y[:2] = [0, 1]
    s = np.round(rng.random(50), 1).astype(np.float32)
    y0, s0 = y.copy(), s.copy()
    y.setflags(write=False)  # any in-place write would raise
    s.setflags(write=False)
    roc_auc(y, s)
    average_precision(y, s)
    assert np.array_equal(y, y0) and y.dtype == np.int32
    assert np.array_equal(s, s0) and s.dtype == np.float32
    # float32 scores are used as they are (exact widening), so the result equals sklearn's
    assert abs(roc_auc(y, s) - roc_auc_score(y0, s0)) <= TOL


def test_clip_inputs_are_copied_and_scores_kept() -> None:
    raws, clips = _random_clips(5, "round1", n_clips=4)
    frozen_raws = copy.deepcopy(raws)
    times = np.array(raws[0]["frame_times_us"])
    clip = ClipScores("x", times, raws[0]["objects"], 10.0)
    times[0] = -5  # a later change of the caller's array does not reach the clip
    assert clip.frame_times_us[0] == 0
    evaluate_clips(clips, EvalOptions(frame_style="dota"))
    frames_dota(clips, "minmax")
    assert raws == frozen_raws
    # scores reach the metrics exactly as given: the frame score is the max object score
    for raw, c in zip(raws, clips, strict=True):
        given = [max(o[1] for o in fr) if fr else None for fr in raw["objects"]]
        got = [None if np.isnan(v) else float(v) for v in c.frame_scores]
        assert got == given
        assert c.object_scores.tolist() == [o[1] for fr in raw["objects"] for o in fr]
    with pytest.raises(ValueError):
        clips[0].frame_scores[0] = 1.0  # read-only


# ------------------------------------------------------------------------------------------
# object level and AUC-Frame against scikit-learn
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ties", TIES)
@pytest.mark.parametrize("seed", range(3))
def test_object_level_matches_sklearn(seed: int, ties: str) -> None:
    raws, clips = _random_clips(seed, ties)
    y = [o[2] for r in raws for fr in r["objects"] for o in fr]
    s = [o[1] for r in raws for fr in r["objects"] for o in fr]
    assert abs(object_auc(clips) - roc_auc_score(y, s)) <= TOL
    assert abs(object_ap(clips) - average_precision_score(y, s)) <= TOL


def _ref_frames_rol(raws: list[dict], empty: str) -> tuple[list[int], list[float]]:
    y, s = [], []
    for r in raws:
        for fr in r["objects"]:
            if not fr and empty == "skip":
                continue
            y.append(int(any(o[2] for o in fr)))
            s.append(max((o[1] for o in fr), default=0.0))
    return y, s


def _ref_frames_dota(raws: list[dict], empty: str, normalise: str):
    y, s = [], []
    for r in raws:
        vy, vs = [], []
        for t, fr in zip(r["frame_times_us"], r["objects"], strict=True):
            if not fr and empty == "skip":
                continue
            vy.append(int(r["anomaly_start_us"] <= t < r["anomaly_end_us"]))
            vs.append(max((o[1] for o in fr), default=0.0))
        if normalise == "minmax" and vs:
            lo, hi = min(vs), max(vs)
            vs = [(v - lo) / (hi - lo + 1e-6) for v in vs]
        y += vy
        s += vs
    return y, s


@pytest.mark.parametrize("empty", ["skip", "zero"])
@pytest.mark.parametrize("ties", TIES)
@pytest.mark.parametrize("seed", range(3))
def test_auc_frame_rol_matches_sklearn(seed: int, ties: str, empty: str) -> None:
    raws, clips = _random_clips(seed, ties)
    y, s = _ref_frames_rol(raws, empty)
    assert abs(auc_frame_rol(clips, empty) - roc_auc_score(y, s)) <= TOL
    got_y, got_s = frames_rol(clips, empty)
    assert got_y.tolist() == y and got_s.tolist() == s


@pytest.mark.parametrize("normalise", ["minmax", "none"])
@pytest.mark.parametrize("empty", ["skip", "zero"])
@pytest.mark.parametrize("ties", TIES)
@pytest.mark.parametrize("seed", range(3))
def test_auc_frame_dota_matches_sklearn(seed: int, ties: str, empty: str, normalise: str) -> None:
    raws, clips = _random_clips(seed, ties)
    y, s = _ref_frames_dota(raws, empty, normalise)
    assert abs(auc_frame_dota(clips, normalise, empty) - roc_auc_score(y, s)) <= TOL


def test_dota_window_is_end_exclusive_on_frame_indices() -> None:
    # DoTA window [2, 4) in frame indices at 30 fps: frames 2 and 3 are anomalous, 4 is not
    fps = 30.0
    clip = _clip(
        "w",
        [[0.1]] * 6,
        fps=fps,
        anomaly_start_us=frame_time_us(2, fps),
        anomaly_end_us=frame_time_us(4, fps),
    )
    assert clip.frame_in_window.tolist() == [0, 0, 1, 1, 0, 0]
    assert frame_times_us(3, fps).tolist() == [0, 33333, 66667]


# ------------------------------------------------------------------------------------------
# mTTA (hand-worked)
# ------------------------------------------------------------------------------------------


def _mtta_clips() -> list[ClipScores]:
    # 10 fps: frame f at t = f * 0.1 s
    a = _clip("A", [[0.1], [], [0.2, 0.6], [0.3], [0.7], [0.9]], accident_us=500_000)
    b = _clip("B", [[0.1], [0.2], [0.4], [0.3], [0.1], [0.8]], accident_us=300_000)
    c = _clip("C", [[0.1], [0.2], [0.4], [0.3], [0.1], [0.45]], accident_us=300_000)
    d = _clip("D", [[0.9]] * 6)  # negative: ignored by mTTA
    return [a, b, c, d]


def test_mtta_fixed_threshold_hand_worked() -> None:
    # thr 0.5: A first >= 0.5 at frame 2 (t 0.2 s): TTA = 0.5 - 0.2 = 0.3 s
    #          B first at frame 5 (0.5 s), accident 0.3 s: max(0.3 - 0.5, 0) = 0 (detected late)
    #          C never: not detected. mTTA = (0.3 + 0) / 2 = 0.15 s, 2 of 3 detected, 1 before.
    r = mtta(_mtta_clips())
    assert r.mtta_s == pytest.approx(0.15, abs=TOL)
    assert (r.n_positive, r.n_detected, r.n_detected_before) == (3, 2, 1)
    assert r.tta_s[2] is None
    assert r.tta_s[0] == pytest.approx(0.3, abs=TOL) and r.tta_s[1] == 0.0
    # thr 0.65: A first >= 0.65 at frame 4 (0.7, t 0.4 s): 0.1 s; B frame 5: 0; C never.
    r = mtta(_mtta_clips(), threshold=0.65)
    assert r.mtta_s == pytest.approx(0.05, abs=TOL)
    # the empty frame 1 of A never alarms, even at threshold 0
    assert mtta(_mtta_clips()[:1], threshold=0.0).tta_s[0] == pytest.approx(0.5, abs=TOL)


def test_mtta_uses_true_frame_times_not_frame_ids() -> None:
    # same scores, frames 0.25 s apart (uneven: a dropped frame): first alarm at t = 0.5 s,
    # accident at 1.25 s -> 0.75 s (frame ids times 1/10 s would give 0.3 s)
    clip = _clip(
        "T",
        [[0.1], [0.2], [0.6], [0.3]],
        times=[0, 250_000, 500_000, 1_000_000],
        accident_us=1_250_000,
    )
    assert mtta([clip]).mtta_s == pytest.approx(0.75, abs=TOL)


def _sweep_clips() -> list[ClipScores]:
    # 10 fps. P1 accident 0.3 s: counted frames t < 0.3 s: scores 0.2, 0.7, 0.95
    p1 = _clip("P1", [[0.2], [0.7], [0.95], [0.99]], accident_us=300_000)
    # P2 accident 0.2 s: counted 0.3, 0.3; frame 2 (0.7 at t = accident) and 3 are not counted
    p2 = _clip("P2", [[0.3], [0.3], [0.7], [0.1]], accident_us=200_000)
    n1 = _clip("N1", [[0.15], [0.5], [0.4], [0.2]])  # negative: all frames counted
    return [p1, p2, n1]


def test_mtta_sweep_hand_worked() -> None:
    # min counted score 0.15 (P2's 0.1 is after its accident); step 0.25 ->
    # thresholds 0.15, 0.40, 0.65, 0.90.
    #  0.15: P1 first frame 0 -> 0.3 s; P2 frame 0 -> 0.2 s; N1 alarms.
    #        recall 2/2, mean TTA 0.25 s, precision 2/3
    #  0.40: P1 frame 1 (0.7) -> 0.2 s; P2 no; N1 alarms (0.5): recall 1/2, 0.2 s, precision 1/2
    #  0.65: P1 frame 1 -> 0.2 s; N1 no: recall 1/2, 0.2 s, precision 1
    #  0.90: P1 frame 2 (0.95) -> 0.1 s: recall 1/2, 0.1 s, precision 1
    # by recall: 0.5 -> max(0.2, 0.2, 0.1) = 0.2; 1.0 -> 0.25. mTTA = (0.2 + 0.25) / 2 = 0.225 s
    r = mtta_sweep(_sweep_clips(), step=0.25)
    assert r.thresholds == pytest.approx([0.15, 0.40, 0.65, 0.90])
    assert r.recall.tolist() == [1.0, 0.5, 0.5, 0.5]
    assert r.precision == pytest.approx([2 / 3, 0.5, 1.0, 1.0])
    assert r.mean_tta_s == pytest.approx([0.25, 0.2, 0.2, 0.1])
    assert r.recalls.tolist() == [0.5, 1.0]
    assert r.tta_by_recall_s == pytest.approx([0.2, 0.25])
    assert r.mtta_s == pytest.approx(0.225, abs=TOL)
    # TTA at recall 80%: nearest distinct recall is 1.0 (|1 - .8| = .2 < |.5 - .8| = .3)
    assert r.recall_used == 1.0 and r.tta_at_recall_s == pytest.approx(0.25)
    r30 = mtta_sweep(_sweep_clips(), step=0.25, recall_target=0.3)
    assert r30.recall_used == 0.5 and r30.tta_at_recall_s == pytest.approx(0.2)


def test_sweep_thresholds_range() -> None:
    th = sweep_thresholds(0.9955)  # 0.9955, 0.9965, ..., 0.9995 (< 1)
    assert th.size == 5 and th[0] == 0.9955 and th[-1] < 1.0
    assert sweep_thresholds(-3.0)[0] == 0.0 and sweep_thresholds(-3.0).size == 1000


# ------------------------------------------------------------------------------------------
# mResponse (hand-worked)
# ------------------------------------------------------------------------------------------


def _response_clips() -> list[ClipScores]:
    # R1: 20 fps frames at 0, 50, 100, 150 ms; end = 150 + 50 = 200 ms; anomaly from 60 ms.
    # Updates between frames: (10 ms, 0.35) (40, 0.05) (70, 0.25) (95, 0.55) (120, 0.85);
    # T_inference 2 ms.
    r1 = _clip(
        "R1",
        [[0.1]] * 4,
        fps=20.0,
        anomaly_start_us=60_000,
        anomaly_end_us=200_000,
        update_times_us=[10_000, 40_000, 70_000, 95_000, 120_000],
        update_scores=[0.35, 0.05, 0.25, 0.55, 0.85],
        latency_us=2_000,
    )
    # R2: no updates -> frame scores at frame times: (0, 0.2) (50, 0.6) (150, 0.95); frame 2 is
    # empty. Anomaly from 40 ms, no latency.
    r2 = _clip(
        "R2",
        [[0.2], [0.6, 0.1], [], [0.95]],
        fps=20.0,
        anomaly_start_us=40_000,
        anomaly_end_us=150_000,
    )
    n = _clip("N", [[0.99]] * 4, fps=20.0)  # no anomaly: not part of mResponse
    return [r1, r2, n]


def test_mresponse_hand_worked() -> None:
    ths = (0.3, 0.5, 0.9)
    # th 0.3: R1 alarms at 10 (before 60: early), 95, 120 -> first >= 60 is 95: 35 + 2 = 37 ms
    #         R2 alarms at 50, 150 -> 50 - 40 = 10 ms.          mean (37 + 10) / 2 = 23.5 ms
    # th 0.5: R1 95 -> 37 ms; R2 50 -> 10 ms.                   mean 23.5 ms
    # th 0.9: R1 none -> penalised: end 200 - 60 + 2 = 142 ms; R2 150 - 40 = 110 ms. mean 126 ms
    # mResponse = (23.5 + 23.5 + 126) / 3 = 57.666.. ms
    r = mresponse(_response_clips(), ths)
    assert r.response_s == pytest.approx((0.0235, 0.0235, 0.126), abs=TOL)
    assert r.mresponse_s == pytest.approx(0.173 / 3, abs=TOL)
    assert r.n_detected == (2, 2, 1) and r.n_undetected == (0, 0, 1) and r.n_early == (1, 0, 0)
    assert r.n_clips == 2
    # exclude: th 0.9 keeps R2 only -> 110 ms; (23.5 + 23.5 + 110) / 3 = 52.333.. ms
    r = mresponse(_response_clips(), ths, undetected="exclude")
    assert r.response_s[2] == pytest.approx(0.110, abs=TOL)
    assert r.mresponse_s == pytest.approx(0.157 / 3, abs=TOL)
    # clamp: th 0.3 R1's first alarm is at 10 ms -> max(10 - 60, 0) + 2 = 2 ms; R2 10 ms -> 6 ms
    # (6 + 23.5 + 126) / 3 = 51.833.. ms
    r = mresponse(_response_clips(), ths, early="clamp")
    assert r.response_s[0] == pytest.approx(0.006, abs=TOL)
    assert r.mresponse_s == pytest.approx(0.1555 / 3, abs=TOL)


def test_mresponse_occurrence_accident_and_all_excluded() -> None:
    # R2 with T_occurrence = accident at 100 ms: th 0.3 alarms 50 (early), 150 -> 50 ms
    r2 = _clip("R2", [[0.2], [0.6], [], [0.95]], fps=20.0, accident_us=100_000)
    r = mresponse([r2], (0.3,), occurrence="accident")
    assert r.mresponse_s == pytest.approx(0.05, abs=TOL) and r.n_early == (1,)
    # nothing reaches 0.99: excluded everywhere -> undefined (None), never a made-up number
    r = mresponse([r2], (0.99,), occurrence="accident", undetected="exclude")
    assert r.response_s == (None,) and r.mresponse_s is None and r.n_undetected == (1,)


def test_mresponse_default_thresholds() -> None:
    assert pytest.approx([0.1 * k for k in range(1, 10)]) == MRESPONSE_THRESHOLDS
    assert len(mresponse(_response_clips()).thresholds) == 9


# ------------------------------------------------------------------------------------------
# throughput, probabilities, the table
# ------------------------------------------------------------------------------------------


def test_throughput_counts_frames_not_boxes() -> None:
    t = throughput(120, 0.5, n_events=3_000_000)
    assert t.fps == 240.0 and t.events_per_s == 6_000_000.0
    assert throughput(10, 2.0).events_per_s is None


def test_positive_probability_is_softmax() -> None:
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 5, (20, 2))
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    ref = e[:, 1] / e.sum(axis=1)
    assert np.allclose(positive_probability(logits), ref, rtol=0, atol=1e-15)
    assert positive_probability([[1000.0, -1000.0], [-1000.0, 1000.0]]).tolist() == [0.0, 1.0]


def test_evaluate_clips_table() -> None:
    raws, clips = _random_clips(11, "round1")
    out = evaluate_clips(clips)
    json.dumps(out)  # plain JSON values
    assert out["auc"] == object_auc(clips) and out["ap"] == object_ap(clips)
    assert out["auc_frame"] == auc_frame_rol(clips)
    assert out["mtta_s"] == mtta(clips).mtta_s
    assert out["mresponse_s"] == mresponse(clips).mresponse_s
    assert out["mtta_sweep_s"] == mtta_sweep(clips).mtta_s
    assert out["n_objects"] == sum(len(fr) for r in raws for fr in r["objects"])
    assert out["n_clips"] == 8 and out["n_positive_clips"] == 8
    assert len(out["mresponse"]["n_undetected"]) == 9
    dota = evaluate_clips(
        clips, EvalOptions.from_dict({"frame_style": "dota", "normalise": "none"})
    )
    assert dota["auc_frame"] == auc_frame_dota(clips, "none")


def test_metrics_import_no_torch_no_sklearn() -> None:
    code = (
        "import sys, eventad.runtime.eval.metrics; "
        "print(int('torch' in sys.modules), int('sklearn' in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["0", "0"]


# ------------------------------------------------------------------------------------------
# errors
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fn", [roc_auc, average_precision])
@pytest.mark.parametrize(
    ("labels", "scores", "match"),
    [
        ([1, 1, 1], [0.1, 0.2, 0.3], r"only one class present \(all 3 labels are 1\)"),
        ([0, 0], [0.1, 0.2], r"only one class present \(all 2 labels are 0\)"),
        (
            [0, 1, 1],
            [0.1, 0.2],
            r"labels and scores differ in length; expected 3 scores \(one per label\), got 2",
        ),
        ([0, 1, 1], [0.1, 0.2, float("nan")], r"scores: NaN score at index 2"),
        ([0, 1], [0.1, float("inf")], r"scores: infinite score at index 1"),
        ([0, 2], [0.1, 0.2], r"labels: label 1; expected 0 or 1, got 2"),
        ([0, 0.5], [0.1, 0.2], r"labels: label 1; expected 0 or 1, got 0.5"),
        ([float("nan"), 1], [0.1, 0.2], r"labels: label 0; expected 0 or 1, got nan"),
        ([0, 1], [[0.1], [0.2]], r"scores: expected a 1-D sequence, got shape \(2, 1\)"),
        ([], [], r"no samples"),
        (["a", "b"], [0.1, 0.2], r"labels: expected 0/1 or bool labels"),
    ],
)
def test_binary_metric_errors(fn, labels, scores, match) -> None:
    with pytest.raises(InputError, match=match):
        fn(labels, scores)


_T = [0, 100_000, 200_000]
_O = [[(1, 0.2, 0)], [(1, 0.4, 1)], []]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"objects": _O[:2]}, r"clip 'c': objects: one entry per frame; expected 3 frames"),
        (
            {"frame_times_us": [0, 100_000, 100_000]},
            r"clip 'c': frame_times_us: frame 2 is not after frame 1",
        ),
        ({"frame_times_us": [0, 1.5, 3]}, r"frame_times_us: frame_times_us\[1\].*got 1.5"),
        (
            {"objects": [[(1, 2.3, 0)], [], []]},
            r"objects\[0\]\[0\]\.score: expected a probability in \[0, 1\] \(softmax output, "
            r"not a logit\), got 2.3",
        ),
        ({"objects": [[(1, float("nan"), 0)], [], []]}, r"objects\[0\]\[0\]\.score"),
        ({"objects": [[(1, 0.2, 0), (1, 0.3, 0)], [], []]}, r"track 1 appears twice in frame 0"),
        ({"objects": [[(1, 0.2, 2)], [], []]}, r"objects\[0\]\[0\]\.label: expected 0 or 1"),
        ({"objects": [[(1, 0.2)], [], []]}, r"objects\[0\]\[0\]: expected \(track_id"),
        ({"fps": 0}, r"clip 'c': fps: expected a finite number > 0, got 0"),
        ({"anomaly_start_us": 100}, r"give both ends of the anomaly window"),
        ({"anomaly_start_us": 100, "anomaly_end_us": 100}, r"empty anomaly window"),
        ({"update_times_us": [0, 10]}, r"update_scores: give update_times_us and update_scores"),
        ({"update_times_us": [0, 10], "update_scores": [0.1]}, r"one score per update time"),
        ({"update_times_us": [10, 0], "update_scores": [0.1, 0.2]}, r"update 1 goes back"),
        ({"update_times_us": [0], "update_scores": [float("nan")]}, r"NaN score at index 0"),
        ({"update_times_us": [0], "update_scores": [3.0]}, r"update_scores\[0\].*not a logit"),
        ({"update_times_us": [900_000], "update_scores": [0.3]}, r"update after the clip end"),
        ({"latency_us": -1.0}, r"latency_us: expected a finite number >= 0"),
        ({"accident_us": "soon"}, r"accident_us: expected an integer time in microseconds"),
        ({"clip_id": ""}, r"ClipScores: clip_id: expected a non-empty string"),
    ],
)
def test_clip_scores_errors(kwargs, match) -> None:
    args = {"clip_id": "c", "frame_times_us": _T, "objects": _O, "fps": 10.0} | kwargs
    with pytest.raises(InputError, match=match):
        ClipScores(**args)


def _ok_clip(name: str = "c", **kw) -> ClipScores:
    return ClipScores(name, _T, _O, 10.0, **kw)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (
            lambda: auc_frame_rol([_ok_clip()], "drop"),
            r"AUC-Frame: empty_frames: expected 'skip' or 'zero', got 'drop'",
        ),
        (lambda: auc_frame_dota([_ok_clip()], "zscore"), r"normalise: expected 'minmax' or 'none'"),
        (lambda: mtta([_ok_clip()]), r"mTTA: accident_us: no positive clip"),
        (lambda: mtta([_ok_clip(accident_us=0)], threshold=1.5), r"threshold: expected a number"),
        (lambda: mtta_sweep([_ok_clip()]), r"mTTA sweep: accident_us: no positive clip"),
        (lambda: object_auc([_ok_clip(), _ok_clip()]), r"duplicate clip id.*got c"),
        (lambda: object_auc([]), r"clips: no clips"),
        (lambda: object_auc(["c"]), r"clips\[0\]: expected a ClipScores, got str"),
        (lambda: mresponse([_ok_clip(accident_us=0)]), r"mResponse: anomaly_start_us: no clip"),
        (
            lambda: mresponse([_ok_clip(accident_us=0)], undetected="ignore"),
            r"undetected: expected 'penalise' or 'exclude'",
        ),
        (lambda: EvalOptions.from_dict({"threshold": 0.5}), r"threshold: unknown option"),
        (lambda: EvalOptions(early="late"), r"EvalOptions: early: expected 'ignore' or 'clamp'"),
        (lambda: throughput(10, 0.0), r"throughput: wall_s: expected a finite number"),
        (lambda: throughput(10, 1.0, n_events=-1), r"n_events: expected an integer >= 0"),
        (lambda: positive_probability([1.0, 2.0, 3.0]), r"logits: expected shape \(\.\.\., 2\)"),
        (lambda: object_auc([_clip("z", [[0.2], [0.3]])]), r"object AUC: labels: only one class"),
    ],
)
def test_metric_errors(call, match) -> None:
    with pytest.raises(InputError, match=match):
        call()
