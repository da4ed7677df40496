"""The budget with the event branch split across engines (``--graph-engine gpu``, docs/budget.md
"The graph features on the GPU"): the structure on the CPU cores, the features (graph.onnx) on
the GPU, the CNN and head on the ``--engine`` figure; DRAM shared by all.

Per load level at rate R (events/s), with the formulation's cost per event (graph_gpu_cost):

    u_cpu      = 2 R M_struct / (e_cpu x cpu peak x S(n) / n)      structure (Amdahl as budget)
    u_features = R max(2 M_f / (e_gather x GPU peak), B_f / (e_bw x DRAM GB/s))   roofline
    u_dense    = 2 dense MACs/s / (e_dense x CNN/head peak)         on the GPU: + u_features
    u_dram     = (R B_f + fps x graph.onnx weight bytes) / (e_bw x DRAM GB/s)
    binding    = the largest; max events/s = the smallest R where one reaches the limit

M_struct = structure_ratio x the numba CSR MACs per event (the CPU's part of
``--graph-engine onnx`` in CSR-feature-equivalent MACs, measured on the host or assumed), so the
structure is budgeted at the rate the budget gives the fp32 graph stage on the chip's CPU
(its fp32 cpu figure and cpu_gather_efficiency, whatever ``--precision``). A row (profile and
power mode) without a gpu, a cpu or a bandwidth figure (the paper's table rows, host profiles,
a mode that publishes no figure at the precision) keeps the budget's own row.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from eventad.runtime.capacity.budget import (
    FLOPS_PER_MAC,
    LOAD_LEVELS,
    BudgetOptions,
    StreamLoad,
    _efficiency,
    _work_notes,
    budget_report,
    estimate_work,
    evaluate_chip,
    figure_record,
    model_spec_from_manifest,
    select_compute,
    select_graph_engine,
    verdict,
)
from eventad.runtime.capacity.chip_profiles import Profile
from eventad.runtime.capacity.graph_gpu_cost import GraphCost
from eventad.runtime.core.errors import InputError

GPU_EFFICIENCY_WHY = (
    "no GPU was available to measure graph.onnx under TensorRT: the profile's planning factors "
    "are used as assumptions (gather_efficiency for the gathers and small matrix products, "
    "bandwidth_efficiency for the row gathers; chips.md: a GNN's gathers rarely exceed a small "
    "fraction of peak)"
)


def _bandwidth_gbps(profile: Profile, mode: str | None) -> float | None:
    pm = profile.mode(mode) if mode is not None else None
    fig = pm.memory.bandwidth if pm is not None and pm.memory.bandwidth else None
    fig = fig or profile.memory.bandwidth
    return None if fig is None else fig.value


def split_row(
    profile: Profile,
    mode: str | None,
    work,
    load: StreamLoad,
    options: BudgetOptions,
    cost: GraphCost,
    model=None,
) -> dict[str, Any] | None:
    """One budget row with the branch split (module doc); None when the profile lacks a dense
    gpu or cpu figure at the precision, or a bandwidth figure."""
    dense = select_compute(profile, options.precision, options.engine, mode)
    gpu = select_compute(profile, options.precision, "gpu", mode)
    # the structure is float/integer bookkeeping timed against the fp32 features: fp32 figure
    cpu_opts = replace(options, graph_engine="cpu", precision="fp32")
    cpu = select_graph_engine(profile, cpu_opts, mode, dense)
    gbps = _bandwidth_gbps(profile, mode)
    if dense is None or gpu is None or cpu.figure is None or gbps is None:
        return None
    eff, eff_notes, basis = _efficiency(profile, options.precision, "batch")
    e_g, e_bw, e_d = (
        eff[k] for k in ("gather_efficiency", "bandwidth_efficiency", "dense_efficiency")
    )
    cpu_ops = cpu.efficiency * cpu.usable_tops * 1e12  # sustained structure ops/s
    gpu_ops, dram = e_g * gpu.figure.value * 1e12, e_bw * gbps * 1e9
    a_cpu = FLOPS_PER_MAC * cost.structure_macs_equivalent / cpu_ops  # utilisation per ev/s
    a_fc = FLOPS_PER_MAC * cost.macs_per_event / gpu_ops
    a_fm = cost.bytes_per_event / dram
    a_f = max(a_fc, a_fm)
    frame_ops = FLOPS_PER_MAC * work.dense_macs_per_s
    u_dense = frame_ops / (e_d * dense.figure.value * 1e12)
    weights = work.fps * cost.weight_bytes / dram
    rate = {lvl: load.rate(lvl) for lvl in LOAD_LEVELS}
    gpu_basis = [
        dict(basis["gather_efficiency"], role="graph features, compute"),
        dict(basis["bandwidth_efficiency"], role="graph features, memory"),
    ]
    engines: dict[str, dict[str, Any]] = {
        "cpu": {
            "stages": ["graph structure"],
            "available_tops": cpu.figure.value,
            "usable_tops": cpu.usable_tops,
            "scaling": cpu.scaling,
            "utilisation": {k: r * a_cpu for k, r in rate.items()},
            "efficiency": [cpu.efficiency_basis],
        },
        "gpu": {
            "stages": ["graph features"],
            "available_tops": gpu.figure.value,
            "utilisation": {k: r * a_f for k, r in rate.items()},
            "roofline": {
                "compute_per_ev_s": a_fc,
                "memory_per_ev_s": a_fm,
                "bound": "memory" if a_fm > a_fc else "compute",
                "macs_per_event": cost.macs_per_event,
                "bytes_per_event": cost.bytes_per_event,
            },
            "efficiency": gpu_basis,
        },
    }
    de = dense.figure.engine
    if de == "gpu":
        engines["gpu"]["stages"] += ["cnn", "head"]
        engines["gpu"]["utilisation"] = {
            k: v + u_dense for k, v in engines["gpu"]["utilisation"].items()
        }
        engines["gpu"]["efficiency"] = [*gpu_basis, basis["dense_efficiency"]]
    else:
        engines[de] = {
            "stages": ["cnn", "head"],
            "available_tops": dense.figure.value,
            "utilisation": dict.fromkeys(LOAD_LEVELS, u_dense),
            "efficiency": [basis["dense_efficiency"]],
        }
    util = {k: max(e["utilisation"][k] for e in engines.values()) for k in LOAD_LEVELS}
    bw_util = {k: r * cost.bytes_per_event / dram + weights for k, r in rate.items()}
    bw = {
        "available_gbps": gbps,
        "usable_gbps": e_bw * gbps,
        "lut_traffic": "graph.onnx",
        "required_gbps": {k: u * e_bw * gbps for k, u in bw_util.items()},
        "utilisation": bw_util,
        "efficiency": basis["bandwidth_efficiency"],
    }
    binding = {k: max(util[k], bw_util[k]) for k in LOAD_LEVELS}
    who = {
        k: "bandwidth"
        if bw_util[k] > util[k]
        else max(engines, key=lambda e, k=k: engines[e]["utilisation"][k])
        for k in LOAD_LEVELS
    }
    lvl = options.verdict_load
    top = who[lvl]
    binds = (
        "bandwidth (DRAM, shared by every engine)"
        if top == "bandwidth"
        else f"{top} compute ({' + '.join(engines[top]['stages'])})"
    )
    limit = options.max_utilisation
    u0_gpu = u_dense if de == "gpu" else 0.0
    by_bound = {
        "cpu (graph structure)": limit / a_cpu if a_cpu > 0 else None,
        "gpu (graph features)": max(0.0, (limit - u0_gpu) / a_f) if a_f > 0 else None,
        "bandwidth": max(0.0, (limit - weights) / (cost.bytes_per_event / dram)),
    }
    if u_dense > limit:
        by_bound = dict.fromkeys(by_bound, 0.0)
    finite = {k: v for k, v in by_bound.items() if v is not None}
    bound_by = min(finite, key=finite.get)
    period = 1.0 / work.fps
    frame_s = FLOPS_PER_MAC * work.frame_macs / (e_d * dense.figure.value * 1e12)

    def per_frame(k: str) -> float | None:
        if binding[k] > 1.0:
            return None
        n = rate[k] * period  # events of a window
        return n * (a_cpu + a_f) + frame_s

    update = {k: per_frame(k) for k in LOAD_LEVELS}
    notes = [
        f"graph structure on cpu: {cpu.figure.label()} x Amdahl share "
        f"{cpu.scaling['share']:.3g}; {cost.structure_macs_equivalent:.4g} CSR-equivalent "
        f"MACs/event (structure_ratio {cost.stats.structure_ratio:.3g}: "
        f"{cost.stats.structure_ratio_source})",
        f"graph features on gpu (graph.onnx): {gpu.figure.label()}, roofline of "
        f"{cost.macs_per_event:.4g} MACs and {cost.bytes_per_event:.4g} B per event; "
        f"gather_efficiency {e_g:g} and bandwidth_efficiency {e_bw:g}: "
        + ("measured" if basis["gather_efficiency"]["measured"] else "assumed")
        + f" ({GPU_EFFICIENCY_WHY})",
        f"structure statistics: {cost.stats.source}",
        *cpu.notes[1:],
    ]
    if dense.note:
        notes.append(dense.note)
    return {
        "name": profile.name,
        "display_name": profile.display_name,
        "kind": profile.kind,
        "status": profile.status,
        "power_mode": mode,
        "watts": None if mode is None else profile.mode(mode).watts,
        "precision": options.precision,
        "required_tops": {
            k: (
                FLOPS_PER_MAC * r * (cost.structure_macs_equivalent + cost.macs_per_event)
                + frame_ops
            )
            / 1e12
            for k, r in rate.items()
        },
        "required_peak_tops": {
            k: (
                r * (a_cpu * cpu.usable_tops + a_fc * gpu.figure.value)
                + u_dense * dense.figure.value
            )
            for k, r in rate.items()
        },
        "efficiency": {
            "cpu_gather": cpu.efficiency,
            "gather": e_g,
            "bandwidth": e_bw,
            "dense": e_d,
        },
        "efficiency_basis": {
            "cpu_gather": cpu.efficiency_basis,
            "gather": basis["gather_efficiency"],
            "bandwidth": basis["bandwidth_efficiency"],
            "dense": basis["dense_efficiency"],
        },
        "overhead_s_per_s": 0.0,
        "graph_engine": "gpu",
        "stages": {
            "graph": "cpu + gpu",
            "graph_structure": "cpu",
            "graph_features": "gpu",
            "cnn": de,
            "head": de,
        },
        "engines": engines,
        "binds": binds,
        "binding_engine": who,
        "engine": de,
        "available_tops": dense.figure.value,
        "available_figure": figure_record(dense),
        "utilisation": util,
        "bandwidth": bw,
        "binding_utilisation": binding,
        "bound": "bandwidth" if top == "bandwidth" else "compute",
        "verdict": verdict(binding["normal"], binding[lvl], limit),
        "latency": {
            "unit": "frame",
            "period_ms": 1e3 * period,
            "frame_ms": 1e3 * frame_s,
            "update_ms": {k: None if v is None else 1e3 * v for k, v in update.items()},
            "mean_ms": {
                k: None if v is None else 1e3 * (period / 2 + v) for k, v in update.items()
            },
            "worst_ms": {k: None if v is None else 1e3 * (period + v) for k, v in update.items()},
        },
        "max_events_per_s": {
            "events_per_s": finite[bound_by],
            "bound": bound_by,
            "by_bound": by_bound,
            "fixed_utilisation": u_dense,
        },
        "assumptions": notes + eff_notes + _work_notes(work, load, options, model),
    }


def split_budget_report(
    manifest: dict[str, Any],
    load: StreamLoad,
    profiles: list[Profile],
    options: BudgetOptions,
    cost: GraphCost,
    *,
    source: str = "manifest.json",
    stream: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """`budget.budget_report` with every chip row that has gpu and cpu figures split (module
    doc); graph.onnx runs one window per frame, so ``options.mode`` must be "batch"."""
    options = options.check()
    if options.mode != "batch":
        raise InputError(
            "--mode",
            "graph.onnx runs one window per frame (`eventad run --graph-engine onnx`)",
            expected="batch",
            got=options.mode,
        )
    report = budget_report(manifest, load, profiles, options, source=source, stream=stream)
    model = model_spec_from_manifest(manifest, source)
    work = estimate_work(model, options)
    rows = []
    for p in profiles:
        modes: list[str | None] = [None]
        if options.power_modes:
            modes += [m.name for m in p.power_modes if m.compute]
        split = [split_row(p, m, work, load, options, cost, model) for m in modes]
        base = evaluate_chip(p, work, load, options, model)  # same modes, same order
        rows += [b if s is None else s for s, b in zip(split, base, strict=True)]
    report["chips"] = rows
    report["graph_cost"] = cost.to_dict()
    return report
