"""1 thread vs every core, alternating in one process, with the host's parallel probe (issue 21).

    python bench/thread_pairs.py BUNDLE CLIP [--micro-ms 50] [--repeats 3] [--tiles 8]

Runs `eventad.benchmarks.async_runtime.throughput` from the clip's 1.1 s mark (0.5 s of stream
into the bundle's window) at 1 thread and at every core, ``--repeats`` pairs, and prints per
pair the events/s and their ratio, the medians of every part's ms (``stage_ms``), whether the
outputs agreed, and `parallel_probe.host_parallel_speedup` before and after: on a shared machine
the ratio means something only next to what the host gave an ideal kernel.
"""

from __future__ import annotations

import argparse
import statistics
import sys


def main(argv: list[str]) -> int:
    from eventad.benchmarks import async_runtime as ba
    from eventad.benchmarks.parallel_probe import host_parallel_speedup
    from eventad.runtime.core import threads
    from eventad.runtime.incremental import event_graph
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    ap = argparse.ArgumentParser()
    ap.add_argument("bundle")
    ap.add_argument("clip")
    ap.add_argument("--micro-ms", type=float, default=50.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tiles", type=int, default=event_graph.DEFAULT_TILES)
    a = ap.parse_args(argv)
    event_graph.DEFAULT_TILES = a.tiles
    b = load_bundle(a.bundle)
    net, window = b.graph_network(), b.config.graph.window_us
    ev = read_clip(a.clip).events
    t_mid, micro = int(ev["t"][0] + 1_100_000), int(a.micro_ms * 1000)
    n = threads.max_threads()
    ba.throughput(net, ev, window, micro, t_mid, 100_000)  # compile
    print(f"host probe before: {host_parallel_speedup(n):.2f}x at {n} threads")
    runs: dict[int, list[dict]] = {1: [], n: []}
    for _ in range(a.repeats):
        for k in runs:
            with threads.use_threads(k):
                runs[k].append(ba.throughput(net, ev, window, micro, t_mid, 500_000))
        r1, rn = runs[1][-1]["events_per_s"], runs[n][-1]["events_per_s"]
        print(f"pair: 1 thread {r1:.0f} ev/s, {n} threads {rn:.0f} ev/s, {rn / r1:.2f}x")
    print(f"host probe after: {host_parallel_speedup(n):.2f}x at {n} threads")
    digests = {r["output_digest"] for rs in runs.values() for r in rs}
    print(f"outputs identical: {len(digests) == 1}")
    for k, rs in runs.items():
        parts = {p: statistics.median(r["stage_ms"][p] for r in rs) for p in rs[0]["stage_ms"]}
        print(
            f"{k} thread(s), median ms per update: "
            + ", ".join(f"{p} {v:.1f}" for p, v in parts.items())
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
