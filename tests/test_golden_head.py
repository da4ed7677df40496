"""The anomaly head over 12 frames against the published code's own outputs (golden head.npz).

Reference: ``shared/golden/eventad-dagr-s/seed0/head.npz``, recorded from one call of EventAD's
``EventADModel.forward`` (models/EventAD.py:178-333) with the README's splitmix64 weights (seed
0); ``logits_testpy_batches`` from the way utils/test.py calls it (batches of 6 frames, state
reset per call). Our side: `scored_objects` picks the objects from the recorded
``batch_features`` and bbox rows, `TrackStates` carries the states, `AnomalyHead` (torch) and
the exported head.onnx (onnxruntime) compute each frame.

Structure (obj_frame, obj_track_id, which tracks carry a state) must match exactly. Float
tolerances are 10x the largest float32-vs-float64 gap the README records for each array
(meta.json ``files["head.npz"].f32_vs_f64``): a float32 implementation with another summation
order stays within that.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from eventad.export.anomaly_head import AnomalyHead
from eventad.runtime.core.config import load_config
from eventad.runtime.model.object_features import FrameObjects, scored_objects
from eventad.runtime.model.track_states import PUBLISHED_TEST_BATCH, TrackStates, score_frames
from tests.golden import GOLDEN, golden_state_dict, load_npz

pytestmark = pytest.mark.skipif(GOLDEN is None, reason="shared/golden fixtures not present")


def _gap(name: str) -> float:
    meta = json.loads((GOLDEN / "seed0" / "meta.json").read_text())
    return float(meta["files"]["head.npz"]["f32_vs_f64"][name]["max_abs"])


def _tol(name: str) -> float:
    return 10 * _gap(name)


@pytest.fixture(scope="module")
def gold() -> dict[str, np.ndarray]:
    return load_npz("head")


@pytest.fixture(scope="module")
def head() -> AnomalyHead:
    cfg = load_config("paper")
    torch.manual_seed(0)
    m = AnomalyHead(cfg).eval()
    sd = golden_state_dict(0)
    ours = m.state_dict()
    # the published head's tensors under their EventAD names (fusion_module.attention unused)
    m.load_state_dict({k: torch.from_numpy(np.array(sd[k])) for k in ours}, strict=True)
    return m


def _frames(gold: dict) -> list[FrameObjects]:
    bbox, bb = gold["bbox"], gold["bbox_batch"]
    return [
        scored_objects(gold["batch_features"][f, 1], bbox[bb == f, :4], bbox[bb == f, 5])
        for f in range(gold["batch_features"].shape[0])
    ]


class Recorder:
    """A HeadFn over the torch head that keeps every intermediate (`HeadStep`)."""

    def __init__(self, head: AnomalyHead) -> None:
        self.head, self.steps, self.inputs = head, [], []

    def __call__(self, f, b, he, hb):
        with torch.no_grad():
            s = self.head.step(*(torch.from_numpy(np.asarray(a)) for a in (f, b, he, hb)))
        self.steps.append(s)
        self.inputs.append((b, he, hb))
        return s.risk.numpy(), s.logits.numpy(), s.h_event_carried.numpy(), s.h_box_carried.numpy()


@pytest.fixture(scope="module")
def run(gold, head):
    rec = Recorder(head)
    states = TrackStates(2, 256, 32)
    w, h = int(gold["width"]), int(gold["height"])
    scores, after = [], []
    for objs in _frames(gold):
        scores.append(states.step(rec, objs, w, h))
        after.append({k: (v[0].copy(), v[1].copy()) for k, v in states.states.items()})
    return rec, scores, after


def test_scored_objects_in_published_order(gold, run) -> None:
    _, scores, _ = run
    frame = np.concatenate([np.full(len(s), f) for f, s in enumerate(scores)])
    ids = np.concatenate([s.ids for s in scores])
    assert np.array_equal(frame, gold["obj_frame"])
    assert np.array_equal(ids, gold["obj_track_id"])
    assert [f for f, s in enumerate(scores) if len(s)] == gold["frames_with_outputs"].tolist()


def test_logits_and_gru_states_per_object(gold, run) -> None:
    rec, scores, _ = run
    logits = np.concatenate([s.logits for s in scores])
    np.testing.assert_allclose(logits, gold["logits"], rtol=0, atol=_tol("logits"))
    boxes = np.concatenate([b for b, _, _ in rec.inputs])
    assert np.array_equal(boxes, gold["obj_norm_box"])  # recorded gap 0: exact
    he_in = np.concatenate([he.transpose(1, 0, 2) for _, he, _ in rec.inputs])
    hb_in = np.concatenate([hb.transpose(1, 0, 2) for _, _, hb in rec.inputs])
    he_out = np.concatenate([s.h_event_gru.numpy().transpose(1, 0, 2) for s in rec.steps])
    hb_out = np.concatenate([s.h_box_gru.numpy().transpose(1, 0, 2) for s in rec.steps])
    for got, key in (
        (he_in, "obj_h_in_event"),
        (hb_in, "obj_h_in_coord"),
        (he_out, "obj_h_out_event"),
        (hb_out, "obj_h_out_coord"),
    ):
        np.testing.assert_allclose(got, gold[key], rtol=0, atol=_tol(key), err_msg=key)
    prob = np.concatenate([s.prob for s in scores])
    want = torch.softmax(torch.from_numpy(gold["logits"]).double(), 1)[:, 1].numpy()
    # softmax is 1/4-Lipschitz per logit difference: |dp| <= 0.5 * max|dlogit|, plus 1 eps32
    np.testing.assert_allclose(prob, want, rtol=0, atol=0.5 * _tol("logits") + 1.2e-7)


def test_attention_weights_per_frame_and_layer(gold, run) -> None:
    rec, scores, _ = run
    n_frames = gold["alpha_event"].shape[0]
    ae = np.full((n_frames, 31, 2), np.nan, np.float32)
    ab = np.full((n_frames, 31, 1), np.nan, np.float32)
    steps = iter(rec.steps)
    for f, s in enumerate(scores):
        if len(s):
            st = next(steps)
            ae[f, s.ids] = st.alpha_event.numpy()[:, :, 0].T
            ab[f, s.ids] = st.alpha_box.numpy()[:, :, 0].T
    for got, key in ((ae, "alpha_event"), (ab, "alpha_coord")):
        want = gold[key]
        assert np.array_equal(np.isnan(got), np.isnan(want)), key
        ok = ~np.isnan(want)
        np.testing.assert_allclose(got[ok], want[ok], rtol=0, atol=_tol(key), err_msg=key)


def test_carried_states_after_every_frame(gold, run) -> None:
    _, _, after = run
    valid = np.zeros_like(gold["state_valid_after"])
    se = np.zeros_like(gold["state_event_after"])
    sc = np.zeros_like(gold["state_coord_after"])
    for f, st in enumerate(after):
        for tid, (he, hb) in st.items():
            valid[f, tid] = True
            se[f, tid] = he[:, 0]
            sc[f, tid] = hb[:, 0]
    assert np.array_equal(valid, gold["state_valid_after"])
    np.testing.assert_allclose(
        se, gold["state_event_after"], rtol=0, atol=_tol("state_event_after")
    )
    np.testing.assert_allclose(
        sc, gold["state_coord_after"], rtol=0, atol=_tol("state_coord_after")
    )


def test_loss_is_the_sum_of_cross_entropies(gold, run) -> None:
    """``losses['cross_entropy']``: sum over scored objects of CE(logits, bbox[:, 4])."""
    _, scores, _ = run
    bbox, bb = gold["bbox"], gold["bbox_batch"]
    labels = []
    for f, s in enumerate(scores):
        rows = bbox[bb == f]
        labels += [int(rows[np.flatnonzero(rows[:, 5] == t)[0], 4]) for t in s.ids.tolist()]
    logits = torch.from_numpy(np.concatenate([s.logits for s in scores])).double()
    loss = torch.nn.functional.cross_entropy(logits, torch.tensor(labels), reduction="sum")
    # d CE / d logit is bounded by 1 per logit (2 logits), summed over K objects; plus the
    # float32 rounding of the peer's running sum (K additions of values <= |loss|).
    k = logits.shape[0]
    atol = k * 2 * _tol("logits") + k * np.finfo(np.float32).eps * float(gold["loss"])
    assert abs(loss.item() - float(gold["loss"])) <= atol


def test_published_test_script_batches(gold, head) -> None:
    """utils/test.py: forward per batch of 6 frames, states reset per call."""
    w, h = int(gold["width"]), int(gold["height"])
    assert int(gold["testpy_batch_size"]) == PUBLISHED_TEST_BATCH
    rec = Recorder(head)
    out = score_frames(
        rec, _frames(gold), TrackStates(2, 256, 32), w, h, reset_every=PUBLISHED_TEST_BATCH
    )
    got = np.concatenate([s.logits for s in out])
    want = gold["logits_testpy_batches"]
    np.testing.assert_allclose(got, want, rtol=0, atol=_tol("logits"))
    # it differs from the single call from frame 6 on, by more than the tolerance
    later = gold["obj_frame"] >= PUBLISHED_TEST_BATCH
    assert np.abs(want[later] - gold["logits"][later]).max() > 100 * _tol("logits")
    np.testing.assert_array_equal(want[~later], gold["logits"][~later])


def test_exported_onnx_head_reproduces_the_sequence(gold, head, tmp_path) -> None:
    """head.onnx (plain matmuls) through onnxruntime, fed its own carried states."""
    import onnxruntime as ort

    from eventad.export.onnx_export import export_head

    path = tmp_path / "head.onnx"
    export_head(head, load_config("paper"), path, method="legacy")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])

    def onnx_head(f, b, he, hb):
        feeds = {"object_features": f, "boxes": b, "h_event": he, "h_box": hb}
        return tuple(sess.run(["risk", "logits", "h_event_out", "h_box_out"], feeds))

    w, h = int(gold["width"]), int(gold["height"])
    states = TrackStates(2, 256, 32)
    out = score_frames(onnx_head, _frames(gold), states, w, h)
    got = np.concatenate([s.logits for s in out])
    np.testing.assert_allclose(got, gold["logits"], rtol=0, atol=_tol("logits"))
    last = gold["state_event_after"][-1]
    for tid, (he, _) in states.states.items():
        np.testing.assert_allclose(he[:, 0], last[tid], rtol=0, atol=_tol("state_event_after"))


def test_e2e_head_over_the_recorded_batch_features(head) -> None:
    """e2e.npz: ``forward(data, testing=True)`` over 3 frames; objects and logits."""
    e = load_npz("e2e")
    bbox, bb = e["batch.bbox"], e["batch.bbox_batch"]
    frames = [
        scored_objects(e["batch_features"][f, 1], bbox[bb == f, :4], bbox[bb == f, 5])
        for f in range(e["batch_features"].shape[0])
    ]
    out = score_frames(Recorder(head), frames, TrackStates(2, 256, 32), 213, 160)
    frame = np.concatenate([np.full(len(s), f) for f, s in enumerate(out)])
    assert np.array_equal(frame, e["obj_frame"])
    assert np.array_equal(np.concatenate([s.ids for s in out]), e["obj_track_id"])
    meta = json.loads((GOLDEN / "seed0" / "meta.json").read_text())
    atol = 10 * meta["files"]["e2e.npz"]["f32_vs_f64"]["logits"]["max_abs"]
    got = np.concatenate([s.logits for s in out])
    np.testing.assert_allclose(got, e["logits"], rtol=0, atol=atol)
