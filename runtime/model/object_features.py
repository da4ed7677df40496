"""Object features from graph nodes, as EventAD's ``_process_bbox`` computes them.

Published code: models/EventAD.py:335-499 (golden fixture README item 8). Everything is in
per-axis normalised coordinates. Nodes sit at ``q_j = (x_j / W, y_j / H)`` (float32; pooled
pixels times float32(1/W), `node_xy`). A box row ``(x, y, w, h)`` (pixels, top-left corner,
float64) has bounds ``x1 = x/W, x2 = (x+w)/W, y1 = y/H, y2 = (y+h)/H`` (float64, compared in
float32 as torch casts Python floats) and centre ``c = float32((x1+x2)/2, (y1+y2)/2)``:

- nodes inside (inclusive: ``x1 <= q_x <= x2`` and ``y1 <= q_y <= y2``): weights
  ``w_j = 1 / (|q_j - c| + 1e-6)``, normalised to sum 1; feature = sum_j w_j f_j;
- no node inside: the mean of the k = min(5, n) nodes nearest to c;
- no node in the frame: the "global mean" of the frame's nodes, i.e. a zero vector.

Rows are assigned to slots by track id: only ids 1..max_objects (30) are processed, a later row
with the same id overwrites the feature (`slot_features`). The head then scores the ids in
ascending order whose feature sums to non-zero, with the box of the *first* row of that id
(`scored_objects`, EventAD.py:218-249). Weights are returned as a matrix so that torch
(training) and numpy (runtime) apply the same weights: features = weights @ node_features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eventad.runtime.core.errors import InputError

_EPS = np.float32(1e-6)


def node_xy(pos_px: np.ndarray, width: int, height: int) -> np.ndarray:
    """Normalised node positions float32 [n, 2]: pixel x, y times float32(1/W), float32(1/H).

    This is how DAGr's pooling writes positions (``floor(...) * float32(1/W)``)."""
    p = np.asarray(pos_px)
    if p.ndim != 2 or p.shape[1] < 2:
        raise InputError("node positions", "", expected="shape [n, >=2]", got=list(p.shape))
    inv = np.array([1.0 / width, 1.0 / height], dtype=np.float32)
    return p[:, :2].astype(np.float32) * inv


def _check_boxes(boxes: np.ndarray, name: str = "boxes") -> np.ndarray:
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim == 1 and b.size == 0:
        b = b.reshape(0, 4)
    if b.ndim != 2 or b.shape[1] < 4:
        raise InputError(name, "", expected="shape [M, 4] (x, y, w, h pixels)", got=list(b.shape))
    return b[:, :4]


def _box_weights(
    q: np.ndarray, boxes: np.ndarray, width: int, height: int, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """(weights float64 [M, n], nodes inside int64 [M]) for normalised node positions ``q``."""
    b = _check_boxes(boxes)
    q = np.asarray(q, dtype=np.float32)
    if q.ndim != 2 or q.shape[1] < 2:
        raise InputError("node positions", "", expected="shape [n, >=2]", got=list(q.shape))
    m, n = b.shape[0], q.shape[0]
    weights = np.zeros((m, n), dtype=np.float64)
    inside_n = np.zeros(m, dtype=np.int64)
    if m == 0 or n == 0:
        return weights, inside_n
    qx, qy = q[None, :, 0], q[None, :, 1]
    x1, y1 = b[:, 0] / width, b[:, 1] / height
    x2, y2 = (b[:, 0] + b[:, 2]) / width, (b[:, 1] + b[:, 3]) / height
    f32 = np.float32
    inside = (
        (qx >= x1.astype(f32)[:, None])
        & (qx <= x2.astype(f32)[:, None])
        & (qy >= y1.astype(f32)[:, None])
        & (qy <= y2.astype(f32)[:, None])
    )
    cx = ((x1 + x2) / 2).astype(f32)[:, None]
    cy = ((y1 + y2) / 2).astype(f32)[:, None]
    dist = np.sqrt((qx - cx) ** 2 + (qy - cy) ** 2)  # float32, as torch.norm on float32
    inside_n[:] = inside.sum(axis=1)
    idw = np.where(inside, 1.0 / (dist + _EPS).astype(np.float64), 0.0)
    has = inside_n > 0
    weights[has] = idw[has] / idw[has].sum(axis=1, keepdims=True)
    rest = np.flatnonzero(~has)
    if rest.size:
        kk = min(k, n)
        nearest = np.argsort(dist[rest], axis=1, kind="stable")[:, :kk]
        weights[rest[:, None], nearest] = 1.0 / kk
    return weights, inside_n


def object_feature_weights(
    q: np.ndarray, boxes: np.ndarray, width: int, height: int, k: int = 5
) -> np.ndarray:
    """Weights float64 [M, n] of the ``n`` nodes (normalised positions ``q`` [n, 2], `node_xy`)
    for each box row (pixels [M, 4]); rows sum to 1, or are zero when there are no nodes."""
    return _box_weights(q, boxes, width, height, k)[0]


@dataclass(frozen=True)
class SlotRows:
    """Per input row: skipped (id outside 1..max), nodes inside, overwritten by a later row."""

    skipped: np.ndarray  # bool [M]
    n_inside: np.ndarray  # int64 [M]
    overwritten: np.ndarray  # bool [M]


def _check_ids(track_ids: np.ndarray, m: int) -> np.ndarray:
    ids = np.asarray(track_ids)
    if ids.shape != (m,):
        raise InputError("track_ids", "", expected=f"shape [{m}] (one per box)", got=ids.shape)
    return ids.astype(np.float64).astype(np.int64)  # int(bbox[5]) truncates, as the peer's


def slot_features(
    q: np.ndarray,
    node_feats: np.ndarray,
    boxes: np.ndarray,
    track_ids: np.ndarray,
    width: int,
    height: int,
    max_objects: int = 30,
    k: int = 5,
) -> tuple[np.ndarray, SlotRows]:
    """EventAD's per-frame feature slots float32 [max_objects + 1, C] (slot = track id; slot 0
    and ids without a row stay zero) and the per-row facts (`SlotRows`).

    ``q`` [n, 2] normalised node positions (`node_xy`), ``node_feats`` [n, C], ``boxes`` [M, 4]
    pixels, ``track_ids`` [M]."""
    f = np.asarray(node_feats)
    q = np.asarray(q)
    if f.ndim != 2 or q.ndim != 2 or f.shape[0] != q.shape[0]:
        raise InputError(
            "node_feats", "", expected=f"shape [{q.shape[0]}, C] (one row per node)", got=f.shape
        )
    b = _check_boxes(boxes)
    ids = _check_ids(track_ids, b.shape[0])
    slots = np.zeros((max_objects + 1, f.shape[1]), np.float32)
    skipped = (ids <= 0) | (ids > max_objects)
    keep = np.flatnonzero(~skipped)
    weights, n_in = _box_weights(q, b[keep], width, height, k)
    n_inside = np.zeros(b.shape[0], np.int64)
    n_inside[keep] = n_in
    overwritten = np.zeros(b.shape[0], bool)
    if keep.size:
        feats = (weights @ f.astype(np.float64)).astype(np.float32)
        last: dict[int, int] = {}
        for j, r in enumerate(keep.tolist()):
            tid = int(ids[r])
            if tid in last:
                overwritten[last[tid]] = True
            last[tid] = r
            slots[tid] = feats[j]
    return slots, SlotRows(skipped, n_inside, overwritten)


@dataclass(frozen=True)
class FrameObjects:
    """The objects the head scores in one frame, in the published order (ids ascending)."""

    ids: np.ndarray  # int64 [N] track ids in 1..max_objects whose feature sums to non-zero
    feats: np.ndarray  # float32 [N, C]
    boxes: np.ndarray  # float64 [N, 4] pixels: the first row of each id

    def __len__(self) -> int:
        return int(self.ids.size)


def scored_objects(slots: np.ndarray, boxes: np.ndarray, track_ids: np.ndarray) -> FrameObjects:
    """Which slots EventAD's forward scores: ids 1..S-1 ascending, ``sum(feature) != 0`` (float32
    sum, as torch), that have a box row; the box is the first row of that id."""
    s = np.asarray(slots, np.float32)
    b = _check_boxes(boxes)
    ids = _check_ids(track_ids, b.shape[0])
    out_ids, rows = [], []
    for tid in range(1, s.shape[0]):
        if np.sum(s[tid], dtype=np.float32) == 0:
            continue
        hit = np.flatnonzero(ids == tid)
        if hit.size:
            out_ids.append(tid)
            rows.append(int(hit[0]))
    r = np.asarray(rows, np.int64)
    return FrameObjects(np.asarray(out_ids, np.int64), s[np.asarray(out_ids, np.int64)], b[r])


def frame_objects(
    q: np.ndarray,
    node_feats: np.ndarray,
    boxes: np.ndarray,
    track_ids: np.ndarray,
    width: int,
    height: int,
    max_objects: int = 30,
    k: int = 5,
    *,
    published_ids: bool = True,
) -> FrameObjects:
    """`slot_features` then `scored_objects`: the head's input objects of one frame.

    ``published_ids``: EventAD's slots are the track ids themselves, so only ids 1..max_objects
    are ever scored (a tracker's ids grow without bound: after id 30 nothing would be scored).
    With ``published_ids=False`` (the deployment default of the runtimes) any positive id is
    scored: the frame's distinct positive ids, ascending, take slots 1..n (at most
    ``max_objects``: the lowest ids), which is the published computation on renumbered ids."""
    if published_ids:
        slots, _ = slot_features(q, node_feats, boxes, track_ids, width, height, max_objects, k)
        return scored_objects(slots, boxes, track_ids)
    b = _check_boxes(boxes)
    ids = _check_ids(track_ids, b.shape[0])
    uniq = np.unique(ids[ids > 0])[:max_objects]
    slot = np.zeros(ids.shape, np.int64)  # 0: not scored
    hit = np.isin(ids, uniq)
    slot[hit] = np.searchsorted(uniq, ids[hit]) + 1
    slots, _ = slot_features(q, node_feats, b, slot, width, height, max(uniq.size, 1), k)
    objs = scored_objects(slots, b, slot)
    return FrameObjects(uniq[objs.ids - 1] if objs.ids.size else objs.ids, objs.feats, objs.boxes)


def normalised_boxes(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """Box features for the anomaly head: [x / W, y / H, w / W, h / H] float32 [N, 4]
    (divided in float64, rounded once, as EventAD.py:247-249)."""
    scale = np.array([width, height, width, height], dtype=np.float64)
    return (_check_boxes(boxes) / scale).astype(np.float32)
