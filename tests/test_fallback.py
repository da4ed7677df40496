"""The int8 fallback: bisection of the sensitivity order, bootstrap interval over clips, and the
"interval wider than the limit" decision."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from eventad.quantize import accuracy, bootstrap, quantizer
from eventad.quantize.options import QuantOptions
from eventad.runtime.eval.metrics import roc_auc

# ---- bisection --------------------------------------------------------------------------------


def _monotone(n_needed: int, calls: list):
    """An oracle that holds once the first ``n_needed`` layers are float (AUC drop in 1/64ths)."""

    def check(floats):
        calls.append(floats)
        drop = max(0, n_needed - len(floats)) / 64 + 1 / 128  # exact binary fractions
        return drop <= 1 / 64, drop, {}

    def linear(floats):
        _, drop, m = check(floats)
        return drop, m

    return check, linear


@pytest.mark.parametrize("n_layers", [2, 5, 64, 101])
def test_bisection_matches_linear_in_log_evaluations(n_layers):
    order = [f"l{i}" for i in range(n_layers)]
    for needed in range(0, n_layers + 1):
        calls: list = []
        check, linear = _monotone(needed, calls)
        lin = accuracy.fallback_search(linear, order, 1 / 64)
        n_linear = len(calls)
        calls.clear()
        res = accuracy.bisect_search(check, order)
        assert res.met == lin.met
        if lin.met:  # the same minimal prefix
            assert res.final.float_layers == lin.final.float_layers
            assert res.final.holds
        k_max = n_layers - 1
        bound = 1 + (1 + math.ceil(math.log2(k_max)) if k_max >= 1 else 0)
        assert len(calls) == res.evaluations <= bound
        if needed >= 4:  # the linear search pays one evaluation per layer
            assert n_linear == needed + 1 if lin.met else n_linear >= needed


def test_bisection_known_first_and_max_layers():
    calls: list = []
    check, _ = _monotone(10, calls)
    order = [f"l{i}" for i in range(64)]
    res = accuracy.bisect_search(check, order, first=(True, 0.0, {}))
    assert res.met and res.final.float_layers == () and calls == []
    res = accuracy.bisect_search(check, order, max_layers=9)  # 10 needed: never holds
    assert not res.met and calls == [(), tuple(order[:9])]
    calls.clear()
    res = accuracy.bisect_search(check, order, max_layers=0)
    assert not res.met and calls == [()]
    # every layer float leaves no int8: never counted, even where it would hold
    calls.clear()
    res = accuracy.bisect_search(check, order[:10])
    assert not res.met and all(len(c) < 10 for c in calls)


def test_bisection_on_a_non_monotone_oracle_returns_a_checked_boundary():
    holds_at = {0: False, 1: True, 2: False, 3: False, 4: True, 5: True, 6: True, 7: True}
    order = [f"l{i}" for i in range(8)]
    res = accuracy.bisect_search(lambda f: (holds_at[len(f)], None, {}), order)
    k = len(res.final.float_layers)
    seen = {len(s.float_layers): s.holds for s in res.steps}
    assert res.met and seen[k] and seen[k - 1] is False


# ---- bootstrap over clips ----------------------------------------------------------------------


def _clip_result(rng, n_clips, shift):
    """An evaluate_bundle-like result: clips with tracks of (label, score)."""
    clips = []
    for j in range(n_clips):
        tracks = {}
        for t in range(int(rng.integers(2, 6))):
            n = int(rng.integers(3, 12))
            lab = int(rng.random() < 0.3)
            sc = np.round(rng.random(n) * 0.6 + 0.3 * lab + shift * rng.random(), 2)  # ties
            tracks[str(t)] = {"t_us": list(range(n)), "score": sc.tolist(), "label": [lab] * n}
        clips.append({"clip_id": f"c{j}", "tracks": tracks})
    return {"clips": clips}


def _direct(fp32, int8, resamples, seed, level=0.95):
    """Resample clips with the same draws, concatenate, roc_auc on each bundle: reference."""
    a, b = bootstrap.clip_objects(fp32), bootstrap.clip_objects(int8)
    ids = list(a)
    counts = bootstrap.resample_counts(len(ids), resamples, seed)
    drops = []
    for row in counts:
        pick = [ids[j] for j in range(len(ids)) for _ in range(row[j])]
        la = np.concatenate([a[k][0] for k in pick])
        if la.min() == la.max():
            continue
        sa = np.concatenate([a[k][1] for k in pick])
        lb = np.concatenate([b[k][0] for k in pick])
        sb = np.concatenate([b[k][1] for k in pick])
        drops.append(roc_auc(la, sa) - roc_auc(lb, sb))
    q = 100 * np.array([(1 - level) / 2, (1 + level) / 2])
    return np.percentile(drops, q), len(drops)


def test_resample_counts_draw_each_resample_with_replacement():
    c = bootstrap.resample_counts(3, 500, seed=7)
    assert c.shape == (500, 3) and (c.sum(axis=1) == 3).all()
    rng = np.random.default_rng(7)
    draws = rng.integers(0, 3, size=(500, 3))
    assert (c == np.stack([np.bincount(r, minlength=3) for r in draws])).all()


def test_bootstrap_interval_matches_direct_resampling():
    rng = np.random.default_rng(11)
    fp32 = _clip_result(rng, 5, 0.0)
    int8 = {"clips": [dict(c) for c in fp32["clips"]]}
    for c in int8["clips"]:  # the same objects, perturbed scores
        c["tracks"] = {
            k: {**t, "score": (np.asarray(t["score"]) + rng.normal(0, 0.05, len(t["score"])))}
            for k, t in c["tracks"].items()
        }
    ci = bootstrap.auc_drop_interval(fp32, int8, resamples=400, seed=3)
    (lo, hi), valid = _direct(fp32, int8, 400, 3)
    # integer/half-integer sums are exact in float64; only divisions and the percentile
    # interpolation round: a few float64 eps of values <= 1
    tol = 8 * np.finfo(np.float64).eps
    assert ci.valid == valid and ci.n_clips == 5
    assert abs(ci.lo - lo) <= tol and abs(ci.hi - hi) <= tol
    la, sa = (np.concatenate(v) for v in zip(*bootstrap.clip_objects(fp32).values(), strict=True))
    lb, sb = (np.concatenate(v) for v in zip(*bootstrap.clip_objects(int8).values(), strict=True))
    assert abs(ci.drop - (roc_auc(la, sa) - roc_auc(lb, sb))) <= tol
    assert ci.lo <= ci.hi


def test_weighted_auc_is_roc_auc_of_duplicates():
    rng = np.random.default_rng(5)
    y = rng.integers(0, 2, 40)
    s = np.round(rng.random(40), 1)  # many ties
    w = rng.integers(0, 4, (6, 40))
    got = bootstrap.weighted_auc(y, s, w)
    for row, g in zip(w, got, strict=True):
        yy, ss = np.repeat(y, row), np.repeat(s, row)
        want = roc_auc(yy, ss) if 0 < yy.sum() < yy.size else np.nan
        assert (np.isnan(want) and np.isnan(g)) or abs(g - want) <= 4 * np.finfo(float).eps


def test_one_clip_has_no_interval_and_never_resolves():
    rng = np.random.default_rng(2)
    r = _clip_result(rng, 1, 0.0)
    r["clips"][0]["tracks"]["x"] = {"t_us": [0, 1], "score": [0.9, 0.1], "label": [1, 0]}
    ci = bootstrap.auc_drop_interval(r, r)
    assert ci.lo is None and ci.drop == 0.0 and math.isinf(ci.width) and not ci.resolves(1.0)


# ---- the "interval wider than the limit" decision ---------------------------------------------


def _fake_evaluate(auc_fp32: float, cost: float, gain: float, n_clips: int, spread: float):
    """evaluate_bundle stand-in: AUC = fp32 - cost + gain x (float layers), with ``n_clips``
    clips whose int8 positives move by ``spread`` x (clip index - middle): from clips int8
    ranks perfectly to clips it ranks backwards, so the interval is wide (0 when spread 0)."""
    from eventad.runtime.model.bundle import load_bundle

    calls: list = []

    def fake(bundle_dir, data, split, progress=None, engine=None):
        calls.append(bundle_dir)
        q = load_bundle(bundle_dir).manifest.get("quantization")
        k = 0 if q is None else len(q["float_layers"])
        clips = []
        for j in range(n_clips):  # fp32 separates perfectly; int8 by clip: good ... bad
            pos, neg = (0.9, 0.1) if q is None else (0.5 + spread * (j - (n_clips - 1) / 2), 0.4)
            tracks = {
                "1": {"t_us": [0, 1], "score": [pos, pos], "label": [1, 1]},
                "2": {"t_us": [0, 1], "score": [neg, neg], "label": [0, 0]},
            }
            clips.append({"clip_id": f"c{j}", "tracks": tracks})
        if progress:
            for j in range(n_clips):
                progress(j + 1, n_clips, f"c{j}")
        auc = auc_fp32 if q is None else auc_fp32 - cost + gain * k
        return {
            "auc": auc,
            "ap": 0.5,
            "auc_frame": 0.5,
            "mtta_s": 1.0,
            "mresponse_s": 0.5,
            "fps": 10.0,
            "clips": clips,
            "counts": {
                "n_clips": n_clips,
                "n_frames": 30,
                "n_objects": 10,
                "n_positive_objects": 2,
            },
        }

    return fake, calls


@pytest.fixture(scope="module")
def fb_dataset(tmp_path_factory):
    from tests.test_quantize import _write_clip

    root = tmp_path_factory.mktemp("fbdata") / "ds"
    _write_clip(root / "train/a", "rush-out", 0)
    _write_clip(root / "test/b", "normal", 3)
    splits = {"train": ["train/a"], "test": ["test/b"]}
    (root / "dataset.json").write_text(
        json.dumps({"format": "eventad-dataset", "format_version": 1, "splits": splits})
    )
    return root


def test_wide_interval_decides_on_per_output_errors(tiny_bundle, fb_dataset, tmp_path, monkeypatch):
    # int8 AUC drop 0.25 > limit 0.125, but 3 clips whose drops spread widely: not resolvable
    fake, calls = _fake_evaluate(0.75, 0.25, 0.0, n_clips=3, spread=0.3)
    monkeypatch.setattr(quantizer, "_evaluate", fake)
    lines: list[str] = []
    opts = QuantOptions(calib_frames=4, probe_frames=1, max_auc_drop=0.125, min_cosine=0.5)
    rep = quantizer.quantize_bundle(tiny_bundle, fb_dataset, tmp_path / "o", opts, log=lines.append)
    ci = rep["auc_drop_ci"]
    assert ci["width"] > 0.125 and ci["n_clips"] == 3 and ci["unit"] == "clip"
    fb = rep["fallback"]
    assert fb["decided_by"] == "per-output" and fb["resolvable"] is False
    assert "cosine >= 0.5" in fb["criterion"]
    assert rep["float_layers"] == []  # the per-output errors are fine: no noise chased
    assert len(calls) == 2  # fp32 and int8, nothing more
    assert any("wider than the limit" in s for s in lines)
    assert any("cannot resolve" in w for w in rep["warnings"])
    assert rep["auc_drop"] == 0.25  # reported as measured, next to its interval


def test_wide_interval_falls_back_on_per_output_errors_then_confirms(
    tiny_bundle, fb_dataset, tmp_path, monkeypatch
):
    fake, calls = _fake_evaluate(0.75, 0.25, 0.0, n_clips=3, spread=0.3)
    monkeypatch.setattr(quantizer, "_evaluate", fake)
    # min cosine 1.0 with at most 3 layers float: every other layer int8, never met
    opts = QuantOptions(
        calib_frames=4, probe_frames=1, max_auc_drop=0.125, min_cosine=1.0, max_float_layers=3
    )
    with pytest.raises(accuracy.AccuracyError, match="cosine >= 1.0"):
        quantizer.quantize_bundle(tiny_bundle, fb_dataset, tmp_path / "o", opts, log=print)
    assert len(calls) == 2  # the per-output search ran no end-to-end evaluation
    assert not (tmp_path / "o").exists()


def test_narrow_interval_decides_end_to_end_with_bisection(
    tiny_bundle, fb_dataset, tmp_path, monkeypatch
):
    # identical clips: every resample gives the same drop, interval width 0 <= limit
    fake, calls = _fake_evaluate(0.75, 0.375, 0.125, n_clips=3, spread=0.0)
    monkeypatch.setattr(quantizer, "_evaluate", fake)
    opts = QuantOptions(calib_frames=4, probe_frames=1, max_auc_drop=0.125)
    rep = quantizer.quantize_bundle(tiny_bundle, fb_dataset, tmp_path / "o", opts, log=print)
    fb = rep["fallback"]
    assert fb["decided_by"] == "end-to-end" and fb["resolvable"] is True
    n = len(rep["layers"])
    ranked = accuracy.rank_by_sensitivity({r["name"]: r["sensitivity"] for r in rep["layers"]})
    assert rep["float_layers"] == ranked[:2]  # 0.375 - 2 x 0.125 <= 0.125
    # fp32 + int8 + k_max + bisection steps: logarithmic, not one per layer
    assert len(calls) == fb["end_to_end_evaluations"] <= 3 + math.ceil(math.log2(n - 1))
    assert rep["auc_drop"] == 0.125


def test_fp32_evaluation_is_cached_across_runs(tiny_bundle, fb_dataset, tmp_path, monkeypatch):
    fake, calls = _fake_evaluate(0.75, 0.0, 0.0, n_clips=3, spread=0.0)
    monkeypatch.setattr(quantizer, "_evaluate", fake)
    opts = QuantOptions(calib_frames=4, probe_frames=1, decide="end-to-end")
    cache = tmp_path / "cache"
    reps = []
    for name in ("a", "b"):
        reps.append(
            quantizer.quantize_bundle(
                tiny_bundle, fb_dataset, tmp_path / name, opts, log=print, eval_cache=cache
            )
        )
    fp32_calls = [c for c in calls if c == tiny_bundle]
    assert len(calls) == 3 and len(fp32_calls) == 1  # fp32 once, int8 twice
    assert [r["fallback"]["fp32_cached"] for r in reps] == [False, True]
    assert reps[1]["auc_fp32"] == reps[0]["auc_fp32"] and len(list(cache.glob("*.json"))) == 1
    (fb_dataset / "dataset.json").touch()  # same bytes: same key
    before = len(calls)
    quantizer.quantize_bundle(
        tiny_bundle, fb_dataset, tmp_path / "c", opts, log=print, eval_cache=cache
    )
    assert len(calls) == before + 1
