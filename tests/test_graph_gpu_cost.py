"""The graph.onnx cost model (runtime/capacity/graph_gpu_cost.py) against brute-force counts, and
the split budget of `eventad profile --graph-engine gpu` (runtime/capacity/graph_split.py)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import onnx
import pytest

from eventad.cli import main
from eventad.runtime.capacity.budget import BudgetOptions, StreamLoad
from eventad.runtime.capacity.chip_profiles import load_profile
from eventad.runtime.capacity.graph_gpu_cost import feature_cost, graph_cost
from eventad.runtime.capacity.graph_split import split_budget_report, split_row
from eventad.runtime.capacity.graph_structure_stats import measure_structure, window_stats
from eventad.runtime.graph.fixed_degree import CHUNK
from tests.conftest import random_events

AGX = "jetson-agx-orin-64gb"


@pytest.fixture(scope="module")
def window(tiny_bundle):
    """One 50 ms window of clustered events on the tiny bundle: structure, feeds, graph.onnx."""
    from eventad.runtime.capacity.host_calibration import zero_frame_maps
    from eventad.runtime.graph.onnx_inputs import graph_feeds, level_specs
    from eventad.runtime.model.bundle import load_bundle

    bundle = load_bundle(tiny_bundle)
    net = bundle.graph_network()
    ev = random_events(np.random.default_rng(7), 2500, 320, 240)
    graphs = net.structure(ev)
    samples = net.image_samples(ev, zero_frame_maps(bundle), graphs)
    meta = bundle.manifest["graph"]
    p = net.params
    feeds = graph_feeds(level_specs(meta), graphs, samples, p.width, p.height, meta["kernel_size"])
    return bundle, ev, graphs, feeds


def _node_shapes(model: onnx.ModelProto, feeds: dict) -> dict[str, tuple[int, ...]]:
    """Every tensor's shape on one run: each node output made a graph output (onnxruntime)."""
    import onnxruntime as ort

    m = onnx.ModelProto()
    m.CopyFrom(model)
    known = {o.name for o in m.graph.output}
    inferred = onnx.shape_inference.infer_shapes(m)
    types = {v.name: v for v in inferred.graph.value_info}
    for node in m.graph.node:
        for o in node.output:
            if o not in known and o in types:
                m.graph.output.append(types[o])
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    shapes = {k: tuple(v.shape) for k, v in feeds.items()}
    for init in m.graph.initializer:
        shapes[init.name] = tuple(init.dims)
    shapes.update(
        {n: np.asarray(v).shape for n, v in zip(names, sess.run(names, feeds), strict=True)}
    )
    return shapes


def _brute_force(model: onnx.ModelProto, shapes: dict) -> tuple[int, int]:
    """(MACs, gathered elements) by walking the nodes: MatMul = prod(out) x inner width; the
    masked slot sums = the Mul elements that feed a ReduceSum of a spline conv (a pooling
    table's Mul is a mean's sum: 0 MACs, as counted); gathered = every Gather's output."""
    producer = {o: n for n in model.graph.node for o in n.output}
    consumers: dict[str, list] = {}
    for n in model.graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)

    def from_table(name: str) -> bool:  # a pooling table's Gather feeds it
        n = producer.get(name)
        return (
            n is not None and n.op_type == "Gather" and n.input[1].startswith(("chunks", "groups"))
        )

    macs = gathered = 0
    for n in model.graph.node:
        out = int(np.prod(shapes[n.output[0]]))
        if n.op_type == "MatMul":
            macs += out * int(shapes[n.input[0]][-1])
        elif n.op_type == "Gather":
            gathered += out
        elif (
            n.op_type == "Mul"
            and any(c.op_type == "ReduceSum" for c in consumers.get(n.output[0], []))
            and not any(from_table(i) for i in n.input)
        ):
            macs += out
    return macs, gathered


def test_cost_model_equals_a_walk_of_the_onnx_graph(window):
    bundle, ev, graphs, feeds = window
    model = onnx.load(bundle.file("graph.onnx"))
    shapes = _node_shapes(model, feeds)
    macs, gathered = _brute_force(model, shapes)
    cost = graph_cost(bundle.manifest, window_stats(graphs, ev.shape[0]))
    n = ev.shape[0]
    # integers below 2**53 divided by n and multiplied back: exact to float64 rounding
    assert cost.macs_per_event * n == pytest.approx(macs, rel=1e-12)
    assert sum(s.gathered_bytes for s in cost.steps) * n == pytest.approx(4 * gathered, rel=1e-12)
    forms = bundle.manifest["graph_onnx"]["formulations"]
    assert {s.name: s.formulation for s in cost.steps if s.name in forms} == forms
    assert cost.formulations_from_manifest
    # the structure inputs are the feeds that are not image samples or positions
    fed = sum(v.nbytes for k, v in feeds.items() if not k.startswith(("image", "pos", "counts")))
    assert cost.input_bytes * n == pytest.approx(fed, rel=1e-12)


def test_csr_cost_and_slots_count_per_edge(window):
    """The CSR side per conv: E c o (+ root) for a LUT conv, N c KK o + E 4 o (+ root) for a
    kernel conv, with E and N the structure's own; S_l is the largest in-degree."""
    bundle, ev, graphs, _ = window
    cost = graph_cost(bundle.manifest, window_stats(graphs, ev.shape[0]))
    kk = bundle.manifest["graph"]["kernel_size"] ** 2
    n_ev = ev.shape[0]
    by_name = {s.name: s for s in cost.steps}
    for lv, layer in enumerate(bundle.manifest["graph"]["layers"]):
        g = graphs[lv]
        n, e = g.pos.shape[0], g.src.shape[0]
        c, o = layer["c_in"], layer["c_out"]
        step = by_name[f"{layer['name']}.conv_a"]
        expect = e * c * o + n * c * o if layer["mode"] == "lut" else n * c * kk * o + e * 4 * o
        if layer["mode"] != "lut":
            expect += n * c * o
        assert step.csr_macs * n_ev == pytest.approx(expect, rel=1e-12)
        st = cost.stats.levels[lv]
        assert st.max_slots == max(1, int(np.bincount(g.dst, minlength=n).max()))
        assert st.slot_cells * n_ev == pytest.approx(n * st.max_slots, rel=1e-12)
        assert st.padding >= 1.0
        if g.pool is not None:
            runs = -(-g.pool.counts // CHUNK)
            assert st.chunk_rows * n_ev == pytest.approx(runs.sum(), rel=1e-12)
            assert st.group_cells * n_ev == pytest.approx(runs.size * runs.max(), rel=1e-12)


def test_measured_structure_scales_by_passes(tiny_bundle):
    from eventad.runtime.model.bundle import load_bundle

    bundle = load_bundle(tiny_bundle)
    ev = random_events(np.random.default_rng(3), 6000, 320, 240, duration_us=200_000)
    st = measure_structure(ev, bundle.manifest, fps=40.0, max_windows=2)
    w = bundle.manifest["graph"]["window_us"]
    assert st.windows == 2 and st.passes_per_event == pytest.approx(40.0 * w / 1e6)
    assert not st.structure_ratio_measured  # no bundle given: the documented default
    one = dataclasses.replace(st, passes_per_event=1.0)
    two = graph_cost(bundle.manifest, st)
    assert two.macs_per_event == pytest.approx(
        st.passes_per_event * graph_cost(bundle.manifest, one).macs_per_event
    )
    timed = measure_structure(ev, bundle.manifest, bundle=bundle, max_windows=2)
    assert timed.structure_ratio_measured and timed.structure_ratio > 0
    assert set(timed.timing) == {"structure_s", "samples_and_feeds_s", "csr_features_s"}


def _split(manifest, ratio: float, rate: float = 1e5) -> dict:
    opts = BudgetOptions(mode="batch", graph_engine="gpu", power_modes=False, fps=20, objects=3)
    cost = feature_cost(manifest, opts)
    cost = dataclasses.replace(cost, stats=dataclasses.replace(cost.stats, structure_ratio=ratio))
    rep = split_budget_report(manifest, StreamLoad.fixed(rate), [load_profile(AGX)], opts, cost)
    return rep["chips"][0], cost


def test_split_row_budgets_each_engine(tiny_bundle):
    from eventad.runtime.model.bundle import load_bundle

    manifest = load_bundle(tiny_bundle).manifest
    row, cost = _split(manifest, 0.8)
    p = load_profile(AGX)
    cpu = row["engines"]["cpu"]
    assert cpu["stages"] == ["graph structure"] and row["stages"]["graph_features"] == "gpu"
    # u_cpu = 2 R M_struct / (e_cpu x fp32 cpu peak x Amdahl share), by hand from the profile
    fig = p.find_compute("cpu", "fp32", "dense", None)
    share = cpu["scaling"]["share"]
    e_cpu = p.assumption("cpu_gather_efficiency", "fp32").value
    u = 2 * 1e5 * cost.structure_macs_equivalent / (e_cpu * fig.value * 1e12 * share)
    assert cpu["utilisation"]["normal"] == pytest.approx(u, rel=1e-12)
    roof = row["engines"]["gpu"]["roofline"]
    bw = p.memory.bandwidth.value * 1e9 * p.assumption("bandwidth_efficiency").value
    assert roof["memory_per_ev_s"] == pytest.approx(cost.bytes_per_event / bw, rel=1e-12)
    assert roof["bound"] in ("memory", "compute")
    # every GPU factor is marked, and assumed (no GPU measured it)
    effs = row["engines"]["gpu"]["efficiency"]
    assert {e["factor"] for e in effs} >= {"gather_efficiency", "bandwidth_efficiency"}
    assert not any(e["measured"] for e in effs)
    assert any("assumed (no GPU was available" in a for a in row["assumptions"])
    # the binding engine follows the structure's cost: cpu when large, the GPU side when nil
    assert row["binding_engine"]["normal"] == "cpu" and row["binds"].startswith("cpu compute")
    free, _ = _split(manifest, 0.0)
    assert free["binding_engine"]["normal"] in ("gpu", "bandwidth")
    assert free["max_events_per_s"]["events_per_s"] > row["max_events_per_s"]["events_per_s"]
    assert row["max_events_per_s"]["events_per_s"] == pytest.approx(1.0 / (u / 1e5), rel=1e-9)


def test_split_keeps_single_engine_rows_and_needs_batch(tiny_bundle):
    from eventad.runtime.core.errors import InputError
    from eventad.runtime.model.bundle import load_bundle

    manifest = load_bundle(tiny_bundle).manifest
    opts = BudgetOptions(mode="batch", graph_engine="gpu", power_modes=False)
    cost = feature_cost(manifest, opts)
    paper = load_profile("paper-orin")  # no cpu figure: the budget's own row
    assert split_row(paper, None, None, StreamLoad.paper(), opts, cost) is None
    with pytest.raises(InputError, match="--mode"):
        split_budget_report(
            manifest, StreamLoad.paper(), [paper], dataclasses.replace(opts, mode="async"), cost
        )


def test_cli_profile_gpu_split(capsys, tiny_bundle, tmp_path):
    from eventad.runtime.io.readers.npz import write_npz

    ev = random_events(np.random.default_rng(5), 8000, 320, 240, duration_us=300_000)
    path = tmp_path / "ev.npz"
    write_npz(path, ev, width=320, height=240)
    base = ["profile", str(tiny_bundle), "--chip", f"{AGX},paper-orin", "--events", str(path)]
    assert main([*base, "--graph-engine", "gpu", "--no-power-modes", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["options"]["mode"] == "batch" and r["options"]["graph_engine"] == "gpu"
    agx, paper = r["chips"]
    assert agx["stages"]["graph"] == "cpu + gpu" and paper["stages"]["graph"] != "cpu + gpu"
    assert agx["binding_engine"]["p99"] in set(agx["engines"]) | {"bandwidth"}
    assert r["graph_cost"]["structure"]["structure_ratio_measured"]
    assert r["graph_cost"]["structure"]["measured"]
    assert (
        "graph structure" in agx["verdict_line"]
        or "GPU" in agx["verdict_line"]
        or "DRAM" in agx["verdict_line"]
    )
    assert main([*base, "--graph-engine", "gpu"]) == 0
    out = capsys.readouterr().out
    assert "graph features (graph.onnx)" in out and "numba CSR" in out
    assert main([*base, "--graph-engine", "gpu", "--mode", "async"]) == 2


def test_demo_table_shows_both_graph_engines(tiny_bundle):
    from eventad.commands.profile import add_verdict_lines
    from eventad.reporting.capacity_section import ENGINE_LABELS, engine_table
    from eventad.runtime.capacity.budget import budget_report
    from eventad.runtime.model.bundle import load_bundle

    manifest = load_bundle(tiny_bundle).manifest
    profiles = [load_profile(AGX), load_profile("jetson-orin-nano-8gb")]
    opts = BudgetOptions(mode="batch", power_modes=False)
    load = StreamLoad.fixed(2e5)
    gpu_opts = dataclasses.replace(opts, graph_engine="gpu")
    reports = {
        "cpu": budget_report(manifest, load, profiles, opts),
        "gpu": split_budget_report(
            manifest, load, profiles, gpu_opts, feature_cost(manifest, gpu_opts)
        ),
    }
    for rep in reports.values():
        add_verdict_lines(rep)
    table = engine_table(reports)
    assert [r[0] for r in table.rows] == [AGX, AGX]  # the AGX Orin rows only, both engines
    assert {r[1] for r in table.rows} == set(ENGINE_LABELS.values())
    assert engine_table(reports, prefix="no-such-chip") is None


def test_bench_graph_cost_kind(capsys, tiny_bundle, tmp_path):
    from eventad.benchmarks.fixtures import simulated_clip

    clip = simulated_clip(tmp_path / "clip", n_frames=30)
    out = tmp_path / "cost.json"
    argv = ["bench", "graph-cost", "--configs", "tiny", "--bundle", f"tiny={tiny_bundle}"]
    argv += ["--clip", f"tiny={clip}", "--no-timing", "--out", str(out), "--json"]
    assert main(argv) == 0
    r = json.loads(capsys.readouterr().out)
    assert r == json.loads(out.read_text())
    tiny = r["configs"]["tiny"]
    assert tiny["sensor"] == [320, 240]
    g, n = tiny["graph_onnx"], tiny["numba_csr"]
    assert tiny["ratio"]["macs"] == pytest.approx(g["macs_per_event"] / n["macs_per_event"])
    assert sum(s["macs"] for s in tiny["steps"]) * tiny["passes_per_event"] == pytest.approx(
        g["macs_per_event"]
    )


def test_per_window_is_the_window_total(window):
    bundle, ev, graphs, _ = window
    cost = graph_cost(bundle.manifest, window_stats(graphs, ev.shape[0]))
    w = cost.per_window()
    assert w["events"] == ev.shape[0]
    assert w["graph_onnx_macs"] == pytest.approx(ev.shape[0] * cost.macs_per_event)
