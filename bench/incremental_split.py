"""Where the MACs of one 50 ms update go: new events, expiry, pooled stages (docs/async.md).

    python bench/incremental_split.py BUNDLE CLIP

As `async_runtime.incremental_vs_recompute`: a 1 s window filled in 50 ms steps up to the clip's
1.1 s mark, then one 50 ms micro-batch. That update runs twice from copies of the filled state:
as is, and with the window widened by 50 ms so that nothing expires; their difference is the
expiry's share. Prints MACs per stage for both and for a from-scratch pass over the new window.
"""

from __future__ import annotations

import copy
import sys


def main(argv: list[str]) -> int:
    import numpy as np

    from eventad.benchmarks import async_runtime as ba
    from eventad.runtime.incremental.reference import IncrementalGNN, batch_macs
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    net = load_bundle(argv[0]).graph_network()
    ev = read_clip(argv[1]).events
    t_start, window, step = int(ev["t"][0] + 1_100_000), 1_000_000, 50_000
    gnn = IncrementalGNN(net, window)
    gnn.set_frame(ba.random_maps(net))
    ba.feed_updates(gnn, ev, t_start - window - 1, t_start, step)
    lo, hi = np.searchsorted(ev["t"], [t_start, t_start + step], side="right")
    batch = ev[lo:hi]
    runs = {}
    for name, widen in (("update", 0), ("nothing_expires", step)):
        g = copy.deepcopy(gnn)  # one copy at a time (a filled tiny state is ~0.7 GB)
        g.graph.window_us += widen
        st = g.update(batch, t_start + step)
        runs[name] = (st.macs.per_stage(), st.inserted, st.expired)
        if name == "update":
            recompute = batch_macs(net, net.structure(g.graph.window_events())).per_stage()
        del g
    print(f"inserted {runs['update'][1]}, expired {runs['update'][2]}")
    print(f"{'stage':8s} {'update':>10s} {'no expiry':>10s} {'recompute':>10s}  (M MACs)")
    for s in recompute:
        u, n = runs["update"][0].get(s, 0), runs["nothing_expires"][0].get(s, 0)
        print(f"{s:8s} {u / 1e6:10.1f} {n / 1e6:10.1f} {recompute[s] / 1e6:10.1f}")
    tot = {k: sum(v[0].values()) for k, v in runs.items()}
    print(
        f"total    {tot['update'] / 1e6:10.1f} {tot['nothing_expires'] / 1e6:10.1f} "
        f"{sum(recompute.values()) / 1e6:10.1f}; expiry share "
        f"{(tot['update'] - tot['nothing_expires']) / tot['update']:.1%}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
