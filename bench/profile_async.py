"""cProfile of the asynchronous runtime at 50 ms micro-batches (the profile behind docs/threads.md).

    python bench/profile_async.py BUNDLE CLIP [STREAM_S] [ROWS]

One warm (compiling) throughput run of 0.1 s, then ``STREAM_S`` (default 0.5) of stream under
cProfile from the clip's 1.1 s mark; prints events/s and the top ``ROWS`` (default 30) functions
by cumulative and by own time.
"""

from __future__ import annotations

import cProfile
import pstats
import sys


def main(argv: list[str]) -> int:
    from eventad.benchmarks import async_runtime as ba
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    bundle, clip_dir = argv[0], argv[1]
    stream_s = float(argv[2]) if len(argv) > 2 else 0.5
    rows = int(argv[3]) if len(argv) > 3 else 30
    b = load_bundle(bundle)
    net, window = b.graph_network(), b.config.graph.window_us
    ev = read_clip(clip_dir).events
    t_mid = int(ev["t"][0] + 1_100_000)
    ba.throughput(net, ev, window, 50_000, t_mid, 100_000)  # compile
    prof = cProfile.Profile()
    prof.enable()
    r = ba.throughput(net, ev, window, 50_000, t_mid, int(stream_s * 1e6))
    prof.disable()
    print(f"events/s {r['events_per_s']:.0f}; MACs/event {r['macs_per_event']:.0f}")
    for key in ("cumulative", "tottime"):
        pstats.Stats(prof).sort_stats(key).print_stats(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
