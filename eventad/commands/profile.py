"""`eventad profile`: will this bundle keep up with this event rate on this chip?

    eventad profile BUNDLE --chip NAME|all [--events FILE | --rate EV_PER_S] [--fps 20]
                    [--objects 10] [--precision int8|fp16|fp32] [--degree D] [--measure-graph]
                    [--chart FILE.png] [--wide]
    eventad profile --list
    eventad profile calibrate --out FILE.toml [--bundle BUNDLE [--clip DIR]] [--quick]

`calibrate` measures this host (runtime/capacity/host_calibration.py) and writes a ``host`` profile.

Without --events or --rate the paper's loads are used (~560k ev/s normal, 10M ev/s peak).
The human output is one verdict line per chip (`--wide`: every column); `--chart` draws the
capacity figure (eventad/reporting/capacity_plot.py). docs/budget.md explains the model and
every default.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from eventad.commands.cadence import add_cadence_arguments, cadence
from eventad.commands.events_arg import add_sort_events_argument
from eventad.runtime.core.errors import InputError

HELP = "budget a bundle against chip profiles (required vs available TOPS, bandwidth, verdict)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "bundle",
        nargs="?",
        metavar="BUNDLE",
        help="bundle folder with manifest.json (not needed with --list)",
    )
    parser.add_argument("--list", action="store_true", help="list the shipped chip profiles")
    parser.add_argument(
        "--chip",
        default="all",
        help="profile name, a profile .toml path, a comma-separated list, or 'all' (default)",
    )
    src = parser.add_mutually_exclusive_group()
    src.add_argument(
        "--events",
        metavar="FILE",
        help=".npz/.npy events file, or a clip folder (then also its frame times "
        "and objects per frame): rates measured on it",
    )
    src.add_argument("--rate", type=float, metavar="EV_PER_S", help="a fixed event rate")
    add_sort_events_argument(parser)
    parser.add_argument(
        "--peak-rate",
        type=float,
        metavar="EV_PER_S",
        help="with --rate: the peak rate (default: the same as --rate)",
    )
    parser.add_argument(
        "--window-us",
        type=int,
        default=10_000,
        help="window for p50/p99/peak rates with --events (default 10000)",
    )
    parser.add_argument(
        "--fps",
        type=float,
        default=None,
        help="frame rate (default: the clip's with a clip folder, else 20)",
    )
    parser.add_argument(
        "--objects",
        type=int,
        default=None,
        help="tracked objects per frame (default: the clip's mean with a clip folder, else 10)",
    )
    parser.add_argument(
        "--precision",
        choices=("int8", "fp16", "fp32"),
        default="int8",
        help="chip figure to compare against, dense (default int8)",
    )
    parser.add_argument(
        "--engine",
        choices=("auto", "gpu", "total", "dla"),
        default="auto",
        help="engine of the CNN and the head: auto = the GPU figure when published, else the "
        "module total; dla: the DLAs",
    )
    parser.add_argument(
        "--graph-engine",
        choices=("cpu", "gpu"),
        default="cpu",
        help="engine of the graph stage: cpu (default: our numba runtime on the CPU cores; the "
        "profile's cpu figure and cpu_gather_efficiency) or gpu (graph.onnx under TensorRT: the "
        "structure on the CPU cores, the features on the GPU as a roofline; batch mode; "
        "docs/jetson.md)",
    )
    parser.add_argument(
        "--cpu-parallel-fraction",
        type=float,
        metavar="P",
        help="graph stage on the cpu: the share of an update that runs in parallel (Amdahl's p; "
        "default: the profile's cpu_parallel_fraction, else 0.2, measured on the development "
        "host; measure yours with `eventad bench async --json`: "
        "events_per_s_pipelined.5ms.parallel_fraction on a host whose cores are free, or "
        "scaling_model_5ms.stages.parallel_fraction_structural_pipelined, an upper bound)",
    )
    parser.add_argument(
        "--degree",
        type=float,
        metavar="D",
        help="mean edges per node for every layer (default: max_neighbors, or "
        "measured with --measure-graph)",
    )
    parser.add_argument(
        "--mode",
        choices=("async", "batch"),
        default=None,
        help="runtime to budget: async (event-by-event updates; default) or "
        "batch (one graph per frame; default with --measure-graph)",
    )
    add_cadence_arguments(parser)
    meas = parser.add_mutually_exclusive_group()
    meas.add_argument(
        "--measure-graph",
        action="store_true",
        help="with --events: measure degree and nodes per event on the "
        "runtime's batch graphs (up to 16 windows)",
    )
    meas.add_argument(
        "--measure-async",
        action="store_true",
        help="with --events: work per event per layer from the asynchronous "
        "runtime's counters, replaying the stream (--measure-seconds)",
    )
    parser.add_argument(
        "--measure-seconds",
        type=float,
        default=2.0,
        help="with --measure-async: seconds of stream replayed (default 2)",
    )
    parser.add_argument(
        "--verdict-load",
        choices=("p99", "peak"),
        default="p99",
        help="load a 'fits' verdict must survive (default p99)",
    )
    parser.add_argument(
        "--max-utilisation",
        type=float,
        default=1.0,
        help="utilisation limit of the usable peak (default 1.0)",
    )
    parser.add_argument(
        "--lut-traffic",
        choices=("cached", "per-message"),
        default="cached",
        help="LUT rows from on-chip cache (default) or DRAM per message",
    )
    parser.add_argument(
        "--no-power-modes", action="store_true", help="only the module figures, not each power mode"
    )
    parser.add_argument(
        "--chart",
        metavar="FILE.png",
        help="also write the capacity figure (PNG): per chip and power mode each engine's "
        "utilisation at normal, p99 and peak load, the binding engine marked; max events/s per "
        "chip against the stream's rates; the paper's rows apart (docs/budget.md)",
    )
    parser.add_argument(
        "--wide",
        action="store_true",
        help="human output: the full table (TOPS, need@eff, available, utilisation, bandwidth, "
        "binds, max ev/s, latency) instead of one verdict line per chip",
    )
    cal = parser.add_argument_group("calibrate (eventad profile calibrate --out FILE)")
    cal.add_argument("--out", metavar="FILE", help="calibrate: host profile .toml to write")
    cal.add_argument(
        "--bundle",
        dest="cal_bundle",
        metavar="BUNDLE",
        help="calibrate: also time this bundle's cnn.onnx/head.onnx and use its LUT",
    )
    cal.add_argument(
        "--int8-bundle",
        dest="cal_int8_bundle",
        metavar="BUNDLE8",
        help="calibrate: also time this int8 bundle (eventad quantize): QDQ "
        "cnn/head, its int8 LUT, and with --clip its int8 graph stage",
    )
    cal.add_argument(
        "--clip",
        metavar="DIR",
        help="calibrate (with --bundle): time the whole graph stage on one real "
        "window of this clip (its midpoint) and the asynchronous runtime's "
        "updates on the 250 ms before it",
    )
    cal.add_argument(
        "--quick", action="store_true", help="calibrate: small sizes, 2 repeats (a few seconds)"
    )


def _profiles(chip: str) -> list:
    from eventad.runtime.capacity.chip_profiles import load_all_profiles, load_profile

    if chip == "all":
        return load_all_profiles()
    names = [c.strip() for c in chip.split(",") if c.strip()]
    if not names:
        raise InputError("--chip", "", expected="a profile name or 'all'", got=repr(chip))
    return [load_profile(n) for n in names]


def run(args: argparse.Namespace) -> dict[str, Any]:
    from eventad.runtime.capacity.budget import (
        BudgetOptions,
        StreamLoad,
        budget_report,
        measure_event_graph,
    )
    from eventad.runtime.capacity.chip_profiles import load_all_profiles

    if args.list:
        return {"profiles": [p.summary() for p in load_all_profiles()]}
    if args.bundle == "calibrate":
        return run_calibrate(args)
    if args.bundle is None:
        raise InputError("BUNDLE", "a bundle folder is required (or use --list)")
    from eventad.runtime.model.bundle import MANIFEST, load_bundle

    bundle = load_bundle(args.bundle)  # the one opening path: manifest + every file's sha256
    manifest = bundle.manifest
    mpath = bundle.path / MANIFEST
    if args.peak_rate is not None and args.rate is None:
        raise InputError("--peak-rate", "only valid together with --rate")
    if args.chart and Path(args.chart).suffix.lower() != ".png":
        raise InputError("--chart", "", expected="a .png path", got=str(args.chart))
    for flag, on in (
        ("--measure-graph", args.measure_graph),
        ("--measure-async", args.measure_async),
    ):
        if on and args.events is None:
            raise InputError(flag, "only valid together with --events")
    mode = args.mode or ("batch" if args.measure_graph or args.graph_engine == "gpu" else "async")
    if args.measure_async and mode != "async":
        raise InputError(
            "--measure-async",
            "measures the asynchronous runtime",
            expected="--mode async",
            got=f"--mode {mode}",
        )
    micro_batch_ms, head_rate_ms = cadence(args)
    if not args.measure_seconds > 0:
        raise InputError("--measure-seconds", "", expected="> 0", got=args.measure_seconds)
    profiles = _profiles(args.chip)
    stats = graph = async_work = None
    events = frame_times = None
    objects = 10 if args.objects is None else args.objects
    objects_source = "given (--objects)" if args.objects is not None else "default 10"
    fps = 20.0 if args.fps is None else args.fps
    fps_source = "given (--fps)" if args.fps is not None else "default 20"
    if args.events is not None:
        from eventad.runtime.capacity.stream_rates import event_rate_stats, read_stream

        events, frame_times, clip_objects, clip_fps = read_stream(
            args.events, manifest, mpath, sort_events=args.sort_events
        )
        if args.objects is None and clip_objects is not None:
            objects, objects_source = (
                clip_objects,
                f"measured: mean boxes per frame of {args.events}",
            )
        if args.fps is None and clip_fps is not None:
            fps, fps_source = clip_fps, f"the clip's ({args.events})"
        rs = event_rate_stats(events["t"], args.window_us, source=args.events)
        load = StreamLoad.from_stats(rs, str(args.events))
        stats = rs.to_dict()
    elif args.rate is not None:
        load = StreamLoad.fixed(args.rate, args.peak_rate)
    else:
        load = StreamLoad.paper()
    options = BudgetOptions(
        precision=args.precision,
        engine=args.engine,
        graph_engine=args.graph_engine,
        cpu_parallel_fraction=args.cpu_parallel_fraction,
        fps=fps,
        objects=int(round(objects)),
        degree=args.degree,
        verdict_load=args.verdict_load,
        max_utilisation=args.max_utilisation,
        lut_traffic=args.lut_traffic,
        power_modes=not args.no_power_modes,
        mode=mode,
        micro_batch_ms=micro_batch_ms,
        head_rate_ms=head_rate_ms,
    ).check()
    if args.measure_graph:
        graph = measure_event_graph(events, manifest, source=str(args.events))
    if args.measure_async:
        async_work = _measure_async(args, events, frame_times, options)
    if args.graph_engine == "gpu":
        from eventad.runtime.capacity.graph_gpu_cost import feature_cost
        from eventad.runtime.capacity.graph_split import split_budget_report

        cost = feature_cost(
            manifest, options, events=events, bundle=bundle, source=str(args.events)
        )
        report = split_budget_report(
            manifest, load, profiles, options, cost, source=str(mpath), stream=stats
        )
    else:
        report = budget_report(
            manifest,
            load,
            profiles,
            options,
            graph=graph,
            source=str(mpath),
            stream=stats,
            async_work=async_work,
        )
    report["bundle"] = str(args.bundle)
    report["work"]["objects_source"] = objects_source
    report["work"]["fps_source"] = fps_source
    add_verdict_lines(report)
    report["wide"] = bool(args.wide)
    if args.chart:
        from eventad.runtime.core.errors import require_module

        require_module("matplotlib", "report")
        from eventad.reporting.capacity_plot import plot_capacity

        report["chart"] = str(plot_capacity(report, args.chart, source="budget"))
    return report


def add_verdict_lines(report: dict[str, Any]) -> None:
    """Each chip row gets ``verdict_line``: does it fit, and what binds, in one line."""
    from eventad.reporting.capacity import (
        capacity_rows,
        utilisation_limit,
        verdict_level,
        verdict_line,
    )

    lvl, limit = verdict_level(report), utilisation_limit(report)
    for row, cap in zip(report["chips"], capacity_rows(report), strict=True):
        row["verdict_line"] = verdict_line(cap, lvl, limit)


def _measure_async(args: argparse.Namespace, events, frame_times, options):
    """Replay the first --measure-seconds of the stream through the bundle's incremental graph
    branch (runtime/capacity/layer_macs.py). Without a clip, frames are assumed every 1 / fps s."""
    import numpy as np

    from eventad.runtime.capacity.layer_macs import measure_async_work
    from eventad.runtime.model.bundle import load_bundle

    bundle = load_bundle(args.bundle)
    t = events["t"]
    if t.size == 0:
        raise InputError(args.events, "no events", field="t")
    t_end = int(t[0] + args.measure_seconds * 1e6)
    if frame_times is None:
        frame_times = np.arange(int(t[0]), int(t[-1]) + 1, int(round(1e6 / options.fps)))
    frame_times = frame_times[frame_times <= t_end]
    part = events[: np.searchsorted(t, t_end, side="right")]
    return measure_async_work(
        part,
        bundle.graph_network(),
        bundle.config.graph.window_us,
        micro_batch_us=int(round(options.micro_batch_ms * 1000)),
        head_rate_ms=options.head_rate_ms,
        frame_times_us=frame_times,
        t_end=max(t_end, int(part["t"][-1])),
        source=str(args.events),
    )


def run_calibrate(args: argparse.Namespace) -> dict[str, Any]:
    """Measure this host and write a host profile to ``--out`` (validated by loading it)."""
    from eventad.runtime.capacity.chip_profiles import load_profile
    from eventad.runtime.capacity.host_calibration import (
        CalibrateOptions,
        calibrate,
        host_profile_path,
        write_host_profile,
    )

    if not args.out:
        raise InputError("--out", "calibrate needs --out FILE.toml")
    host_profile_path(args.out)
    from eventad.runtime.model.bundle import load_bundle

    bundle = load_bundle(args.cal_bundle) if args.cal_bundle else None
    int8_bundle = load_bundle(args.cal_int8_bundle) if args.cal_int8_bundle else None
    window = None
    extra = []
    opts = CalibrateOptions.quick() if args.quick else CalibrateOptions()
    if args.clip:
        if bundle is None and int8_bundle is None:
            raise InputError("--clip", "only valid together with --bundle or --int8-bundle")
        from eventad.runtime.capacity.host_calibration import clip_window
        from eventad.runtime.io.clip_folders import read_clip

        events = read_clip(args.clip, sort_events=args.sort_events).events
        window = clip_window(events, (bundle or int8_bundle).manifest["graph"]["window_us"])
        if bundle is not None:  # the asynchronous runtime is float only
            from eventad.runtime.capacity.async_calibration import measure_async

            seg = 100_000 if args.quick else 250_000
            extra.append(lambda: measure_async(bundle, events, segment_us=seg))
    meas = calibrate(opts, bundle, window, int8_bundle=int8_bundle, extra=extra)
    path = write_host_profile(args.out, meas)
    prof = load_profile(path)
    return {
        "calibrate": str(path),
        "profile": prof.summary(),
        "measurements": [
            {
                "name": m.name,
                "work": m.work,
                "seconds": m.seconds,
                "rate_per_s": m.rate,
                "detail": m.detail,
            }
            for m in meas
        ],
        "assumptions": {a.key: a.value for a in prof.assumptions},
        "not_measured": _not_measured({m.name for m in meas}),
    }


_HOW_TO_MEASURE = {
    "frame": "the fp32 CNN + head: --bundle B",
    "graph": "the fp32 graph stage on a real window: --bundle B --clip C",
    "async_graph": "the asynchronous runtime's updates: --bundle B --clip C",
    "frame_int8": "the int8 CNN + head: --int8-bundle B8 (written by eventad quantize)",
    "graph_int8": "the int8 graph stage: --int8-bundle B8 --clip C",
}


def _not_measured(done: set[str]) -> list[str]:
    """What this calibration skipped and the options that would measure it."""
    return [f"{k}: {how}" for k, how in _HOW_TO_MEASURE.items() if k not in done]


def _num(v: float | None, digits: int = 3) -> str:
    if v is None:
        return "-"
    return f"{v:.{digits}g}" if abs(v) < 10**digits else f"{v:.0f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    lines = [fmt.format(*header), fmt.format(*("-" * w for w in widths))]
    return [line.rstrip() for line in lines + [fmt.format(*r) for r in rows]]


def _format_list(result: dict[str, Any]) -> str:
    rows = []
    for p in result["profiles"]:
        h = p["headline"]
        rows.append(
            [
                p["name"],
                p["kind"],
                p["status"],
                f"{h['value']:g} {h['unit']} {h['precision']} {h['sparsity']} ({h['engine']})",
                _num(p["bandwidth_gbps"]),
                ", ".join(p["power_modes"]) or "-",
            ]
        )
    return "\n".join(_table(["profile", "kind", "status", "headline", "GB/s", "power modes"], rows))


def _rate(v: float | None) -> str:
    """events/s as 1.66G / 2.95M / 257k."""
    if v is None:
        return "-"
    for div, unit in ((1e9, "G"), (1e6, "M")):
        if v >= div:
            return f"{v / div:.3g}{unit}"
    return f"{v / 1e3:.3g}k"


def _latency(lat: dict[str, Any] | None, lvl: str) -> str:
    """Mean latency at normal / verdict load ('-' when unknown, 'behind' when it falls behind)."""
    if not lat:
        return "-"
    vals = [
        "behind" if lat["mean_ms"][k] is None else f"{lat['mean_ms'][k]:.3g}"
        for k in ("normal", lvl)
    ]
    return " / ".join(vals)


def format_human(result: dict[str, Any]) -> str:
    if "profiles" in result:
        return _format_list(result)
    if "calibrate" in result:
        lines = [f"wrote {result['calibrate']} ({result['profile']['display_name']})"]
        for m in result["measurements"]:
            if m["name"] == "update_overhead":
                value, unit = 1e6 * m["seconds"] / m["work"], "us/update"
            else:
                value = m["rate_per_s"] / 1e9
                unit = (
                    "GB/s"
                    if m["name"] == "bandwidth"
                    else "GOP/s"
                    if m["name"].endswith("int8")
                    else "GFLOP/s"
                )
            lines.append(f"  {m['name']:<15} {value:10.4g} {unit:<9}  {m['detail']}")
        lines += [f"  {k} = {v:.4g}" for k, v in result["assumptions"].items()]
        lines += [f"  not measured: {x}" for x in result.get("not_measured", [])]
        return "\n".join(lines)
    load, work, opts = result["stream"]["load"], result["work"], result["options"]
    lvl = opts["verdict_load"]
    lines = [
        f"stream: normal {_num(load['normal_ev_per_s'])} ev/s, p99 {_num(load['p99_ev_per_s'])}, "
        f"peak {_num(load['peak_ev_per_s'])} ({load['source']})",
        f"work: graph {work['graph_mflops_per_event']:.4g} MFLOPs/event "
        f"({work['vs_paper_mflops_per_event']:.3g}x the paper's 8.732); frames "
        f"{work['frame_gflops_per_s']:.4g} GFLOPs/s at {work['fps']:g} fps, "
        f"{work['objects']} objects; degree {work['degree_source']}",
        f"runtime: {work['mode']}"
        + (
            f", {work['micro_batch_ms']:g} ms micro-batches, {work['updates_per_s']:.4g} updates/s, "
            f"{work['head_ticks_per_s']:.4g} head ticks/s"
            if work["mode"] == "async"
            else ""
        )
        + f"; work from {work['work_source']}",
        f"precision {opts['precision']} dense, engine {opts['engine']} (cnn, head), graph engine "
        f"{opts.get('graph_engine', 'gpu')}; "
        + (
            "need@eff = required / sustained efficiency; avail graph on the cpu = its peak x "
            "Amdahl speedup / cores; "
            if result.get("wide")
            else "utilisation = required at sustained efficiency / available; "
        )
        + f"verdict on the {lvl} load",
        "",
    ]
    if "graph_cost" in result:
        lines[1:2] = _graph_cost_lines(result["graph_cost"])
    lines += _wide_table(result, lvl) if result.get("wide") else _verdict_table(result, lvl)
    from eventad.reporting.capacity import cpu_scaling_lines

    lines += cpu_scaling_lines(result)
    ref = result["paper_reference"]
    lines += [
        "",
        f"paper: {ref['mflops_per_event']} MFLOPs/event x {_num(ref['peak_ev_per_s'])} "
        f"ev/s = {ref['required_tflops']['peak']:.4g} TFLOPs vs {ref['chip']} "
        f"{ref['available_tops']:g} TOPS ({ref['utilisation']['peak']:.1%}, "
        f"{ref['power_w']:g} W)",
    ]
    if not result.get("wide"):
        lines.append("every column: --wide; the capacity figure: --chart FILE.png")
    return "\n".join(lines)


def _graph_cost_lines(cost: dict[str, Any]) -> list[str]:
    """The split's work: graph.onnx vs the numba CSR path per event, and the structure."""
    g, n, st = cost["graph_onnx"], cost["numba_csr"], cost["structure"]
    return [
        f"work: graph features (graph.onnx) {g['macs_per_event']:.4g} MACs, "
        f"{g['bytes_per_event']:.4g} B per event vs numba CSR {n['macs_per_event']:.4g} MACs, "
        f"{n['bytes_per_event']:.4g} B ({cost['ratio']['macs']:.3g}x, {cost['ratio']['bytes']:.3g}x); "
        f"{cost['passes_per_event']:g} passes per event",
        f"structure on the cpu: {cost['structure_macs_equivalent_per_event']:.4g} CSR-equivalent "
        f"MACs per event (ratio {st['structure_ratio']:.3g}, "
        f"{'measured' if st['structure_ratio_measured'] else 'assumed'}); statistics "
        f"{st['source']}",
    ]


def _verdict_table(result: dict[str, Any], lvl: str) -> list[str]:
    """One verdict line per chip row; the paper's own rows (one "total" engine) apart."""
    from eventad.reporting.capacity import PAPER_KIND

    def rows(paper: bool) -> list[list[str]]:
        return [
            [
                c["name"],
                c["power_mode"] or "-",
                _rate((c.get("max_events_per_s") or {}).get("events_per_s")),
                c.get("verdict_line") or c["verdict"],
            ]
            for c in result["chips"]
            if (c.get("kind") == PAPER_KIND) == paper
        ]

    header = ["chip", "mode", "max ev/s", f"does it fit, and what binds (verdict on {lvl})"]
    lines = _table(header, rows(False)) if rows(False) else []
    if rows(True):
        lines += [
            *([""] if lines else []),
            "the paper's own analysis rows (profiles/paper-*.toml: graph, CNN and head on one "
            '"total" engine at the paper\'s table figure):',
            *_table(header, rows(True)),
        ]
    return lines


def _wide_table(result: dict[str, Any], lvl: str) -> list[str]:
    """Every column of every chip row (``--wide``)."""
    rows = []
    for c in result["chips"]:
        req, reqp = c["required_tops"], c["required_peak_tops"]
        util, bw = c["utilisation"], c["bandwidth"]
        rows.append(
            [
                c["name"],
                c["power_mode"] or "-",
                _stages(c),
                f"{_num(req['normal'])} / {_num(req[lvl])}",
                f"{_num(reqp['normal'])} / {_num(reqp[lvl])}",
                _avail(c),
                "-" if util is None else f"{util['normal']:.2f} / {util[lvl]:.2f}",
                "-"
                if bw is None
                else f"{bw['utilisation']['normal']:.2f} / {bw['utilisation'][lvl]:.2f}",
                c.get("binds") or c["bound"] or "-",
                c["verdict"],
                _rate((c.get("max_events_per_s") or {}).get("events_per_s")),
                _latency(c.get("latency"), lvl),
            ]
        )
    return _table(
        [
            "chip",
            "mode",
            "graph / cnn+head",
            f"TOPS normal/{lvl}",
            f"need@eff normal/{lvl}",
            "avail graph / cnn+head",
            f"compute util normal/{lvl}",
            f"bw util normal/{lvl}",
            "binds",
            "verdict",
            "max ev/s",
            f"latency ms normal/{lvl}",
        ],
        rows,
    )


def _stages(c: dict) -> str:
    """'cpu / gpu': the engine each stage is budgeted on (graph / CNN + head)."""
    st = c.get("stages") or {}
    return f"{st.get('graph') or '-'} / {st.get('cnn') or c.get('engine') or '-'}"


def _avail(c: dict) -> str:
    """The available TOPS of the graph's engine and of the CNN/head engine (one when shared)."""
    eng = c.get("engines") or {}
    if "cpu" in eng and len(eng) == 2:
        cpu = eng["cpu"]
        return (
            f"{_num(cpu.get('usable_tops', cpu['available_tops']))} / {_num(c['available_tops'])}"
        )
    return _num(c["available_tops"])
