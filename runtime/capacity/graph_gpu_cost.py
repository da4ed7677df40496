"""Cost of the event branch's feature path as graph.onnx computes it, against the numba CSR path.

Structure statistics per level l, per event (window totals / window events; docs/jetson.md):
N_l nodes, E_l edges (mean in-degree d_l = E_l / N_l), N_l S_l slot cells (S_l: the window's
largest in-degree, runtime/graph/fixed_degree.neighbour_slots), and for the pooling after l
R_l chunk rows (of CHUNK members) and N_{l+1} P_l group cells (fixed_degree.pool_tables).

Per spline conv (c = C_in, o = C_out, b bytes per element, KK = K^2, R = (2r+1)^2 LUT rows,
S = N_l S_l slot cells), per the formulation the manifest's ``graph_onnx.formulations`` names:

    root (every conv, both paths)  N c o MACs
    graph.onnx "precompute"  N c R o + S o (masked slot sum)  written Z N R o b, gathered S o b
    graph.onnx "gather"      S c o + S o                      gathered S c o b (LUT entries)
                                                                       + S c b (source rows)
    graph.onnx "kernel"      N c KK o + S 4 o (basis terms)   written Z N KK o b,
                                                              gathered S 4 o b
    numba CSR (runtime/capacity/budget's per-node count at d = E / N):
        lut  E c o;  kernel  N c KK o + E 4 o;  its bytes as the budget counts them
    every conv writes its output N o b; the skip linear is N C_in C_out MACs on both paths

Pooling (0 MACs): graph.onnx gathers R_l CHUNK c b then N_{l+1} P_l c b and writes
(R_l + N_{l+1}) c b; the CSR path reads N_l c b and writes N_{l+1} c b. Structure inputs of
graph.onnx (host to device, int32 indices, float32 masks): per level S (src 4 + valid 4,
+ offset 4 with a LUT conv, + basis 4 x 8 with a kernel conv) + (R_l CHUNK + N_{l+1} P_l) 8 B.
Padding overhead of level l: S_l N_l / E_l slot cells per edge.

The statistics come from runtime/capacity/graph_structure_stats.py (measured on a stream's
windows, with the host's ``structure_ratio``, or assumed).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from eventad.runtime.capacity.budget import (
    ELEMENT_BYTES,
    LayerSpec,
    ModelSpec,
    _conv_cost,
    model_spec_from_manifest,
)
from eventad.runtime.capacity.graph_structure_stats import (
    LevelStats,
    StructureStats,
    assumed_stats,
    measure_structure,
)
from eventad.runtime.core.errors import InputError
from eventad.runtime.graph.fixed_degree import BASIS_TERMS, CHUNK
from eventad.runtime.graph.onnx_inputs import DET_LEVELS, N_LEVELS

INDEX_BYTES = 4  # int32 indices, float32 masks and basis weights


def _convs(graph: dict) -> list[tuple[int, str, dict]]:
    """(level, name, meta with c_in/c_out) of every spline conv of the feature path."""
    out = []
    detection = graph.get("detection") or []
    for lv, layer in enumerate(graph["layers"]):
        c_in, c_out = int(layer["c_in"]), int(layer["c_out"])
        for i, part in enumerate(layer.get("convs", ("conv_a", "conv_b"))):
            meta = dict(layer, c_in=c_in if i == 0 else c_out, c_out=c_out)
            out.append((lv, f"{layer['name']}.{part}", meta))
        if lv in DET_LEVELS and DET_LEVELS.index(lv) < len(detection):
            s = DET_LEVELS.index(lv)
            for part, c in detection[s]["convs"].items():
                out.append((lv, f"det{s}.{part}", c))
    return out


def _formulation(manifest: dict, name: str, meta: dict, max_neighbors: int) -> tuple[str, bool]:
    """(formulation, from the manifest?) of conv ``name``: ``graph_onnx.formulations``, else
    the export rule (precompute when (2r+1)^2 <= max_neighbors C_in) for an older bundle."""
    forms = (manifest.get("graph_onnx") or {}).get("formulations") or {}
    if name in forms:
        return str(forms[name]), True
    if meta["mode"] != "lut":
        return "kernel", False
    r = int(meta["lut_radius"])
    return (
        "precompute" if (2 * r + 1) ** 2 <= max_neighbors * int(meta["c_in"]) else "gather"
    ), False


@dataclass(frozen=True)
class StepCost:
    """One conv, skip or pooling step per event: graph.onnx vs the numba CSR path."""

    name: str
    level: int
    formulation: str  # "precompute" | "gather" | "kernel" | "skip" | "pool-max" | "pool-mean"
    macs: float
    gathered_bytes: float
    written_bytes: float
    csr_macs: float
    csr_bytes: float

    @property
    def bytes(self) -> float:
        return self.gathered_bytes + self.written_bytes


def _conv_step(
    name: str, lv: int, form: str, meta: dict, st: LevelStats, model: ModelSpec, b: int
) -> StepCost:
    c, o = int(meta["c_in"]), int(meta["c_out"])
    n, s = st.nodes, st.slot_cells
    kk = model.kernel_size**2
    macs, written, gathered = n * c * o, n * o * b, 0.0
    if form == "precompute":
        r = (2 * int(meta["lut_radius"]) + 1) ** 2
        macs += n * c * r * o + s * o
        written += n * r * o * b
        gathered += s * o * b
    elif form == "gather":
        macs += s * c * o + s * o
        gathered += s * c * o * b + s * c * b
    elif form == "kernel":
        macs += n * c * kk * o + s * BASIS_TERMS * o
        written += n * kk * o * b
        gathered += s * BASIS_TERMS * o * b
    else:
        raise InputError("manifest.json", "", field=f"graph_onnx.formulations.{name}", got=form)
    spec = LayerSpec(name, c, o, ("conv_a",), False, meta["mode"], int(meta["lut_radius"]))
    m1, a1, _, _ = _conv_cost(c, o, st.mean_degree, spec, model, b)
    return StepCost(name, lv, form, macs, gathered, written, n * m1, n * a1)


def _pool_step(lv: int, reduce: str, c: int, st: LevelStats, nxt: LevelStats, b: int) -> StepCost:
    gathered = (st.chunk_rows * CHUNK + st.group_cells) * c * b
    written = (st.chunk_rows + nxt.nodes) * c * b
    csr = (st.nodes + nxt.nodes) * c * b
    return StepCost(f"pool{lv}", lv, f"pool-{reduce}", 0.0, gathered, written, 0.0, csr)


def _input_bytes(spec_lut: bool, spec_basis: bool, st: LevelStats) -> float:
    per_slot = 2 * INDEX_BYTES + (INDEX_BYTES if spec_lut else 0)
    per_slot += BASIS_TERMS * 2 * INDEX_BYTES if spec_basis else 0
    return st.slot_cells * per_slot + (st.chunk_rows * CHUNK + st.group_cells) * 2 * INDEX_BYTES


@dataclass(frozen=True)
class GraphCost:
    """Per event (x passes_per_event) of the whole feature path, both paths, and its steps."""

    steps: tuple[StepCost, ...]
    input_bytes: float  # graph.onnx's structure inputs
    weight_bytes: float  # graph.onnx initializers (read once per window)
    element_bytes: int
    stats: StructureStats
    formulations_from_manifest: bool

    def _sum(self, key: str) -> float:
        return self.stats.passes_per_event * sum(getattr(s, key) for s in self.steps)

    @property
    def macs_per_event(self) -> float:
        return self._sum("macs")

    @property
    def bytes_per_event(self) -> float:
        """Gathered + written + structure inputs (what the roofline's memory side moves)."""
        return self._sum("bytes") + self.stats.passes_per_event * self.input_bytes

    @property
    def csr_macs_per_event(self) -> float:
        return self._sum("csr_macs")

    @property
    def csr_bytes_per_event(self) -> float:
        return self._sum("csr_bytes")

    @property
    def structure_macs_equivalent(self) -> float:
        """The CPU's part per event in CSR-feature-equivalent MACs (structure_ratio x CSR)."""
        return self.stats.structure_ratio * self.csr_macs_per_event

    def per_window(self) -> dict[str, float] | None:
        """One update of the batch runtime (a window, one per frame): the mean window's events
        and its MACs and bytes on both paths; None for assumed statistics (no windows)."""
        st = self.stats
        if not st.windows:
            return None
        ev = st.events / st.windows
        one = ev / st.passes_per_event if st.passes_per_event else 0.0  # per-event -> per pass
        return {
            "events": ev,
            "graph_onnx_macs": one * self.macs_per_event,
            "graph_onnx_bytes": one * self.bytes_per_event,
            "numba_csr_macs": one * self.csr_macs_per_event,
            "numba_csr_bytes": one * self.csr_bytes_per_event,
        }

    def to_dict(self) -> dict[str, Any]:
        p = self.stats.passes_per_event
        return {
            "counting": "MACs (FLOPs = 2 x MACs) and bytes per input event, x passes_per_event",
            "element_bytes": self.element_bytes,
            "passes_per_event": p,
            "graph_onnx": {
                "macs_per_event": self.macs_per_event,
                "bytes_per_event": self.bytes_per_event,
                "gathered_bytes_per_event": self._sum("gathered_bytes"),
                "written_bytes_per_event": self._sum("written_bytes"),
                "input_bytes_per_event": p * self.input_bytes,
                "weight_bytes": self.weight_bytes,
            },
            "numba_csr": {
                "macs_per_event": self.csr_macs_per_event,
                "bytes_per_event": self.csr_bytes_per_event,
            },
            "ratio": {
                "macs": _ratio(self.macs_per_event, self.csr_macs_per_event),
                "bytes": _ratio(self.bytes_per_event, self.csr_bytes_per_event),
            },
            "per_window": self.per_window(),
            "structure_macs_equivalent_per_event": self.structure_macs_equivalent,
            "formulations_from_manifest": self.formulations_from_manifest,
            "steps": [dict(asdict(s), bytes=s.bytes) for s in self.steps],
            "structure": self.stats.to_dict(),
        }


def _ratio(a: float, b: float) -> float | None:
    return a / b if b else None


def graph_cost(
    manifest: dict[str, Any], stats: StructureStats, precision: str = "fp32"
) -> GraphCost:
    """The feature path's cost per event on ``stats`` (module doc), elements of ``precision``."""
    model = model_spec_from_manifest(manifest)
    graph = manifest["graph"]
    b = ELEMENT_BYTES[precision]
    convs = _convs(graph)
    modes = [{m["mode"] for lv, _, m in convs if lv == level} for level in range(N_LEVELS)]
    if len(stats.levels) != N_LEVELS:
        raise InputError(
            stats.source, "", field="levels", expected=str(N_LEVELS), got=len(stats.levels)
        )
    steps: list[StepCost] = []
    weights = 0.0
    all_known = True
    for lv, name, meta in convs:
        form, known = _formulation(manifest, name, meta, model.max_neighbors)
        all_known &= known
        steps.append(_conv_step(name, lv, form, meta, stats.levels[lv], model, b))
        c, o = int(meta["c_in"]), int(meta["c_out"])
        n_w = (
            (2 * int(meta["lut_radius"]) + 1) ** 2
            if meta["mode"] == "lut"
            else model.kernel_size**2
        )
        weights += (n_w + 1) * c * o * b
    inputs = 0.0
    for lv, layer in enumerate(graph["layers"]):
        st = stats.levels[lv]
        c_in, c_out = int(layer["c_in"]), int(layer["c_out"])
        if layer.get("skip", True):
            skip_macs = st.nodes * c_in * c_out
            written, csr_bytes = st.nodes * c_out * b, st.nodes * (c_in + c_out) * b
            name = f"{layer['name']}.skip"
            steps.append(StepCost(name, lv, "skip", skip_macs, 0.0, written, skip_macs, csr_bytes))
            weights += c_in * c_out * b
        inputs += _input_bytes("lut" in modes[lv], bool(modes[lv] - {"lut"}), st)
        pool = layer.get("pool")
        if pool is not None and lv + 1 < N_LEVELS:
            c = c_out + int(graph["layers"][lv + 1].get("image_channels", 0))
            steps.append(_pool_step(lv, str(pool["reduce"]), c, st, stats.levels[lv + 1], b))
    return GraphCost(tuple(steps), inputs, weights, b, stats, all_known)


def feature_cost(
    manifest: dict[str, Any],
    options,
    *,
    events: np.ndarray | None = None,
    bundle=None,
    source: str = "events",
) -> GraphCost:
    """The cost the split budget reads (runtime/capacity/graph_split.py): measured on
    ``events``' windows (timed with ``bundle``) when given, else `assumed_stats` from the
    budget's analytic degree and node ratio (``options``: budget.BudgetOptions)."""
    from eventad.runtime.capacity.budget import estimate_work

    if events is not None:
        stats = measure_structure(events, manifest, fps=options.fps, bundle=bundle, source=source)
    else:
        work = estimate_work(model_spec_from_manifest(manifest), options)
        stats = assumed_stats(
            manifest,
            tuple(lw.degree for lw in work.layers),
            tuple(lw.nodes_per_event for lw in work.layers),
        )
    return graph_cost(manifest, stats, options.precision)
