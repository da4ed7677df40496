"""One asynchronous throughput run (50 ms micro-batches), one JSON line: compares two trees.

    python bench/throughput_once.py BUNDLE CLIP THREADS [STREAM_S]

Uses only `eventad.benchmarks.async_runtime.throughput`, which every tree since the async runtime
has, so the same file runs under an older install too (e.g. ``git worktree add /tmp/old REV;
python3 -m venv /tmp/oldvenv; /tmp/oldvenv/bin/pip install -e /tmp/old``) and the two can be
alternated on the same bundle and clip. THREADS sets the graph kernels' count where the tree
has `eventad.runtime.core.threads`, else numba's.
"""

from __future__ import annotations

import json
import sys


def main(argv: list[str]) -> int:
    import numba

    from eventad.benchmarks import async_runtime as ba
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    bundle, clip_dir, threads = argv[0], argv[1], int(argv[2])
    stream_s = float(argv[3]) if len(argv) > 3 else 0.5
    try:
        from eventad.runtime.core.threads import graph_threads

        graph_threads(threads)
    except ImportError:  # a tree before runtime/core/threads.py
        numba.set_num_threads(threads)
    b = load_bundle(bundle)
    net = b.graph_network()
    ev = read_clip(clip_dir).events
    t_mid = int(ev["t"][0] + 1_100_000)
    window = b.config.graph.window_us
    ba.throughput(net, ev, window, 50_000, t_mid, 100_000)  # compile
    r = ba.throughput(net, ev, window, 50_000, t_mid, int(stream_s * 1e6))
    keys = ("events_per_s", "macs_per_event", "lut_gmacs_per_s", "events", "wall_s", "stage_ms")
    print(json.dumps({k: r.get(k) for k in keys}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
