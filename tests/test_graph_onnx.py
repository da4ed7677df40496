"""graph.onnx (export/graph_onnx.py): the event branch's feature path as an ONNX model.

- Its op set is the written whitelist ``GRAPH_OPS`` (ops TensorRT 8.5+ parses without plugins)
  for every built-in config; indices are int32; no scatter.
- On onnxruntime's CPU provider it equals the numba batch runtime at every stage and at the
  detection maps, for tiny and paper, one window and a batch of windows. Tolerance
  (tests/tolerance.py): both are float32 with different summation orders (root + messages in
  one order vs ReduceSum over slots), so twice one side's bound,
  ``16 eps32 + 2 graph_rtol(net) max|ref|``; a swapped input or a wrong slot is far outside.
- The fixed-degree layout (runtime/graph/fixed_degree.py) against brute force: slots in the CSR
  order, LUT rows, basis terms, and pooling tables that give the same max (exactly) and mean.
"""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from eventad.export.graph_onnx import GRAPH_OPS, OPSET, build_graph_onnx, lut_formulation
from eventad.runtime.core.config import BUILTIN_CONFIGS, load_config
from eventad.runtime.graph.event_graph import GraphParams
from eventad.runtime.graph.fixed_degree import (
    CHUNK,
    basis_slots,
    lut_rows,
    neighbour_slots,
    pool_tables,
)
from eventad.runtime.graph.message_kernels import csr_lut_terms
from eventad.runtime.graph.network import build_structure
from eventad.runtime.graph.onnx_engine import OnnxGraphNetwork
from eventad.runtime.graph.onnx_inputs import graph_feeds, level_specs
from eventad.runtime.graph.spline import edge_attributes, spline_basis
from eventad.runtime.graph.voxel_pooling import reduce_features
from tests.conftest import random_events
from tests.test_graph_parity import _maps, batched_window
from tests.tolerance import EPS32, assert_close_max, graph_rtol


@pytest.fixture(scope="module", params=["tiny", "paper"])
def baked(request, tmp_path_factory):
    """(cfg, numba net, OnnxGraphNetwork, section) for a config, graph.onnx written to disk."""
    import torch

    from eventad.export.bake import bake_graph
    from eventad.export.graph_branch import GraphBranch, GraphDetHead
    from eventad.export.graph_onnx import write_graph_onnx
    from tests.test_graph_parity import randomise_batch_norms

    cfg = load_config(request.param)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    branch, head = GraphBranch(cfg).eval(), GraphDetHead(cfg).eval()
    randomise_batch_norms(branch, gen)
    randomise_batch_norms(head, gen)
    arrays, meta = bake_graph(branch, head, cfg, cfg.detection_maps)
    model, section = build_graph_onnx(arrays, meta)
    path = tmp_path_factory.mktemp(f"graph_onnx_{request.param}") / "graph.onnx"
    write_graph_onnx(model, path)
    from eventad.runtime.graph.network import GraphNetwork

    net = GraphNetwork.from_arrays(arrays, meta)
    return cfg, net, OnnxGraphNetwork(net, meta, path, providers="cpu"), section


@pytest.mark.parametrize("config", BUILTIN_CONFIGS)
def test_op_set_is_the_whitelist(config):
    """Every built-in config's graph.onnx: opset 17, ops in GRAPH_OPS, int32 index inputs,
    dynamic node / slot axes, and no scatter or data-dependent-shape op."""
    import torch

    from eventad.export.bake import bake_graph
    from eventad.export.graph_branch import GraphBranch, GraphDetHead

    cfg = load_config(config)
    torch.manual_seed(0)
    arrays, meta = bake_graph(GraphBranch(cfg).eval(), GraphDetHead(cfg).eval(), cfg)
    model, section = build_graph_onnx(arrays, meta)
    ops = {n.op_type for n in model.graph.node}
    assert ops <= GRAPH_OPS, ops - GRAPH_OPS
    assert not ops & {"ScatterElements", "ScatterND", "NonZero", "Unique", "Loop", "GridSample"}
    assert model.opset_import[0].version == OPSET >= 17
    assert section["ops"] == sorted(ops)
    for inp in model.graph.input:
        t = inp.type.tensor_type
        assert t.elem_type in (onnx.TensorProto.FLOAT, onnx.TensorProto.INT32), inp.name
        assert t.shape.dim[0].dim_param, inp.name  # dynamic first axis (nodes / rows)
    # every conv's formulation is recorded, as the rule gives it
    for layer in meta["layers"]:
        for part in ("conv_a", "conv_b"):
            form = section["formulations"][f"{layer['name']}.{part}"]
            want = (
                "kernel"
                if layer["mode"] == "kernel"
                else lut_formulation(layer["lut_radius"], layer["c_in"], meta["max_neighbors"])
            )
            assert form == want


@pytest.mark.parametrize("frames", [1, 3])
def test_onnx_equals_numba_at_every_stage(baked, frames):
    cfg, net, onnx_net, section = baked
    rng = np.random.default_rng(7 + frames)
    events, _, graphs = batched_window(cfg, net, rng, frames, 6000)
    maps = _maps(cfg, rng, frames)
    maps = maps if frames > 1 else [m[0] for m in maps]
    ref = net.run(events, maps, graphs)
    got = onnx_net.run(events, maps, graphs)
    assert ref.counts == got.counts and got.counts["edges.layer5"] > 0
    rtol = 2 * graph_rtol(net)
    for level, (a, b) in enumerate(zip(got.stages, ref.stages, strict=True)):
        assert a.feats.shape == b.feats.shape
        assert np.abs(b.feats).max() > 0
        assert_close_max(a.feats, b.feats, rtol=rtol, atol=16 * EPS32, what=f"stage{level}")
    for s, (a, b) in enumerate(zip(got.det, ref.det, strict=True)):
        assert a.shape == b.shape and np.abs(b).max() > 0
        assert_close_max(a, b, rtol=rtol, atol=16 * EPS32, what=f"det{s}")
    # a wrong structure input is caught: shuffled slot sources move the first stage far out
    p = net.params
    feeds = graph_feeds(
        onnx_net.specs,
        graphs,
        net.image_samples(events, maps, graphs),
        p.width,
        p.height,
        onnx_net.kernel_size,
    )
    feeds["src0"] = rng.permutation(feeds["src0"].ravel()).reshape(feeds["src0"].shape)
    names = [o.name for o in onnx_net.session.get_outputs()]
    bad = dict(zip(names, onnx_net.session.run(None, feeds)))["stage0"]
    bound = 16 * EPS32 + rtol * float(np.abs(ref.stages[0].feats).max())
    assert np.abs(bad - ref.stages[0].feats).max() > 100 * bound


def test_every_formulation_is_exercised(baked):
    """The configs between them cover LUT precompute, LUT gather, kernel, max and mean pools."""
    cfg, net, onnx_net, section = baked
    forms = set(section["formulations"].values())
    assert {"kernel", "precompute"} <= forms
    if cfg.name == "tiny":
        assert "gather" in forms
    assert {s.pool for s in onnx_net.specs} == {"max", "mean", None}


def test_empty_window(baked):
    cfg, net, onnx_net, _ = baked
    events = random_events(np.random.default_rng(0), 0, cfg.sensor.width, cfg.sensor.height)
    maps = [m[0] for m in _maps(cfg, np.random.default_rng(0), 1)]
    out = onnx_net.run(events, maps)
    assert out.scale2.feats.shape[0] == 0 and all(not d.any() for d in out.det)


def test_slots_follow_the_csr_order(rng):
    """Slot s of node i is its s-th in-edge in stable dst order (numba's CSR); LUT rows and
    basis terms per slot equal the per-edge ones."""
    n = 50
    src = rng.integers(0, n, 400)
    dst = rng.integers(0, n, 400)
    pos = rng.integers(0, 30, (n, 2))
    slots = neighbour_slots(n, src, dst)
    order, ptr, s_sorted, rows = csr_lut_terms(pos, src, dst, 3)
    deg = np.diff(ptr)
    assert slots.width == deg.max()
    r = lut_rows(pos, slots, 3)
    index, weight = basis_slots(pos, slots, 64, 48, 0.1, 5)
    e_idx, e_w = spline_basis(
        edge_attributes(pos[src, 0] - pos[dst, 0], pos[src, 1] - pos[dst, 1], 64, 48, 0.1), 5
    )
    for i in range(n):
        k = deg[i]
        np.testing.assert_array_equal(slots.src[i, :k], s_sorted[ptr[i] : ptr[i + 1]])
        np.testing.assert_array_equal(slots.edge[i, :k], order[ptr[i] : ptr[i + 1]])
        assert slots.valid[i, :k].all() and not slots.valid[i, k:].any()
        assert (slots.edge[i, k:] == -1).all() and (slots.src[i, k:] == 0).all()
        np.testing.assert_array_equal(r[i, :k], rows[ptr[i] : ptr[i + 1]])
        edges = order[ptr[i] : ptr[i + 1]]
        np.testing.assert_array_equal(index[i, :k], e_idx[edges])
        np.testing.assert_array_equal(weight[i, :k], e_w[edges].astype(np.float32))
        assert not weight[i, k:].any()
    empty = neighbour_slots(0, src[:0], dst[:0])
    assert empty.src.shape == (0, 1)


def test_pool_tables_reduce_like_the_runtime(rng):
    """Two masked Gather + Reduce steps over the tables give reduce_features' max (exactly) and
    its mean (float32 sums of <= counts terms: 4 eps32 sqrt(count) bound per value)."""
    cfg = load_config("tiny")
    w, h = cfg.sensor.width, cfg.sensor.height
    events = random_events(rng, 5000, w, h)
    graphs = build_structure(events, GraphParams.from_config(cfg), list(cfg.graph.pool_grids))
    g = graphs[0]
    pool = g.pool
    assert pool.counts.max() > CHUNK  # some voxel spans several chunk rows
    t = pool_tables(pool)
    x = rng.normal(size=(g.pos.shape[0], 7)).astype(np.float32)

    def reduce(vals, table, valid, how):
        gathered = vals[table]
        if how == "max":
            return np.where(valid[..., None] > 0, gathered, -np.inf).max(axis=1)
        return (gathered * valid[..., None]).sum(axis=1)

    mx = reduce(reduce(x, t.chunks, t.chunk_valid, "max"), t.groups, t.group_valid, "max")
    np.testing.assert_array_equal(mx, reduce_features(x, pool, "max"))
    sm = reduce(reduce(x, t.chunks, t.chunk_valid, "sum"), t.groups, t.group_valid, "sum")
    mean = sm / t.counts
    ref = reduce_features(x, pool, "mean")
    scale = np.abs(x).max() * 4 * EPS32 * np.sqrt(pool.counts.max())
    assert np.abs(mean - ref).max() <= scale + EPS32 * np.abs(ref).max()
    # every member appears exactly once
    members = t.chunks[t.chunk_valid > 0]
    np.testing.assert_array_equal(np.sort(members), np.arange(g.pos.shape[0]))
    assert t.groups.shape == (pool.num_nodes, int(np.ceil(pool.counts.max() / CHUNK)))


def test_bundle_carries_graph_onnx(tiny_bundle):
    """`eventad export` writes graph.onnx, records its section and gates it against torch."""
    from eventad.runtime.model.bundle import load_bundle

    b = load_bundle(tiny_bundle)
    sec = b.manifest["graph_onnx"]
    assert sec["file"] == "graph.onnx" and b.manifest["precision"]["graph.onnx"] == "fp32"
    assert sec["min_tensorrt"] == "8.5" and set(sec["ops"]) <= GRAPH_OPS
    sess = ort.InferenceSession(str(b.file("graph.onnx")), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == sec["inputs"]
    want = [n for s in level_specs(b.manifest["graph"]) for n in s.input_names()]
    assert sec["inputs"] == want
    gate = b.manifest["parity_gate"]["outputs"]
    onnx_rows = {k: v for k, v in gate.items() if k.startswith("graph_onnx.")}
    assert set(onnx_rows) == {f"graph_onnx.{p}" for p in ("scale1", "scale2", "det0", "det1")}
    assert all(v["ok"] and v["max_abs_ref"] > 0 for v in onnx_rows.values())


def test_graph_engine_onnx_needs_graph_onnx(tiny_bundle, tmp_path):
    """An older bundle without graph.onnx: one clear error naming the manifest's files."""
    import json
    import shutil

    from eventad.runtime.core.errors import InputError
    from eventad.runtime.model.bundle import load_bundle

    old = tmp_path / "old"
    shutil.copytree(tiny_bundle, old)
    (old / "graph.onnx").unlink()
    m = json.loads((old / "manifest.json").read_text())
    del m["files"]["graph.onnx"], m["precision"]["graph.onnx"]
    (old / "manifest.json").write_text(json.dumps(m))
    b = load_bundle(old)
    assert b.graph_engine("numba") is not None
    with pytest.raises(InputError, match="no graph.onnx.*--graph-engine numba"):
        b.graph_engine("onnx")
    with pytest.raises(InputError, match="--graph-engine"):
        b.graph_engine("tensorrt")


@pytest.mark.parametrize("published_eval", [False, True])
def test_run_and_eval_with_the_onnx_engine(tiny_bundle, published_eval):
    """The batch loop (run) and evaluate_bundle (eval) with graph.onnx: the same rows, scores
    within twice `prob_bound` of the model's weights (two float32 paths of one model, as
    tests/test_realtime.py), pipelined rows identical to serial ones (same kernels)."""
    from eventad.export.model import build_model
    from eventad.runtime.eval.evaluate import EvaluateOptions, evaluate_bundle
    from eventad.runtime.loops.batch import OnnxBackend, run_clip
    from eventad.runtime.model.bundle import load_bundle
    from tests.conftest import synthetic_clip
    from tests.test_evaluate import LabelledClip
    from tests.tolerance import max_abs_error, prob_bound, weights_rtol

    b = load_bundle(tiny_bundle)
    clip = synthetic_clip(n_frames=7)
    runs = {}
    for engine in ("numba", "onnx"):
        backend = OnnxBackend(b, threads=1, graph_engine=engine)
        runs[engine] = run_clip(clip, backend, b.config, published_eval=published_eval)
    serial = run_clip(
        clip,
        OnnxBackend(b, threads=1, graph_engine="onnx"),
        b.config,
        pipeline=False,
        published_eval=published_eval,
    )
    assert serial.rows == runs["onnx"].rows
    key = [(r["frame"], r["track_id"]) for r in runs["numba"].rows]
    assert key == [(r["frame"], r["track_id"]) for r in runs["onnx"].rows] and len(key) > 0
    s_ref = np.array([r["score"] for r in runs["numba"].rows])
    s_onnx = np.array([r["score"] for r in runs["onnx"].rows])
    bound = 2 * prob_bound(s_ref, weights_rtol(build_model(b.config, seed=0)))
    assert max_abs_error(s_onnx, s_ref) <= bound
    if published_eval:
        return
    clips = [LabelledClip(n_frames=5, seed=0), LabelledClip(n_frames=5, seed=1, anomaly=False)]
    res = {
        e: evaluate_bundle(
            tiny_bundle, None, "test", EvaluateOptions(threads=1, graph_engine=e), clips=clips
        )
        for e in ("numba", "onnx")
    }
    for a, c in zip(res["numba"]["clips"], res["onnx"]["clips"], strict=True):
        for tid, tr in a["tracks"].items():
            got = np.array(c["tracks"][tid]["score"])
            assert max_abs_error(got, tr["score"]) <= 2 * prob_bound(
                np.array(tr["score"]), weights_rtol(build_model(b.config, seed=0))
            )


def test_cli_graph_engine_flags(tiny_bundle, tmp_path, capsys):
    """`eventad run --graph-engine onnx` runs and says so; async refuses it (exit 2)."""
    import json

    from eventad.cli import main
    from eventad.sim.writer import ClipOptions, simulate_clip, write_clip

    clip = write_clip(
        simulate_clip(ClipOptions(scenario="normal", seed=0, n_frames=3)), tmp_path / "c"
    )
    capsys.readouterr()
    assert main(["run", str(tiny_bundle), str(clip), "--graph-engine", "onnx", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["graph_engine"] == "onnx"
    argv = ["run", str(tiny_bundle), str(clip), "--graph-engine", "onnx", "--mode", "async"]
    assert main([*argv, "--json"]) == 2
    assert "--graph-engine" in capsys.readouterr().out
    for cmd in ("eval", "verify"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        assert "--graph-engine" in capsys.readouterr().out
