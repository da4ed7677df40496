"""Host calibration: measure this machine's achieved throughput and write a ``host`` profile.

Measurements (all fp32, median of ``repeats`` timed runs after one warm-up):

* dense peak: ``a @ b`` with a, b float32 [n, n]; FLOPs = 2 n^3 (numpy BLAS, all threads).
* graph stage (bundle + real window, ``--clip``): ``GraphNetwork.run`` on one window of the
  clip (graph build, every layer, pooling); FLOPs = 2 x the budget's MACs for that window.
  This is what gather_efficiency is taken from when it is measured.
* LUT kernel: ``runtime/gnn.spline_conv`` in mode "lut" on one window of N nodes with
  d in-edges each (random sources, random LUT rows, dense non-zero features [N, c]); MACs counted
  as the budget counts them (runtime/budget.py): (d + 1) c C_out per node.
  Widths c, C_out and the LUT come from the bundle's conv1.conv_a when a bundle is given.
* CNN + head (bundle only): cnn.onnx on a zero frame and head.onnx for ``objects`` objects
  through onnxruntime, each timed call preceded (untimed) by a graph-stage run when a window is
  given, as in the batch loop (on a 2-core host the CNN is ~2x slower there than in
  isolation); MACs = manifest macs.cnn_per_frame + objects x macs.head_per_object.
* memory bandwidth: ``np.copyto`` of a float32 buffer of ``mib`` MiB; bytes = 2 x size (read +
  write), GB/s = 1e9 bytes/s.

Profile figures: compute[0] = the best dense fp32 rate measured (matmul or CNN+head; engine
"total", fp32 dense, TFLOPS = 1e12 FLOP/s);
gather_efficiency = graph-stage rate (else LUT kernel rate) / dense peak;
dense_efficiency = CNN+head rate / dense peak;
bandwidth_efficiency = 1 (the bandwidth figure is itself the achieved copy rate).
"""

from __future__ import annotations

import json
import platform
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.errors import InputError

_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9-]*$")


@dataclass(frozen=True)
class CalibrateOptions:
    """Sizes of the measurements; ``quick`` shrinks them for tests (< 10 s in all)."""

    matmul_n: int = 1024
    nodes: int = 20_000
    degree: int = 16
    mib: int = 256
    objects: int = 10
    repeats: int = 5

    @classmethod
    def quick(cls) -> CalibrateOptions:
        return cls(matmul_n=384, nodes=4_000, degree=16, mib=32, objects=10, repeats=2)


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


def _best(fn: Callable[[], Any], repeats: int, before: Callable[[], Any] | None = None
          ) -> float:
    """Median seconds of ``repeats`` timed calls after one warm-up (numba compile, BLAS
    threads, onnxruntime arenas); the median, not the minimum: a sustained rate.
    ``before`` (untimed) runs ahead of each call, e.g. the graph stage that precedes the CNN in
    the batch loop (caches and thread pools then are as in the runtime)."""
    fn()
    times = []
    for _ in range(repeats):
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


def measure_matmul(n: int, repeats: int) -> Measurement:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    s = _best(lambda: a @ b, repeats)
    return Measurement("dense", 2.0 * n**3, s, f"numpy float32 matmul {n}x{n} @ {n}x{n}")


def measure_bandwidth(mib: int, repeats: int) -> Measurement:
    src = np.ones(mib * (1 << 20) // 4, dtype=np.float32)
    dst = np.empty_like(src)
    s = _best(lambda: np.copyto(dst, src), repeats)
    return Measurement("bandwidth", 2.0 * src.nbytes, s, f"np.copyto of {mib} MiB float32")


def _lut_weights(bundle):
    """conv1.conv_a of the bundle (SplineWeights, mode lut), or a synthetic 32 -> 32 LUT."""
    from eventad.runtime.gnn import SplineWeights

    if bundle is not None:
        conv = bundle.graph_network().stages[0].conv_a
        if isinstance(conv, SplineWeights) and conv.mode == "lut":
            return conv, "bundle conv1.conv_a"
    rng = np.random.default_rng(1)
    r, c, co = 3, 32, 32
    table = rng.standard_normal(((2 * r + 1) ** 2, c, co), dtype=np.float32)
    w = SplineWeights(rng.standard_normal((c, co), dtype=np.float32),
                      np.zeros(co, np.float32), "lut", table, r, float(r), 5)
    return w, "synthetic 32 -> 32 LUT (radius 3)"


def measure_lut(nodes: int, degree: int, repeats: int, bundle=None) -> Measurement:
    """spline_conv (mode lut) on nodes x degree edges; FLOPs = 2 (d + 1) c C_out per node."""
    from eventad.runtime.gnn import spline_conv

    w, what = _lut_weights(bundle)
    rng = np.random.default_rng(2)
    n_rows, c, co = w.table.shape
    x = rng.uniform(0.1, 1.0, (nodes, c)).astype(np.float32)  # non-zero: no skipped rows
    pos = np.zeros((nodes, 2), np.float32)
    dst = np.repeat(np.arange(nodes, dtype=np.int64), degree)
    src = rng.integers(0, nodes, dst.size).astype(np.int64)
    rows = rng.integers(0, n_rows, dst.size).astype(np.int64)
    s = _best(lambda: spline_conv(x, pos, src, dst, w, 1, 1, terms=rows), repeats)
    flops = 2.0 * nodes * (degree + 1) * c * co
    return Measurement("lut", flops, s, f"runtime spline_conv lut, {what}, {c}->{co}, "
                                        f"{nodes} nodes x {degree} edges, dense features")


def graph_runner(bundle, window: np.ndarray) -> tuple[Callable[[], Any], dict[str, int]]:
    """(a call running GraphNetwork.run on ``window``, its counts); fusion maps from cnn.onnx
    on a zero frame."""
    import onnxruntime as ort

    if window.shape[0] == 0:
        raise InputError("--clip", "the calibration window has no events", field="events")
    so = ort.SessionOptions()
    so.log_severity_level = 3
    cnn = ort.InferenceSession(str(bundle.file("cnn.onnx")), so,
                               providers=["CPUExecutionProvider"])
    outs = dict(zip([o.name for o in cnn.get_outputs()], cnn.run(None, _feed(cnn, {}))))
    maps = [outs[f"fusion{i}"][0] for i in range(5)]
    gnn = bundle.graph_network()
    return (lambda: gnn.run(window, maps)), gnn.run(window, maps).counts


def measure_graph_stage(bundle, window: np.ndarray, repeats: int) -> Measurement:
    """GraphNetwork.run (graph build + all layers, as the batch runtime runs it) on one real
    window (EVENT_DTYPE) with fusion maps from cnn.onnx on a zero frame.

    FLOPs = 2 x the budget's graph MACs for the window's measured node and edge counts
    (budget.estimate_work on budget.measure_graph), so the rate is directly the budget's rate.
    """
    from eventad.runtime.budget import (
        LAYER_NAMES,
        BudgetOptions,
        estimate_work,
        measure_graph,
        model_spec_from_manifest,
    )

    run, counts = graph_runner(bundle, window)
    s = _best(run, repeats)
    nodes = [counts.get(f"nodes.{n}", 0) for n in LAYER_NAMES]
    edges = [counts.get(f"edges.{n}", 0) for n in LAYER_NAMES]
    g = measure_graph(int(window.shape[0]), nodes, edges, source="calibration window")
    work = estimate_work(model_spec_from_manifest(bundle.manifest),
                         BudgetOptions(precision="fp32"), g)
    flops = 2.0 * work.graph_macs_per_event * window.shape[0]
    return Measurement("graph", flops, s, f"runtime GraphNetwork.run (graph build + layers) on "
                                          f"one real window of {window.shape[0]} events")


def _feed(sess, overrides: dict[str, int]) -> dict[str, np.ndarray]:
    feed = {}
    for inp in sess.get_inputs():
        shape = [d if isinstance(d, int) else overrides.get(inp.name, 1) for d in inp.shape]
        dtype = np.int64 if "int64" in inp.type else np.float32
        feed[inp.name] = np.zeros(shape, dtype=dtype)
    return feed


def measure_onnx(bundle, objects: int, repeats: int,
                 before: Callable[[], Any] | None = None) -> Measurement:
    """cnn.onnx once + head.onnx for ``objects`` objects; FLOPs = 2 x manifest MACs.
    ``before``: untimed call ahead of each timed one (the graph stage, as in the batch loop)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    prov = ["CPUExecutionProvider"]
    cnn = ort.InferenceSession(str(bundle.file("cnn.onnx")), so, providers=prov)
    head = ort.InferenceSession(str(bundle.file("head.onnx")), so, providers=prov)
    f_cnn, f_head = _feed(cnn, {}), _feed(head, {})
    for k, v in f_head.items():  # object axis: the dynamic one (object_features [N, D] etc.)
        if k in ("object_features", "boxes"):
            f_head[k] = np.zeros((objects, *v.shape[1:]), np.float32)
        elif k.startswith("h_"):
            f_head[k] = np.zeros((v.shape[0], objects, *v.shape[2:]), np.float32)
    s = _best(lambda: (cnn.run(None, f_cnn), head.run(None, f_head)), repeats, before)
    macs = bundle.manifest["macs"]
    flops = 2.0 * (macs["cnn_per_frame"] + objects * macs["head_per_object"])
    how = "isolated" if before is None else "each after a graph-stage run, as in the batch loop"
    return Measurement("frame", flops, s, f"onnxruntime fp32 cnn.onnx + head.onnx x {objects} "
                                          f"objects, {how}")


def calibrate(options: CalibrateOptions = CalibrateOptions(), bundle=None,
              window: np.ndarray | None = None) -> list[Measurement]:
    """Run every measurement (ONNX only with a bundle; the graph stage with a bundle and a
    real event ``window``)."""
    o = options
    out = [measure_matmul(o.matmul_n, o.repeats), measure_lut(o.nodes, o.degree, o.repeats, bundle),
           measure_bandwidth(o.mib, o.repeats)]
    if bundle is not None:
        before = None if window is None else graph_runner(bundle, window)[0]
        out.append(measure_onnx(bundle, o.objects, o.repeats, before))
        if window is not None:
            out.append(measure_graph_stage(bundle, window, o.repeats))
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


def profile_toml(name: str, measurements: list[Measurement], when: datetime | None = None) -> str:
    """The host profile document (schema of docs/profiles.md) for these measurements."""
    when = when or datetime.now(UTC)
    m = {x.name: x for x in measurements}
    stamp = when.strftime("%Y-%m-%d %H:%M UTC")
    cpu = cpu_model()
    src = f"eventad profile calibrate on {platform.node() or 'this host'}, {stamp}"
    dense = [x for x in (m["dense"], m.get("frame")) if x is not None]
    top = max(dense, key=lambda x: x.rate)  # the best fp32 dense rate any kernel achieved
    peak = top.rate
    lines = [
        f"# Host profile measured by `eventad profile calibrate` ({stamp}).",
        "schema = 1", f"name = {_s(name)}", f"display_name = {_s('host: ' + cpu)}",
        'kind = "host"', 'status = "released"', f"source = {_s(src)}",
        f"notes = [{_s('CPU: ' + cpu)}, {_s('measured ' + stamp)}, "
        f"{_s('all figures fp32, median of the timed runs; see runtime/calibrate.py')}]", "",
        "[hardware]", f"cpu = {_s(cpu)}", f"source = {_s('/proc/cpuinfo')}", "",
        "[[compute]]", 'engine = "total"', 'precision = "fp32"', 'sparsity = "dense"',
        f"value = {peak / 1e12:.6g}", 'unit = "TFLOPS"', 'basis = "measured"',
        f"source = {_s(src + ': best dense fp32 rate measured, ' + top.detail)}", "",
        "[memory.bandwidth]", f"value = {m['bandwidth'].rate / 1e9:.6g}", 'unit = "GB/s"',
        'basis = "measured"', f"source = {_s(src + ': ' + m['bandwidth'].detail)}", "",
    ]
    gather = m.get("graph", m.get("lut"))  # the whole graph stage when measured, else the LUT
    effs = [("gather_efficiency", gather), ("dense_efficiency", m.get("frame"))]
    for key, meas in effs:
        if meas is None:
            continue
        e = min(meas.rate / peak, 1.0)
        lines += [f"[assumptions.{key}]", f"value = {e:.6g}", 'unit = "fraction"',
                  "assumption = false",
                  f"note = {_s(f'{meas.rate / 1e9:.4g} GFLOP/s achieved / dense peak')}",
                  f"source = {_s(src + ': ' + meas.detail)}", ""]
    lines += ["[assumptions.bandwidth_efficiency]", "value = 1.0", 'unit = "fraction"',
              "assumption = false",
              f"note = {_s('the bandwidth figure is itself the achieved copy rate')}",
              f"source = {_s(src + ': ' + m['bandwidth'].detail)}", ""]
    return "\n".join(lines)


def host_profile_path(out: str | Path) -> Path:
    """``out`` checked: a .toml path whose stem (the profile name) matches the name rule."""
    path = Path(out)
    if path.suffix != ".toml" or not _NAME_RE.match(path.stem):
        raise InputError("--out", "", expected="a .toml path whose stem is lower-case letters, "
                         "digits and '-' (the profile name)", got=str(out))
    return path


def write_host_profile(out: str | Path, measurements: list[Measurement]) -> Path:
    """Write the profile to ``out`` (.toml; its stem is the profile name) atomically."""
    from eventad.runtime.atomic import atomic_path

    path = host_profile_path(out)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(profile_toml(path.stem, measurements), encoding="utf-8")
    return path
