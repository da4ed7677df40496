"""`--published-eval`: the published test script's batching, state reset and id range, as one
switch; the deployment default scores any positive track id."""

from __future__ import annotations

import numpy as np
import pytest

from eventad.runtime.io.run_inputs import ArrayClip
from eventad.runtime.loops.batch import OnnxBackend, run_clip
from eventad.runtime.model.bundle import load_bundle
from eventad.runtime.model.object_features import frame_objects
from tests.conftest import synthetic_clip

N_FRAMES = 12


def _clip_with_ids(ids=(1, 31, 45)):
    clip = synthetic_clip(n_frames=N_FRAMES, seed=3)
    for i in range(N_FRAMES):
        _, boxes = clip.boxes[i]
        clip.boxes[i] = (np.array(ids, np.int64), boxes)
    return clip


def _from_frame(clip, start: int) -> ArrayClip:
    """Frames start.. of ``clip`` as a clip of their own (same events, boxes, images)."""
    n = len(clip.frame_times_us)
    sub = ArrayClip(
        clip.width,
        clip.height,
        clip.events,
        clip.frame_times_us[start:],
        None,
        {i - start: clip.boxes_at_frame(i) for i in range(start, n)},
    )
    sub.frame = lambda i: clip.frame(i + start)  # type: ignore[method-assign]
    return sub


@pytest.fixture(scope="module")
def runs(tiny_bundle):
    bundle = load_bundle(tiny_bundle)
    backend = OnnxBackend(bundle, threads=1)
    clip = _clip_with_ids()
    cfg = bundle.config
    return {
        "default": run_clip(clip, backend, cfg, decode=False),
        "published": run_clip(clip, backend, cfg, decode=False, published_eval=True),
        "published_from_6": run_clip(
            _from_frame(clip, 6), backend, cfg, decode=False, published_eval=True
        ),
    }


def test_published_ids_are_1_to_30_default_scores_every_id(runs):
    assert {r["track_id"] for r in runs["published"].rows} == {1}
    assert {r["track_id"] for r in runs["default"].rows} == {1, 31, 45}


def test_published_batches_of_six_and_reset(runs):
    """Frames 6..11 of the published run are one batch with a fresh state: exactly what the
    published run of the clip starting at frame 6 computes; the continuous run differs."""
    pub = [r for r in runs["published"].rows if r["frame"] >= 6]
    sub = runs["published_from_6"].rows
    assert len(pub) == len(sub) > 0
    for a, b in zip(pub, sub):
        assert (a["frame"] - 6, a["track_id"]) == (b["frame"], b["track_id"])
        assert a["logits"] == b["logits"]  # same inputs, same computation: bit-identical
    assert all(f["counts"]["batch_frames"] == 6 for f in runs["published"].frames)
    cont = {(r["frame"], r["track_id"]): r["logits"] for r in runs["default"].rows}
    assert any(cont[(a["frame"], a["track_id"])] != a["logits"] for a in pub)


def test_renumbered_ids_give_the_published_features(rng):
    """Deployment ids are the published computation on renumbered slots: same features, same
    order, whatever the ids' values."""
    n = 40
    q = rng.uniform(0, 1, (n, 2)).astype(np.float32)
    feats = rng.uniform(0, 1, (n, 8)).astype(np.float32)
    boxes = np.array([[10, 20, 60, 50], [100, 80, 40, 40], [200, 30, 30, 90]], np.float64)
    small = frame_objects(q, feats, boxes, np.array([5, 2, 9]), 320, 240, published_ids=True)
    big = frame_objects(q, feats, boxes, np.array([500, 200, 900]), 320, 240, published_ids=False)
    assert small.ids.tolist() == [2, 5, 9] and big.ids.tolist() == [200, 500, 900]
    np.testing.assert_array_equal(small.feats, big.feats)
    np.testing.assert_array_equal(small.boxes, big.boxes)
    capped = frame_objects(
        q, feats, boxes, np.array([500, 200, 900]), 320, 240, max_objects=2, published_ids=False
    )
    assert capped.ids.tolist() == [200, 500]  # the lowest max_objects ids
