"""The runtime (onnxruntime + numpy LUT graph layers) computes what the torch reference computes.

Tolerance (issue 11, tests/tolerance.py): the runtime's float32 scores are compared with the
same model in float64 (tests/reference64.py). Logits: ``max|z - z64| <= atol + rtol * max|z64|``
with ``rtol = weights_rtol(model)`` (K = widest fan-in, depth = number of weights, whole model);
probabilities: `prob_bound` (sigmoid is 1/4-Lipschitz). Another seed's model fails the bound.
"""

from __future__ import annotations

import numpy as np

from eventad.export.model import TorchBackend, build_model
from eventad.runtime.core.config import load_config
from eventad.runtime.loops.batch import OnnxBackend, run_clip
from eventad.runtime.model.bundle import load_bundle
from tests.conftest import synthetic_clip
from tests.reference64 import Float64Backend
from tests.tolerance import EPS32, assert_close_max, max_abs_error, prob_bound, weights_rtol


def _scores(result):
    return np.array([r["score"] for r in result.rows]), [
        (r["frame"], r["track_id"]) for r in result.rows
    ]


def test_runtime_scores_equal_torch_reference(tiny_bundle):
    cfg = load_config("tiny")
    clip = synthetic_clip(n_frames=5)
    model = build_model(cfg, seed=0)
    rtol = weights_rtol(model)
    runtime = OnnxBackend(load_bundle(tiny_bundle))
    for score in ("prob", "logit"):
        s_rt, keys_rt = _scores(run_clip(clip, runtime, cfg, score=score))
        s_ref, keys_ref = _scores(run_clip(clip, Float64Backend(model), cfg, score=score))
        assert keys_rt == keys_ref and len(keys_rt) == 15
        if score == "prob":
            bound = prob_bound(s_ref, rtol)
            assert max_abs_error(s_rt, s_ref) <= bound
        else:
            bound = 8 * EPS32 + rtol * float(np.abs(s_ref).max())
            assert_close_max(s_rt, s_ref, rtol=rtol, what="logits")
        # scores differ between objects/frames by more than the bound: the check is not vacuous
        assert np.ptp(s_ref) > 10 * bound
        other = run_clip(clip, TorchBackend(build_model(cfg, seed=1)), cfg, score=score)
        assert max_abs_error(_scores(other)[0], s_ref) > 10 * bound  # another model fails it


def test_summary_keys(tiny_bundle):
    cfg = load_config("tiny")
    res = run_clip(synthetic_clip(n_frames=3), OnnxBackend(load_bundle(tiny_bundle)), cfg)
    s = res.summary()
    assert s["frames"] == 3 and s["events_per_s"] > 0 and s["frames_per_s"] > 0
    for stage in ("cnn", "graph", "head", "total"):
        assert s["latency_ms"][stage]["p99"] >= s["latency_ms"][stage]["p50"] > 0
