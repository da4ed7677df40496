"""Structure statistics of a stream's windows for the graph.onnx cost model
(runtime/capacity/graph_gpu_cost.py), measured or assumed, and the host timing ratio.

Per level l, per event (window totals / window events): N_l nodes, E_l edges, N_l S_l slot
cells, R_l chunk rows, N_{l+1} P_l group cells (runtime/graph/fixed_degree.py).
`measure_structure` counts them on a stream's windows (runtime/graph/network.build_structure,
the batch runtime's windows) and, given the bundle, times on one thread the CPU's part of
``--graph-engine onnx`` (structure + image samples + graph.onnx feeds) against the numba
features on the same structure: ``structure_ratio`` = CPU-part seconds / CSR-feature seconds.
`assumed_stats` is the budget's analytic stand-in without a stream.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.graph.fixed_degree import CHUNK
from eventad.runtime.graph.onnx_inputs import N_LEVELS, structure_dims

#: the CPU's part of --graph-engine onnx over the numba features' time on the same windows, one
#: thread, for a budget without a measured stream: the larger of tiny's 0.82 and paper's 0.42
#: (`eventad bench graph-cost`, 2-core development host, 2026-12-22; an assumption elsewhere)
DEFAULT_STRUCTURE_RATIO = 0.8
DEFAULT_STRUCTURE_SOURCE = (
    "assumed: the development host's measured ratio (eventad bench graph-cost, tiny 0.82, "
    "paper 0.42; docs/jetson.md)"
)


@dataclass(frozen=True)
class LevelStats:
    """Structure of one level per event: nodes, edges, slot cells, pooling-table rows/cells."""

    nodes: float
    edges: float
    slot_cells: float  # N_l S_l
    chunk_rows: float  # R_l (0 on the last level)
    group_cells: float  # N_{l+1} P_l (0 on the last level)
    max_slots: int  # the largest S_l of any window
    mean_slots: float  # slot cells / nodes

    @property
    def mean_degree(self) -> float:
        return self.edges / self.nodes if self.nodes else 0.0

    @property
    def padding(self) -> float:
        """Slot cells per edge (>= 1; 1 = no padding)."""
        return self.slot_cells / self.edges if self.edges else 0.0


@dataclass(frozen=True)
class StructureStats:
    """Per-event structure of a stream's windows (or assumed), and the host timing ratio."""

    events: int
    windows: int
    window_us: int | None
    passes_per_event: float  # fps x window_us / 1e6: windows each event lies in (batch)
    levels: tuple[LevelStats, ...]
    measured: bool
    source: str
    structure_ratio: float  # CPU part of --graph-engine onnx / numba features, seconds
    structure_ratio_measured: bool
    structure_ratio_source: str
    timing: dict[str, float] | None = None  # host seconds over the windows, one thread

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for lv, st in zip(d["levels"], self.levels, strict=True):
            lv["mean_degree"], lv["padding"] = st.mean_degree, st.padding
        return d


def assumed_stats(
    manifest: dict[str, Any],
    degree: tuple[float, ...],
    nodes_per_event: tuple[float, ...],
    passes_per_event: float = 1.0,
) -> StructureStats:
    """Statistics without a stream: N_l = r_l, E_l = r_l d_l, S_l = max(max_neighbors, ceil d_l)
    (the builder's bound on level 0; pooled levels assumed alike), R_l = N_{l+1} + N_l / CHUNK
    (at most one partial row per pooled node), P_l = 1 run per pooled node on average."""
    m = int(manifest["graph"]["max_neighbors"])
    levels = []
    for lv, (d, r) in enumerate(zip(degree, nodes_per_event, strict=True)):
        s = max(m, int(np.ceil(d)))
        nxt = nodes_per_event[lv + 1] if lv + 1 < len(nodes_per_event) else 0.0
        rows = nxt + r / CHUNK if nxt else 0.0
        levels.append(LevelStats(r, r * d, r * s, rows, rows, s, float(s)))
    return StructureStats(
        0,
        0,
        None,
        passes_per_event,
        tuple(levels),
        False,
        f"assumed: S_l = max(max_neighbors {m}, degree); nodes and degree as the budget's work",
        DEFAULT_STRUCTURE_RATIO,
        False,
        DEFAULT_STRUCTURE_SOURCE,
    )


def _windows(t: np.ndarray, w: int, max_windows: int) -> np.ndarray:
    """Up to ``max_windows`` evenly spaced complete window indices k of [t0 + k w, t0 + (k+1) w)."""
    k_all = np.unique((t - t[0]) // w)
    k_all = k_all[k_all < (t[-1] - t[0]) // w] if k_all.size > 1 else k_all
    idx = np.unique(
        np.linspace(0, k_all.size - 1, min(max_windows, k_all.size)).round().astype(int)
    )
    return k_all[idx]


def _window_counts(graphs: list) -> list[list[float]]:
    """[N, E, N S, R, N_next P, S] per level of one window's structure."""
    dims = structure_dims(graphs)
    out = []
    for lv, g in enumerate(graphs):
        n, s = dims[f"N{lv}"], dims[f"S{lv}"]
        rows = dims.get(f"R{lv}", 0)
        cells = dims.get(f"N{lv + 1}", 0) * dims.get(f"P{lv}", 0) if g.pool is not None else 0
        out.append([n, int(g.src.shape[0]), n * s, rows, cells, s])
    out += [[0, 0, 0, 0, 0, 0]] * (N_LEVELS - len(out))
    return out


def _stats(totals: np.ndarray, max_s: np.ndarray, n_events: int) -> tuple[LevelStats, ...]:
    per = totals / max(n_events, 1)
    return tuple(
        LevelStats(
            *map(float, per[lv]),
            int(max_s[lv]),
            float(per[lv, 2] / per[lv, 0]) if per[lv, 0] else 0.0,
        )
        for lv in range(N_LEVELS)
    )


def window_stats(graphs: list, n_events: int, source: str = "window") -> StructureStats:
    """The statistics of one window's structure (`network.build_structure`), one pass."""
    counts = np.array(_window_counts(graphs), np.float64)
    return StructureStats(
        int(n_events),
        1,
        None,
        1.0,
        _stats(counts[:, :5], counts[:, 5], n_events),
        True,
        source,
        DEFAULT_STRUCTURE_RATIO,
        False,
        DEFAULT_STRUCTURE_SOURCE,
    )


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def measure_structure(
    events: np.ndarray,
    manifest: dict[str, Any],
    *,
    fps: float = 20.0,
    bundle=None,
    max_windows: int = 16,
    source: str = "events",
) -> StructureStats:
    """Count the structure statistics on up to ``max_windows`` complete windows of
    ``manifest["graph"]["window_us"]`` (as budget.measure_event_graph picks them); with
    ``bundle``, also time on one thread (after one untimed warm-up window) the CPU's part of
    ``--graph-engine onnx`` (structure, image samples, feeds) and the numba features on the
    same structure, whose ratio is ``structure_ratio``."""
    from eventad.runtime.core.config import config_from_dict
    from eventad.runtime.graph.event_graph import GraphParams
    from eventad.runtime.graph.network import build_structure

    t = events["t"]
    if t.size == 0:
        raise InputError(source, "no events: cannot measure the structure", field="t")
    graph = manifest["graph"]
    w = int(graph["window_us"])
    grids = [
        None if lay.get("pool") is None else tuple(lay["pool"]["grid"]) for lay in graph["layers"]
    ]
    params = GraphParams.from_config(config_from_dict(manifest["config"], f"{source}: config"))
    timer = _Timer(bundle, graph) if bundle is not None else None
    pick = _windows(t, w, max_windows)
    totals, max_s, n_events = np.zeros((N_LEVELS, 5)), np.zeros(N_LEVELS, np.int64), 0
    for i, k in enumerate(pick):
        lo, hi = np.searchsorted(t, [t[0] + k * w, t[0] + (k + 1) * w], side="left")
        win = events[lo:hi]
        if timer is not None:
            if i == 0:
                timer.run(win, warm=True)
            graphs = timer.run(win)
        else:
            graphs = build_structure(win, params, grids)
        counts = np.array(_window_counts(graphs), np.float64)
        totals += counts[:, :5]
        max_s = np.maximum(max_s, counts[:, 5].astype(np.int64))
        n_events += hi - lo
    levels = _stats(totals, max_s, n_events)
    what = f"{source}: {pick.size} windows of {w} us, {n_events} events"
    if timer is None or timer.csr_s <= 0:
        ratio, rm, rsrc, timing = DEFAULT_STRUCTURE_RATIO, False, DEFAULT_STRUCTURE_SOURCE, None
    else:
        cpu = timer.structure_s + timer.feeds_s
        ratio, rm, timing = cpu / timer.csr_s, True, timer.to_dict()
        rsrc = (
            f"measured on this host, one thread, {what}: structure {timer.structure_s:.3g} s + "
            f"samples and feeds {timer.feeds_s:.3g} s vs numba features {timer.csr_s:.3g} s"
        )
    return StructureStats(
        int(n_events), int(pick.size), w, fps * w / 1e6, levels, True, what, ratio, rm, rsrc, timing
    )


class _Timer:
    """One-thread timings of the structure, the graph.onnx host part and the numba features."""

    def __init__(self, bundle, graph: dict) -> None:
        from eventad.runtime.capacity.host_calibration import zero_frame_maps
        from eventad.runtime.graph.onnx_inputs import level_specs

        self.net = bundle.graph_network()
        self.maps = zero_frame_maps(bundle)
        self.specs = level_specs(graph)
        self.kernel_size = int(graph["kernel_size"])
        self.structure_s = self.feeds_s = self.samples_s = self.run_s = 0.0

    @property
    def csr_s(self) -> float:
        """Numba features: GraphNetwork.run on the given structure less its image sampling."""
        return self.run_s - self.samples_s

    def run(self, win: np.ndarray, warm: bool = False) -> list:
        from eventad.runtime.core.threads import use_threads
        from eventad.runtime.graph.onnx_inputs import graph_feeds

        net, p = self.net, self.net.params
        with use_threads(1):
            graphs, ts = _timed(net.structure, win)
            samples, tsm = _timed(net.image_samples, win, self.maps, graphs)
            _, tf = _timed(
                graph_feeds, self.specs, graphs, samples, p.width, p.height, self.kernel_size
            )
            _, tr = _timed(net.run, win, self.maps, graphs)
        if not warm:
            self.structure_s += ts
            self.feeds_s += tsm + tf
            self.samples_s += tsm
            self.run_s += tr
        return graphs

    def to_dict(self) -> dict[str, float]:
        return {
            "structure_s": self.structure_s,
            "samples_and_feeds_s": self.feeds_s,
            "csr_features_s": self.csr_s,
        }
