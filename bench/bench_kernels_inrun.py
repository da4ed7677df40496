"""The float32 LUT kernel inside the real async run: new vs the starting commit's, alternated.

    .venv/bin/python bench/bench_kernels_inrun.py BUNDLE CLIP [--threads 2] [--repeats 3]
                                                  [--out bench/results/kernels_inrun.json]

One process, one tree: `async_runtime.throughput` (50 ms micro-batches, 0.5 s of stream from the
clip's 1.1 s mark) with `runtime.graph.message_kernels.csr_messages_*` swapped between the
current kernels and the old copies in bench/bench_kernels.py (`old_serial`, `old_parallel`),
taking turns (old first on even rounds, new first on odd ones). Everything else is the current
code, so the difference is the kernel's. Keys per variant: events_per_s, lut_gmacs_per_s,
conv1_spline_ms (per update) per round; ``digest_stable``: the new kernel's outputs hash the same
in every round.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv: list[str]) -> int:
    import bench_kernels as bk

    from eventad.benchmarks import async_runtime as ba
    from eventad.runtime.core import threads
    from eventad.runtime.core.atomic import atomic_path
    from eventad.runtime.graph import message_kernels as kernels
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bundle")
    p.add_argument("clip")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "kernels_inrun.json"))
    args = p.parse_args(argv)
    threads.graph_threads(args.threads)
    b = load_bundle(args.bundle)
    net, window = b.graph_network(), b.config.graph.window_us
    ev = read_clip(args.clip).events
    t_mid = int(ev["t"][0] + 1_100_000)
    variants = {
        "old": (bk.old_serial, bk.old_parallel),
        "new": (kernels.csr_messages_serial, kernels.csr_messages_parallel),
    }

    def run(name: str, stream_us: int) -> dict:
        kernels.csr_messages_serial, kernels.csr_messages_parallel = variants[name]
        return ba.throughput(net, ev, window, 50_000, t_mid, stream_us)

    try:
        for name in variants:  # compile both
            run(name, 100_000)
        res: dict[str, list] = {"old": [], "new": []}
        digests = []
        for rep in range(args.repeats):
            for name in ("old", "new") if rep % 2 == 0 else ("new", "old"):
                r = run(name, 500_000)
                res[name].append(
                    {
                        "events_per_s": r["events_per_s"],
                        "lut_gmacs_per_s": r["lut_gmacs_per_s"],
                        "conv1_spline_ms": r["stage_ms"].get("conv1.spline"),
                    }
                )
                if name == "new":
                    digests.append(r["output_digest"])
    finally:
        kernels.csr_messages_serial, kernels.csr_messages_parallel = variants["new"]
    out = {"threads": args.threads, **res, "digest_stable": len(set(digests)) == 1}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:
        Path(tmp).write_text(json.dumps(out, indent=1) + "\n")
    for name in ("old", "new"):
        print(name, [(round(x["events_per_s"]), round(x["lut_gmacs_per_s"], 2)) for x in res[name]])
    print(f"digest stable: {out['digest_stable']}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
