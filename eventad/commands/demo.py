"""`eventad demo`: the main job end to end on an embedded default.

simulate a rush-out clip -> export the tiny model to a bundle -> run the bundle on CPU ->
capacity for the chip profiles -> OUT/report.html (scores over time, capacity figure, latency
per stage, parity; eventad/reporting/demo_report.py). Each step is the same code path as its
own subcommand.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HELP = (
    "simulate a rush-out clip, export a bundle, run it, budget it on the chip profiles and "
    "write OUT/report.html"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo-out", help="output folder (default ./demo-out)")
    p.add_argument("--config", default="tiny", help="model config (default tiny)")
    p.add_argument(
        "--checkpoint",
        help="checkpoint to export (default for tiny: the committed "
        "checkpoints/tiny.pt, trained by `eventad train`; else seeded random init)",
    )
    p.add_argument("--random-init", action="store_true", help="export a seeded random init instead")
    p.add_argument("--seed", type=int, default=0, help="scenario and init seed (default 0)")
    p.add_argument(
        "--frames", type=int, default=60, help="clip length in frames (default 60 = 3 s)"
    )


def default_checkpoint(config: str) -> Path | None:
    """The committed trained checkpoint of a built-in config, when this is a source checkout."""
    import eventad

    path = Path(eventad.__file__).resolve().parent.parent / "checkpoints" / f"{config}.pt"
    return path if path.is_file() else None


def run(args: argparse.Namespace) -> dict:
    from eventad.commands.invoke import invoke

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    quiet = args.json or args.quiet
    say = (lambda s: None) if quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    steps = {}
    t0 = time.perf_counter()

    say(f"[1/5] simulating a rush-out clip ({args.frames} frames) -> {out / 'clip'}")
    steps["simulate"] = invoke(
        [
            "simulate",
            "--scenario",
            "rush-out",
            "--seed",
            str(args.seed),
            "--frames",
            str(args.frames),
            "--out",
            str(out / "clip"),
            "--force",
        ],
        args.quiet,
    )
    say(f"[2/5] exporting config '{args.config}' -> {out / 'bundle'}")
    ckpt = args.checkpoint or (None if args.random_init else default_checkpoint(args.config))
    src = [str(ckpt)] if ckpt else ["--random-init", "--seed", str(args.seed)]
    say(f"      model: {ckpt or f'seeded random init (seed {args.seed})'}")
    steps["export"] = invoke(
        ["export", *src, "--config", args.config, "--out", str(out / "bundle"), "--force"],
        args.quiet,
    )
    say("[3/5] running the bundle over the clip (onnxruntime + numpy LUT graph layers)")
    steps["run"] = invoke(
        [
            "run",
            str(out / "bundle"),
            str(out / "clip"),
            "--out",
            str(out / "scores.jsonl"),
            "--latency-out",
            str(out / "latency.json"),
        ],
        args.quiet,
    )
    say("[4/5] capacity on the chip profiles (work from the async runtime's counters, 0.5 s)")
    steps["profile"] = invoke(
        [
            "profile",
            str(out / "bundle"),
            "--chip",
            "all",
            "--events",
            str(out / "clip"),
            "--measure-async",
            "--measure-seconds",
            "0.5",
        ],
        args.quiet,
    )
    say(
        "      AGX Orin, batch runtime: graph stage on the CPU, or split with graph.onnx on the GPU"
    )
    agx = "jetson-agx-orin-64gb,jetson-agx-orin-32gb"
    base = ["profile", str(out / "bundle"), "--chip", agx, "--events", str(out / "clip")]
    steps["profile_engines"] = {
        "cpu": invoke([*base, "--measure-graph"], args.quiet),
        "gpu": invoke([*base, "--graph-engine", "gpu"], args.quiet),
    }
    say(f"[5/5] writing the report -> {out / 'report.html'}")
    steps["report"] = _report(out, steps["profile"], steps["profile_engines"])
    return {"out": str(out), "wall_s": round(time.perf_counter() - t0, 2), **steps}


def _report(out: Path, profile: dict, engines: dict | None = None) -> dict:
    from eventad.runtime.core.errors import require_module

    require_module("matplotlib", "report")
    from eventad.reporting.demo_report import DemoInputs, write_demo_report
    from eventad.runtime.eval.metrics import EvalOptions

    return write_demo_report(
        DemoInputs(
            out=out,
            clip=out / "clip",
            scores=out / "scores.jsonl",
            latency=out / "latency.json",
            bundle=out / "bundle",
            profile=profile,
            engine_profiles=engines,
            threshold=EvalOptions().mtta_threshold,
        )
    )


def format_human(r: dict) -> str:
    from eventad.commands import export as export_cmd
    from eventad.commands import profile as profile_cmd
    from eventad.commands import run as run_cmd

    sim = r["simulate"]
    gt = sim.get("ground_truth", {})
    lines = [
        f"== clip: {sim.get('path', '')}  ({sim.get('n_events', 0)} events, "
        f"{sim.get('event_rate_mev_s', 0):.2f} M ev/s, "
        f"risky track {gt.get('risky_track_ids')}, anomaly from "
        f"{gt.get('anomaly_start_us', 0) / 1e6:.2f} s)",
        "",
        "== export",
        export_cmd.format_human(r["export"]),
        "",
        "== run",
        run_cmd.format_human(r["run"]),
        "",
    ]
    lines += ["== scores (risky track marked *)", _score_table(r), ""]
    lines += [
        "== capacity",
        profile_cmd.format_human(r["profile"]),
        "",
        *_engine_lines(r.get("profile_engines") or {}),
        f"demo finished in {r['wall_s']:.1f} s; outputs in {r['out']}/",
        f"open {r['report']['report_html']}",
    ]
    return "\n".join(lines)


def _engine_lines(engines: dict) -> list[str]:
    """AGX Orin rows with the graph on the CPU and split onto the GPU (batch runtime)."""
    if not engines:
        return []
    lines = ["== AGX Orin: graph engine cpu vs gpu (batch runtime)"]
    for key, rep in engines.items():
        for c in rep.get("chips", []):
            rate = (c.get("max_events_per_s") or {}).get("events_per_s")
            mode = c.get("power_mode") or "-"
            lines.append(
                f"  {key}  {c['name']} {mode}: {rate or 0:.3g} ev/s max; {c.get('verdict_line')}"
            )
    return [*lines, ""]


def _score_table(r: dict) -> str:
    import json

    path = r["run"].get("scores")
    risky = set(r["simulate"].get("ground_truth", {}).get("risky_track_ids", []))
    by_frame: dict[int, list] = {}
    with open(path) as fh:
        for line in fh:
            row = json.loads(line)
            by_frame.setdefault(row["frame"], []).append(row)
    lines = []
    frames = sorted(by_frame)
    for f in frames[:: max(1, len(frames) // 12)]:
        rows = by_frame[f]
        cells = " ".join(
            f"{'*' if row['track_id'] in risky else ' '}{row['track_id']}:{row['score']:.3f}"
            for row in rows
        )
        lines.append(f"t={rows[0]['t_us'] / 1e6:5.2f}s  {cells}")
    return "\n".join(lines) if lines else "(no tracked objects)"
