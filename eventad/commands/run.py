"""`eventad run`: a bundle over a clip (or an events file) on CPU -> scores JSONL + summary."""

from __future__ import annotations

import argparse
import sys

HELP = "run a bundle over a simulated clip or an events file; write per-object scores (JSONL)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", help="bundle folder written by `eventad export`")
    p.add_argument("input", help="a clip folder (eventad simulate) or an events .npz/.npy file")
    p.add_argument("--frames", help="with an events file: image folder with timestamps.txt (us)")
    p.add_argument("--boxes", help="with an events file: DSEC-layout tracks.npy")
    p.add_argument("--fps", type=float, default=20.0, help="window rate without frames (default 20)")
    p.add_argument("--out", help="scores JSONL path (default: none)")
    p.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0 = default)")


def run(args: argparse.Namespace) -> dict:
    from eventad.runtime.bundle import load_bundle
    from eventad.runtime.pipeline import OnnxBackend, run_clip
    from eventad.runtime.sources import open_run_input

    bundle = load_bundle(args.bundle)
    cfg = bundle.config
    clip = open_run_input(args.input, width=cfg.sensor.width, height=cfg.sensor.height,
                          frames=args.frames, boxes=args.boxes, fps=args.fps)
    backend = OnnxBackend(bundle, threads=args.threads or None)

    def progress(i: int, n: int) -> None:
        if not args.json:
            print(f"\rframe {i}/{n}", end="" if i < n else "\n", file=sys.stderr)

    result = run_clip(clip, backend, cfg, progress=progress)
    if args.out:
        result.write_jsonl(args.out)
    summary = result.summary()
    summary.update(bundle=str(args.bundle), config=cfg.name, scores=args.out,
                   max_score=max((r["score"] for r in result.rows), default=None))
    return summary


def format_human(s: dict) -> str:
    lines = [f"{s['frames']} frames, {s['objects']} object scores, {s['events']} events in "
             f"{s['wall_s']:.2f} s: {s['frames_per_s']:.1f} frames/s, "
             f"{s['events_per_s'] / 1e3:.1f} k events/s"]
    lines.append(f"{'stage':12s} {'p50 ms':>9s} {'p99 ms':>9s}")
    for stage, v in s["latency_ms"].items():
        lines.append(f"{stage:12s} {v['p50']:9.2f} {v['p99']:9.2f}")
    if s.get("scores"):
        lines.append(f"scores: {s['scores']}")
    return "\n".join(lines)
