"""The runtime (onnxruntime + numpy LUT graph layers) computes what the torch reference computes."""

from __future__ import annotations

import numpy as np

from eventad.export.model import TorchBackend, build_model
from eventad.runtime.bundle import load_bundle
from eventad.runtime.config import load_config
from eventad.runtime.pipeline import OnnxBackend, run_clip
from tests.conftest import synthetic_clip


def _scores(result):
    return np.array([r["score"] for r in result.rows]), [
        (r["frame"], r["track_id"]) for r in result.rows
    ]


def test_runtime_scores_equal_torch_reference(tiny_bundle):
    cfg = load_config("tiny")
    clip = synthetic_clip(n_frames=5)
    runtime = run_clip(clip, OnnxBackend(load_bundle(tiny_bundle)), cfg)
    reference = run_clip(clip, TorchBackend(build_model(cfg, seed=0)), cfg)
    s_rt, keys_rt = _scores(runtime)
    s_ref, keys_ref = _scores(reference)
    assert keys_rt == keys_ref and len(keys_rt) == 15
    np.testing.assert_allclose(s_rt, s_ref, atol=1e-4, rtol=0)
    assert np.ptp(s_ref) > 1e-4  # scores differ between objects/frames: the check is not vacuous
    other = run_clip(clip, TorchBackend(build_model(cfg, seed=1)), cfg)
    assert np.max(np.abs(_scores(other)[0] - s_ref)) > 1e-3  # another model is told apart


def test_summary_keys(tiny_bundle):
    cfg = load_config("tiny")
    res = run_clip(synthetic_clip(n_frames=3), OnnxBackend(load_bundle(tiny_bundle)), cfg)
    s = res.summary()
    assert s["frames"] == 3 and s["events_per_s"] > 0 and s["frames_per_s"] > 0
    for stage in ("cnn", "graph", "head", "total"):
        assert s["latency_ms"][stage]["p99"] >= s["latency_ms"][stage]["p50"] > 0
