"""The budget model: will this bundle, at this event rate, keep up on this chip?

Counting convention (docs/budget.md): work is counted in MACs (one multiply-add = 1 MAC);
FLOPs = 2 x MACs; a chip's "TOPS"/"TFLOPS" are 1e12 ops/s with ops = FLOP-equivalents, so
required TOPS = 2 x MACs/s / 1e12 whatever the precision.

Work per event (graph branch) comes from one of three sources:
* the asynchronous runtime's counters on a stream (runtime/capacity/layer_macs.py): MACs per layer as
  counted, rows and messages per event from them;
* batch graphs measured on the stream (``measure_event_graph``): degree d_l and node ratio r_l;
* analytically, per layer l with node ratio r_l and mean degree d_l (in-edges per node), for
  each spline conv with input width c, per node:
    mode "lut":     d_l * c * C_out          one LUT row (c x C_out) times x_src per message
    mode "kernel":  K^2 * c * C_out          z = x @ all K^2 folded kernels (runtime/graph/network.py)
                  + d_l * 4 * C_out          4 non-zero basis products per edge combine z rows
  + c * C_out root weight, plus C_in * C_out for the skip linear; conv_a takes c = C_in, conv_b
  c = C_out; MACs per event = sum_l r_l * MACs per node (times fps * window_us / 1e6 for batch
  windows). Bias, BN, ReLU, pooling, concatenation and bilinear sampling count 0 MACs.
Work per frame: CNN MACs + head MACs per object x objects, at ``fps``; in async mode also a head
evaluation per head tick between frames.

Compute check: utilisation = 2 (R * graph MACs / e_gather + dense MACs/s / e_dense) / peak
(+ updates/s x update overhead in async mode); e_* are the profile's sustained-efficiency
factors (assumptions on chips, measured on a host). Bandwidth check: DRAM bytes per event x R
(+ weights once per frame) against e_bandwidth x peak GB/s. A load fits when both utilisations
are <= ``max_utilisation``. ``latency_estimate`` gives the latency per micro-batch (or frame).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from eventad.runtime.capacity.chip_profiles import ComputeFigure, Profile, load_profile
from eventad.runtime.capacity.stream_rates import RateStats
from eventad.runtime.core.errors import InputError

FLOPS_PER_MAC = 2
INDEX_BYTES_PER_EDGE = 4  # one int32 source index per edge
ELEMENT_BYTES = {"fp32": 4, "fp16": 2, "int8": 1}
PRECISIONS = tuple(ELEMENT_BYTES)
ENGINES = ("auto", "gpu", "total", "dla")
GRAPH_ENGINES = ("cpu", "gpu")  # where the graph stage is budgeted (docs/budget.md "Engines")
LOAD_LEVELS = ("normal", "p99", "peak")
LUT_TRAFFIC = ("cached", "per-message")
MODES = ("async", "batch")  # the runtime being budgeted (docs/budget.md "Runtime mode")
VERDICTS = ("fits", "fits normal only", "does not fit", "unknown")
LAYER_NAMES = ("conv1", "layer2", "layer3", "layer4", "layer5")
DEFAULT_NODES_PER_EVENT = 1.0
#: used when a profile has no [assumptions] entry; assumptions, not measurements
DEFAULT_EFFICIENCY = {
    "gather_efficiency": 0.10,
    "dense_efficiency": 0.50,
    "bandwidth_efficiency": 0.70,
}
#: graph stage on a chip's CPU cores without a ``cpu_gather_efficiency`` entry (assumption)
DEFAULT_CPU_GATHER_EFFICIENCY = 0.05
#: share p of one async graph update that runs in parallel, for a profile without a
#: ``cpu_parallel_fraction`` entry: Amdahl's p fitted to the asynchronous runtime as it runs
#: (pipelined, every core) against one thread at the budget's 5 ms micro-batches, ``eventad
#: bench async``'s ``events_per_s_pipelined["5ms"].parallel_fraction``, the lower of tiny and
#: paper, measured on the development host while it gave an ideal kernel 1.65-2.0x on its 2
#: cores (docs/budget.md "Engines")
DEFAULT_CPU_PARALLEL_FRACTION = 0.2
DEFAULT_CPU_PARALLEL_SOURCE = (
    "eventad bench async --configs tiny,paper --parts graph --repeats 5: "
    "events_per_s_pipelined['5ms'].parallel_fraction 0.48 (tiny) / 0.28 (paper), an earlier "
    "run 0.60 / 0.19, and 0.20 / 0.26 from 5 alternating 1-thread / pipelined runs (1.11x / "
    "1.15x at 2 threads); with the lanes sharing cores, two runs 0.44 / 0.16 and 0.42 / 0.34; "
    "about the lowest, 0.2; the runtime's structural upper bound (both serial lanes "
    "overlapped, the split parts scaling perfectly) is 0.66 / 0.59; 2-core AMD EPYC, an ideal "
    "parallel kernel 1.65-2.0x at 2 threads in the same runs, 2026-12-22"
)

#: the paper's own analysis (shared/reference/model.md, chips.md)
PAPER_MFLOPS_PER_EVENT = 8.732
PAPER_NORMAL_EV_PER_S = 560_000.0
PAPER_PEAK_EV_PER_S = 10_000_000.0
PAPER_POWER_W = 42.0
PAPER_CHIP = "paper-orin"


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class LayerSpec:
    """One graph layer of the bundle manifest; widths after fusion and position concat."""

    name: str
    c_in: int
    c_out: int
    convs: tuple[str, ...]  # ("conv_a",) or ("conv_a", "conv_b")
    skip: bool
    mode: str  # "lut" | "kernel"
    lut_radius: int  # LUT covers offsets [-r, r]^2


@dataclass(frozen=True)
class ModelSpec:
    """What the budget reads from a bundle manifest."""

    config_name: str
    layers: tuple[LayerSpec, ...]
    max_neighbors: int
    spline_degree: int
    kernel_size: int
    cnn_macs_per_frame: int
    head_macs_per_object: int
    precision: tuple[tuple[str, str], ...]  # (bundle file, "fp32" | "int8")


@dataclass(frozen=True)
class GraphMeasurement:
    """Degree and node ratio per layer measured on a real graph (5 values each).

    ``window_us`` set: measured on batch windows of that length (the batch runtime), so every
    event is processed fps * window_us / 1e6 times on average and the work is scaled by that.
    """

    degree: tuple[float, ...]  # mean in-edges per node (the event graph includes self edges)
    nodes_per_event: tuple[float, ...]  # nodes of layer l / input events
    source: str
    window_us: int | None = None


@dataclass(frozen=True)
class StreamLoad:
    """Event rates (events/s) at normal load (mean), p99 window and peak window."""

    normal_ev_per_s: float
    p99_ev_per_s: float
    peak_ev_per_s: float
    source: str

    @classmethod
    def from_stats(cls, stats: RateStats, source: str) -> StreamLoad:
        return cls(
            stats.mean_ev_per_s,
            stats.p99_ev_per_s,
            stats.peak_ev_per_s,
            f"{source}: mean rate; p99/peak of {stats.window_us} us windows",
        )

    @classmethod
    def fixed(cls, rate: float, peak_rate: float | None = None) -> StreamLoad:
        """A fixed rate; ``peak_rate`` (default: the same) is used for both p99 and peak."""
        peak = rate if peak_rate is None else peak_rate
        for flag, v in (("--rate", rate), ("--peak-rate", peak)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
                raise InputError(flag, "", expected="events per second > 0", got=v)
        if peak < rate:
            raise InputError("--peak-rate", "", expected=f">= --rate ({rate:g})", got=peak)
        src = "fixed rate" if peak_rate is None else "fixed normal and peak rates"
        return cls(float(rate), float(peak), float(peak), src)

    @classmethod
    def paper(cls) -> StreamLoad:
        return cls(
            PAPER_NORMAL_EV_PER_S,
            PAPER_PEAK_EV_PER_S,
            PAPER_PEAK_EV_PER_S,
            "the paper's loads: ~560k ev/s normal (ROL), up to 10M ev/s peak",
        )

    def rate(self, level: str) -> float:
        return {
            "normal": self.normal_ev_per_s,
            "p99": self.p99_ev_per_s,
            "peak": self.peak_ev_per_s,
        }[level]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class BudgetOptions:
    """Knobs of the budget; every default is stated in docs/budget.md."""

    precision: str = "int8"  # compared against the chip's dense figure at this precision
    engine: str = "auto"  # CNN + head: auto = the GPU figure when the profile has one, else total
    graph_engine: str = "cpu"  # graph stage: "cpu" (where our runtime runs it) | "gpu" (same
    # engine as the CNN/head: the view for a future GPU graph kernel)
    fps: float = 20.0
    objects: int = 10  # tracked objects per frame (anomaly head runs once per object)
    degree: float | None = None  # overrides measured/assumed degree for every layer
    nodes_per_event: tuple[float, ...] | None = None  # overrides per layer (5 values)
    verdict_load: str = "p99"  # the load a "fits" verdict must survive: "p99" | "peak"
    max_utilisation: float = 1.0
    lut_traffic: str = "cached"  # "cached": LUT rows stay on chip | "per-message"
    power_modes: bool = True  # also evaluate power modes that publish their own figures
    mode: str = "async"  # "async": event-by-event updates | "batch": one graph per frame
    micro_batch_ms: float = 5.0  # async: stream time per graph update
    head_rate_ms: float | None = 5.0  # async: head evaluations between frames (None: frames only)
    cpu_parallel_fraction: float | None = None  # graph on the cpu: Amdahl's p (None: profile's)

    def check(self) -> BudgetOptions:
        def bad(flag: str, expected: str, got: object) -> InputError:
            return InputError(flag, "", expected=expected, got=got)

        if self.precision not in PRECISIONS:
            raise bad("--precision", " | ".join(PRECISIONS), self.precision)
        if self.engine not in ENGINES:
            raise bad("--engine", " | ".join(ENGINES), self.engine)
        if self.graph_engine not in GRAPH_ENGINES:
            raise bad("--graph-engine", " | ".join(GRAPH_ENGINES), self.graph_engine)
        if not self.fps > 0:
            raise bad("--fps", "> 0", self.fps)
        if self.objects < 0:
            raise bad("--objects", ">= 0", self.objects)
        if self.degree is not None and not self.degree > 0:
            raise bad("--degree", "> 0", self.degree)
        if self.nodes_per_event is not None and (
            len(self.nodes_per_event) != len(LAYER_NAMES)
            or any(not r >= 0 for r in self.nodes_per_event)
        ):
            raise bad("nodes_per_event", f"{len(LAYER_NAMES)} ratios >= 0", self.nodes_per_event)
        if self.verdict_load not in ("p99", "peak"):
            raise bad("verdict_load", "'p99' | 'peak'", self.verdict_load)
        if not self.max_utilisation > 0:
            raise bad("--max-utilisation", "> 0", self.max_utilisation)
        if self.lut_traffic not in LUT_TRAFFIC:
            raise bad("--lut-traffic", " | ".join(LUT_TRAFFIC), self.lut_traffic)
        if self.mode not in MODES:
            raise bad("--mode", " | ".join(MODES), self.mode)
        if not self.micro_batch_ms > 0:
            raise bad("--micro-batch-ms", "> 0", self.micro_batch_ms)
        if self.head_rate_ms is not None and not self.head_rate_ms > 0:
            raise bad("--head-rate-ms", "> 0 (or none: frames only)", self.head_rate_ms)
        p = self.cpu_parallel_fraction
        if p is not None and not 0 <= p <= 1:
            raise bad("--cpu-parallel-fraction", "0 <= p <= 1", p)
        return self


def _check_type(value: Any, key: str, source: str, kind: type | tuple[type, ...]) -> Any:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        names = {
            int: "an integer",
            str: "a string",
            dict: "an object",
            list: "a list",
            bool: "true/false",
        }
        raise InputError(
            source, "", field=key, expected=" or ".join(names[k] for k in kinds), got=repr(value)
        )
    return value


def _get(d: Any, keys: str, source: str, kind: type | tuple[type, ...]) -> Any:
    """``d[k1][k2]...`` for dotted ``keys``, type-checked; errors name the dotted key."""
    cur = d
    for k in keys.split("."):
        if not isinstance(cur, dict) or k not in cur:
            raise InputError(source, "missing key", field=keys)
        cur = cur[k]
    return _check_type(cur, keys, source, kind)


def _layer(item: Any, i: int, source: str) -> LayerSpec:
    key = f"graph.layers[{i}]"
    if not isinstance(item, dict):
        raise InputError(source, "", field=key, expected="an object", got=type(item).__name__)

    def get(k: str, kind: type | tuple[type, ...]) -> Any:
        if k not in item:
            raise InputError(source, "missing key", field=f"{key}.{k}")
        return _check_type(item[k], f"{key}.{k}", source, kind)

    name = get("name", str)
    if name != LAYER_NAMES[i]:
        raise InputError(
            source, "", field=f"{key}.name", expected=repr(LAYER_NAMES[i]), got=repr(name)
        )
    widths = {}
    for k in ("c_in", "c_out", "lut_radius"):
        v = get(k, int)
        if v < (0 if k == "lut_radius" else 1):
            raise InputError(
                source,
                "",
                field=f"{key}.{k}",
                expected=">= 1" if k != "lut_radius" else ">= 0",
                got=v,
            )
        widths[k] = v
    convs = get("convs", list)
    if convs not in (["conv_a"], ["conv_a", "conv_b"]):
        raise InputError(
            source,
            "",
            field=f"{key}.convs",
            expected="['conv_a'] or ['conv_a', 'conv_b']",
            got=convs,
        )
    mode = get("mode", str)
    if mode not in ("lut", "kernel"):
        raise InputError(
            source, "", field=f"{key}.mode", expected="'lut' | 'kernel'", got=repr(mode)
        )
    return LayerSpec(
        name=name,
        c_in=widths["c_in"],
        c_out=widths["c_out"],
        convs=tuple(convs),
        skip=get("skip", bool),
        mode=mode,
        lut_radius=widths["lut_radius"],
    )


def model_spec_from_manifest(manifest: dict[str, Any], source: str = "manifest.json") -> ModelSpec:
    """Read and check the manifest fields the budget uses (see docs/budget.md)."""
    if not isinstance(manifest, dict):
        raise InputError(source, "", expected="a JSON object", got=type(manifest).__name__)
    layers = _get(manifest, "graph.layers", source, list)
    if len(layers) != len(LAYER_NAMES):
        raise InputError(
            source, "", field="graph.layers", expected=f"{len(LAYER_NAMES)} layers", got=len(layers)
        )
    specs = tuple(_layer(item, i, source) for i, item in enumerate(layers))
    precision = _get(manifest, "precision", source, dict)
    for k, v in precision.items():
        if v not in ("fp32", "fp16", "int8"):
            raise InputError(
                source, "", field=f"precision.{k}", expected="'fp32' | 'fp16' | 'int8'", got=repr(v)
            )
    counts = {}
    for k in (
        "macs.cnn_per_frame",
        "macs.head_per_object",
        "graph.max_neighbors",
        "config.graph.degree",
        "config.graph.kernel_size",
    ):
        v = _get(manifest, k, source, int)
        if v < 0 or (v == 0 and not k.startswith("macs")):
            raise InputError(
                source, "", field=k, expected=">= 0" if k.startswith("macs") else ">= 1", got=v
            )
        counts[k] = v
    return ModelSpec(
        config_name=str(manifest["config"].get("name", "?")),
        layers=specs,
        max_neighbors=counts["graph.max_neighbors"],
        spline_degree=counts["config.graph.degree"],
        kernel_size=counts["config.graph.kernel_size"],
        cnn_macs_per_frame=counts["macs.cnn_per_frame"],
        head_macs_per_object=counts["macs.head_per_object"],
        precision=tuple(sorted(precision.items())),
    )


def measure_graph(
    n_events: int,
    nodes_per_layer: list[int],
    edges_per_layer: list[int],
    source: str = "graph",
    window_us: int | None = None,
) -> GraphMeasurement:
    """Degree = edges / nodes and node ratio = nodes / events per layer, from graph counts."""
    if n_events <= 0:
        raise InputError(source, "", field="n_events", expected="> 0", got=n_events)
    if len(nodes_per_layer) != len(LAYER_NAMES) or len(edges_per_layer) != len(LAYER_NAMES):
        raise InputError(
            source,
            "",
            field="layers",
            expected=f"{len(LAYER_NAMES)} layers",
            got=f"{len(nodes_per_layer)} node / {len(edges_per_layer)} edge counts",
        )
    degree = tuple(
        e / n if n else 0.0 for n, e in zip(nodes_per_layer, edges_per_layer, strict=True)
    )
    ratio = tuple(n / n_events for n in nodes_per_layer)
    return GraphMeasurement(
        degree=degree, nodes_per_event=ratio, source=source, window_us=window_us
    )


def measure_event_graph(
    events: np.ndarray,
    manifest: dict[str, Any],
    *,
    max_windows: int = 16,
    source: str = "events",
) -> GraphMeasurement:
    """Build the runtime's graphs (event graph + pooled graphs, runtime/graph/network.build_structure) on
    up to ``max_windows`` evenly spaced batch windows [t0 + k w, t0 + (k+1) w) of ``events``
    (EVENT_DTYPE, sorted) and count nodes and edges per layer, summed over the windows.
    w = manifest graph.window_us; graph parameters from manifest["config"]."""
    from eventad.runtime.core.config import config_from_dict
    from eventad.runtime.graph.event_graph import GraphParams
    from eventad.runtime.graph.network import build_structure

    cfg = config_from_dict(_get(manifest, "config", source, dict), f"{source}: config")
    params = GraphParams.from_config(cfg)
    w = _get(manifest, "graph.window_us", source, int)
    layers = _get(manifest, "graph.layers", source, list)
    grids = [
        None if not isinstance(lay, dict) or lay.get("pool") is None else tuple(lay["pool"]["grid"])
        for lay in layers
    ]
    t = events["t"]
    if t.size == 0:
        raise InputError(source, "no events: cannot measure a graph", field="t")
    k_all = np.unique((t - t[0]) // w)
    k_all = k_all[k_all < (t[-1] - t[0]) // w] if k_all.size > 1 else k_all  # complete windows
    pick = k_all[
        np.unique(np.linspace(0, k_all.size - 1, min(max_windows, k_all.size)).round().astype(int))
    ]
    n_events, nodes, edges = 0, np.zeros(len(layers)), np.zeros(len(layers))
    for k in pick:
        lo, hi = np.searchsorted(t, [t[0] + k * w, t[0] + (k + 1) * w], side="left")
        stages = build_structure(events[lo:hi], params, grids)
        n_events += hi - lo
        for i, st in enumerate(stages):
            nodes[i] += st.pos.shape[0]
            edges[i] += st.src.shape[0]
    return measure_graph(
        int(n_events),
        nodes.tolist(),
        edges.tolist(),
        source=f"{source}: {pick.size} windows of {w} us",
        window_us=w,
    )


# --------------------------------------------------------------------------- work model


@dataclass(frozen=True)
class LayerWork:
    """Per-layer cost. MACs and bytes per event already include the node ratio."""

    name: str
    degree: float
    nodes_per_event: float
    macs_per_node: float
    macs_per_event: float
    act_bytes_per_event: float  # feature gathers + own feature + output + edge indices
    weight_bytes: int  # LUT/kernel + root + skip weights of the layer (read once per frame)
    weight_bytes_per_event_no_reuse: float  # LUT row + root + skip read for every use


@dataclass(frozen=True)
class Work:
    layers: tuple[LayerWork, ...]
    cnn_macs_per_frame: int
    head_macs_per_object: int
    objects: int
    fps: float
    element_bytes: int
    degree_source: str
    nodes_source: str
    passes_per_event: float = 1.0  # batch runtime: fps * window_us / 1e6 (measured windows)
    mode: str = "async"
    micro_batch_ms: float = 5.0
    updates_per_s: float = 0.0  # async: graph updates per second of stream (0 in batch mode)
    head_ticks_per_s: float = 0.0  # async: head evaluations between frames per second
    work_source: str = "analytic"  # "analytic" | "batch graphs" | "async counters"

    @property
    def graph_macs_per_event(self) -> float:
        return self.passes_per_event * sum(lw.macs_per_event for lw in self.layers)

    @property
    def frame_macs(self) -> int:
        return self.cnn_macs_per_frame + self.head_macs_per_object * self.objects

    @property
    def head_tick_macs(self) -> int:
        """MACs of one head evaluation between frames (every tracked object)."""
        return self.head_macs_per_object * self.objects

    @property
    def dense_macs_per_s(self) -> float:
        """CNN + head MACs per second of stream: frames, plus head ticks between them."""
        return self.frame_macs * self.fps + self.head_tick_macs * self.head_ticks_per_s

    def bytes_per_s(self, rate: float, lut_traffic: str) -> float:
        act = self.passes_per_event * sum(lw.act_bytes_per_event for lw in self.layers)
        if lut_traffic == "per-message":
            no_reuse = sum(lw.weight_bytes_per_event_no_reuse for lw in self.layers)
            return rate * (act + self.passes_per_event * no_reuse)
        return rate * act + self.fps * sum(lw.weight_bytes for lw in self.layers)

    def to_dict(self) -> dict[str, Any]:
        gm = self.graph_macs_per_event
        return {
            "counting": "MACs; FLOPs = 2 x MACs; TOPS = 1e12 ops/s (ops = FLOP-equivalents)",
            "graph_macs_per_event": gm,
            "graph_mflops_per_event": FLOPS_PER_MAC * gm / 1e6,
            "cnn_macs_per_frame": self.cnn_macs_per_frame,
            "head_macs_per_object": self.head_macs_per_object,
            "objects": self.objects,
            "fps": self.fps,
            "frame_macs": self.frame_macs,
            "frame_gflops_per_s": FLOPS_PER_MAC * self.frame_macs * self.fps / 1e9,
            "dense_gflops_per_s": FLOPS_PER_MAC * self.dense_macs_per_s / 1e9,
            "mode": self.mode,
            "work_source": self.work_source,
            "micro_batch_ms": self.micro_batch_ms if self.mode == "async" else None,
            "updates_per_s": self.updates_per_s,
            "head_ticks_per_s": self.head_ticks_per_s,
            "element_bytes": self.element_bytes,
            "act_bytes_per_event": sum(lw.act_bytes_per_event for lw in self.layers),
            "weight_bytes": sum(lw.weight_bytes for lw in self.layers),
            "weight_bytes_per_event_no_reuse": sum(
                lw.weight_bytes_per_event_no_reuse for lw in self.layers
            ),
            "degree_source": self.degree_source,
            "nodes_source": self.nodes_source,
            "passes_per_event": self.passes_per_event,
            "layers": [asdict(lw) for lw in self.layers],
        }


def _conv_cost(
    c: int, c_out: int, d: float, layer: LayerSpec, model: ModelSpec, b: int
) -> tuple[float, float, float, float]:
    """(MACs, activation bytes, resident weight bytes, no-reuse weight bytes) of one spline conv
    per node, as runtime/graph/network.spline_conv computes it (see the module doc)."""
    mat = c * c_out
    index = d * INDEX_BYTES_PER_EDGE
    if layer.mode == "lut":
        n_off = (2 * layer.lut_radius + 1) ** 2  # one c x C_out matrix per integer offset
        macs = d * mat + mat  # a matrix-vector product per message, + root
        act = (d * c + c + c_out) * b + index  # neighbour gathers, own feature, output
        return macs, act, (n_off + 1) * mat * b, (d + 1) * mat * b
    kk = model.kernel_size**2
    nb = (model.spline_degree + 1) ** 2  # non-zero basis products per edge (4)
    macs = kk * mat + d * nb * c_out + mat  # z = x @ all K^2 kernels, basis combine, root
    act = (c + kk * c_out + d * nb * c_out + c_out) * b + index  # own, z write, z gathers, out
    return macs, act, (kk + 1) * mat * b, (kk + 1) * mat * b


def _layer_work(layer: LayerSpec, model: ModelSpec, d: float, r: float, b: int) -> LayerWork:
    macs = act = weights = no_reuse = 0.0
    for i, _ in enumerate(layer.convs):
        c = layer.c_in if i == 0 else layer.c_out
        m, a, w, nr = _conv_cost(c, layer.c_out, d, layer, model, b)
        macs, act, weights, no_reuse = macs + m, act + a, weights + w, no_reuse + nr
    if layer.skip:
        mat = layer.c_in * layer.c_out
        macs += mat
        act += layer.c_in * b
        weights += mat * b
        no_reuse += mat * b
    return LayerWork(
        name=layer.name,
        degree=d,
        nodes_per_event=r,
        macs_per_node=macs,
        macs_per_event=r * macs,
        act_bytes_per_event=r * act,
        weight_bytes=int(weights),
        weight_bytes_per_event_no_reuse=r * no_reuse,
    )


def _layer_work_async(layer: LayerSpec, model: ModelSpec, counts, events: int, b: int) -> LayerWork:
    """A layer's work per event from the asynchronous runtime's counters (runtime/async_work):
    MACs as counted; bytes per conv: messages x (c_in b + 4 index bytes) gathered, rows x
    (c_in + c_out) b own feature and output, plus the skip input; no-reuse weights: one c_in x
    c_out matrix per message and root, and the skip matrix per skip row."""
    used = [c for c in counts.convs if c.name in layer.convs]
    act = no_reuse = 0.0
    for c in used:
        act += c.messages * (c.c_in * b + INDEX_BYTES_PER_EDGE) + c.rows * (c.c_in + c.c_out) * b
        no_reuse += (c.messages + c.rows) * c.c_in * c.c_out * b
    act += counts.skip_rows * counts.skip_c_in * b
    no_reuse += counts.skip_rows * layer.c_in * layer.c_out * b
    rows = used[0].rows if used else 0
    degree = used[0].messages / rows if rows else 0.0
    resident = _layer_work(layer, model, degree, 0.0, b).weight_bytes
    return LayerWork(
        name=layer.name,
        degree=degree,
        nodes_per_event=rows / events,
        macs_per_node=counts.macs / rows if rows else 0.0,
        macs_per_event=counts.macs / events,
        act_bytes_per_event=act / events,
        weight_bytes=resident,
        weight_bytes_per_event_no_reuse=no_reuse / events,
    )


def _async_rates(options: BudgetOptions) -> tuple[float, float]:
    """(updates/s, head ticks/s between frames) of the asynchronous loop, analytically:
    1000 / micro_batch_ms updates (frame times add a few more when not on the grid), and
    1000 / head_rate_ms - fps head evaluations (ticks on frames are frame steps)."""
    if options.mode != "async":
        return 0.0, 0.0
    ticks = (
        0.0 if options.head_rate_ms is None else max(0.0, 1e3 / options.head_rate_ms - options.fps)
    )
    return 1e3 / options.micro_batch_ms, ticks


def estimate_work(
    model: ModelSpec,
    options: BudgetOptions,
    graph: GraphMeasurement | None = None,
    async_work=None,
) -> Work:
    """MACs and bytes per event and per frame (see module doc for the formulas).

    ``async_work`` (runtime/capacity/layer_macs.AsyncWorkMeasurement): per-layer work from the
    asynchronous runtime's counters on a stream, which replaces the degree/node-ratio model;
    needs ``options.mode == "async"``. ``graph`` measured on batch windows needs "batch"."""
    n = len(model.layers)
    b = ELEMENT_BYTES[options.precision]
    updates_per_s, ticks_per_s = _async_rates(options)
    if async_work is not None:
        if options.mode != "async":
            raise InputError(
                "--mode",
                "the asynchronous runtime's counters describe the asynchronous runtime",
                expected="async",
                got=options.mode,
            )
        if async_work.events <= 0:
            raise InputError(async_work.source, "no events were processed", field="events")
        if len(async_work.layers) != n:
            raise InputError(
                async_work.source,
                "",
                field="layers",
                expected=f"{n} layers",
                got=len(async_work.layers),
            )
        layers = tuple(
            _layer_work_async(lay, model, cnt, async_work.events, b)
            for lay, cnt in zip(model.layers, async_work.layers, strict=True)
        )
        src = f"measured ({async_work.source})"
        return Work(
            layers=layers,
            cnn_macs_per_frame=model.cnn_macs_per_frame,
            head_macs_per_object=model.head_macs_per_object,
            objects=options.objects,
            fps=options.fps,
            element_bytes=b,
            degree_source=src,
            nodes_source=src,
            mode="async",
            micro_batch_ms=async_work.micro_batch_us / 1e3,
            updates_per_s=async_work.updates_per_s,
            head_ticks_per_s=async_work.head_ticks_per_s,
            work_source="async counters",
        )
    if graph is not None and graph.window_us is not None and options.mode != "batch":
        raise InputError(
            "--mode",
            "a graph measured on batch windows (--measure-graph) describes the batch runtime",
            expected="batch",
            got=options.mode,
        )
    if options.degree is not None:
        degrees, dsrc = (options.degree,) * n, "given (--degree)"
    elif graph is not None:
        degrees, dsrc = graph.degree, f"measured ({graph.source})"
    else:
        degrees = (float(model.max_neighbors),) * n
        dsrc = "assumed: max_neighbors for every layer"
    if options.nodes_per_event is not None:
        ratios, rsrc = options.nodes_per_event, "given"
    elif graph is not None:
        ratios, rsrc = graph.nodes_per_event, f"measured ({graph.source})"
    else:
        ratios = (DEFAULT_NODES_PER_EVENT,) * n
        rsrc = "assumed: one updated node per event per layer"
    layers = tuple(
        _layer_work(lay, model, float(d), float(r), b)
        for lay, d, r in zip(model.layers, degrees, ratios, strict=True)
    )
    passes = 1.0
    if graph is not None and graph.window_us is not None and options.nodes_per_event is None:
        passes = options.fps * graph.window_us / 1e6
    return Work(
        layers=layers,
        cnn_macs_per_frame=model.cnn_macs_per_frame,
        head_macs_per_object=model.head_macs_per_object,
        objects=options.objects,
        fps=options.fps,
        element_bytes=b,
        degree_source=dsrc,
        nodes_source=rsrc,
        passes_per_event=passes,
        mode=options.mode,
        micro_batch_ms=options.micro_batch_ms,
        updates_per_s=updates_per_s,
        head_ticks_per_s=ticks_per_s,
        work_source="batch graphs" if graph is not None else "analytic",
    )


# --------------------------------------------------------------------------- chips


@dataclass(frozen=True)
class Selection:
    figure: ComputeFigure
    note: str | None  # set when the figure is not the exact dense figure asked for


def select_compute(
    profile: Profile, precision: str, engine: str = "auto", mode: str | None = None
) -> Selection | None:
    """The chip figure a budget compares against (rules in docs/budget.md), or None."""
    engines = ("gpu", "total") if engine == "auto" else (engine,)
    for e in engines:
        c = profile.find_compute(e, precision, "dense", mode)
        if c is not None:
            return Selection(c, None)
    for e in engines:
        c = profile.find_compute(e, precision, "unspecified", mode)
        if c is not None:
            return Selection(
                c, f"the source does not say whether {c.label()} is dense or sparse; used as dense"
            )
    if profile.kind == "paper-table" and mode is None:
        h = profile.headline
        return Selection(
            h,
            f"the paper's table gives one figure ({h.label()}); used as is for "
            f"{precision}, as the paper does",
        )
    return None


def _describe(name: str, a) -> str:
    tag = "assumption" if a.assumption else f"measured: {a.source}"
    scope = f" [{a.precision}]" if a.precision else ""
    unit = " us" if a.unit == "us" else ""
    return f"{name} {a.value:g}{unit}: profile{scope} ({tag})"


def factor_basis(factor: str, value: float, a=None) -> dict[str, Any]:
    """Where a planning factor came from: ``measured`` True only for a profile entry with
    ``assumption = false`` (a host calibration); a budget default or an ``assumption = true``
    entry is assumed. ``a``: the profile's Assumption, None for a budget default."""
    return {
        "factor": factor,
        "value": value,
        "measured": a is not None and not a.assumption,
        "source": "budget default" if a is None else (a.source or a.note or "profile"),
    }


def _efficiency(
    profile: Profile, precision: str, mode: str = "batch"
) -> tuple[dict[str, float], list[str], dict[str, dict[str, Any]]]:
    """Sustained-efficiency factors (and, in async mode, the per-update overhead in us) for
    ``precision``: the profile's precision-scoped entry, else its generic one, else the budget
    default. In async mode ``gather_efficiency`` is the profile's ``async_gather_efficiency``
    when it has one (a host measures it), else its ``gather_efficiency``. Also returns each
    factor's `factor_basis` (measured or assumed), keyed like the values."""
    values, notes, basis = {}, [], {}
    for name, default in DEFAULT_EFFICIENCY.items():
        a = None
        if name == "gather_efficiency" and mode == "async":
            a = profile.assumption("async_gather_efficiency", precision)
            # a host measures the (float-only) async runtime against its fp32 peak: that
            # generic entry does not carry over to another precision's peak
            if a is not None and (
                a.precision == precision or precision == "fp32" or profile.kind != "host"
            ):
                values[name] = a.value
                notes.append(_describe("async_gather_efficiency", a))
                basis[name] = factor_basis("async_gather_efficiency", a.value, a)
                continue
            if a is not None:
                notes.append(
                    "async_gather_efficiency: measured against the host's fp32 peak; "
                    f"not used at {precision}"
                )
        a = profile.assumption(name, precision)
        if a is None:
            values[name] = default
            notes.append(f"{name} {default:g}: budget default (assumption)")
        else:
            values[name] = a.value
            notes.append(_describe(name, a))
        basis[name] = factor_basis(name, values[name], a)
    if mode == "async":
        a = profile.assumption("update_overhead_us", precision)
        values["update_overhead_us"] = 0.0 if a is None else a.value
        notes.append(
            "update_overhead_us 0: the profile gives no fixed cost per micro-batch "
            "update (kernel launches, bookkeeping): not modelled"
            if a is None
            else _describe("update_overhead_us", a)
        )
    return values, notes, basis


@dataclass(frozen=True)
class GraphEngine:
    """Where the graph stage is budgeted: ``figure`` None = on the CNN/head engine.

    On the cpu, ``scaling`` holds Amdahl's law over the figure's cores n with the parallel
    share p of an update: speedup S = 1 / ((1 - p) + p / n), and the graph stage gets
    ``usable_tops`` = peak x S / n (the peak sums n cores; S of them do graph work)."""

    engine: str
    figure: ComputeFigure | None
    efficiency: float | None  # the graph's planning factor on ``figure`` (None: e_gather)
    notes: tuple[str, ...]
    scaling: dict[str, Any] | None = None
    efficiency_basis: dict[str, Any] | None = None  # `factor_basis` of ``efficiency``

    @property
    def usable_tops(self) -> float | None:
        if self.figure is None:
            return None
        return self.figure.value * (1.0 if self.scaling is None else self.scaling["share"])


def amdahl(p: float, n: int) -> float:
    """Speedup of n cores when a share p of the work runs in parallel: 1 / ((1 - p) + p / n)."""
    return 1.0 / ((1.0 - p) + p / n)


def _cpu_scaling(profile: Profile, options: BudgetOptions, cores: int | None) -> dict[str, Any]:
    """Amdahl's factors of the graph stage on ``cores`` CPU cores: p from --cpu-parallel-fraction,
    else the profile's ``cpu_parallel_fraction``, else DEFAULT_CPU_PARALLEL_FRACTION."""
    if options.cpu_parallel_fraction is not None:
        p, source = options.cpu_parallel_fraction, "--cpu-parallel-fraction"
    else:
        a = profile.assumption("cpu_parallel_fraction", options.precision)
        if a is None:
            p, source = (
                DEFAULT_CPU_PARALLEL_FRACTION,
                f"budget default ({DEFAULT_CPU_PARALLEL_SOURCE})",
            )
        else:
            p, source = a.value, f"profile ({a.source or a.note})"
    n = 1 if cores is None else cores
    s = amdahl(p, n)
    return {
        "cores": cores,
        "parallel_fraction": p,
        "speedup": s,
        "share": s / n,
        "source": source,
    }


def select_graph_engine(
    profile: Profile, options: BudgetOptions, mode: str | None, dense: Selection | None
) -> GraphEngine:
    """The graph stage's engine (docs/budget.md "Engines"): with ``graph_engine = "cpu"`` the
    profile's dense ``cpu`` figure at the precision (the mode's, else the module's), its
    ``cpu_gather_efficiency`` (the host-measured efficiency per core, a planning factor) and
    Amdahl's scaling over the figure's cores (`_cpu_scaling`); else, or without a cpu figure,
    the CNN/head engine with ``gather_efficiency``."""
    same = dense.figure.engine if dense is not None else options.engine
    if options.graph_engine != "cpu":
        return GraphEngine(same, None, None, (f"graph stage: on {same} (--graph-engine gpu)",))
    notes: list[str] = []
    c = profile.find_compute("cpu", options.precision, "dense", mode)
    if c is None and mode is not None:
        c = profile.find_compute("cpu", options.precision, "dense", None)
        if c is not None:
            notes.append(f"cpu: the module figure (mode {mode} publishes none)")
    if c is None:
        why = (
            "a host profile's figures are its CPU's"
            if profile.kind == "host"
            else f"no dense {options.precision} cpu figure in the profile; the GPU view"
        )
        return GraphEngine(same, None, None, (f"graph stage: on {same} ({why})",))
    a = profile.assumption("cpu_gather_efficiency", options.precision)
    if a is None:
        e = DEFAULT_CPU_GATHER_EFFICIENCY
        notes.append(f"cpu_gather_efficiency {e:g}: budget default (assumption)")
    else:
        e = a.value
        notes.append(
            f"cpu_gather_efficiency {e:g}: planning factor = the host-measured graph-stage "
            f"efficiency per core ({a.source or a.note})"
            + ("; an assumption for this chip" if a.assumption else "")
        )
    scaling = _cpu_scaling(profile, options, c.cores)
    notes.append(
        f"cpu scaling: Amdahl p = {scaling['parallel_fraction']:g} over "
        f"{scaling['cores']} cores -> {scaling['speedup']:.2f}x one core = "
        f"{100 * scaling['share']:.0f}% of the all-core peak ({scaling['source']})"
    )
    fig = c.figure
    notes.insert(
        0,
        f"graph stage: on cpu, {c.label()} ({fig.basis}"
        + (f"; {fig.derivation}" if fig.derivation else "")
        + ("; rests on an interpretation (assumption = true)" if fig.assumption else "")
        + ")",
    )
    basis = factor_basis("cpu_gather_efficiency", e, a)
    return GraphEngine("cpu", c, e, tuple(notes), scaling, basis)


def _levels(fn) -> dict[str, float]:
    return {lvl: fn(lvl) for lvl in LOAD_LEVELS}


def verdict(u_normal: float, u_verdict: float, limit: float) -> str:
    """'fits' if the verdict load fits, 'fits normal only' if only the mean load fits."""
    if u_verdict <= limit:
        return "fits"
    if u_normal <= limit:
        return "fits normal only"
    return "does not fit"


def evaluate_chip(
    profile: Profile,
    work: Work,
    load: StreamLoad,
    options: BudgetOptions,
    model: ModelSpec | None = None,
) -> list[dict[str, Any]]:
    """One row for the profile's own figures, plus one per power mode with published figures."""
    modes: list[str | None] = [None]
    if options.power_modes:
        modes += [m.name for m in profile.power_modes if m.compute]
    return [_row(profile, m, work, load, options, model) for m in modes]


def figure_record(sel: Selection) -> dict[str, Any]:
    """The JSON record of a budget row's chosen compute figure (a `Selection`): engine,
    precision, sparsity, value and unit, and where the figure comes from."""
    fig = sel.figure
    return {
        "engine": fig.engine,
        "precision": fig.precision,
        "sparsity": fig.sparsity,
        "value": fig.value,
        "unit": fig.figure.unit,
        "basis": fig.figure.basis,
        "derivation": fig.figure.derivation,
        "assumption": fig.figure.assumption,
        "source": fig.figure.source,
    }


def _row(
    profile: Profile,
    mode: str | None,
    work: Work,
    load: StreamLoad,
    options: BudgetOptions,
    model: ModelSpec | None,
) -> dict[str, Any]:
    eff, eff_notes, basis = _efficiency(profile, options.precision, work.mode)
    notes: list[str] = []
    if profile.status != "released":
        notes.append(f"status: {profile.status} (not a chip one can buy)")
    graph_ops = _levels(lambda lvl: FLOPS_PER_MAC * work.graph_macs_per_event * load.rate(lvl))
    frame_ops = FLOPS_PER_MAC * work.dense_macs_per_s
    overhead = work.updates_per_s * eff.get("update_overhead_us", 0.0) / 1e6  # s per stream s
    required = {k: (v + frame_ops) / 1e12 for k, v in graph_ops.items()}
    required_peak = {
        k: (v / eff["gather_efficiency"] + frame_ops / eff["dense_efficiency"]) / 1e12
        for k, v in graph_ops.items()
    }
    sel = select_compute(profile, options.precision, options.engine, mode)
    ge = select_graph_engine(profile, options, mode, sel)
    split = ge.figure is not None  # graph on the CPU, CNN/head on the GPU/DLA/total figure
    if split:  # the GPU gather factors do not apply to the CPU: cpu_gather_efficiency does
        eff_notes = [n for n in eff_notes if not n.startswith(("gather_eff", "async_gather"))]
        eff["gather_efficiency"] = ge.efficiency  # the graph's factor on its own engine
        basis["gather_efficiency"] = ge.efficiency_basis
        required_peak = {
            k: (v / ge.efficiency / ge.scaling["share"] + frame_ops / eff["dense_efficiency"])
            / 1e12
            for k, v in graph_ops.items()
        }
    pm = profile.mode(mode) if mode is not None else None
    row: dict[str, Any] = {
        "name": profile.name,
        "display_name": profile.display_name,
        "kind": profile.kind,
        "status": profile.status,
        "power_mode": mode,
        "watts": None if pm is None else pm.watts,
        "precision": options.precision,
        "required_tops": required,
        "required_peak_tops": required_peak,
        "efficiency": {k.removesuffix("_efficiency"): v for k, v in eff.items()},
        "efficiency_basis": {k.removesuffix("_efficiency"): v for k, v in basis.items()},
        "overhead_s_per_s": overhead,
        "graph_engine": ge.engine,
        "stages": {"graph": ge.engine, "cnn": ge.engine, "head": ge.engine},
        "engines": None,
        "binds": None,
        "binding_engine": None,
    }
    if sel is None:
        notes.append(
            f"no {options.precision} figure for engine '{options.engine}' in the "
            f"profile{'' if mode is None else f' (mode {mode})'}: not judged"
        )
        row.update(
            engine=None,
            stages={"graph": ge.engine if split else None, "cnn": None, "head": None},
            available_tops=None,
            available_figure=None,
            utilisation=None,
            bandwidth=_bandwidth(profile, pm, work, load, options, eff, notes, basis),
            binding_utilisation=None,
            bound=None,
            verdict="unknown",
            latency=None,
            assumptions=notes
            + list(ge.notes)
            + eff_notes
            + _work_notes(work, load, options, model),
        )
        return row
    fig = sel.figure
    avail = fig.value
    notes.append(
        f"available: {fig.label()} ({fig.figure.basis}"
        + (f"; {fig.figure.derivation}" if fig.figure.derivation else "")
        + ("; rests on an interpretation (assumption = true)" if fig.figure.assumption else "")
        + ")"
    )
    if sel.note:
        notes.append(sel.note)
    dense_engine = fig.engine
    if split:
        cpu_tops = ge.usable_tops
        u_dense = frame_ops / eff["dense_efficiency"] / (avail * 1e12)
        u_graph = {
            k: v / ge.efficiency / (cpu_tops * 1e12) + overhead for k, v in graph_ops.items()
        }
        util = {k: max(u_dense, u_graph[k]) for k in LOAD_LEVELS}
        engines = {
            "cpu": {
                "stages": ["graph"],
                "available_tops": ge.figure.value,
                "usable_tops": cpu_tops,
                "scaling": ge.scaling,
                "utilisation": u_graph,
                "efficiency": [basis["gather_efficiency"]],
            },
            dense_engine: {
                "stages": ["cnn", "head"],
                "available_tops": avail,
                "utilisation": dict.fromkeys(LOAD_LEVELS, u_dense),
                "efficiency": [basis["dense_efficiency"]],
            },
        }
    else:
        util = {k: v / avail + overhead for k, v in required_peak.items()}
        engines = {
            dense_engine: {
                "stages": ["graph", "cnn", "head"],
                "available_tops": avail,
                "utilisation": util,
                "efficiency": [basis["gather_efficiency"], basis["dense_efficiency"]],
            }
        }
    bw = _bandwidth(profile, pm, work, load, options, eff, notes, basis)
    binding = {k: max(util[k], bw["utilisation"][k]) if bw else util[k] for k in LOAD_LEVELS}
    lvl = options.verdict_load
    binding_engine = _binding_engine(engines, util, bw)
    bound = "bandwidth" if binding_engine[lvl] == "bandwidth" else "compute"
    if bound == "bandwidth":
        binds = "bandwidth (DRAM, shared by every engine)"
    else:
        top = binding_engine[lvl]
        binds = f"{top} compute ({' + '.join(engines[top]['stages'])})"
    row.update(
        engine=dense_engine,
        stages={
            "graph": ge.engine if split else dense_engine,
            "cnn": dense_engine,
            "head": dense_engine,
        },
        graph_engine=ge.engine if split else dense_engine,
        engines=engines,
        binds=binds,
        binding_engine=binding_engine,
        available_tops=avail,
        available_figure=figure_record(sel),
        utilisation=util,
        bandwidth=bw,
        binding_utilisation=binding,
        bound=bound,
        verdict=verdict(binding["normal"], binding[lvl], options.max_utilisation),
        latency=latency_estimate(
            work, load, eff, avail, binding, graph_tops=ge.usable_tops if split else None
        ),
        max_events_per_s=max_event_rate(
            work, eff, avail, bw, options, overhead, graph_tops=ge.usable_tops if split else None
        ),
        assumptions=notes + list(ge.notes) + eff_notes + _work_notes(work, load, options, model),
    )
    return row


def _binding_engine(
    engines: dict[str, dict[str, Any]], util: dict[str, float], bw: dict[str, Any] | None
) -> dict[str, str]:
    """Per load level, what binds: "bandwidth" when its utilisation exceeds the compute
    utilisation, else the engine (a key of ``engines``) with the largest utilisation."""
    out = {}
    for lvl in LOAD_LEVELS:
        if bw is not None and bw["utilisation"][lvl] > util[lvl]:
            out[lvl] = "bandwidth"
        else:
            out[lvl] = max(engines, key=lambda e, lvl=lvl: engines[e]["utilisation"][lvl])
    return out


def max_event_rate(
    work: Work,
    eff: dict[str, float],
    avail_tops: float,
    bw: dict[str, Any] | None,
    options: BudgetOptions,
    overhead: float,
    graph_tops: float | None = None,
) -> dict[str, Any]:
    """Largest event rate R whose utilisation stays <= ``options.max_utilisation`` at the given
    frame rate (frames, head ticks and update overhead fixed; graph work and bytes grow with R).
    Both utilisations are affine in R: u(R) = u0 + R u1; R_max = (limit - u0) / u1, 0 when the
    fixed part alone exceeds the limit. ``graph_tops``: the graph stage on its own engine (the
    CPU) of that peak; then u1 is that engine's, u0 its overhead, and the CNN/head engine's
    fixed utilisation must stay within the limit too (else 0)."""
    limit = options.max_utilisation
    peak = avail_tops * 1e12
    g_peak = peak if graph_tops is None else graph_tops * 1e12
    u1 = FLOPS_PER_MAC * work.graph_macs_per_event / (eff["gather_efficiency"] * g_peak)
    u_dense = FLOPS_PER_MAC * work.dense_macs_per_s / (eff["dense_efficiency"] * peak)
    u0 = u_dense + overhead if graph_tops is None else overhead
    compute = max(0.0, (limit - u0) / u1) if u1 > 0 else None
    if graph_tops is not None and u_dense > limit:
        compute = 0.0
    rates = {"compute": compute}
    if bw is not None:
        usable = bw["usable_gbps"] * 1e9
        b0 = work.bytes_per_s(0.0, options.lut_traffic)
        b1 = work.bytes_per_s(1.0, options.lut_traffic) - b0
        rates["bandwidth"] = max(0.0, (limit * usable - b0) / b1) if b1 > 0 else None
    finite = {k: v for k, v in rates.items() if v is not None}
    bound = min(finite, key=finite.get) if finite else None
    return {
        "events_per_s": finite.get(bound),
        "bound": bound,
        "by_bound": rates,
        "fixed_utilisation": u0 if graph_tops is None else max(u0, u_dense),
    }


def update_service_s(
    graph_macs,
    gather_ops_per_s: float,
    *,
    overhead_s: float = 0.0,
    head_ticks=0.0,
    head_tick_s: float = 0.0,
    frames=0.0,
    frame_s: float = 0.0,
):
    """Service time (s) of an update: overhead + 2 graph_MACs / (sustained gather ops/s)
    + head_ticks x head_tick_s + frames x frame_s.

    The one per-update model: `latency_estimate` applies it to the mean update of a load level
    (head_ticks = the share of updates with a tick, frames = 0), `eventad bench budget` to each
    update of a run (its counted MACs; head_ticks, frames 0/1 per update). Scalars or numpy
    arrays of one length."""
    return (
        overhead_s
        + FLOPS_PER_MAC * graph_macs / gather_ops_per_s
        + head_ticks * head_tick_s
        + frames * frame_s
    )


def latency_estimate(
    work: Work,
    load: StreamLoad,
    eff: dict[str, float],
    avail_tops: float,
    binding: dict[str, float],
    graph_tops: float | None = None,
) -> dict[str, Any]:
    """Latency from an event's arrival to the end of the update that includes it (ms).
    ``graph_tops``: the graph term on its own engine (the CPU) of that peak, else on the
    CNN/head engine's ``avail_tops``.

    async, micro-batch T = micro_batch_ms, at rate R of each load level:
        update (service) = overhead + 2 R T graph_MACs/event / (e_gather peak)
                           + head tick MACs x 2 / (e_dense peak)   (when ticks run)
        frame            = 2 frame_MACs / (e_dense peak)           (CNN + head step at a frame)
        mean = T / 2 + update;   worst = T + update + frame
    batch, period T = 1 / fps:
        update = 2 R T graph_MACs/event / (e_gather peak) + frame;  mean = T/2 + update;
        worst = T + update
    None at a level whose binding utilisation exceeds 1: the queue grows without bound.
    Peak = the chip figure in ops/s (avail_tops x 1e12)."""
    peak = avail_tops * 1e12
    dense_ops = eff["dense_efficiency"] * peak
    frame_s = FLOPS_PER_MAC * work.frame_macs / dense_ops
    if work.mode == "async":
        period = work.micro_batch_ms / 1e3
        extra = {
            "overhead_s": eff.get("update_overhead_us", 0.0) / 1e6,
            "head_ticks": min(1.0, work.head_ticks_per_s * period),  # share of updates
            "head_tick_s": FLOPS_PER_MAC * work.head_tick_macs / dense_ops,
        }
    else:
        period = 1.0 / work.fps
        extra = {"frames": 1.0, "frame_s": frame_s}
    gather_ops = eff["gather_efficiency"] * (peak if graph_tops is None else graph_tops * 1e12)
    update, mean, worst = {}, {}, {}
    for lvl in LOAD_LEVELS:
        u = update_service_s(
            load.rate(lvl) * period * work.graph_macs_per_event, gather_ops, **extra
        )
        ok = binding[lvl] <= 1.0
        update[lvl] = 1e3 * u if ok else None
        mean[lvl] = 1e3 * (period / 2 + u) if ok else None
        worst[lvl] = 1e3 * (period + u + (frame_s if work.mode == "async" else 0.0)) if ok else None
    return {
        "unit": "micro-batch" if work.mode == "async" else "frame",
        "period_ms": 1e3 * period,
        "frame_ms": 1e3 * frame_s,
        "update_ms": update,
        "mean_ms": mean,
        "worst_ms": worst,
    }


def _bandwidth(
    profile: Profile,
    pm,
    work: Work,
    load: StreamLoad,
    options: BudgetOptions,
    eff: dict[str, float],
    notes: list[str],
    basis: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any] | None:
    fig = pm.memory.bandwidth if pm is not None and pm.memory.bandwidth else None
    if fig is None:
        fig = profile.memory.bandwidth
        if fig is not None and pm is not None:
            notes.append("bandwidth: the module figure (no per-mode figure published)")
    if fig is None:
        notes.append("no memory bandwidth figure: bandwidth not checked")
        return None
    usable = fig.value * eff["bandwidth_efficiency"]
    req = _levels(lambda lvl: work.bytes_per_s(load.rate(lvl), options.lut_traffic) / 1e9)
    other = "per-message" if options.lut_traffic == "cached" else "cached"
    req_other = _levels(lambda lvl: work.bytes_per_s(load.rate(lvl), other) / 1e9)
    if options.lut_traffic == "cached":
        notes.append(
            "LUT/kernel weights stay in on-chip cache (read from DRAM once per frame); "
            f"read per message instead, {options.verdict_load} load would need "
            f"{req_other[options.verdict_load]:.4g} GB/s"
        )
    return {
        "available_gbps": fig.value,
        "usable_gbps": usable,
        "lut_traffic": options.lut_traffic,
        "required_gbps": req,
        "utilisation": {k: v / usable for k, v in req.items()},
        f"required_gbps_{other.replace('-', '_')}": req_other,
        "efficiency": None if basis is None else basis["bandwidth_efficiency"],
    }


def _work_notes(
    work: Work, load: StreamLoad, options: BudgetOptions, model: ModelSpec | None
) -> list[str]:
    if work.mode == "async":
        runtime = (
            f"runtime: asynchronous, {work.micro_batch_ms:g} ms micro-batches "
            f"({work.updates_per_s:.4g} updates/s), {work.head_ticks_per_s:.4g} head "
            f"evaluations/s between frames; work: {work.work_source}"
        )
    else:
        runtime = (
            f"runtime: batch, one graph per frame at {work.fps:g} fps; work: {work.work_source}"
        )
    notes = [
        runtime,
        f"degree: {work.degree_source} ({', '.join(f'{lw.degree:.4g}' for lw in work.layers)})",
        f"nodes per event: {work.nodes_source} "
        f"({', '.join(f'{lw.nodes_per_event:.4g}' for lw in work.layers)})"
        + (
            ""
            if work.passes_per_event == 1.0
            else f"; batch windows: each event processed {work.passes_per_event:g} times"
        ),
        f"load: {load.source}; verdict on the {options.verdict_load} load, "
        f"limit {options.max_utilisation:g} of the usable peak",
        "BN, ReLU, pooling, bias, concatenation and bilinear sampling counted as 0 MACs; "
        "CNN/head DRAM traffic not counted",
    ]
    if model is not None:
        differ = [f"{k} is {v}" for k, v in model.precision if v != options.precision]
        if differ:
            notes.append(
                f"bundle precision differs from the assumed {options.precision} "
                f"execution: {', '.join(differ)}"
            )
    return notes


# --------------------------------------------------------------------------- report


def paper_reference(profile: Profile | None = None) -> dict[str, Any]:
    """The paper's analysis: 8.732 MFLOPs/event x 10M events/s = 87.32 TFLOPs vs Orin 254 TOPS."""
    orin = profile if profile is not None else load_profile(PAPER_CHIP)
    avail = orin.headline.value
    flops = PAPER_MFLOPS_PER_EVENT * 1e6
    need = {
        "normal": flops * PAPER_NORMAL_EV_PER_S / 1e12,
        "peak": flops * PAPER_PEAK_EV_PER_S / 1e12,
    }
    return {
        "source": "EventAD paper (ICML 2025), via shared/reference/model.md and chips.md",
        "mflops_per_event": PAPER_MFLOPS_PER_EVENT,
        "normal_ev_per_s": PAPER_NORMAL_EV_PER_S,
        "peak_ev_per_s": PAPER_PEAK_EV_PER_S,
        "required_tflops": need,
        "chip": orin.name,
        "available_tops": avail,
        "utilisation": {k: v / avail for k, v in need.items()},
        "power_w": PAPER_POWER_W,
        "note": "the paper divides FLOPs/s by the headline TOPS at full efficiency; that headline "
        "is an INT8 vendor peak (for Orin usually sparse), while its MFLOPs/event "
        "count a float model processed asynchronously",
    }


def budget_report(
    manifest: dict[str, Any],
    load: StreamLoad,
    profiles: list[Profile],
    options: BudgetOptions = BudgetOptions(),
    graph: GraphMeasurement | None = None,
    source: str = "manifest.json",
    stream: dict[str, Any] | None = None,
    async_work=None,
) -> dict[str, Any]:
    """The whole budget as a JSON-able dict: stream, work, one row per chip/mode, paper figures.
    ``async_work``: runtime/capacity/layer_macs.AsyncWorkMeasurement (work from the runtime's counters)."""
    options = options.check()
    model = model_spec_from_manifest(manifest, source)
    work = estimate_work(model, options, graph, async_work)
    chips = [row for p in profiles for row in evaluate_chip(p, work, load, options, model)]
    work_d = work.to_dict()
    work_d["config"] = model.config_name
    work_d["vs_paper_mflops_per_event"] = work_d["graph_mflops_per_event"] / PAPER_MFLOPS_PER_EVENT
    if async_work is not None:
        work_d["async_counters"] = async_work.to_dict()
    opts = asdict(options)
    return {
        "stream": {"load": load.to_dict(), **({"stats": stream} if stream else {})},
        "work": work_d,
        "options": opts,
        "chips": chips,
        "paper_reference": paper_reference(),
    }
