"""The stages of `eventad verify` (runtime/verify/compare.py): each runs the bundle's runtime path.

Reference arrays and their meaning: docs/verify.md (the format of shared/golden/). A stage
returns None when its reference file is absent.
"""

from __future__ import annotations

import numpy as np

from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.verify.compare import (
    Reference,
    StageResult,
    compare_edge_sets,
    compare_exact,
    compare_float,
    need,
)

POOLS = ("pool1", "pool2", "pool3", "pool4")
LAYERS = ("conv_block1", "layer2", "layer3", "layer4", "layer5")


def reference_events(x, y, t, p) -> np.ndarray:
    """Loader-processed reference events (int16 x/y, int32 t, int8 p = +-1) as EVENT_DTYPE."""
    ev = np.empty(len(x), EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"], ev["p"] = x, y, t, p
    return ev


def _backend(bundle, graph_engine: str = "numba"):
    from eventad.runtime.loops.batch import OnnxBackend

    return OnnxBackend(bundle, threads=1, graph_engine=graph_engine)


def stage_preprocess(
    bundle, ref: Reference, factor: float, graph_engine: str = "numba"
) -> StageResult | None:
    """Raw BGR frame -> the CNN input tensor (resize, channel order, scaling)."""
    if "cnn" not in ref.files:
        return None
    from eventad.runtime.model.preprocess import preprocess_image

    z = ref.arrays("cnn")
    raw, image_input = need(z, ref.files["cnn"], "image_raw_u8", "image_input")
    res = StageResult("preprocess")
    rgb = np.ascontiguousarray(raw[..., ::-1])  # our readers give RGB; the reference is BGR
    x = preprocess_image(rgb, bundle.config.image)
    res.checks.append(
        compare_float("image_input", x, image_input, ref.gap("cnn", "image_input"), factor)
    )
    return res


def stage_cnn(
    bundle, ref: Reference, factor: float, graph_engine: str = "numba"
) -> StageResult | None:
    """The reference's CNN input -> fusion maps feat0..4 and the YOLOX CNN head outputs."""
    if "cnn" not in ref.files:
        return None
    z = ref.arrays("cnn")
    (image_input,) = need(z, ref.files["cnn"], "image_input")
    res = StageResult("cnn")
    maps, det = _backend(bundle).image(np.ascontiguousarray(image_input, np.float32))
    for i, m in enumerate(maps):
        name = f"feat{i}"
        (want,) = need(z, ref.files["cnn"], name)
        res.checks.append(compare_float(name, m, want[0], ref.gap("cnn", name), factor))
    for s, d in enumerate(det):
        parts = {"reg": d[:4], "obj": d[4:5], "cls": d[5:]}
        for part, ours in parts.items():
            name = f"head.{part}_output{s}"
            (want,) = need(z, ref.files["cnn"], name)
            res.checks.append(compare_float(name, ours, want[0], ref.gap("cnn", name), factor))
    return res


def _graph_events(ref: Reference) -> np.ndarray:
    z = ref.arrays("graph")
    x, y, t, p = need(z, ref.files["graph"], "ev_x", "ev_y", "ev_t", "ev_p")
    return reference_events(x, y, t, p)


def stage_graph_structure(
    bundle, ref: Reference, factor: float, graph_engine: str = "numba"
) -> StageResult | None:
    """Events -> stage-1 edges (as sets, exactly) and every pooling assignment (exactly)."""
    if "graph" not in ref.files:
        return None
    z = ref.arrays("graph")
    src_file = ref.files["graph"]
    res = StageResult("graph_structure")
    gnn = bundle.graph_network()
    stages = gnn.structure(_graph_events(ref))
    (edge_index,) = need(z, src_file, "edge_index")
    res.checks.append(compare_edge_sets("edges", stages[0].src, stages[0].dst, edge_index))
    for i, pool in enumerate(POOLS):
        (cluster,) = need(z, src_file, f"{pool}.cluster")
        g = stages[i]
        if g.pool is None or g.pool.cluster.shape != cluster.shape:
            got = None if g.pool is None else g.pool.cluster.shape
            res.checks.append(
                compare_exact(f"{pool}.cluster", np.zeros(0 if got is None else got), cluster)
            )
            break  # later pools see other inputs
        res.checks.append(compare_exact(f"{pool}.cluster", g.pool.cluster, cluster))
        (out_edges,) = need(z, src_file, f"{pool}.out_edge_index")
        res.checks.append(compare_edge_sets(f"{pool}.edges", g.pool.src, g.pool.dst, out_edges))
    return res


def stage_graph_layers(
    bundle, ref: Reference, factor: float, graph_engine: str = "numba"
) -> StageResult | None:
    """Events + the reference's image maps -> every graph layer's node features."""
    if "graph" not in ref.files or "cnn" not in ref.files:
        return None
    zc = ref.arrays("cnn")
    maps = [need(zc, ref.files["cnn"], f"feat{i}")[0][0] for i in range(5)]
    z = ref.arrays("graph")
    res = StageResult("graph_layers")
    gnn = bundle.graph_engine(graph_engine, threads=1)
    out = gnn.run(_graph_events(ref), maps)
    for name, state in zip(LAYERS, out.stages):
        (want,) = need(z, ref.files["graph"], f"{name}.out_x")
        res.checks.append(
            compare_float(
                f"{name}.out_x", state.feats, want, ref.gap("graph", f"{name}.out_x"), factor
            )
        )
    return res


STAGES = {
    "preprocess": stage_preprocess,
    "cnn": stage_cnn,
    "graph_structure": stage_graph_structure,
    "graph_layers": stage_graph_layers,
}


def _objects_case(ref: Reference, z, prefix: str, nodes_prefix: str, cfg, factor: float):
    from eventad.runtime.model.object_features import slot_features

    src = ref.files["objects"]
    node_x, node_pos = need(z, src, f"{nodes_prefix}node_x", f"{nodes_prefix}node_pos")
    bbox, want = need(z, src, f"{prefix}bbox", f"{prefix}batch_features")
    slots, rows = slot_features(
        node_pos[:, :2],
        node_x,
        bbox[:, :4],
        bbox[:, 5],
        cfg.sensor.width,
        cfg.sensor.height,
        cfg.anomaly.max_objects,
        cfg.anomaly.nearest_nodes,
    )
    name = f"{prefix}batch_features"
    checks = [compare_float(name, slots, want[0, 1], ref.gap("objects", "batch_features"), factor)]
    if f"{prefix}bbox_skipped" in z:
        checks.append(
            compare_exact(f"{prefix}bbox_skipped", rows.skipped, z[f"{prefix}bbox_skipped"])
        )
    return checks


def stage_objects(
    bundle, ref: Reference, factor: float, graph_engine: str = "numba"
) -> StageResult | None:
    """Last-layer nodes + boxes -> EventAD's per-track feature slots and skipped boxes."""
    if "objects" not in ref.files:
        return None
    z = ref.arrays("objects")
    cfg = bundle.config
    res = StageResult("objects")
    res.checks += _objects_case(ref, z, "", "", cfg, factor)
    for case in ("raw.", "few_nodes.", "no_nodes."):
        if f"{case}bbox" in z:
            nodes = case if f"{case}node_x" in z else ""
            res.checks += _objects_case(ref, z, case, nodes, cfg, factor)
    return res


def _frames_of(bf: np.ndarray, bbox: np.ndarray, bbox_batch: np.ndarray):
    from eventad.runtime.model.object_features import scored_objects

    return [
        scored_objects(bf[f, 1], bbox[bbox_batch == f, :4], bbox[bbox_batch == f, 5])
        for f in range(bf.shape[0])
    ]


def _scored(backend, frames, cfg, reset_every):
    from eventad.runtime.model.track_states import TrackStates, score_frames

    scores = score_frames(
        backend.head,
        frames,
        TrackStates.from_config(cfg),
        cfg.sensor.width,
        cfg.sensor.height,
        reset_every=reset_every,
    )
    frame = np.concatenate([np.full(len(s), f, np.int64) for f, s in enumerate(scores)])
    ids = np.concatenate([s.ids for s in scores]).astype(np.int64)
    logits = np.concatenate([s.logits for s in scores]).reshape(-1, 2)
    return frame, ids, logits


def stage_head(
    bundle, ref: Reference, factor: float, graph_engine: str = "numba"
) -> StageResult | None:
    """A sequence of frames' feature slots + boxes -> scored objects and their logits."""
    if "head" not in ref.files:
        return None
    from eventad.runtime.model.track_states import PUBLISHED_TEST_BATCH

    z = ref.arrays("head")
    src = ref.files["head"]
    bf, bbox, bbox_batch = need(z, src, "batch_features", "bbox", "bbox_batch")
    cfg = bundle.config
    res = StageResult("head")
    res.checks.append(
        compare_exact(
            "geometry",
            np.array([cfg.sensor.width, cfg.sensor.height]),
            np.array(
                [int(z.get("width", cfg.sensor.width)), int(z.get("height", cfg.sensor.height))]
            ),
        )
    )
    backend = _backend(bundle, graph_engine)
    frames = _frames_of(bf, bbox, bbox_batch)
    frame, ids, logits = _scored(backend, frames, cfg, None)
    obj_frame, obj_ids, want = need(z, src, "obj_frame", "obj_track_id", "logits")
    res.checks.append(compare_exact("obj_frame", frame, obj_frame))
    res.checks.append(compare_exact("obj_track_id", ids, obj_ids))
    res.checks.append(compare_float("logits", logits, want, ref.gap("head", "logits"), factor))
    if "logits_testpy_batches" in z:
        _, _, lt = _scored(backend, frames, cfg, PUBLISHED_TEST_BATCH)
        res.checks.append(
            compare_float(
                "logits_testpy_batches",
                lt,
                z["logits_testpy_batches"],
                ref.gap("head", "logits"),
                factor,
            )
        )
    return res


def stage_e2e(
    bundle, ref: Reference, factor: float, graph_engine: str = "numba"
) -> StageResult | None:
    """Collated loader output of consecutive frames -> out4, feature slots and logits, with the
    frames as one graph batch (`--published-eval`)."""
    if "e2e" not in ref.files:
        return None
    from eventad.runtime.model.object_features import slot_features

    z = ref.arrays("e2e")
    src = ref.files["e2e"]
    pos, x, batch, image, bbox, bbox_batch = need(
        z,
        src,
        "batch.pos",
        "batch.x",
        "batch.batch",
        "batch.image",
        "batch.bbox",
        "batch.bbox_batch",
    )
    cfg = bundle.config
    w, h, t_win = cfg.sensor.width, cfg.sensor.height, cfg.graph.time_window_us
    scale = np.array([w, h, t_win], np.float32)
    ints = (pos * scale + np.float32(1e-3)).astype(np.int64)  # the peer's own de-normalisation
    events = reference_events(ints[:, 0], ints[:, 1], ints[:, 2], x[:, 0])
    res = StageResult("e2e")
    backend = _backend(bundle, graph_engine)
    n_frames = image.shape[0]
    images = [
        backend.image(np.ascontiguousarray(image[b : b + 1], np.float32)) for b in range(n_frames)
    ]
    stacked = [np.stack([m[level] for m, _ in images]) for level in range(5)]
    batch = np.asarray(batch, np.int64)
    structure = backend.gnn.structure(events, batch)
    if "graph.edge_index" in z:
        g0 = structure[0]
        res.checks.append(compare_edge_sets("edges", g0.src, g0.dst, z["graph.edge_index"]))
    for i, pool in enumerate(POOLS):
        key = f"graph.{pool}.cluster"
        if key in z and structure[i].pool is not None:
            got = structure[i].pool.cluster
            if got.shape != z[key].shape:
                res.checks.append(compare_exact(f"{pool}.cluster", got, z[key]))
                break
            res.checks.append(compare_exact(f"{pool}.cluster", got, z[key]))
    out = backend.graph_branch.run(events, stacked, structure)
    last = out.scale2
    want_x, want_pos, want_batch = need(z, src, "out4.x", "out4.pos", "out4.batch")
    res.checks.append(compare_exact("out4.batch", last.batch, want_batch))
    res.checks.append(compare_float("out4.pos", last.pos_norm, want_pos, 0.0, factor))
    res.checks.append(compare_float("out4.x", last.feats, want_x, ref.gap("e2e", "out4.x"), factor))
    if last.feats.shape != want_x.shape:
        return res
    slots = np.zeros((n_frames, cfg.anomaly.max_objects + 1, last.feats.shape[1]), np.float32)
    for b in range(n_frames):
        keep = last.batch == b
        rows = bbox[bbox_batch == b]
        slots[b], _ = slot_features(
            last.pos_norm[keep, :2],
            last.feats[keep],
            rows[:, :4],
            rows[:, 5],
            w,
            h,
            cfg.anomaly.max_objects,
            cfg.anomaly.nearest_nodes,
        )
    (want_bf,) = need(z, src, "batch_features")
    res.checks.append(
        compare_float(
            "batch_features", slots, want_bf[:, 1], ref.gap("e2e", "batch_features"), factor
        )
    )
    bf = np.stack([np.zeros_like(slots), slots], axis=1)
    frame, ids, logits = _scored(backend, _frames_of(bf, bbox, bbox_batch), cfg, None)
    obj_frame, obj_ids, want = need(z, src, "obj_frame", "obj_track_id", "logits")
    res.checks.append(compare_exact("obj_frame", frame, obj_frame))
    res.checks.append(compare_exact("obj_track_id", ids, obj_ids))
    res.checks.append(compare_float("logits", logits, want, ref.gap("e2e", "logits"), factor))
    return res


STAGES.update(objects=stage_objects, head=stage_head, e2e=stage_e2e)
