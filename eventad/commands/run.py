"""`eventad run`: a bundle over a clip (or an events file) on CPU -> scores JSONL + summary."""

from __future__ import annotations

import argparse
import sys

from eventad.commands.cadence import add_cadence_arguments, cadence
from eventad.commands.events_arg import add_sort_events_argument
from eventad.commands.graph_engine_arg import add_graph_engine_argument
from eventad.commands.providers import add_providers_argument, apply_providers
from eventad.commands.scoring import add_scoring_arguments
from eventad.commands.threads_arg import add_threads_argument, apply_threads

HELP = "run a bundle over a simulated clip or an events file; write per-object scores (JSONL)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", help="bundle folder written by `eventad export`")
    p.add_argument("input", help="a clip folder (eventad simulate) or an events .npz/.npy file")
    p.add_argument("--frames", help="with an events file: image folder with timestamps.txt (us)")
    p.add_argument("--boxes", help="with an events file: DSEC-layout tracks.npy")
    p.add_argument(
        "--fps", type=float, default=20.0, help="window rate without frames (default 20)"
    )
    p.add_argument("--out", help="scores JSONL path (default: none)")
    p.add_argument(
        "--latency-out",
        metavar="FILE.json",
        help="also write every latency sample (ms) as JSON, the run folder's latency.json "
        "layout: per frame and stage (batch), or per update (async; stage 'update')",
    )
    add_sort_events_argument(p)
    add_threads_argument(p)
    add_providers_argument(p)
    add_graph_engine_argument(p)
    add_scoring_arguments(
        p,
        "the rows' score: prob = softmax(logits)[1] (default, for alerts); logit = the raw "
        "anomaly logit logits[1], what EventAD's published evaluation uses. Rows carry both "
        "(prob, logits) either way (docs/metrics.md)",
    )
    a = p.add_argument_group("asynchronous mode (docs/async.md)")
    a.add_argument(
        "--mode",
        choices=("batch", "async"),
        default="batch",
        help="batch: one graph per frame (default); async: event-by-event updates",
    )
    add_cadence_arguments(a)
    a.add_argument(
        "--micro-batch-events",
        type=int,
        default=0,
        help="async: also cap events per graph update (0 = by duration only)",
    )
    a.add_argument(
        "--max-speed",
        action="store_true",
        help="async: process as fast as possible instead of at the events' timestamps",
    )
    a.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="async: stream seconds per wall second when paced (default 1)",
    )
    a.add_argument(
        "--overload",
        choices=("drop-oldest", "subsample", "block"),
        default="drop-oldest",
        help="async: policy when processing falls behind",
    )
    a.add_argument(
        "--max-lag-ms",
        type=float,
        default=50.0,
        help="async: lag that triggers the overload policy (default 50)",
    )
    a.add_argument(
        "--queue-events",
        type=int,
        default=200_000,
        help="async: bounded input queue, events (default 200000)",
    )
    a.add_argument(
        "--frame-policy",
        choices=("insertion", "refresh"),
        default="insertion",
        help="async: image features sampled at insertion (default) or refreshed at every frame",
    )


def run(args: argparse.Namespace) -> dict:
    from eventad.runtime.io.run_inputs import open_run_input
    from eventad.runtime.loops.batch import OnnxBackend, run_clip
    from eventad.runtime.model.bundle import load_bundle

    providers = apply_providers(args)  # first: a missing provider is exit 2 before any work
    bundle = load_bundle(args.bundle)
    cfg = bundle.config
    clip = open_run_input(
        args.input,
        width=cfg.sensor.width,
        height=cfg.sensor.height,
        frames=args.frames,
        boxes=args.boxes,
        fps=args.fps,
        sort_events=args.sort_events,
    )
    if args.mode == "async" and args.graph_engine != "numba":
        from eventad.runtime.core.errors import InputError

        raise InputError(
            "--graph-engine",
            "the asynchronous runtime updates the graph incrementally on the CPU",
            expected="numba with --mode async",
            got=args.graph_engine,
        )
    backend = OnnxBackend(bundle, threads=apply_threads(args), graph_engine=args.graph_engine)

    def progress(i: int, n: int) -> None:
        if not (args.json or args.quiet):
            print(f"\rframe {i}/{n}", end="" if i < n else "\n", file=sys.stderr)

    if args.published_eval and args.mode == "async":
        from eventad.runtime.core.errors import InputError

        raise InputError(
            "--published-eval", "reproduces the batch test script", expected="--mode batch"
        )
    if args.mode == "async":
        return {**_run_async(args, bundle, cfg, clip, backend), "providers": providers}
    result = run_clip(
        clip,
        backend,
        cfg,
        progress=progress,
        score=args.score,
        published_eval=args.published_eval,
    )
    if args.out:
        result.write_jsonl(args.out)
    if args.latency_out:
        write_latency(args.latency_out, "frame", result.latency_ms)
    summary = result.summary()
    summary.update(
        bundle=str(args.bundle),
        config=cfg.name,
        graph_engine=args.graph_engine,
        scores=args.out,
        latency=args.latency_out,
        score=args.score,
        max_score=max((r["score"] for r in result.rows), default=None),
        providers=providers,
    )
    return summary


def write_latency(path: str, per: str, stages: dict[str, list[float]]) -> None:
    """``{"unit": "ms", "per": per, "stages": {stage: [ms, ...]}}``, written atomically."""
    import json

    from eventad.runtime.core.atomic import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({"unit": "ms", "per": per, "stages": stages}) + "\n")


def _run_async(args: argparse.Namespace, bundle, cfg, clip, backend) -> dict:
    import json

    from eventad.runtime.core.atomic import atomic_path
    from eventad.runtime.loops.realtime import RealtimeOptions, run_clip_async

    micro_batch_ms, head_rate_ms = cadence(args)
    opts = RealtimeOptions(
        micro_batch_us=max(1, int(round(micro_batch_ms * 1000))),
        micro_batch_events=args.micro_batch_events,
        head_rate_ms=head_rate_ms,
        max_speed=args.max_speed,
        speed=args.speed,
        queue_events=args.queue_events,
        max_lag_ms=args.max_lag_ms,
        overload=args.overload,
    )
    res = run_clip_async(clip, backend, cfg, opts, frame_policy=args.frame_policy, score=args.score)
    if args.out:
        with atomic_path(args.out) as tmp, open(tmp, "w") as fh:
            for row in res.rows:
                fh.write(json.dumps(row) + "\n")
    if args.latency_out:
        write_latency(
            args.latency_out, "update", {"update": [u["latency_ms"] for u in res.updates]}
        )
    summary = res.summary()
    summary.update(
        mode="async",
        bundle=str(args.bundle),
        config=cfg.name,
        scores=args.out,
        latency=args.latency_out,
        score=args.score,
        max_score=max((r["score"] for r in res.rows), default=None),
        micro_batch_ms=args.micro_batch_ms,
        head_rate_ms=args.head_rate_ms,
        overload=args.overload,
        max_speed=args.max_speed,
        frame_policy=args.frame_policy,
    )
    return summary


def _format_async(s: dict) -> str:
    lines = [
        f"async: {s['events_processed']} of {s['events_in']} events processed "
        f"({s['events_dropped']} dropped: {s['dropped']}) in {s['wall_s']:.2f} s, "
        f"{s['events_per_s'] / 1e3:.1f} k events/s",
        f"{s['frames']} frames ({s['frames_skipped']} skipped), {s['head_evaluations']} head "
        f"evaluations ({s['head_inter']} between frames), {s['objects']} object scores",
        f"update latency p50 {s['update_latency_ms']['p50']:.2f} ms p99 "
        f"{s['update_latency_ms']['p99']:.2f} ms; lag p99 {s['lag_ms']['p99']:.1f} ms max "
        f"{s['lag_ms']['max']:.1f} ms; {s['macs_per_event']:.0f} MACs/event; state peak "
        f"{s['peak_state_mb']:.1f} MB",
    ]
    if s.get("scores"):
        lines.append(f"scores: {s['scores']}")
    return "\n".join(lines)


def format_human(s: dict) -> str:
    if s.get("mode") == "async":
        return _format_async(s)
    lines = [
        f"{s['frames']} frames, {s['objects']} object scores, {s['events']} events in "
        f"{s['wall_s']:.2f} s: {s['frames_per_s']:.1f} frames/s, "
        f"{s['events_per_s'] / 1e3:.1f} k events/s"
    ]
    lines.append(f"{'stage':12s} {'p50 ms':>9s} {'p99 ms':>9s}")
    for stage, v in s["latency_ms"].items():
        lines.append(f"{stage:12s} {v['p50']:9.2f} {v['p99']:9.2f}")
    if s.get("scores"):
        lines.append(f"scores: {s['scores']}")
    return "\n".join(lines)
