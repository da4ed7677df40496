"""Tests of eventad.export.train: features, the batched head recurrence, loss, the loop.

References: the per-frame `AnomalyHead.forward` with states carried per track id (what
`run_clip` does), the numpy runtime's object features from an exported bundle, and a
hand-written weighted cross-entropy.

Tolerances (issue 11, tests/tolerance.py): two float32 computations of the same function
(torch vs the numpy/onnxruntime runtime; batched vs per-frame recurrence) agree within twice one
computation's bound: features ``atol + rtol * max|f|``, risks `prob_bound`, with ``rtol =
weights_rtol(model or head, steps)``. A recurrence whose states are not carried fails it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eventad.export.checkpoint import load_into, read_checkpoint_file
from eventad.export.model import build_model
from eventad.export.train import (
    FeatureCache,
    FeatureExtractor,
    TrainOptions,
    clip_layout,
    extract_clip,
    frozen_digest,
    head_sequence,
    initial_states,
    predict,
    score_samples,
    train_samples,
    weighted_loss,
)
from eventad.runtime.core.config import load_config
from eventad.runtime.core.errors import InputError
from eventad.runtime.loops.batch import OnnxBackend
from eventad.runtime.model.bundle import load_bundle
from eventad.runtime.model.object_features import node_xy, object_feature_weights
from eventad.runtime.model.preprocess import preprocess_image
from tests.test_evaluate import RISKY, LabelledClip
from tests.tolerance import EPS32, max_abs_error, prob_bound, weights_rtol


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: the loop is small, and extra threads spin on a busy machine."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny")


@pytest.fixture(scope="module")
def model(cfg):
    return build_model(cfg, seed=0)


def test_layout_slots_labels_mask(cfg):
    clip = LabelledClip(n_frames=6, seed=3)
    s = clip_layout(clip, cfg, "c")
    assert s.track_ids.tolist() == [1, 2, 3]
    assert s.mask.all()
    for i, t in enumerate(clip.frame_times_us):
        want = clip.object_labels([1, 2, 3], int(t))
        assert s.labels[i].tolist() == want.tolist()
        ids, boxes = clip.boxes_at_frame(i)
        # one float32 division per coordinate: <= eps32 / 2 relative (x2 for the reference)
        np.testing.assert_allclose(
            s.boxes[i, 0].numpy(), boxes[0] / [320, 240, 320, 240], rtol=EPS32, atol=0
        )
    assert int(s.labels.sum()) > 0


def test_frozen_features_equal_the_numpy_runtime(cfg, model, tiny_bundle):
    """tiny_bundle is exported from build_model(tiny, seed=0): the runtime's own features."""
    clip = LabelledClip(n_frames=3, seed=4)
    sample = extract_clip(FeatureExtractor(model), clip, "c", frozen=True)
    backend = OnnxBackend(load_bundle(tiny_bundle))
    rtol = weights_rtol(model.image, model.graph)  # the chain up to the object features
    for i, t in enumerate(clip.frame_times_us):
        x = preprocess_image(clip.frame(i), cfg.image)
        maps, _ = backend.image(x)
        ev = clip.events
        window = ev[(ev["t"] > t - cfg.graph.window_us) & (ev["t"] <= t)]
        g = backend.graph(window, maps)
        _, boxes = clip.boxes_at_frame(i)
        q = node_xy(g.scale2.pos, cfg.sensor.width, cfg.sensor.height)
        w = object_feature_weights(q, boxes, cfg.sensor.width, cfg.sensor.height, 5)
        want = w @ g.scale2.feats.astype(np.float64)
        # torch float32 vs the runtime's float32 through the image and graph branches; the
        # object pooling is a weighted mean (weights sum to <= 1): it keeps the scale
        bound = 2 * (8 * EPS32 + rtol * float(np.abs(want).max()))
        assert max_abs_error(sample.feats[i].numpy(), want) <= bound
        assert np.abs(want).max() > 10 * bound  # non-trivial features


def _runtime_loop(head, feats, boxes, present):
    """Per frame AnomalyHead.forward on the present objects, states per slot (run_clip)."""
    T, S = present.shape
    he0, hb0 = head.initial_state(1)
    states = {}
    out = np.full((T, S), np.nan)
    for t in range(T):
        idx = np.flatnonzero(present[t])
        if not idx.size:
            continue
        he = torch.cat([states.get(k, (he0, hb0))[0] for k in idx], 1)
        hb = torch.cat([states.get(k, (he0, hb0))[1] for k in idx], 1)
        risk, _, he, hb = head(feats[t, idx], boxes[t, idx], he, hb)
        for j, k in enumerate(idx):
            states[k] = (he[:, j : j + 1], hb[:, j : j + 1])
        out[t, idx] = risk.numpy()
    return out


def test_head_sequence_equals_per_frame_head(model):
    head = model.anomaly.eval()
    g = torch.Generator().manual_seed(0)
    T, S, C = 7, 4, model.cfg.object_feature_dim
    clips = []
    for b in range(2):
        feats = torch.randn(T, S, C, generator=g)
        boxes = torch.rand(T, S, 4, generator=g)
        present = torch.rand(T, S, generator=g) > 0.35
        present[2, :] = b == 0  # a frame with no object in clip 1
        clips.append((feats, boxes, present))
    f = torch.stack([c[0] for c in clips], 1)
    bx = torch.stack([c[1] for c in clips], 1)
    m = torch.stack([c[2] for c in clips], 1)
    with torch.no_grad():
        he, hb = initial_states(head, 2, S)
        # two chunks: the states carried between them must give the same answer
        l1, he, hb = head_sequence(head, f[:3], bx[:3], m[:3], he, hb)
        l2, he, hb = head_sequence(head, f[3:], bx[3:], m[3:], he, hb)
        risk = torch.softmax(torch.cat([l1, l2]), -1)[..., 1]
        # states not carried between the chunks: a real defect the bound must catch
        he0, hb0 = initial_states(head, 2, S)
        l2_reset, _, _ = head_sequence(head, f[3:], bx[3:], m[3:], he0, hb0)
        reset = torch.softmax(torch.cat([l1, l2_reset]), -1)[..., 1]
        rtol = weights_rtol(head, steps=T)  # T recurrent steps through the head's weights
        for b, (feats, boxes, present) in enumerate(clips):
            want = _runtime_loop(head, feats, boxes, present.numpy())
            got = risk[:, b].numpy()
            sel = present.numpy()
            bound = 2 * prob_bound(want[sel], rtol)  # two float32 computations
            assert max_abs_error(got[sel], want[sel]) <= bound
            assert max_abs_error(reset[:, b].numpy()[sel], want[sel]) > bound


def test_weighted_loss_by_hand():
    logits = torch.tensor([[[[2.0, -1.0], [0.5, 0.2], [0.0, 3.0]]]])
    labels = torch.tensor([[[0, 1, 1]]])
    mask = torch.tensor([[[True, True, False]]])
    got = weighted_loss(logits, labels, mask, (0.27, 1.0))
    p = torch.softmax(logits[0, 0].double(), -1)  # the reference in float64
    ce = -torch.log(torch.stack([p[0, 0], p[1, 1]]))
    want = (0.27 * ce[0] + 1.0 * ce[1]) / 1.27
    # float32 log-softmax of logits <= 3 and a 2-term weighted mean: ~8 roundings of eps32 / 2
    # each, on terms of size <= max|logit|, i.e. <= 4 eps32 x 3 (x4 margin: 16 eps32 x 3)
    assert float(got) == pytest.approx(float(want), rel=0, abs=16 * EPS32 * 3.0)


def test_options_are_checked():
    with pytest.raises(InputError, match="epochs"):
        TrainOptions(epochs=0)
    with pytest.raises(InputError, match="class_weights"):
        TrainOptions(class_weights=(0.27, -1.0))
    with pytest.raises(InputError, match="lr_head"):
        TrainOptions(lr_head=float("nan"))
    assert TrainOptions().class_weights == (0.27, 1.0)
    assert not TrainOptions(train_graph=True).frozen_features


@pytest.fixture(scope="module")
def toy(cfg, model):
    """Clips whose risky object 'rushes out' (box jumps and grows) inside the window."""
    fx = FeatureExtractor(model)
    opt = TrainOptions()
    train = [
        extract_clip(
            fx,
            LabelledClip(n_frames=8, seed=s, rush=True, anomaly=s % 3 != 2),
            f"t{s}",
            frozen=opt.frozen_features,
        )
        for s in range(6)
    ]
    val = [
        extract_clip(fx, LabelledClip(n_frames=8, seed=s, rush=True), f"v{s}", frozen=True)
        for s in (10, 11)
    ]
    return train, val


def _state(m):
    return {k: v.clone() for k, v in m.anomaly.state_dict().items()}


def test_training_learns_and_is_deterministic(cfg, toy):
    train, val = toy
    opt = TrainOptions(epochs=6, seed=1, clips_per_batch=3, bptt_frames=4)
    m1 = build_model(cfg, seed=0)
    before = score_samples(m1, val, None, opt.class_weights)
    r1 = train_samples(m1, train, val, opt, progress=False, log=lambda s: None)
    assert len(r1.history) == 6
    assert r1.best_val_auc is not None and r1.best_val_auc > 0.95
    assert r1.best_val_auc == max(h["val_auc"] for h in r1.history)
    after = score_samples(m1, val, None, opt.class_weights)
    assert after["auc"] == pytest.approx(r1.best_val_auc)  # the best epoch was kept
    assert after["loss"] < before["loss"]
    # image and graph branches untouched (frozen)
    ref = build_model(cfg, seed=0)
    for k, v in ref.state_dict().items():
        if k.startswith(("image.", "graph.")):
            assert torch.equal(v, m1.state_dict()[k]), k
    m2 = build_model(cfg, seed=0)
    train_samples(m2, train, val, opt, progress=False, log=lambda s: None)
    s1, s2 = _state(m1), _state(m2)
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    m3 = build_model(cfg, seed=0)
    train_samples(
        m3,
        train,
        val,
        TrainOptions(epochs=1, seed=2, clips_per_batch=3),
        progress=False,
        log=lambda s: None,
    )
    s3 = _state(m3)
    assert any(not torch.equal(s1[k], s3[k]) for k in s1)


def test_train_graph_updates_graph_weights(cfg):
    """--train-graph: features recomputed with gradients; graph weights change, CNN does not."""
    m = build_model(cfg, seed=0)
    fx = FeatureExtractor(m)
    opt = TrainOptions(epochs=1, train_graph=True, clips_per_batch=2, bptt_frames=3)
    clips = [
        extract_clip(fx, LabelledClip(n_frames=4, seed=s, rush=True), f"g{s}", frozen=False)
        for s in (0, 1)
    ]
    assert clips[0].feats is None
    before = {k: v.clone() for k, v in m.state_dict().items()}
    train_samples(m, clips, clips[:1], opt, progress=False, log=lambda s: None)
    after = m.state_dict()
    changed = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"graph", "anomaly"}
    risks = predict(m, clips[:1], FeatureExtractor(m))
    assert risks[0].shape == (4, 3) and np.all((risks[0] >= 0) & (risks[0] <= 1))


def test_feature_cache_round_trip(tmp_path, model):
    clip_dir = tmp_path / "clip"
    clip_dir.mkdir()
    (clip_dir / "clip.json").write_text("{}")
    cache = FeatureCache(tmp_path / "cache", frozen_digest(model))
    feats = torch.randn(3, 2, 32)
    assert cache.load(clip_dir, (3, 2, 32)) is None
    cache.store(clip_dir, feats)
    assert torch.equal(cache.load(clip_dir, (3, 2, 32)), feats)
    assert cache.load(clip_dir, (3, 2, 31)) is None  # wrong shape: recompute
    (clip_dir / "clip.json").write_text('{"changed": 1}')
    assert cache.load(clip_dir, (3, 2, 32)) is None  # clip changed: new key
    other = FeatureCache(tmp_path / "cache", frozen_digest(build_model(model.cfg, seed=1)))
    assert other.path(clip_dir) != cache.path(clip_dir)


def test_checkpoint_loads_for_export(tmp_path, cfg, toy):
    from eventad.export.checkpoint import save_checkpoint

    train, val = toy
    m = build_model(cfg, seed=0)
    train_samples(m, train[:2], val, TrainOptions(epochs=1), progress=False, log=lambda s: None)
    path = tmp_path / "ck.pt"
    save_checkpoint(m, cfg, path, meta={"history": [{"epoch": 1}]})
    fresh = build_model(cfg, seed=5)
    report = load_into(fresh, path)
    assert not report.missing
    assert all(torch.equal(v, m.state_dict()[k]) for k, v in fresh.state_dict().items())
    assert read_checkpoint_file(path)["meta"]["history"] == [{"epoch": 1}]
    assert RISKY in train[0].track_ids
