"""The batch loop with and without the pipelined CNN: frames/s, stage latencies, identical rows.

    .venv/bin/python bench/bench_pipeline.py [--bundle DIR --clip DIR] [--config paper]
        [--repeats 2] [--out bench/results/pipeline.json]

Without ``--bundle``/``--clip``: a random-init bundle of ``--config`` and a rush-out clip at its
sensor size, made in a temporary folder (the bench async helpers).

``run_clip(..., pipeline=False)`` and ``pipeline=True`` alternate ``--repeats`` times in one
process on the same backend (after one warm-up pass); the JSON holds frames/s of every pass,
whether the rows were identical, and the p50 stage latencies of the last pipelined pass
(``period``: wall time between consecutive frames' results; runtime/pipeline.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from eventad.runtime.atomic import atomic_path
from eventad.runtime.bundle import load_bundle
from eventad.runtime.clip import read_clip
from eventad.runtime.pipeline import OnnxBackend, run_clip


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bundle")
    p.add_argument("--clip")
    p.add_argument("--config", default="paper")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "pipeline.json"))
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="eventad-bench-") as tmp:
        return measure(args, Path(tmp))


def measure(args: argparse.Namespace, tmp: Path) -> int:
    """The alternating passes; writes ``args.out``."""
    if not args.bundle:
        from eventad.commands.bench_async import _export

        args.bundle = str(_export(args.config, tmp))
    b = load_bundle(args.bundle)
    if not args.clip:
        from eventad.commands.bench_async import simulate

        cfg = b.config
        args.clip = str(simulate(0, tmp / "clip", cfg.sensor.width, cfg.sensor.height))
    clip = read_clip(args.clip)
    backend = OnnxBackend(b)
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


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
