"""The batch loop with and without the pipelined CNN: frames/s, stage latencies, identical rows.

    .venv/bin/python bench/bench_pipeline.py [--bundle DIR --clip DIR] [--config paper]
        [--repeats 2] [--mode batch|async] [--out bench/results/pipeline[-async].json]

``--mode async``: the asynchronous loop (`run_clip_async`, max speed, 5 ms micro-batches, head
ticks every 5 ms) with ``overlap_frames`` off and on (the CNN beside the graph updates,
runtime/loops/realtime.py), alternating the same way: the JSON holds the wall seconds and events/s of
every pass, whether every row was identical, and the p50 update latency and CNN wait.

Without ``--bundle``/``--clip``: a random-init bundle of ``--config`` and a rush-out clip at its
sensor size, made in a temporary folder (the bench async helpers).

``run_clip(..., pipeline=False)`` and ``pipeline=True`` alternate ``--repeats`` times in one
process on the same backend (after one warm-up pass); the JSON holds frames/s of every pass,
whether the rows were identical, and the p50 stage latencies of the last pipelined pass
(``period``: wall time between consecutive frames' results; runtime/loops/batch.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from eventad.runtime.core.atomic import atomic_path
from eventad.runtime.io.clip_folders import read_clip
from eventad.runtime.loops.batch import OnnxBackend, run_clip
from eventad.runtime.model.bundle import load_bundle


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bundle")
    p.add_argument("--clip")
    p.add_argument("--config", default="paper")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--mode", choices=("batch", "async"), default="batch")
    p.add_argument("--out")
    args = p.parse_args(argv)
    name = "pipeline.json" if args.mode == "batch" else "pipeline-async.json"
    args.out = args.out or str(Path(__file__).parent / "results" / name)
    with tempfile.TemporaryDirectory(prefix="eventad-bench-") as tmp:
        return measure(args, Path(tmp))


def measure(args: argparse.Namespace, tmp: Path) -> int:
    """The alternating passes; writes ``args.out``."""
    if not args.bundle:
        from eventad.benchmarks.fixtures import random_init_bundle

        args.bundle = str(random_init_bundle(args.config, tmp))
    b = load_bundle(args.bundle)
    if not args.clip:
        from eventad.benchmarks.fixtures import simulated_clip

        cfg = b.config
        args.clip = str(
            simulated_clip(tmp / "clip", width=cfg.sensor.width, height=cfg.sensor.height)
        )
    clip = read_clip(args.clip)
    backend = OnnxBackend(b)
    if args.mode == "async":
        return measure_async(args, b, clip, backend)
    run_clip(clip, backend, b.config, pipeline=False)  # warm-up (compile, session start)
    fps: dict[str, list[float]] = {"serial": [], "pipelined": []}
    rows, lat = {}, {}
    for _ in range(args.repeats):
        for name, flag in (("serial", False), ("pipelined", True)):
            r = run_clip(clip, backend, b.config, pipeline=flag)
            fps[name].append(len(r.frames) / r.wall_s)
            rows[name] = r.rows
            lat[name] = {k: v["p50"] for k, v in r.summary()["latency_ms"].items()}
    result = {
        "bundle": str(args.bundle),
        "clip": str(args.clip),
        "frames": len(clip.frame_times_us),
        "frames_per_s": fps,
        "ratio": [q / s for s, q in zip(fps["serial"], fps["pipelined"])],
        "identical": rows["serial"] == rows["pipelined"],
        "latency_p50_ms": lat,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:
        Path(tmp).write_text(json.dumps(result, indent=1) + "\n")
    print(f"{'pass':10s} " + " ".join(f"{k:>8s}" for k in ("serial", "piped", "ratio")))
    for i, r in enumerate(result["ratio"]):
        print(f"{i:<10d} {fps['serial'][i]:8.2f} {fps['pipelined'][i]:8.2f} {r:8.2f}")
    print(f"identical rows: {result['identical']}; p50 ms (pipelined): {lat['pipelined']}")
    print(f"wrote {args.out}")
    return 0


def measure_async(args: argparse.Namespace, b, clip, backend) -> int:
    """``overlap_frames`` off and on, alternating; writes ``args.out``."""
    import numpy as np

    from eventad.runtime.loops.realtime import RealtimeOptions, run_clip_async

    def once(overlap: bool):
        return run_clip_async(clip, backend, b.config, RealtimeOptions(overlap_frames=overlap))

    once(False)  # warm-up (compile, session start)
    walls: dict[str, list[float]] = {"serial": [], "overlap": []}
    rows, lat = {}, {}
    for _ in range(args.repeats):
        for name, flag in (("serial", False), ("overlap", True)):
            r = once(flag)
            walls[name].append(r.wall_s)
            rows[name] = r.rows
            lat[name] = {
                k: float(np.median([u[k] for u in r.updates if k in u] or [0.0]))
                for k in ("latency_ms", "frame_wait_ms")
            }
    n_events = int(clip.events.size)
    result = {
        "bundle": str(args.bundle),
        "clip": str(args.clip),
        "mode": "async",
        "events": n_events,
        "frames": len(clip.frame_times_us),
        "wall_s": walls,
        "events_per_s": {k: [n_events / w for w in v] for k, v in walls.items()},
        "ratio": [s / o for s, o in zip(walls["serial"], walls["overlap"])],
        "identical": rows["serial"] == rows["overlap"],
        "update_p50_ms": lat,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:
        Path(tmp).write_text(json.dumps(result, indent=1) + "\n")
    print(f"{'pass':10s} " + " ".join(f"{k:>9s}" for k in ("serial_s", "overlap_s", "ratio")))
    for i, r in enumerate(result["ratio"]):
        print(f"{i:<10d} {walls['serial'][i]:9.2f} {walls['overlap'][i]:9.2f} {r:9.2f}")
    print(f"identical rows: {result['identical']}; p50 ms: {lat}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
