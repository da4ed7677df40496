"""Host calibration: measure this machine's achieved throughput and write a ``host`` profile.

Measurements (median of the timed runs after one warm-up: at least ``repeats`` of them, more
until ``min_time_s`` has passed; CalibrateOptions), fp32:

* ``dense``: ``a @ b`` with a, b float32 [n, n]; FLOPs = 2 n^3 (numpy BLAS, all threads).
* ``graph`` (bundle + real window, ``--clip``): ``GraphNetwork.run`` on one window of the
  clip (graph build, every layer, pooling); FLOPs = 2 x the budget's MACs for that window.
  This is what gather_efficiency is taken from when it is measured.
* ``lut``: ``runtime/gnn.spline_conv`` in mode "lut" on a synthetic graph of N nodes with d
  in-edges each (`lut_graph`: spatial neighbours within the LUT radius, node order shuffled;
  dense non-zero features [N, c]); MACs counted as the budget counts them
  (runtime/capacity/budget.py): (d + 1) c C_out per node. The per-stage edge terms (LUT rows) are
  computed once, untimed, as GraphNetwork.run shares them between a stage's two convs.
  Widths c, C_out and the LUT come from the bundle's conv1.conv_a when a bundle is given.
* ``frame`` (bundle only): cnn.onnx on a zero frame and head.onnx for ``objects`` objects
  through onnxruntime, each timed call preceded (untimed) by a graph-stage run when a window is
  given, as in the batch loop (on a 2-core host the CNN is ~2x slower there than in
  isolation); MACs = manifest macs.cnn_per_frame + objects x macs.head_per_object.
* ``bandwidth``: ``np.copyto`` of a float32 buffer of ``mib`` MiB; bytes = 2 x size (read +
  write), GB/s = 1e9 bytes/s.

int8 (ops = 2 x MACs, as the FLOPs):

* ``dense_int8``: the runtime's integer product (runtime/graph/int8_layers.py ``integer_matmul()``:
  onnxruntime MatMulInteger, uint8 codes [n, n] x int8 [n, n] -> int32, zero point 128); 2 n^3.
* ``lut_int8``: ``Int8SplineWeights.apply`` (mode "lut": edges grouped by LUT row, one uint8 x
  int8 product per row, int32 sums) on the same graph, widths and work count as ``lut``; the
  int8 bundle's conv1.conv_a when given, else ``lut``'s weights quantised with runtime/graph/int8_layers.py's
  ``quantize_weight`` (per channel) and a symmetric activation scale. The edge grouping is
  cached after the warm-up call (the runtime computes it once per stage), like ``lut``'s rows.
* ``frame_int8`` (int8 bundle): its QDQ cnn.onnx + head.onnx, as ``frame``.
* ``graph_int8`` (int8 bundle + window): ``GraphNetwork.run`` of the int8 bundle, as ``graph``.

Profile figures: compute[0] = the best dense fp32 rate measured (matmul or CNN+head; engine
"total", fp32 dense, TFLOPS = 1e12 FLOP/s); compute[1] = the best dense int8 rate
(dense_int8 or frame_int8; TOPS);
gather_efficiency = graph-stage rate (else LUT kernel rate) / fp32 peak;
dense_efficiency = CNN+head rate / fp32 peak;
bandwidth_efficiency = 1 (the bandwidth figure is itself the achieved copy rate);
int8.gather_efficiency = graph_int8 (else lut_int8) rate / int8 peak;
int8.dense_efficiency = frame_int8 rate / int8 peak;
async_gather_efficiency = ``async_graph`` rate / fp32 peak and update_overhead_us =
1e6 x ``update_overhead`` seconds / updates, when those measurements are supplied (``extra``).
Every efficiency is capped at 1.
"""

from __future__ import annotations

import json
import platform
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.errors import InputError

_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9-]*$")


@dataclass(frozen=True)
class CalibrateOptions:
    """Sizes of the measurements; ``quick`` shrinks them for tests (< 10 s in all).

    ``repeats``: at least this many timed calls per measurement; ``min_time_s``: and at least
    this many seconds of timed calls (short kernels such as the int8 matmul, ~2 ms, then get
    ~100 samples: their median is steady on a shared host where 5 samples are not).
    """

    matmul_n: int = 1024
    nodes: int = 20_000
    degree: int = 16
    mib: int = 256
    objects: int = 10
    repeats: int = 5
    min_time_s: float = 0.25

    @classmethod
    def quick(cls) -> CalibrateOptions:
        return cls(
            matmul_n=384, nodes=4_000, degree=16, mib=32, objects=10, repeats=2, min_time_s=0.0
        )


@dataclass(frozen=True)
class Measurement:
    """One timed kernel: ``work`` units (FLOPs, or bytes for bandwidth) in ``seconds``."""

    name: str
    work: float
    seconds: float
    detail: str

    @property
    def rate(self) -> float:
        """work per second"""
        return self.work / self.seconds


_MAX_SAMPLES = 2000


def _best(
    fn: Callable[[], Any],
    repeats: int,
    before: Callable[[], Any] | None = None,
    min_time_s: float = 0.0,
) -> float:
    """Median seconds of the timed calls after one warm-up (numba compile, BLAS threads,
    onnxruntime arenas): at least ``repeats`` calls, and more until ``min_time_s`` seconds have
    passed (``before`` included; at most _MAX_SAMPLES); the median, not the minimum: a
    sustained rate. ``before`` (untimed) runs ahead of each call, e.g. the graph stage that
    precedes the CNN in the batch loop (caches and thread pools then are as in the runtime)."""
    fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeats or (
        time.perf_counter() - start < min_time_s and len(times) < _MAX_SAMPLES
    ):
        if before is not None:
            before()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return max(float(np.median(times)), 1e-9)


def cpu_model() -> str:
    """'model name' of /proc/cpuinfo, else platform.processor()."""
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def measure_matmul(n: int, repeats: int, min_time_s: float = 0.0) -> Measurement:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    s = _best(lambda: a @ b, repeats, min_time_s=min_time_s)
    return Measurement("dense", 2.0 * n**3, s, f"numpy float32 matmul {n}x{n} @ {n}x{n}")


def measure_bandwidth(mib: int, repeats: int, min_time_s: float = 0.0) -> Measurement:
    src = np.ones(mib * (1 << 20) // 4, dtype=np.float32)
    dst = np.empty_like(src)
    s = _best(lambda: np.copyto(dst, src), repeats, min_time_s=min_time_s)
    return Measurement("bandwidth", 2.0 * src.nbytes, s, f"np.copyto of {mib} MiB float32")


def _lut_weights(bundle):
    """conv1.conv_a of the bundle (SplineWeights, mode lut), or a synthetic 32 -> 32 LUT."""
    from eventad.runtime.graph.network import SplineWeights

    if bundle is not None:
        conv = bundle.graph_network().stages[0].conv_a
        if isinstance(conv, SplineWeights) and conv.mode == "lut":
            return conv, "bundle conv1.conv_a"
    rng = np.random.default_rng(1)
    r, c, co = 3, 32, 32
    table = rng.standard_normal(((2 * r + 1) ** 2, c, co), dtype=np.float32)
    w = SplineWeights(
        rng.standard_normal((c, co), dtype=np.float32),
        np.zeros(co, np.float32),
        "lut",
        table,
        r,
        float(r),
        5,
    )
    return w, "synthetic 32 -> 32 LUT (radius 3)"


def _int8_lut_weights(int8_bundle, bundle):
    """(Int8SplineWeights mode lut, what): the int8 bundle's conv1.conv_a when it is an int8
    LUT layer, else `_lut_weights(bundle)` quantised with runtime/graph/int8_layers.py's helpers (weights
    per channel, symmetric activations of scale 1/127)."""
    from eventad.runtime.graph import int8_layers as int8

    if int8_bundle is not None:
        conv = int8_bundle.graph_network().stages[0].conv_a
        if isinstance(conv, int8.Int8SplineWeights) and conv.mode == "lut":
            return conv, "int8 bundle conv1.conv_a"
    fw, what = _lut_weights(bundle)
    rq, rs = int8.quantize_weight(fw.root)
    tq, ts = int8.quantize_weight(fw.table)
    w8 = int8.Int8SplineWeights(
        rq,
        rs,
        fw.bias,
        "lut",
        tq,
        ts,
        fw.radius,
        fw.max_offset,
        fw.kernel_size,
        int8.ActQuant(1.0 / 127, 0, "int8"),
    )
    return w8, f"{what} quantised (int8 per channel)"


def lut_graph(
    nodes: int, degree: int, radius: int, seed: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A synthetic graph for the LUT kernels: (pos int64 [N, 2], src, dst int64 [N d]).

    Nodes fill a G x ceil(N / G) pixel grid (G = ceil(sqrt N)) in shuffled index order (a real
    window's nodes are in time order, not spatial order); node i has d in-edges from the nodes
    at random offsets in [-radius, radius]^2 (clipped at the grid border), so the LUT rows are
    spread over all (2r + 1)^2 offsets and the sources over the whole feature array.
    """
    rng = np.random.default_rng(seed)
    g = int(np.ceil(np.sqrt(nodes)))
    cell_of = rng.permutation(nodes)  # node -> grid cell
    node_at = np.empty(nodes, np.int64)
    node_at[cell_of] = np.arange(nodes)
    pos = np.stack([cell_of % g, cell_of // g], axis=1).astype(np.int64)
    dst = np.repeat(np.arange(nodes, dtype=np.int64), degree)
    off = rng.integers(-radius, radius + 1, (dst.size, 2))
    h = (nodes + g - 1) // g
    x = np.clip(pos[dst, 0] + off[:, 0], 0, g - 1)
    y = np.clip(pos[dst, 1] + off[:, 1], 0, h - 1)
    cell = np.minimum(y * g + x, nodes - 1)  # the last grid row may be partial
    return pos, node_at[cell], dst


def _lut_flops(nodes: int, degree: int, c: int, co: int) -> float:
    """2 (d + 1) c C_out per node: d messages + the root product (the budget's count)."""
    return 2.0 * nodes * (degree + 1) * c * co


def measure_lut(
    nodes: int, degree: int, repeats: int, bundle=None, min_time_s: float = 0.0
) -> Measurement:
    """spline_conv (mode lut) on `lut_graph`; FLOPs = 2 (d + 1) c C_out per node."""
    from eventad.runtime.graph.network import edge_terms, spline_conv

    w, what = _lut_weights(bundle)
    _, c, co = w.table.shape
    pos, src, dst = lut_graph(nodes, degree, w.radius)
    x = np.random.default_rng(3).uniform(0.1, 1.0, (nodes, c)).astype(np.float32)  # non-zero
    rows = edge_terms(pos, src, dst, w, 1, 1)
    s = _best(
        lambda: spline_conv(x, pos, src, dst, w, 1, 1, terms=rows), repeats, min_time_s=min_time_s
    )
    return Measurement(
        "lut",
        _lut_flops(nodes, degree, c, co),
        s,
        f"runtime spline_conv lut fp32, {what}, {c}->{co}, {nodes} nodes x "
        f"{degree} edges, dense features",
    )


def measure_lut_int8(
    nodes: int, degree: int, repeats: int, int8_bundle=None, bundle=None, min_time_s: float = 0.0
) -> Measurement:
    """Int8SplineWeights.apply (mode lut) on the same graph as `measure_lut`; ops = 2 (d + 1)
    c C_out per node. Features are codes != the zero point, dequantised (no zero rows)."""
    from eventad.runtime.graph.int8_layers import integer_matmul

    w, what = _int8_lut_weights(int8_bundle, bundle)
    _, c, co = w.table_q.shape
    pos, src, dst = lut_graph(nodes, degree, w.radius)
    zp = w.act.code_zero_point
    codes = np.random.default_rng(3).integers(0, 255, (nodes, c)).astype(np.uint8)
    codes[codes >= zp] += 1  # 0..255 without zp: every feature non-zero
    x = w.act.dequantize(codes)
    s = _best(lambda: w.apply(x, pos, src, dst, 1, 1), repeats, min_time_s=min_time_s)
    return Measurement(
        "lut_int8",
        _lut_flops(nodes, degree, c, co),
        s,
        f"runtime Int8SplineWeights lut ({integer_matmul().engine} integer "
        f"products), {what}, {c}->{co}, {nodes} nodes x {degree} edges, dense "
        "features",
    )


def measure_matmul_int8(n: int, repeats: int, min_time_s: float = 0.0) -> Measurement:
    """The runtime's integer product (onnxruntime MatMulInteger where exact): uint8 [n, n] x
    int8 [n, n] -> int32, zero point 128; ops = 2 n^3."""
    from eventad.runtime.graph.int8_layers import SYMMETRIC_ZERO_POINT, integer_matmul

    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (n, n)).astype(np.uint8)
    b = rng.integers(-127, 128, (n, n)).astype(np.int8)
    mm = integer_matmul()
    s = _best(lambda: mm(a, b, SYMMETRIC_ZERO_POINT), repeats, min_time_s=min_time_s)
    how = (
        "onnxruntime MatMulInteger"
        if mm.engine == "onnxruntime"
        else "exact BLAS fallback (MatMulInteger not exact on this CPU)"
    )
    return Measurement("dense_int8", 2.0 * n**3, s, f"{how} uint8 {n}x{n} x int8 {n}x{n} -> int32")


def zero_frame_maps(bundle) -> list[np.ndarray]:
    """The 5 fusion maps [C, h, w] of the bundle's cnn.onnx on an all-zero frame (CPU)."""
    from eventad.runtime.onnx.sessions import create_session

    cnn = create_session(bundle.file("cnn.onnx"), providers="cpu")
    outs = dict(zip([o.name for o in cnn.get_outputs()], cnn.run(None, _feed(cnn, {}))))
    return [outs[f"fusion{i}"][0] for i in range(5)]


def graph_runner(bundle, window: np.ndarray) -> tuple[Callable[[], Any], dict[str, int]]:
    """(a call running GraphNetwork.run on ``window``, its counts); fusion maps from cnn.onnx
    on a zero frame."""
    if window.shape[0] == 0:
        raise InputError("--clip", "the calibration window has no events", field="events")
    maps = zero_frame_maps(bundle)
    gnn = bundle.graph_network()
    return (lambda: gnn.run(window, maps)), gnn.run(window, maps).counts


def measure_graph_stage(
    bundle, window: np.ndarray, repeats: int, name: str = "graph", min_time_s: float = 0.0
) -> Measurement:
    """GraphNetwork.run (graph build + all layers, as the batch runtime runs it) on one real
    window (EVENT_DTYPE) with fusion maps from cnn.onnx on a zero frame. An int8 bundle runs
    its int8 layers (``name`` "graph_int8").

    FLOPs = 2 x the budget's graph MACs for the window's measured node and edge counts
    (budget.estimate_work on budget.measure_graph), so the rate is directly the budget's rate.
    """
    from eventad.runtime.capacity.budget import (
        LAYER_NAMES,
        BudgetOptions,
        estimate_work,
        measure_graph,
        model_spec_from_manifest,
    )

    run, counts = graph_runner(bundle, window)
    s = _best(run, repeats, min_time_s=min_time_s)
    nodes = [counts.get(f"nodes.{n}", 0) for n in LAYER_NAMES]
    edges = [counts.get(f"edges.{n}", 0) for n in LAYER_NAMES]
    g = measure_graph(int(window.shape[0]), nodes, edges, source="calibration window")
    work = estimate_work(
        model_spec_from_manifest(bundle.manifest), BudgetOptions(precision="fp32"), g
    )
    flops = 2.0 * work.graph_macs_per_event * window.shape[0]
    return Measurement(
        name,
        flops,
        s,
        f"runtime GraphNetwork.run (graph build + layers, graph.npz "
        f"{_file_precision(bundle, 'graph.npz')}) on one real "
        f"window of {window.shape[0]} events",
    )


def _feed(sess, overrides: dict[str, int]) -> dict[str, np.ndarray]:
    feed = {}
    for inp in sess.get_inputs():
        shape = [d if isinstance(d, int) else overrides.get(inp.name, 1) for d in inp.shape]
        dtype = np.int64 if "int64" in inp.type else np.float32
        feed[inp.name] = np.zeros(shape, dtype=dtype)
    return feed


def _file_precision(bundle, name: str) -> str:
    return str(bundle.precision.get(name, "fp32"))


def measure_onnx(
    bundle,
    objects: int,
    repeats: int,
    before: Callable[[], Any] | None = None,
    name: str = "frame",
    min_time_s: float = 0.0,
) -> Measurement:
    """cnn.onnx once + head.onnx for ``objects`` objects; FLOPs = 2 x manifest MACs.
    ``before``: untimed call ahead of each timed one (the graph stage, as in the batch loop).
    An int8 bundle's QDQ models run the same way (``name`` "frame_int8")."""
    from eventad.runtime.onnx.sessions import create_session

    # the host's CPU, as the runtime runs it there (int8 QDQ: the in-memory uint8 rewrite)
    cnn = create_session(bundle.file("cnn.onnx"), providers="cpu")
    head = create_session(bundle.file("head.onnx"), providers="cpu")
    f_cnn, f_head = _feed(cnn, {}), _feed(head, {})
    for k, v in f_head.items():  # object axis: the dynamic one (object_features [N, D] etc.)
        if k in ("object_features", "boxes"):
            f_head[k] = np.zeros((objects, *v.shape[1:]), np.float32)
        elif k.startswith("h_"):
            f_head[k] = np.zeros((v.shape[0], objects, *v.shape[2:]), np.float32)
    s = _best(lambda: (cnn.run(None, f_cnn), head.run(None, f_head)), repeats, before, min_time_s)
    macs = bundle.manifest["macs"]
    flops = 2.0 * (macs["cnn_per_frame"] + objects * macs["head_per_object"])
    how = "isolated" if before is None else "each after a graph-stage run, as in the batch loop"
    prec = f"{_file_precision(bundle, 'cnn.onnx')}/{_file_precision(bundle, 'head.onnx')}"
    return Measurement(
        name, flops, s, f"onnxruntime {prec} cnn.onnx + head.onnx x {objects} objects, {how}"
    )


def check_int8_bundle(int8_bundle) -> None:
    """InputError (naming manifest.json, field ``precision``) unless some file is int8."""
    precision = int8_bundle.precision
    if "int8" not in precision.values():
        raise InputError(
            int8_bundle.path / "manifest.json",
            "not an int8 bundle (write one with `eventad quantize`)",
            field="precision",
            expected="'int8' for at least one file",
            got=json.dumps(precision),
        )


def calibrate(
    options: CalibrateOptions = CalibrateOptions(),
    bundle=None,
    window: np.ndarray | None = None,
    int8_bundle=None,
    extra: Sequence[Callable[[], list[Measurement]]] = (),
) -> list[Measurement]:
    """Run every measurement: dense, lut, bandwidth, dense_int8, lut_int8 always; frame with a
    bundle, graph with a bundle and a real event ``window``; frame_int8 with an ``int8_bundle``
    (written by `eventad quantize`), graph_int8 with it and the window; then each ``extra``
    callable's measurements, appended in order."""
    o = options
    if int8_bundle is not None:
        check_int8_bundle(int8_bundle)
    r, t = o.repeats, o.min_time_s
    out = [
        measure_matmul(o.matmul_n, r, t),
        measure_lut(o.nodes, o.degree, r, bundle, t),
        measure_bandwidth(o.mib, r, t),
    ]
    if bundle is not None:
        before = None if window is None else graph_runner(bundle, window)[0]
        out.append(measure_onnx(bundle, o.objects, r, before, min_time_s=t))
        if window is not None:
            out.append(measure_graph_stage(bundle, window, r, min_time_s=t))
    out += [
        measure_matmul_int8(o.matmul_n, r, t),
        measure_lut_int8(o.nodes, o.degree, r, int8_bundle, bundle, t),
    ]
    if int8_bundle is not None:
        before = None if window is None else graph_runner(int8_bundle, window)[0]
        out.append(measure_onnx(int8_bundle, o.objects, r, before, "frame_int8", t))
        if window is not None:
            out.append(measure_graph_stage(int8_bundle, window, r, "graph_int8", t))
    for fn in extra:
        out += list(fn())
    return out


def clip_window(events: np.ndarray, window_us: int) -> np.ndarray:
    """The ``window_us`` window of sorted ``events`` ending at the stream's midpoint."""
    t = events["t"]
    if t.size == 0:
        raise InputError("--clip", "no events", field="events")
    mid = int(t[0]) + (int(t[-1]) - int(t[0])) // 2
    lo, hi = np.searchsorted(t, [mid - window_us, mid], side="right")
    return events[lo:hi]


def _s(v: str) -> str:
    return json.dumps(v)  # a JSON string is a valid TOML basic string


def _best_dense(m: dict[str, Measurement], names: tuple[str, ...]) -> Measurement | None:
    """The fastest of the measurements ``names`` present in ``m`` (None if none is)."""
    dense = [m[n] for n in names if n in m]
    return max(dense, key=lambda x: x.rate) if dense else None


def _factor(key: str, value: float, unit: str, note: str, source: str) -> list[str]:
    """One measured ``[assumptions.<key>]`` table."""
    return [
        f"[assumptions.{key}]",
        f"value = {value:.6g}",
        f"unit = {_s(unit)}",
        "assumption = false",
        f"note = {_s(note)}",
        f"source = {_s(source)}",
        "",
    ]


def profile_toml(name: str, measurements: list[Measurement], when: datetime | None = None) -> str:
    """The host profile document (schema of docs/profiles.md) for these measurements.

    Needs ``dense`` and ``bandwidth``; every other figure is written when its measurement is
    present (names in the module docstring).
    """
    when = when or datetime.now(UTC)
    m = {x.name: x for x in measurements}
    stamp = when.strftime("%Y-%m-%d %H:%M UTC")
    cpu = cpu_model()
    src = f"eventad profile calibrate on {platform.node() or 'this host'}, {stamp}"
    top = _best_dense(m, ("dense", "frame"))  # the best fp32 dense rate any kernel achieved
    top8 = _best_dense(m, ("dense_int8", "frame_int8"))
    peak = top.rate
    what = "fp32 and int8 figures" if top8 is not None else "all figures fp32"
    lines = [
        f"# Host profile measured by `eventad profile calibrate` ({stamp}).",
        "schema = 1",
        f"name = {_s(name)}",
        f"display_name = {_s('host: ' + cpu)}",
        'kind = "host"',
        'status = "released"',
        f"source = {_s(src)}",
        f"notes = [{_s('CPU: ' + cpu)}, {_s('measured ' + stamp)}, "
        f"{_s(what + ', median of the timed runs; see runtime/capacity/host_calibration.py')}]",
        "",
        "[hardware]",
        f"cpu = {_s(cpu)}",
        f"source = {_s('/proc/cpuinfo')}",
        "",
        "[[compute]]",
        'engine = "total"',
        'precision = "fp32"',
        'sparsity = "dense"',
        f"value = {peak / 1e12:.6g}",
        'unit = "TFLOPS"',
        'basis = "measured"',
        f"source = {_s(src + ': best dense fp32 rate measured, ' + top.detail)}",
        "",
    ]
    if top8 is not None:
        lines += [
            "[[compute]]",
            'engine = "total"',
            'precision = "int8"',
            'sparsity = "dense"',
            f"value = {top8.rate / 1e12:.6g}",
            'unit = "TOPS"',
            'basis = "measured"',
            f"source = {_s(src + ': best dense int8 rate measured, ' + top8.detail)}",
            "",
        ]
    lines += [
        "[memory.bandwidth]",
        f"value = {m['bandwidth'].rate / 1e9:.6g}",
        'unit = "GB/s"',
        'basis = "measured"',
        f"source = {_s(src + ': ' + m['bandwidth'].detail)}",
        "",
    ]
    # generic factors (fp32 measurements / fp32 peak), then the int8-scoped ones / int8 peak
    fractions = [
        ("gather_efficiency", m.get("graph", m.get("lut")), peak, "dense peak"),
        ("dense_efficiency", m.get("frame"), peak, "dense peak"),
    ]
    int8_fractions = (
        []
        if top8 is None
        else [
            ("int8.gather_efficiency", m.get("graph_int8", m.get("lut_int8")), top8.rate),
            ("int8.dense_efficiency", m.get("frame_int8"), top8.rate),
        ]
    )
    for key, meas, ref, of in fractions:
        if meas is not None:
            lines += _factor(
                key,
                min(meas.rate / ref, 1.0),
                "fraction",
                f"{meas.rate / 1e9:.4g} GFLOP/s achieved / {of}",
                src + ": " + meas.detail,
            )
    lines += _factor(
        "bandwidth_efficiency",
        1.0,
        "fraction",
        "the bandwidth figure is itself the achieved copy rate",
        src + ": " + m["bandwidth"].detail,
    )
    agraph, upd = m.get("async_graph"), m.get("update_overhead")
    if agraph is not None:
        lines += _factor(
            "async_gather_efficiency",
            min(agraph.rate / peak, 1.0),
            "fraction",
            f"{agraph.rate / 1e9:.4g} GFLOP/s achieved by the asynchronous "
            "runtime, net of its fixed update overhead / dense fp32 peak",
            src + ": " + agraph.detail,
        )
    if upd is not None and upd.work > 0:
        lines += _factor(
            "update_overhead_us",
            1e6 * upd.seconds / upd.work,
            "us",
            f"{upd.seconds:.4g} s of fixed overhead over {upd.work:g} updates",
            src + ": " + upd.detail,
        )
    for key, meas, ref in int8_fractions:
        if meas is not None:
            lines += _factor(
                key,
                min(meas.rate / ref, 1.0),
                "fraction",
                f"{meas.rate / 1e9:.4g} GOP/s achieved / dense int8 peak",
                src + ": " + meas.detail,
            )
    return "\n".join(lines)


def host_profile_path(out: str | Path) -> Path:
    """``out`` checked: a .toml path whose stem (the profile name) matches the name rule."""
    path = Path(out)
    if path.suffix != ".toml" or not _NAME_RE.match(path.stem):
        raise InputError(
            "--out",
            "",
            expected="a .toml path whose stem is lower-case letters, "
            "digits and '-' (the profile name)",
            got=str(out),
        )
    return path


def write_host_profile(out: str | Path, measurements: list[Measurement]) -> Path:
    """Write the profile to ``out`` (.toml; its stem is the profile name) atomically."""
    from eventad.runtime.core.atomic import atomic_path

    path = host_profile_path(out)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(profile_toml(path.stem, measurements), encoding="utf-8")
    return path
