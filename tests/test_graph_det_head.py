"""Graph detection head (DAGr GNNHead's spline-conv part + SplineConvToDense).

There is no recorded output of it in shared/golden, so it is checked against an independent
float64 brute force (every one of the K*K hat-function basis products evaluated per edge, BN
unfolded, the dense map written node by node) and torch against the numpy runtime. Structure
(which cells hold a node, which node wins a cell) must match exactly.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from eventad.export.bake import bake_graph
from eventad.export.graph_branch import DET_PARTS, ConvBlock, GraphBranch, GraphDetHead
from eventad.runtime.core.config import load_config
from eventad.runtime.graph.detection_maps import dense_cells, dense_map
from eventad.runtime.graph.event_graph import GraphParams
from eventad.runtime.graph.network import GraphNetwork, GraphState, StageGraph, build_structure
from eventad.runtime.graph.voxel_pooling import pooled_positions
from tests.conftest import random_events
from tests.golden import GOLDEN, golden_state_dict, layout, load_npz
from tests.tolerance import EPS32, f32_rtol


def _randomise(head: GraphDetHead, seed: int) -> None:
    """Non-trivial BN statistics and biases, so folding and the pred biases are exercised."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in head.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                c = m.num_features
                m.running_mean.copy_(0.1 * torch.randn(c, generator=g))
                m.running_var.copy_(0.5 + torch.rand(c, generator=g))
                m.weight.copy_(0.5 + torch.rand(c, generator=g))
                m.bias.copy_(0.1 * torch.randn(c, generator=g))
        for s in range(2):
            for part in ("cls_pred", "reg_pred", "obj_pred"):
                head.part(part, s).bias.copy_(0.1 * torch.randn(head.part(part, s).bias.shape))


def _hat_weights(kernel: np.ndarray, u: np.ndarray) -> np.ndarray:
    """W(u) [E, C_in, C_out] = sum over all (kx, ky) of hat(u_x (K-1) - kx) hat(u_y (K-1) - ky)
    kernel[kx + K ky] (PyG's degree-1 open B-spline, first coordinate fastest), in float64."""
    k = int(round(np.sqrt(kernel.shape[0])))
    out = np.zeros((u.shape[0], *kernel.shape[1:]))
    for ky in range(k):
        for kx in range(k):
            b = np.maximum(0, 1 - np.abs(u[:, 0] * (k - 1) - kx)) * np.maximum(
                0, 1 - np.abs(u[:, 1] * (k - 1) - ky)
            )
            out += b[:, None, None] * kernel[kx + k * ky].astype(np.float64)
    return out


def _conv64(x, pos, src, dst, conv, m, width, height) -> np.ndarray:
    """x_i R + sum_{j -> i} x_j W(u_ji) (+ bias), u = (pos_j - pos_i) / ([W, H] 2M) + 0.5."""
    out = x @ conv.lin.weight.detach().double().numpy().T
    if conv.bias is not None:
        out = out + conv.bias.detach().double().numpy()
    d = (pos[src] - pos[dst]).astype(np.float64)
    u = np.clip(np.stack([d[:, 0] / width, d[:, 1] / height], 1) / (2 * m) + 0.5, 0, 1)
    msgs = np.einsum("ei,eio->eo", x[src], _hat_weights(conv.weight.detach().numpy(), u))
    for e in range(src.shape[0]):  # explicit loop: an independent aggregation order
        out[dst[e]] += msgs[e]
    return out


def _block64(x, g, mod, m, width, height) -> np.ndarray:
    z = _conv64(x, *g, mod.conv, m, width, height)
    bn = mod.norm
    mean, var = bn.running_mean.double().numpy(), bn.running_var.double().numpy()
    gamma, beta = bn.weight.detach().double().numpy(), bn.bias.detach().double().numpy()
    return np.maximum((z - mean) / np.sqrt(var + bn.eps) * gamma + beta, 0)


def _reference(head: GraphDetHead, feats, pos, src, dst, scale, m, cfg) -> np.ndarray:
    """Float64 dense map [5 + K, h, w]: the GNNHead formulas, then node-by-node writes."""
    w, h = cfg.sensor.width, cfg.sensor.height
    g = (pos, src, dst)
    x = _block64(feats.astype(np.float64), g, head.part("stem", scale), m, w, h)
    c = _block64(x, g, head.part("cls_conv", scale), m, w, h)
    r = _block64(x, g, head.part("reg_conv", scale), m, w, h)
    y = np.concatenate(
        [
            _conv64(r, *g, head.part("reg_pred", scale), m, w, h),
            _conv64(r, *g, head.part("obj_pred", scale), m, w, h),
            _conv64(c, *g, head.part("cls_pred", scale), m, w, h),
        ],
        1,
    )
    hh, ww = cfg.detection_maps[scale]
    out = np.zeros((y.shape[1], hh, ww))
    inv_w, inv_h = np.float32(1) / np.float32(w), np.float32(1) / np.float32(h)
    vx, vy = np.float32(1.0 / ww), np.float32(1.0 / hh)
    for i in range(pos.shape[0]):  # DAGr to_dense: float32 quotients, later nodes overwrite
        cx = int((np.float32(pos[i, 0]) * inv_w) / vx)
        cy = int((np.float32(pos[i, 1]) * inv_h) / vy)
        out[:, cy, cx] = y[i]
    return out


@pytest.mark.parametrize("name", ["tiny", "paper"])
def test_head_matches_float64_brute_force_and_torch(name: str) -> None:
    cfg = load_config(name)
    torch.manual_seed(0)
    rng = np.random.default_rng(7)
    branch, head = GraphBranch(cfg).eval(), GraphDetHead(cfg).eval()
    _randomise(head, 3)
    arrays, meta = bake_graph(branch, head, cfg)
    net = GraphNetwork.from_arrays(arrays, meta)
    ev = random_events(rng, 6000, cfg.sensor.width, cfg.sensor.height)
    graphs = build_structure(ev, GraphParams.from_config(cfg), net.pool_grids)
    terms = branch.stage_inputs(graphs)
    for s in range(2):
        g = graphs[3 + s]
        n = g.pos.shape[0]
        c_in = cfg.graph.widths[4 + s]
        feats = np.maximum(rng.normal(size=(n, c_in)), 0).astype(np.float32)  # post-ReLU
        m = branch.max_offsets[3 + s]
        ref = _reference(head, feats, g.pos, g.src, g.dst, s, m, cfg)
        got = net._det_map(
            GraphState(g.pos, feats, g.src, g.dst), net.det_heads[s], net.det_maps[s]
        )
        with torch.no_grad():
            t = head(torch.from_numpy(feats), terms[3 + s], g.pos, s).numpy()
        assert got.shape == t.shape == ref.shape == (7, *cfg.detection_maps[s])
        assert g.src.size > n  # a real graph, with messages
        # structure: the occupied cells (every node output is non-zero almost surely)
        occupied = (ref != 0).any(0)
        assert np.array_equal((got != 0).any(0), occupied)
        assert np.array_equal((t != 0).any(0), occupied)
        assert 0 < occupied.sum() < occupied.size  # some cells are empty (zeros), some are not
        # float32 vs float64: a length-L dot product errs by at most L eps32 (relative to the
        # magnitudes summed); L = 3 convs deep x (max in-degree + 1) x C x 4 basis terms
        deg = np.bincount(g.dst, minlength=n).max() + 1
        tol = 3 * deg * max(c_in, 5) * 4 * EPS32 * np.abs(ref).max()
        assert np.abs(got - ref).max() <= tol
        assert np.abs(t - ref).max() <= tol


def test_later_node_wins_a_cell_and_float32_cells() -> None:
    """Two nodes in one cell: the later one is written (DAGr's in-order assignment); empty cells
    stay 0. tiny (W = 320, 14 columns): pixel 160 lies in column 6 in float32 (160 * fl(1/320) /
    fl(1/14) = 6.99999...), not in the exact column 7, as in DAGr."""
    pos = np.array([[160, 0], [0, 0], [10, 3], [319, 239]], np.int64)
    cells = dense_cells(pos, (14, 10), 320, 240)
    assert cells.tolist() == [6, 0, 0, 9 * 14 + 13]
    values = np.arange(8, dtype=np.float32).reshape(4, 2) + 1
    out = dense_map(values, cells, (10, 14))
    assert out.shape == (2, 10, 14)
    assert out[:, 0, 0].tolist() == [5.0, 6.0]  # node 2 overwrote node 1
    assert out[:, 0, 6].tolist() == [1.0, 2.0]
    assert out[:, 9, 13].tolist() == [7.0, 8.0]
    assert np.count_nonzero(out.any(0)) == 3
    batched = dense_map(values, cells, (10, 14), np.array([0, 0, 1, 1]), 2)
    assert batched.shape == (2, 2, 10, 14)
    assert batched[0, :, 0, 0].tolist() == [3.0, 4.0] and batched[1, :, 0, 0].tolist() == [5.0, 6.0]


def test_torch_head_writes_the_later_node() -> None:
    cfg = load_config("tiny")
    torch.manual_seed(0)
    head = GraphDetHead(cfg).eval()
    pos = np.array([[0, 0], [10, 3], [200, 100]], np.int64)
    e = torch.zeros(0, dtype=torch.int64)
    terms = (e, e, torch.zeros((0, 4), dtype=torch.int64), torch.zeros((0, 4)))
    feats = torch.rand(3, cfg.graph.widths[4])
    with torch.no_grad():
        y = head.node_outputs(feats, terms, 0)
        out = head(feats, terms, pos, 0)
    assert torch.equal(out[:, 0, 0], y[1])
    assert torch.equal(out[:, 4, 8], y[2])
    assert int((out != 0).any(0).sum()) == 2


def test_lut_and_kernel_modes_agree() -> None:
    """paper: the small-output preds fit the LUT cap, the 64x64 convs do not (mixed modes); with
    no LUT at all every conv uses its kernels. Both are exact per offset: float32 noise apart."""
    cfg = load_config("paper")
    torch.manual_seed(1)
    branch, head = GraphBranch(cfg).eval(), GraphDetHead(cfg).eval()
    _randomise(head, 4)
    arrays, meta = bake_graph(branch, head, cfg)
    modes = {p: c["mode"] for p, c in meta["detection"][0]["convs"].items()}
    assert modes["stem"] == "kernel" and modes["obj_pred"] == "lut"
    no_lut = dataclasses.replace(cfg, graph=dataclasses.replace(cfg.graph, lut_max_bytes=0))
    arrays_k, meta_k = bake_graph(branch, head, no_lut)
    assert {c["mode"] for c in meta_k["detection"][1]["convs"].values()} == {"kernel"}
    nets = [GraphNetwork.from_arrays(a, m) for a, m in ((arrays, meta), (arrays_k, meta_k))]
    rng = np.random.default_rng(2)
    ev = random_events(rng, 4000, 213, 160)
    g = build_structure(ev, GraphParams.from_config(cfg), nets[0].pool_grids)[3]
    feats = np.maximum(rng.normal(size=(g.pos.shape[0], 64)), 0).astype(np.float32)
    a, b = (
        n._det_map(GraphState(g.pos, feats, g.src, g.dst), n.det_heads[0], n.det_maps[0])
        for n in nets
    )
    # two float32 paths (LUT vs kernels): twice one path's bound, K = the widest spline-conv
    # reduction ((max_neighbors x 4 basis terms + root) x 64 channels + bias), depth = the head's
    # convs (tests/tolerance.py); a wrong conv moves the map by O(1) relative
    k = (cfg.graph.max_neighbors * 4 + 1) * 64 + 1
    depth = len(meta["detection"][0]["convs"])
    assert np.abs(a - b).max() <= 2 * (8 * EPS32 + f32_rtol(k, depth) * np.abs(a).max())


def test_empty_stage_gives_zero_maps() -> None:
    cfg = load_config("tiny")
    head = GraphDetHead(cfg).eval()
    net = GraphNetwork.from_arrays(*bake_graph(GraphBranch(cfg).eval(), head, cfg))
    e = np.zeros(0, np.int64)
    state = GraphState(np.zeros((0, 2), np.int64), np.zeros((0, 32), np.float32), e, e)
    out = net._det_map(state, net.det_heads[1], net.det_maps[1])
    assert out.shape == (7, 5, 7) and not out.any()
    te = torch.zeros(0, dtype=torch.int64)
    with torch.no_grad():
        t = head(torch.zeros(0, 32), (te, te, te.view(0, 4), torch.zeros(0, 4)), state.pos, 1)
    assert t.shape == (7, 5, 7) and not t.any()


def test_bundle_meta_names_each_conv() -> None:
    cfg = load_config("tiny")
    branch, head = GraphBranch(cfg).eval(), GraphDetHead(cfg).eval()
    _, meta = bake_graph(branch, head, cfg)
    for s, d in enumerate(meta["detection"]):
        assert d["map"] == list(cfg.detection_maps[s])
        assert d["grid"] == list(cfg.graph.pool_grids[2 + s])
        assert list(d["convs"]) == list(DET_PARTS)
        for part, c in d["convs"].items():
            # scale s uses its stage's max offset (DAGr cache_luts: pool3's / pool4's params)
            assert c["max_offset"] == branch.max_offsets[3 + s]
            assert (c["activation"] == "relu") == isinstance(head.part(part, s), ConvBlock)


@pytest.mark.skipif(GOLDEN is None, reason="shared/golden fixtures not present")
def test_module_names_and_shapes_mirror_dagr() -> None:
    """graph_head.* = DAGr ``head.{stem,cls_conv,...}{1,2}.*`` (BN ``norm.module.`` -> ``norm.``),
    shapes as in the published state dict (layout.json)."""
    want = {}
    for t in layout()["tensors"]:
        name = t["name"]
        for part in DET_PARTS:
            for s in (1, 2):
                prefix = f"dagr_model.head.{part}{s}."
                if name.startswith(prefix) and not name.endswith(("kernel_size", "is_open_spline")):
                    ours = f"{part}{s}." + name[len(prefix) :].replace("norm.module.", "norm.")
                    want[ours] = tuple(t["shape"])
    got = {k: tuple(v.shape) for k, v in GraphDetHead(load_config("paper")).state_dict().items()}
    assert got == want


@pytest.mark.parametrize(("stride", "sx", "sy"), [("dagr", 16, 16), ("per_axis", 213 / 14, 16)])
def test_decode_uses_dagr_strides(stride: str, sx: float, sy: float) -> None:
    """paper scale 0 (10x14 map, 213x160): DAGr's stride is ceil(float32(1/10) * 160) = 16 on
    both axes (Net.strides), the box centre (j + reg_x) * 16; "per_axis" uses 213/14 in x."""
    from eventad.runtime.graph.detection_maps import dagr_stride, decode_detections

    assert [dagr_stride(10, 160), dagr_stride(5, 160)] == [16, 32]
    m = np.full((7, 10, 14), -20.0, np.float32)  # sigmoid(-20): nothing detected
    m[:, 3, 5] = [0.25, 0.75, np.log(2.0), 0.0, 20.0, 20.0, -20.0]  # reg x, y, log w, log h
    det = decode_detections([m], 213, 160, stride=stride)
    assert det.shape == (1, 6)
    cx, cy, bw, bh = (5 + 0.25) * sx, (3 + 0.75) * sy, 2 * sx, sy
    # float32 decode: exp, (cell + offset) x stride, +-half size: a few roundings of eps32 / 2
    np.testing.assert_allclose(
        det[0, :4], [cx - bw / 2, cy - bh / 2, bw, bh], rtol=4 * EPS32, atol=4 * EPS32 * 213
    )
    assert det[0, 5] == 0 and det[0, 4] > 0.99


def _golden_head() -> GraphDetHead:
    """GraphDetHead(paper) with the fixture weights (seed 0) of DAGr's ``head.*{1,2}``."""
    head = GraphDetHead(load_config("paper")).eval()
    own = head.state_dict()
    sd = {}
    for key, value in golden_state_dict(0).items():
        if key.startswith("dagr_model.head.") and not key.endswith(
            ("kernel_size", "is_open_spline")
        ):
            ours = key[len("dagr_model.head.") :].replace("norm.module.", "norm.")
            if ours in own:
                sd[ours] = torch.from_numpy(value)
    head.load_state_dict(sd, strict=True)
    return head


@pytest.mark.skipif(GOLDEN is None, reason="shared/golden fixtures not present")
def test_head_on_the_published_graph() -> None:
    """The recorded layer4 / layer5 outputs, positions and edges of graph.npz (the published run)
    with the fixture weights: our edge attributes equal the recorded ones, our cells equal
    trunc(recorded pos / voxel), and numpy, torch and the float64 brute force agree."""
    cfg = load_config("paper")
    z = load_npz("graph")
    head = _golden_head()
    branch = GraphBranch(cfg).eval()
    arrays, meta = bake_graph(branch, head, cfg)
    net = GraphNetwork.from_arrays(arrays, meta)
    for s, (stage, pool) in enumerate((("layer4", "pool3"), ("layer5", "pool4"))):
        pos_f = z[f"{pool}.out_pos"]
        q = np.rint(pos_f[:, :2] * [213, 160]).astype(np.int64)
        np.testing.assert_array_equal(pooled_positions(q, 213, 160), pos_f[:, :2])
        src, dst = z[f"{pool}.out_edge_index"]
        # edge attributes: ours (float64 from integer offsets) vs the recorded float32 ones
        m = branch.max_offsets[3 + s]
        d = q[src] - q[dst]
        u = np.stack([d[:, 0] / 213, d[:, 1] / 160], 1) / (2 * m) + 0.5
        np.testing.assert_allclose(u, z[f"{stage}.edge_attr"][:, :2], atol=4 * EPS32)
        hh, ww = cfg.detection_maps[s]
        voxel = np.array([1 / ww, 1 / hh], np.float32)
        want_cells = (pos_f[:, :2] / voxel).astype(np.int64)
        cells = dense_cells(q, (ww, hh), 213, 160)
        np.testing.assert_array_equal(cells, want_cells[:, 1] * ww + want_cells[:, 0])
        feats = z[f"{stage}.out_x"]
        ref = _reference(head, feats, q, src, dst, s, m, cfg)
        got = net._det_map(GraphState(q, feats, src, dst), net.det_heads[s], net.det_maps[s])
        n = q.shape[0]
        sg = StageGraph(pos=q, src=src, dst=dst, pool=None, pos_norm=pos_f, batch=np.zeros(n, int))
        terms = branch.stage_inputs([sg] * 5)  # the stage's own max offset is entry 3 + s
        with torch.no_grad():
            t = head(torch.from_numpy(feats), terms[3 + s], q, s).numpy()
        deg = np.bincount(dst, minlength=q.shape[0]).max() + 1
        tol = 3 * deg * 64 * 4 * EPS32 * np.abs(ref).max()  # as in the random-graph test
        assert np.abs(got - ref).max() <= tol and np.abs(t - ref).max() <= tol
        assert np.array_equal((got != 0).any(0), (ref != 0).any(0))
    assert len(np.unique(cells)) < len(cells)  # pool4: the t/T = 1 node shares a cell
