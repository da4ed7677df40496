"""The graph stage's efficiency per CPU core on this host: the planning factor of the budget's
graph-on-CPU rows (profiles' ``cpu_gather_efficiency``, docs/budget.md "Engines").

    .venv/bin/python bench/bench_cpu_graph.py --bundle tiny=DIR --clip tiny=CLIP \
        [--bundle paper=DIR --clip paper=CLIP] [--int8 tiny=DIR8 ...] [--repeats 5]

Everything on one thread (OMP/BLAS/numba/onnxruntime): per-core efficiency = the graph stage's
rate (runtime/calibrate.measure_graph_stage: GraphNetwork.run on the 50 ms window ending at the
clip's midpoint, FLOPs = 2 x the budget's MACs for that window) / the same core's dense rate
(fp32: numpy sgemm 1024^3; int8: the runtime's MatMulInteger 1024^3). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_v] = "1"  # before numpy / numba start their pools


def _pairs(items: list[str], flag: str) -> dict[str, str]:
    out = {}
    for it in items:
        name, sep, path = it.partition("=")
        if not sep:
            sys.exit(f"{flag}: expected CONFIG=PATH, got {it!r}")
        out[name] = path
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", action="append", default=[], help="CONFIG=fp32 bundle")
    p.add_argument("--int8", action="append", default=[], help="CONFIG=int8 bundle (optional)")
    p.add_argument("--clip", action="append", default=[], help="CONFIG=clip folder")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    from eventad.runtime.capacity.host_calibration import (
        clip_window,
        measure_graph_stage,
        measure_matmul,
        measure_matmul_int8,
    )
    from eventad.runtime.graph.int8_layers import set_integer_matmul_threads
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    set_integer_matmul_threads(1)
    clips = _pairs(args.clip, "--clip")
    dense = measure_matmul(1024, args.repeats, min_time_s=0.5).rate
    dense8 = measure_matmul_int8(1024, args.repeats, min_time_s=0.5).rate
    out: dict = {"dense_fp32_gflops_1thread": dense / 1e9, "dense_int8_gops_1thread": dense8 / 1e9}
    for tag, bundles, peak, name in (
        ("fp32", _pairs(args.bundle, "--bundle"), dense, "graph"),
        ("int8", _pairs(args.int8, "--int8"), dense8, "graph_int8"),
    ):
        for cfg, path in bundles.items():
            b = load_bundle(path)
            win = clip_window(read_clip(clips[cfg]).events, b.manifest["graph"]["window_us"])
            g = measure_graph_stage(b, win, args.repeats, name=name, min_time_s=0.5)
            out[f"{cfg}.{tag}"] = {
                "events": int(win.shape[0]),
                "graph_ms": g.seconds * 1e3,
                "graph_gops": g.rate / 1e9,
                "per_core_efficiency": g.rate / peak,
            }
    out["load_average"] = [round(v, 2) for v in os.getloadavg()]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
