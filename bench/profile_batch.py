"""cProfile of the batch graph runtime at 1 and 2 threads, alternating (`GraphNetwork.run`).

    python bench/profile_batch.py BUNDLE CLIP [ROWS]

The window is the clip's midpoint window of the bundle's ``time_window_us`` with random
fusion maps and the structure built once (as bench/bench_kernels.py's batch row); one warm
run per thread count, then 1, 2, 1, 2 threads: wall seconds and the top ``ROWS`` (default 7)
functions by own time.
"""

from __future__ import annotations

import cProfile
import pstats
import sys
import time


def main(argv: list[str]) -> int:
    from eventad.benchmarks.async_runtime import random_maps
    from eventad.runtime.core import threads
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    net = load_bundle(argv[0]).graph_network()
    ev = read_clip(argv[1]).events
    rows = int(argv[2]) if len(argv) > 2 else 7
    t_mid = int(ev["t"][0] + (int(ev["t"][-1]) - int(ev["t"][0])) // 2)
    w = ev[(ev["t"] > t_mid - net.time_window_us) & (ev["t"] <= t_mid)]
    maps, structure = random_maps(net), net.structure(w)
    for k in (1, 2, 1, 2):
        with threads.use_threads(k):
            net.run(w, maps, structure)  # warm
            prof = cProfile.Profile()
            t0 = time.perf_counter()
            prof.enable()
            net.run(w, maps, structure)
            prof.disable()
            print(f"threads {k}: {time.perf_counter() - t0:.3f} s")
            pstats.Stats(prof).sort_stats("tottime").print_stats(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
