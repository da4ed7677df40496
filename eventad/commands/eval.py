"""`eventad eval`: run a bundle over every clip of a dataset split; the paper's table.

    eventad eval BUNDLE --data DIR [--split test] [--out RUN_DIR] [--threads N]
                 [--providers tensorrt,cuda,cpu] [--score prob|logit]
                 [--engine serial|ray] [--workers N] [--address ADDR] --json

Prints AUC, AP, AUC-Frame, mTTA, FPS and mResponse (keys auc, ap, auc_frame, mtta_s, fps,
mresponse_s) for fp32 and int8 bundles alike; --out writes the run folder that `eventad
report` reads (docs/report.md). Definitions: docs/metrics.md.

``--engine ray`` runs one Ray task per clip on a pool of ``--workers`` actors (a local Ray
runtime, or the cluster at ``--address``); the metrics are those of the serial run (docs/
scale.md). A clip that fails (after ``--retries``) is listed in ``clips_failed`` and left out
of the metrics (``clips_covered`` names the clips they cover); the command then exits 1.
``--data`` is our dataset folder, or a DoTA / ROL folder read in place (docs/scale.md).
"""

from __future__ import annotations

import argparse

from eventad.commands.events_arg import add_sort_events_argument
from eventad.commands.graph_engine_arg import add_graph_engine_argument
from eventad.commands.providers import add_providers_argument, apply_providers
from eventad.commands.scoring import add_scoring_arguments
from eventad.commands.threads_arg import add_threads_argument, apply_threads

HELP = "evaluate a bundle on a dataset split: AUC, AP, AUC-Frame, mTTA, FPS, mResponse"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", metavar="BUNDLE", help="bundle folder (eventad export / quantize)")
    p.add_argument(
        "--data",
        required=True,
        help="dataset folder: eventad simulate --dataset, or a DoTA / ROL folder",
    )
    p.add_argument("--split", default="test", help="split to evaluate (default test)")
    p.add_argument(
        "--out",
        metavar="RUN_DIR",
        help="write the run folder: summary.json, clips.json, scores.jsonl, latency.json",
    )
    p.add_argument("--force", action="store_true", help="replace an existing RUN_DIR")
    add_sort_events_argument(p)
    add_threads_argument(p)
    add_providers_argument(p)
    add_graph_engine_argument(p)
    add_scoring_arguments(
        p,
        "object score: prob = softmax(logits)[1] (default); logit = the raw anomaly logit "
        "logits[1], as EventAD's published evaluation (utils/test.py); thresholds such as "
        "mTTA's 0.5 then apply to the logit (docs/metrics.md)",
    )
    p.add_argument(
        "--frame-style",
        choices=("rol", "dota"),
        default="rol",
        help="AUC-Frame style (default rol)",
    )
    add_engine_arguments(p)


def add_engine_arguments(p: argparse.ArgumentParser) -> None:
    """--engine, --workers, --address, --retries (shared by eval and quantize)."""
    p.add_argument(
        "--engine",
        choices=("serial", "ray"),
        default="serial",
        help="where clips run: serial (this process, default) or ray (one task per clip on a "
        "Ray pool; pip install .[scale])",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="Ray workers (default: all CPUs of the local machine or the cluster)",
    )
    p.add_argument(
        "--address",
        default=None,
        help="join a Ray cluster: Ray's address (auto, HOST:6379, ray://HOST:10001); "
        "default: start a local Ray runtime",
    )
    p.add_argument(
        "--retries",
        type=int,
        default=1,
        help="extra attempts of a clip that fails before it is reported (default 1)",
    )


def engine_options(args: argparse.Namespace):
    """The EngineOptions of ``args`` (InputError for a bad combination)."""
    from eventad.runtime.eval.worker_pool import EngineOptions

    return EngineOptions(
        engine=args.engine, workers=args.workers, address=args.address, retries=args.retries
    )


def run(args: argparse.Namespace) -> dict:
    from pathlib import Path

    from eventad.runtime.core.errors import InputError
    from eventad.runtime.eval.evaluate import (
        EvaluateOptions,
        evaluate_bundle,
        summary_of,
        write_run,
    )
    from eventad.runtime.eval.metrics import EvalOptions

    ort_threads = apply_threads(args)  # graph kernels: set here; onnxruntime: per session
    providers = apply_providers(args)  # the default of every session evaluate_bundle makes
    if args.out and Path(args.out).exists() and not args.force:
        raise InputError(args.out, "already exists (use --force to replace it)")
    engine = engine_options(args)
    options = EvaluateOptions(
        metrics=EvalOptions(frame_style=args.frame_style),
        threads=ort_threads,
        score=args.score,
        published_eval=args.published_eval,
        sort_events=args.sort_events,
        graph_engine=args.graph_engine,
    )

    from eventad.runtime.core.progress import from_args

    prog = from_args(args)  # a bar on stderr in every output mode; off with --quiet
    with prog.stage("evaluate"):
        result = evaluate_bundle(
            args.bundle,
            args.data,
            args.split,
            options,
            progress=prog.callback("eval", "clip"),
            engine=engine,
            providers=args.providers if args.engine == "ray" else None,
        )
    if args.out:
        with prog.stage("write"):
            write_run(result, args.out, overwrite=args.force)
    out = summary_of(result)
    out["run_dir"] = args.out
    out["elapsed_s"] = dict(prog.elapsed)
    out["providers"] = providers
    if out["clips_failed"]:
        out["exit_code"] = 1  # a partial result: printed, but not a success
        for f in out["clips_failed"]:
            prog.write(f"eval: clip {f['clip']} failed: {f['error']}")
    return out


def _fmt(v, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def format_human(r: dict) -> str:
    c = r["counts"]
    lines = [
        f"bundle {r['bundle']['path']} ({r['bundle']['config']}, "
        f"{r['bundle']['precision']}) on {r['dataset']} [{r['split']}]: {c['n_clips']} clips "
        f"({c['n_positive_clips']} with an anomaly), {c['n_frames']} frames, "
        f"{c['n_objects']} objects ({c['n_positive_objects']} risky); score {r.get('score')}",
        f"{'AUC':>7s} {'AP':>7s} {'AUC-Frame':>10s} {'mTTA (s)':>9s} {'FPS':>8s} "
        f"{'mResponse (s)':>14s}",
        f"{_fmt(r['auc']):>7s} {_fmt(r['ap']):>7s} {_fmt(r['auc_frame']):>10s} "
        f"{_fmt(r['mtta_s'], 2):>9s} {_fmt(r['fps'], 2):>8s} {_fmt(r['mresponse_s']):>14s}",
        f"events/s {r['events_per_s']:.0f}; latency per frame p50 "
        f"{r['latency_ms'].get('total', {}).get('p50', float('nan')):.1f} ms",
    ]
    lines.append(
        f"engine {r.get('engine')} ({r.get('workers')} worker(s)), wall {r.get('wall_s')} s"
    )
    if r.get("clips_failed"):
        lines.append(
            f"{len(r['clips_failed'])} clip(s) FAILED and left out of the metrics: "
            + ", ".join(f"{f['clip']} ({f['error']})" for f in r["clips_failed"])
        )
    if r.get("run_dir"):
        lines.append(f"run folder: {r['run_dir']} (eventad report {r['run_dir']} --out DIR)")
    return "\n".join(lines)
