"""Object features against the published code's own outputs (golden objects.npz).

Reference: ``shared/golden/eventad-dagr-s/seed0/objects.npz``, recorded from EventAD's
``extract_features`` / ``_process_bbox`` (models/EventAD.py:335-499). Structural outputs (which
rows are skipped, how many nodes lie inside, which rows are overwritten, which slots are
scored) must match exactly. Feature tolerance: the README records the largest float32-vs-float64
gap of ``batch_features`` as 2.45e-7 (meta.json ``f32_vs_f64``); a float32 implementation with
another summation order stays within 10x that gap, so ``atol = 10 * 2.45e-7``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from eventad.runtime.core.errors import InputError
from eventad.runtime.model.object_features import (
    node_xy,
    object_feature_weights,
    scored_objects,
    slot_features,
)
from tests.golden import GOLDEN, load_npz

pytestmark = pytest.mark.skipif(GOLDEN is None, reason="shared/golden fixtures not present")

W, H, MAX_OBJECTS = 213, 160, 30


def _gap(name: str) -> float:
    meta = json.loads((GOLDEN / "seed0" / "meta.json").read_text())
    return float(meta["files"]["objects.npz"]["f32_vs_f64"][name]["max_abs"])


@pytest.fixture(scope="module")
def obj() -> dict[str, np.ndarray]:
    return load_npz("objects")


def _case(obj: dict, prefix: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(node positions [n, 2], node features, bbox rows) of one case of objects.npz."""
    key = f"{prefix}." if prefix else ""
    nodes = prefix if prefix in ("few_nodes", "no_nodes") else ""
    nk = f"{nodes}." if nodes else ""
    return obj[f"{nk}node_pos"][:, :2], obj[f"{nk}node_x"], obj[f"{key}bbox"]


@pytest.mark.parametrize("prefix", ["", "raw", "few_nodes", "no_nodes"])
def test_batch_features_match_published(obj: dict, prefix: str) -> None:
    q, x, bbox = _case(obj, prefix)
    slots, rows = slot_features(q, x, bbox[:, :4], bbox[:, 5], W, H, MAX_OBJECTS, 5)
    key = f"{prefix}." if prefix else ""
    want = obj[f"{key}batch_features"][0, 1]
    assert slots.shape == want.shape and slots.dtype == np.float32
    atol = 10 * _gap("batch_features")
    np.testing.assert_allclose(slots, want, rtol=0, atol=atol)
    # untouched slots are exactly zero, like the peer's torch.zeros
    assert np.array_equal(slots == 0, want == 0)
    if f"{key}bbox_skipped" in obj:
        assert np.array_equal(rows.skipped, obj[f"{key}bbox_skipped"])
        assert np.array_equal(rows.n_inside, obj[f"{key}bbox_n_nodes_inside"])
        assert np.array_equal(rows.overwritten, obj[f"{key}bbox_overwritten"])


def test_previous_frame_boxes_fill_slot_zero_plane(obj: dict) -> None:
    """``bbox0`` goes through the same function into ``batch_features[:, 0]`` (unused later)."""
    q, x, _ = _case(obj, "")
    b0 = obj["bbox0"]
    slots, _ = slot_features(q, x, b0[:, :4], b0[:, 5], W, H, MAX_OBJECTS, 5)
    np.testing.assert_allclose(
        slots, obj["batch_features"][0, 0], rtol=0, atol=10 * _gap("batch_features")
    )


def test_node_positions_are_pixels_times_float32_inverse(obj: dict) -> None:
    """The runtime keeps pooled pixels; `node_xy` must give the peer's float32 positions bit
    for bit (they decide the float32 inside test)."""
    q = obj["node_pos"][:, :2]
    px = np.round(q.astype(np.float64) * [W, H]).astype(np.int64)
    assert np.array_equal(node_xy(px, W, H), q)


@pytest.mark.parametrize("prefix", ["", "raw", "few_nodes", "no_nodes"])
def test_scored_slots_are_the_non_zero_ones_with_first_row_boxes(obj: dict, prefix: str) -> None:
    q, x, bbox = _case(obj, prefix)
    slots, _ = slot_features(q, x, bbox[:, :4], bbox[:, 5], W, H, MAX_OBJECTS, 5)
    objs = scored_objects(slots, bbox[:, :4], bbox[:, 5])
    key = f"{prefix}." if prefix else ""
    want_feats = obj[f"{key}batch_features"][0, 1]
    want_ids = [t for t in range(1, 31) if want_feats[t].sum(dtype=np.float32) != 0]
    assert objs.ids.tolist() == want_ids
    for tid, box in zip(objs.ids.tolist(), objs.boxes, strict=True):
        first = int(np.flatnonzero(bbox[:, 5] == tid)[0])
        assert np.array_equal(box, bbox[first, :4])
    if prefix == "no_nodes":
        assert len(objs) == 0  # zero features are never scored


def test_brute_force_float64_reference_on_the_main_case(obj: dict) -> None:
    """An independent float64 loop over rows (README item 8), on out4 of graph.npz."""
    q, x, bbox = _case(obj, "")
    q64, x64 = q.astype(np.float64), x.astype(np.float64)
    want = np.zeros((31, 64))
    for row in bbox:
        tid = int(row[5])
        if not 1 <= tid <= 30:
            continue
        x1, y1, x2, y2 = row[0] / W, row[1] / H, (row[0] + row[2]) / W, (row[1] + row[3]) / H
        c = np.array([(x1 + x2) / 2, (y1 + y2) / 2])
        d = np.sqrt(((q64 - c) ** 2).sum(1))
        ins = (q64[:, 0] >= x1) & (q64[:, 0] <= x2) & (q64[:, 1] >= y1) & (q64[:, 1] <= y2)
        if ins.any():
            w = 1.0 / (d[ins] + 1e-6)
            want[tid] = (w / w.sum()) @ x64[ins]
        else:
            want[tid] = x64[np.argsort(d)[:5]].mean(0)
    slots, _ = slot_features(q, x, bbox[:, :4], bbox[:, 5], W, H, MAX_OBJECTS, 5)
    # float64 vs our float32 result: one float32 rounding of values <= max|x| (~1.1) plus the
    # float32 distances (rel 1e-7) in the weights: 4 eps32 * max|x| bounds it.
    np.testing.assert_allclose(slots, want, rtol=0, atol=4 * np.finfo(np.float32).eps * 1.2)


def test_weights_rows_sum_to_one_or_zero(obj: dict) -> None:
    q, _, bbox = _case(obj, "raw")
    w = object_feature_weights(q, bbox[:, :4], W, H)
    np.testing.assert_allclose(w.sum(1), 1.0, rtol=0, atol=1e-12)  # float64 normalisation
    assert object_feature_weights(q[:0], bbox[:, :4], W, H).shape == (bbox.shape[0], 0)


def test_bad_inputs_name_the_field(obj: dict) -> None:
    q, x, bbox = _case(obj, "")
    with pytest.raises(InputError, match="track_ids"):
        slot_features(q, x, bbox[:, :4], bbox[:3, 5], W, H)
    with pytest.raises(InputError, match="boxes"):
        slot_features(q, x, bbox[:, :3], bbox[:, 5], W, H)
    with pytest.raises(InputError, match="node_feats"):
        slot_features(q, x[:3], bbox[:, :4], bbox[:, 5], W, H)


def test_e2e_batch_of_three_frames() -> None:
    """e2e.npz: out4 of a 3-frame batch (nodes split by ``out4.batch``) -> batch_features."""
    e = load_npz("e2e")
    meta = json.loads((GOLDEN / "seed0" / "meta.json").read_text())
    atol = 10 * meta["files"]["e2e.npz"]["f32_vs_f64"]["batch_features"]["max_abs"]
    bbox, bb = e["batch.bbox"], e["batch.bbox_batch"]
    b0, bb0 = e["batch.bbox0"], e["batch.bbox0_batch"]
    for f in range(e["batch_features"].shape[0]):
        m = e["out4.batch"] == f
        q, x = e["out4.pos"][m, :2], e["out4.x"][m]
        for plane, rows in ((1, bbox[bb == f]), (0, b0[bb0 == f])):
            slots, _ = slot_features(q, x, rows[:, :4], rows[:, 5], W, H, MAX_OBJECTS, 5)
            want = e["batch_features"][f, plane]
            np.testing.assert_allclose(slots, want, rtol=0, atol=atol, err_msg=f"{f}/{plane}")
            assert np.array_equal(slots == 0, want == 0)
