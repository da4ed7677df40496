"""Kernel-mode offset caches: W(dx, dy) matrices built per update, by cache size, over a clip.

    .venv/bin/python bench/bench_offset_cache.py [--config paper] [--cache-mb 16,32,64]
        [--micro-ms 50] [--bundle DIR --clip DIR] [--out bench/results/offset-cache.json]

The asynchronous runtime (`IncrementalGNN`, eager, 1 thread) runs the whole clip in
``--micro-ms`` micro-batches once per cache size (``offset_cache_mb`` per spline conv). Counts
come from the runtime's MAC counter (``lutbuild`` = 4 x C_in x C_out per offset built), so
they do not depend on the host: per conv the offsets built, and per 0.5 s of stream the mean
offsets built per update (the first half second fills the caches from empty; a running
deployment sees the later ones). Wall seconds of the building are in `eventad bench async`
(``stages1_4``); this counts the work.

Without ``--bundle``/``--clip``: a random-init bundle of ``--config`` and a rush-out clip at
its sensor size, made in a temporary folder (the bench async helpers).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from eventad.runtime.core.atomic import atomic_path
from eventad.runtime.io.clip_folders import read_clip
from eventad.runtime.model.bundle import load_bundle


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="paper")
    p.add_argument("--bundle")
    p.add_argument("--clip")
    p.add_argument("--cache-mb", default="16,32,64")
    p.add_argument("--micro-ms", type=float, default=50.0)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "offset-cache.json"))
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="eventad-bench-") as tmp:
        result = measure(args, Path(tmp))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp_out:
        tmp_out.write_text(json.dumps(result, indent=2) + "\n")
    print(format_table(result))
    return 0


def measure(args: argparse.Namespace, tmp: Path) -> dict:
    """Offsets built per conv and per half second of stream, for each cache size."""
    from eventad.benchmarks.async_runtime import feed_updates, random_maps
    from eventad.runtime.core import threads
    from eventad.runtime.incremental.reference import IncrementalGNN

    if not args.bundle:
        from eventad.benchmarks.fixtures import random_init_bundle

        args.bundle = str(random_init_bundle(args.config, tmp))
    b = load_bundle(args.bundle)
    if not args.clip:
        from eventad.benchmarks.fixtures import simulated_clip

        s = b.config.sensor
        args.clip = str(simulated_clip(tmp / "clip", width=s.width, height=s.height))
    net = b.graph_network()
    events = read_clip(args.clip).events
    t = events["t"]
    step = int(args.micro_ms * 1000)
    ticks = np.arange(int(t[0]), int(t[-1]) + step, step)
    per_chunk = max(1, int(round(500_000 / step)))  # updates per 0.5 s of stream
    result: dict = {"bundle": args.bundle, "clip": args.clip, "micro_ms": args.micro_ms, "runs": {}}
    threads.graph_threads(1)
    for mb in [int(x) for x in args.cache_mb.split(",") if x]:
        gnn = IncrementalGNN(net, b.config.graph.window_us, offset_cache_mb=mb)
        gnn.set_frame(random_maps(net))
        size = {c.key: 4 * c.c_in * c.c_out for pair in gnn.convs for c in pair if c.kernel}
        per_update = []
        by_conv = dict.fromkeys(size, 0)
        for a, e in zip(ticks[:-1], ticks[1:]):
            rec: list = []
            feed_updates(gnn, events, int(a), int(e), step, rec)  # eager: stats complete
            n = 0
            for *_, stats in rec:
                for key, macs in stats.macs.counts.items():
                    conv = key.removesuffix(".lutbuild")
                    if key.endswith(".lutbuild") and conv in size:
                        by_conv[conv] += macs // size[conv]
                        n += macs // size[conv]
            per_update.append(n)
        chunks = [
            float(np.mean(per_update[i : i + per_chunk]))
            for i in range(0, len(per_update), per_chunk)
        ]
        result["runs"][str(mb)] = {
            "offset_cache_mb": mb,
            "updates": len(per_update),
            "offsets_built_per_update_by_half_second": chunks,
            "offsets_built_by_conv": by_conv,
            "cache_entries_by_conv": {
                c.key: c.max_entries for pair in gnn.convs for c in pair if c.kernel
            },
        }
    return result


def format_table(r: dict) -> str:
    lines = [f"offsets built per {r['micro_ms']:g} ms update, per 0.5 s of the clip"]
    for mb, run in r["runs"].items():
        chunks = " ".join(f"{x:6.0f}" for x in run["offsets_built_per_update_by_half_second"])
        lines.append(f"{mb:>4s} MB per conv: {chunks}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
