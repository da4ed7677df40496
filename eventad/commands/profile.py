"""`eventad profile`: will this bundle keep up with this event rate on this chip?

    eventad profile BUNDLE --chip NAME|all [--events FILE | --rate EV_PER_S] [--fps 20]
                    [--objects 10] [--precision int8|fp16|fp32] [--degree D] [--measure-graph]
    eventad profile --list
    eventad profile calibrate --out FILE.toml [--bundle BUNDLE [--clip DIR]] [--quick]

`calibrate` measures this host (runtime/calibrate.py) and writes a ``host`` profile.

Without --events or --rate the paper's loads are used (~560k ev/s normal, 10M ev/s peak).
docs/budget.md explains the model and every default.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from eventad.runtime.errors import InputError

HELP = "budget a bundle against chip profiles (required vs available TOPS, bandwidth, verdict)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", nargs="?", metavar="BUNDLE",
                        help="bundle folder with manifest.json (not needed with --list)")
    parser.add_argument("--list", action="store_true", help="list the shipped chip profiles")
    parser.add_argument("--chip", default="all",
                        help="profile name, a profile .toml path, a comma-separated list, or "
                             "'all' (default)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--events", metavar="FILE", help=".npz/.npy events file: rates measured on it")
    src.add_argument("--rate", type=float, metavar="EV_PER_S", help="a fixed event rate")
    parser.add_argument("--peak-rate", type=float, metavar="EV_PER_S",
                        help="with --rate: the peak rate (default: the same as --rate)")
    parser.add_argument("--window-us", type=int, default=10_000,
                        help="window for p50/p99/peak rates with --events (default 10000)")
    parser.add_argument("--fps", type=float, default=20.0, help="frame rate (default 20)")
    parser.add_argument("--objects", type=int, default=10,
                        help="tracked objects per frame (default 10)")
    parser.add_argument("--precision", choices=("int8", "fp16", "fp32"), default="int8",
                        help="chip figure to compare against, dense (default int8)")
    parser.add_argument("--engine", choices=("auto", "gpu", "total", "dla"), default="auto",
                        help="auto: the GPU figure when published, else the module total")
    parser.add_argument("--degree", type=float, metavar="D",
                        help="mean edges per node for every layer (default: max_neighbors, or "
                             "measured with --measure-graph)")
    parser.add_argument("--measure-graph", action="store_true",
                        help="with --events: measure degree and nodes per event on the "
                             "runtime's batch graphs (up to 16 windows)")
    parser.add_argument("--verdict-load", choices=("p99", "peak"), default="p99",
                        help="load a 'fits' verdict must survive (default p99)")
    parser.add_argument("--max-utilisation", type=float, default=1.0,
                        help="utilisation limit of the usable peak (default 1.0)")
    parser.add_argument("--lut-traffic", choices=("cached", "per-message"), default="cached",
                        help="LUT rows from on-chip cache (default) or DRAM per message")
    parser.add_argument("--no-power-modes", action="store_true",
                        help="only the module figures, not each power mode")
    parser.add_argument("--chart", metavar="FILE.png",
                        help="also write a PNG: required (at sustained efficiency) vs available "
                             "TOPS per chip at normal and p99 load")
    cal = parser.add_argument_group("calibrate (eventad profile calibrate --out FILE)")
    cal.add_argument("--out", metavar="FILE", help="calibrate: host profile .toml to write")
    cal.add_argument("--bundle", dest="cal_bundle", metavar="BUNDLE",
                     help="calibrate: also time this bundle's cnn.onnx/head.onnx and use its LUT")
    cal.add_argument("--clip", metavar="DIR",
                     help="calibrate (with --bundle): time the whole graph stage on one real "
                          "window of this clip (its midpoint)")
    cal.add_argument("--quick", action="store_true",
                     help="calibrate: small sizes, 2 repeats (a few seconds)")


def _load_manifest(path: str | Path) -> dict[str, Any]:
    """Read BUNDLE/manifest.json (to be replaced by the runtime's bundle loader)."""
    folder = Path(path)
    mpath = folder / "manifest.json"
    if not folder.is_dir():
        raise InputError(folder, "not a bundle folder", field="BUNDLE")
    if not mpath.is_file():
        raise InputError(mpath, "no manifest.json in the bundle")
    try:
        data = json.loads(mpath.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(mpath, f"not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(mpath, "", expected="a JSON object", got=type(data).__name__)
    return data


def _profiles(chip: str) -> list:
    from eventad.runtime.profiles import load_all_profiles, load_profile

    if chip == "all":
        return load_all_profiles()
    names = [c.strip() for c in chip.split(",") if c.strip()]
    if not names:
        raise InputError("--chip", "", expected="a profile name or 'all'", got=repr(chip))
    return [load_profile(n) for n in names]


def _sensor(manifest: dict[str, Any], source: Path) -> tuple[int, int]:
    config = manifest.get("config")
    sensor = config.get("sensor") if isinstance(config, dict) else None
    if not isinstance(sensor, dict):
        raise InputError(source, "missing key", field="config.sensor")
    dims = []
    for k in ("width", "height"):
        v = sensor.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise InputError(source, "", field=f"config.sensor.{k}", expected="an integer > 0",
                             got=repr(v))
        dims.append(v)
    return dims[0], dims[1]


def run(args: argparse.Namespace) -> dict[str, Any]:
    from eventad.runtime.budget import (
        BudgetOptions,
        StreamLoad,
        budget_report,
        measure_event_graph,
    )
    from eventad.runtime.profiles import load_all_profiles

    if args.list:
        return {"profiles": [p.summary() for p in load_all_profiles()]}
    if args.bundle == "calibrate":
        return run_calibrate(args)
    if args.bundle is None:
        raise InputError("BUNDLE", "a bundle folder is required (or use --list)")
    manifest = _load_manifest(args.bundle)
    mpath = Path(args.bundle) / "manifest.json"
    if args.peak_rate is not None and args.rate is None:
        raise InputError("--peak-rate", "only valid together with --rate")
    if args.measure_graph and args.events is None:
        raise InputError("--measure-graph", "only valid together with --events")
    options = BudgetOptions(
        precision=args.precision, engine=args.engine, fps=args.fps, objects=args.objects,
        degree=args.degree, verdict_load=args.verdict_load, max_utilisation=args.max_utilisation,
        lut_traffic=args.lut_traffic, power_modes=not args.no_power_modes,
    ).check()
    profiles = _profiles(args.chip)
    stats = graph = None
    if args.events is not None:
        from eventad.runtime.readers.npz import read_npz
        from eventad.runtime.stream_stats import event_rate_stats

        width, height = _sensor(manifest, mpath)
        events = read_npz(args.events, width, height)
        rs = event_rate_stats(events["t"], args.window_us, source=args.events)
        load = StreamLoad.from_stats(rs, str(args.events))
        stats = rs.to_dict()
        if args.measure_graph:
            graph = measure_event_graph(events, manifest, source=str(args.events))
    elif args.rate is not None:
        load = StreamLoad.fixed(args.rate, args.peak_rate)
    else:
        load = StreamLoad.paper()
    report = budget_report(manifest, load, profiles, options, graph=graph, source=str(mpath),
                           stream=stats)
    report["bundle"] = str(args.bundle)
    if args.chart:
        report["chart"] = str(write_chart(report, args.chart))
    return report


def write_chart(report: dict[str, Any], out: str | Path) -> Path:
    """PNG (matplotlib Agg): per chip row with a figure, bars of the required peak-equivalent
    TOPS (required / sustained efficiency) at normal and p99 load and the available TOPS; log y."""
    path = Path(out)
    if path.suffix.lower() != ".png":
        raise InputError("--chart", "", expected="a .png path", got=str(out))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from eventad.runtime.atomic import atomic_path

    rows = [c for c in report["chips"] if c["available_tops"] is not None]
    if not rows:
        raise InputError("--chart", "no chip row has a figure for this precision to chart")
    labels = [c["name"] + (f"\n{c['power_mode']}" if c["power_mode"] else "") for c in rows]
    x = np.arange(len(rows))
    series = [("required, normal", [c["required_peak_tops"]["normal"] for c in rows], "#4c72b0"),
              ("required, p99", [c["required_peak_tops"]["p99"] for c in rows], "#dd8452"),
              ("available", [c["available_tops"] for c in rows], "#55a868")]
    fig, ax = plt.subplots(figsize=(max(8.0, 0.55 * len(rows) + 3), 5.5))
    for k, (name, vals, colour) in enumerate(series):
        ax.bar(x + (k - 1) * 0.27, vals, 0.27, label=name, color=colour)
    ax.set_yscale("log")
    ax.set_xticks(x, labels, rotation=70, ha="right", fontsize=7)
    ax.set_ylabel("TOPS / TFLOPS (1e12 ops/s)")
    load = report["stream"]["load"]
    ax.set_title(f"{report['work'].get('config', '?')}: {report['options']['precision']} dense; "
                 f"load normal {load['normal_ev_per_s']:.3g} ev/s, p99 {load['p99_ev_per_s']:.3g}"
                 " ev/s; required at sustained efficiency", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def run_calibrate(args: argparse.Namespace) -> dict[str, Any]:
    """Measure this host and write a host profile to ``--out`` (validated by loading it)."""
    from eventad.runtime.calibrate import (
        CalibrateOptions,
        calibrate,
        host_profile_path,
        write_host_profile,
    )
    from eventad.runtime.profiles import load_profile

    if not args.out:
        raise InputError("--out", "calibrate needs --out FILE.toml")
    host_profile_path(args.out)
    bundle = None
    if args.cal_bundle:
        from eventad.runtime.bundle import load_bundle

        bundle = load_bundle(args.cal_bundle)
    window = None
    if args.clip:
        if bundle is None:
            raise InputError("--clip", "only valid together with --bundle")
        from eventad.runtime.calibrate import clip_window
        from eventad.runtime.clip import read_clip

        window = clip_window(read_clip(args.clip).events, bundle.manifest["graph"]["window_us"])
    opts = CalibrateOptions.quick() if args.quick else CalibrateOptions()
    meas = calibrate(opts, bundle, window)
    path = write_host_profile(args.out, meas)
    prof = load_profile(path)
    return {
        "calibrate": str(path), "profile": prof.summary(),
        "measurements": [{"name": m.name, "work": m.work, "seconds": m.seconds,
                          "rate_per_s": m.rate, "detail": m.detail} for m in meas],
        "assumptions": {a.name: a.value for a in prof.assumptions},
    }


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
        rows.append([p["name"], p["kind"], p["status"],
                     f"{h['value']:g} {h['unit']} {h['precision']} {h['sparsity']} ({h['engine']})",
                     _num(p["bandwidth_gbps"]), ", ".join(p["power_modes"]) or "-"])
    return "\n".join(_table(["profile", "kind", "status", "headline", "GB/s", "power modes"],
                            rows))


def format_human(result: dict[str, Any]) -> str:
    if "profiles" in result:
        return _format_list(result)
    if "calibrate" in result:
        lines = [f"wrote {result['calibrate']} ({result['profile']['display_name']})"]
        for m in result["measurements"]:
            unit = "GB/s" if m["name"] == "bandwidth" else "GFLOP/s"
            lines.append(f"  {m['name']:<10} {m['rate_per_s'] / 1e9:10.4g} {unit}  {m['detail']}")
        lines += [f"  {k} = {v:.4g}" for k, v in result["assumptions"].items()]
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
        f"precision {opts['precision']} dense, engine {opts['engine']}; need@eff = required / "
        f"sustained efficiency; verdict on the {lvl} load",
        "",
    ]
    rows = []
    for c in result["chips"]:
        req, reqp = c["required_tops"], c["required_peak_tops"]
        util, bw = c["utilisation"], c["bandwidth"]
        rows.append([
            c["name"], c["power_mode"] or "-", c["engine"] or "-",
            f"{_num(req['normal'])} / {_num(req[lvl])}",
            f"{_num(reqp['normal'])} / {_num(reqp[lvl])}",
            _num(c["available_tops"]),
            "-" if util is None else f"{util['normal']:.2f} / {util[lvl]:.2f}",
            "-" if bw is None else f"{bw['utilisation']['normal']:.2f} / "
                                   f"{bw['utilisation'][lvl]:.2f}",
            c["bound"] or "-", c["verdict"],
        ])
    lines += _table(["chip", "mode", "engine", f"TOPS normal/{lvl}", f"need@eff normal/{lvl}",
                     "avail", f"compute util normal/{lvl}", f"bw util normal/{lvl}", "bound",
                     "verdict"],
                    rows)
    ref = result["paper_reference"]
    lines += ["", f"paper: {ref['mflops_per_event']} MFLOPs/event x {_num(ref['peak_ev_per_s'])} "
              f"ev/s = {ref['required_tflops']['peak']:.4g} TFLOPs vs {ref['chip']} "
              f"{ref['available_tops']:g} TOPS ({ref['utilisation']['peak']:.1%}, "
              f"{ref['power_w']:g} W)"]
    return "\n".join(lines)
