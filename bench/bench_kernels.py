"""The graph message kernels on the real layer shapes: GMAC/s at 1 and 2 threads, old vs new.

    .venv/bin/python bench/bench_kernels.py [--bundle DIR --clip DIR] [--repeats 5] [--quick]
        [--out bench/results/kernels.json]

Rows of the table (all in one process, old and new interleaved, best of ``--repeats``):
* per layer shape of tiny and paper (runtime/configs/*.toml ``layer_io``; stage 0 is the LUT
  layer, in-degree 16 = 15 neighbours + the root term as an edge, as the async runtime feeds
  `csr_messages`; pooled stages in-degree 5, their offset cache 256 entries): nominal GMAC/s
  (edges x C_in x C_out / s, skipped zeros counted) of the old kernel (a copy of the numba-loop
  kernel before the register tiles, heap accumulator, kept here only, with the same serial /
  prange dispatch) and the new `kernels.csr_messages`, each at 1 and 2 threads; fraction of the
  host's peak (`eventad.benchmarks.async_runtime.host_peak_gmacs`, dense float32 BLAS on every
  core); whether 1 and 2 threads gave the same bits (old and new each);
* basis: `basis_messages_serial` (mode "kernel") old loop vs new tiles, C_out 16/32/64, float32
  and int32 z (nominal GMAC/s, edges x 4 x C_out / s);
* launch: serial vs ``prange`` for small row counts (where `kernels.PARALLEL_MIN_MACS` sits);
* with ``--bundle``/``--clip``: `GraphNetwork.run` wall on the 1 s window at the clip's
  midpoint, old graph code (a copy of the old spline conv, patched in) and new at 1/2 threads;
  `build_event_graph` of that window at 1 thread (serial search) and 2 (the parallel search
  forced on: by default it runs from `graph.PARALLEL_SEARCH_MIN_THREADS` threads).
Features are ReLU outputs of standard normals (half zero) as in `async_runtime.lut_kernel_isolated`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numba
import numpy as np

from eventad.runtime.core import threads
from eventad.runtime.core.atomic import atomic_path
from eventad.runtime.graph import message_kernels as kernels

# The kernel of the commit before the register tiles (runtime/graph/message_kernels.py `_row`, its serial and
# prange builds and their dispatch), kept here only as the "old" column of the ratio.
OLD_FASTMATH = {"nnan", "ninf", "nsz", "arcp", "contract"}


# The old row is the runtime's generic row loop (`_row_generic`: two partials for C_out <= 16,
# zero skipping above) compiled with the old fastmath flags: the same loop, not a copy.
_old_row = numba.njit(inline="always", fastmath=OLD_FASTMATH)(kernels._row_generic.py_func)


@numba.njit(cache=True, nogil=True, fastmath=OLD_FASTMATH)
def old_serial(feats, src, widx, ptr, table, out, lo, hi):  # pragma: no cover - compiled
    acc = np.zeros((2, out.shape[1]), np.float32)
    for i in range(lo, hi):
        _old_row(feats, src, widx, ptr, table, out, acc, i)


@numba.njit(cache=True, nogil=True, fastmath=OLD_FASTMATH, parallel=True)
def old_parallel(feats, src, widx, ptr, table, out, bounds):  # pragma: no cover - compiled
    for k in numba.prange(bounds.shape[0] - 1):
        acc = np.zeros((2, out.shape[1]), np.float32)
        for i in range(bounds[k], bounds[k + 1]):
            _old_row(feats, src, widx, ptr, table, out, acc, i)


def old_csr_messages(feats, src, widx, ptr, table, out) -> None:
    """The old kernel with the same serial / prange dispatch as `kernels.csr_messages`."""
    n = ptr.shape[0] - 1
    bounds = kernels.parallel_chunks(ptr, feats.shape[1] * out.shape[1])
    if bounds is None:
        old_serial(feats, src, widx, ptr, table, out, 0, n)
    else:
        old_parallel(feats, src, widx, ptr, table, out, bounds)


@numba.njit(cache=True, nogil=True, fastmath=OLD_FASTMATH)
def old_basis_serial(z, src, index, weight, ptr, kk, out, lo, hi):  # pragma: no cover - compiled
    """The old `basis_messages` row loop (heap accumulator, one sum in (edge, basis) order)."""
    acc = np.zeros(out.shape[1], np.float32)
    c_out = out.shape[1]
    for i in range(lo, hi):
        for o in range(c_out):
            acc[o] = 0.0
        for e in range(ptr[i], ptr[i + 1]):
            base = src[e] * kk
            for j in range(index.shape[1]):
                w = weight[e, j]
                if w != 0.0:
                    row = base + index[e, j]
                    for o in range(c_out):
                        acc[o] += w * np.float32(z[row, o])
        for o in range(c_out):
            out[i, o] += acc[o]


def bench_basis(repeats: int, rows: int) -> list[dict]:
    """Mode "kernel" messages, serial, old loop vs new tiles: C_out 16/32/64, in-degree 5,
    kk = 25, 4 basis terms (30 % of edges with 2 zero weights), float32 and int32 z."""
    res = []
    rng = np.random.default_rng(1)
    n_src, kk, deg = 4000, 25, 5
    e = rows * deg
    src = np.sort(rng.integers(0, n_src, e))
    ptr = np.arange(0, e + 1, deg, dtype=np.int64)
    index = rng.integers(0, kk, (e, 4))
    weight = rng.uniform(0, 1, (e, 4)).astype(np.float32)
    weight[rng.random(e) < 0.3, 2:] = 0.0
    for c_out in (16, 32, 64):
        for zt in ("float32", "int32"):
            if zt == "float32":
                z = rng.standard_normal((n_src * kk, c_out)).astype(np.float32)
            else:
                z = rng.integers(-(2**20), 2**20, (n_src * kk, c_out)).astype(np.int32)
            out = np.zeros((rows, c_out), np.float32)
            args = (z, src, index, weight, ptr, np.int64(kk), out, 0, rows)
            best = _best(
                {
                    "old_1": lambda a=args: old_basis_serial(*a),
                    "new_1": lambda a=args: kernels.basis_messages_serial(*a),
                },
                repeats,
            )
            macs = e * 4 * c_out
            gm = {key: macs / v / 1e9 for key, v in best.items()}
            res.append({"c_out": c_out, "z": zt, "edges": e, "gmacs": gm})
    return res


@numba.njit(cache=True, nogil=True)
def old_lut_messages(x, src, dst, rows, table, agg):  # pragma: no cover - compiled
    """The pre-issue-13 batch kernel: agg[dst_e] += x[src_e] @ table[rows_e], edge order."""
    c_in = x.shape[1]
    c_out = table.shape[2]
    for e in range(src.shape[0]):
        s, d, r = src[e], dst[e], rows[e]
        for c in range(c_in):
            v = x[s, c]
            if v != 0.0:
                for o in range(c_out):
                    agg[d, o] += v * table[r, c, o]


def layer_shapes(config: str) -> list[dict]:
    """(name, C_in, C_out, table entries, in-degree) of every conv of a config's graph layers."""
    from eventad.runtime.core.config import load_config

    cfg = load_config(config)
    shapes = []
    for i, (c_in, c_out) in enumerate(cfg.layer_io()):
        entries, deg = (81, 16) if i == 0 else (256, 5)
        for part, ci in (("conv_a", c_in), ("conv_b", c_out)):
            shapes.append(
                {"layer": f"{config}.stage{i}.{part}", "c_in": ci, "c_out": c_out,
                 "entries": entries, "degree": deg}
            )  # fmt: skip
    # the same conv shape appears in several stages (paper stages 2-4): time each once
    seen, out = set(), []
    for s in shapes:
        key = (s["c_in"], s["c_out"], s["entries"], s["degree"])
        if key not in seen:
            seen.add(key)
            out.append(s)
    return out


def _data(rows: int, c_in: int, c_out: int, entries: int, deg: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    feats = np.maximum(rng.standard_normal((rows, c_in)), 0).astype(np.float32)
    e = rows * deg
    src = np.sort(rng.integers(0, rows, e))
    widx = rng.integers(0, entries, e)
    ptr = np.arange(0, e + 1, deg, dtype=np.int64)
    table = rng.standard_normal((entries, c_in, c_out)).astype(np.float32)
    return feats, src, widx, ptr, table


def _best(fns: dict, repeats: int) -> dict[str, float]:
    """Best wall time (s) of each callable, calls interleaved (old and new share the noise)."""
    for f in fns.values():
        f()  # compile / warm
    best = dict.fromkeys(fns, float("inf"))
    for rep in range(repeats):
        for k in list(fns) if rep % 2 == 0 else list(fns)[::-1]:
            t0 = time.perf_counter()
            fns[k]()
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


def _with_threads(n: int, fn):
    def run():
        with threads.use_threads(n):
            fn()

    return run


def bench_shape(s: dict, repeats: int, rows: int) -> dict:
    feats, src, widx, ptr, table = _data(rows, s["c_in"], s["c_out"], s["entries"], s["degree"])
    out = np.zeros((rows, s["c_out"]), np.float32)
    fns = {}
    for n in (1, 2):
        fns[f"old_{n}"] = _with_threads(
            n, lambda: old_csr_messages(feats, src, widx, ptr, table, out)
        )
        fns[f"new_{n}"] = _with_threads(
            n, lambda: kernels.csr_messages(feats, src, widx, ptr, table, out)
        )
    once = {}
    for k, f in fns.items():  # same bits across thread counts, old and new each
        out[...] = 0.0
        f()
        once[k] = out.copy()
    same = np.array_equal(once["new_1"], once["new_2"]) and np.array_equal(
        once["old_1"], once["old_2"]
    )
    rel = float(np.abs(once["new_1"] - once["old_1"]).max() / np.abs(once["old_1"]).max())
    best = _best(fns, repeats)
    macs = src.size * s["c_in"] * s["c_out"]
    return {**s, "rows": rows, "edges": int(src.size), "macs": int(macs),
            "gmacs": {k: macs / v / 1e9 for k, v in best.items()},
            "identical_1_vs_2_threads": bool(same), "max_rel_diff_new_vs_old": rel}  # fmt: skip


def _launch_row(rows: int, repeats: int) -> dict:
    feats, src, widx, ptr, table = _data(max(rows, 64), 19, 16, 81, 16)
    ptr = ptr[: rows + 1]
    o = np.zeros((rows, 16), np.float32)
    bounds = kernels.row_chunks(ptr, 2)
    best = _best(
        {
            "serial": lambda: kernels.csr_messages_serial(feats, src, widx, ptr, table, o, 0, rows),
            "prange": lambda: kernels.csr_messages_parallel(
                feats, src, widx, ptr, table, o, bounds
            ),
        },
        max(repeats, 50),
    )
    return {
        "rows": rows,
        "macs": int(ptr[-1]) * 19 * 16,
        "us": {k: v * 1e6 for k, v in best.items()},
    }


def bench_launch(repeats: int) -> list[dict]:
    """Serial vs forced prange (2 threads) on small row counts of the stage-0 shape."""
    with threads.use_threads(2):
        return [_launch_row(rows, repeats) for rows in (8, 32, 128, 512, 2048, 8192)]


def _old_graph_code():
    """Patches restoring the pre-issue-13 batch spline conv (edge order, scatter) in gnn."""
    from eventad.runtime.graph import network as gnn
    from eventad.runtime.graph.spline import edge_attributes, lut_index, spline_basis

    def edge_terms(pos, src, dst, w, width, height):
        dx = pos[src, 0] - pos[dst, 0]
        dy = pos[src, 1] - pos[dst, 1]
        if w.mode == "lut":
            return lut_index(dx, dy, w.radius)
        index, weight = spline_basis(
            edge_attributes(dx, dy, width, height, w.max_offset), w.kernel_size
        )
        return index, weight.astype(np.float32)

    def spline_conv(x, pos, src, dst, w, width, height, terms=None):
        if not isinstance(w, gnn.SplineWeights):
            return w.apply(x, pos, src, dst, width, height)
        n = x.shape[0]
        out = x @ w.root + w.bias
        if src.shape[0] == 0:
            return out.astype(np.float32)
        if terms is None:
            terms = edge_terms(pos, src, dst, w, width, height)
        c_out = w.root.shape[1]
        agg = np.zeros((n, c_out), dtype=np.float32)
        if w.mode == "lut":
            old_lut_messages(np.ascontiguousarray(x, np.float32), src, dst, terms, w.table, agg)
        else:
            index, weight = terms
            kk = w.table.shape[0]
            z = (x @ w.table.transpose(1, 0, 2).reshape(x.shape[1], kk * c_out)).reshape(
                n * kk, c_out
            )
            np.add.at(agg, dst, np.einsum("ek,eko->eo", weight, z[src[:, None] * kk + index]))
        out += agg
        return out.astype(np.float32, copy=False)

    return {"edge_terms": edge_terms, "spline_conv": spline_conv}


def bench_batch(bundle: str, clip_dir: str, repeats: int) -> dict:
    from eventad.benchmarks.async_runtime import random_maps
    from eventad.runtime.graph import network as gnn
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    net = load_bundle(bundle).graph_network()
    ev = read_clip(clip_dir).events
    t_mid = int(ev["t"][0] + (int(ev["t"][-1]) - int(ev["t"][0])) // 2)
    w = ev[(ev["t"] > t_mid - net.time_window_us) & (ev["t"] <= t_mid)]
    maps = random_maps(net)
    structure = net.structure(w)
    new = {k: getattr(gnn, k) for k in ("edge_terms", "spline_conv")}
    old = _old_graph_code()

    def run_with(patch, n):
        def run():
            for k, v in patch.items():
                setattr(gnn, k, v)
            try:
                with threads.use_threads(n):
                    return net.run(w, maps, structure)
            finally:
                for k, v in new.items():
                    setattr(gnn, k, v)

        return run

    fns = {"old_1": run_with(old, 1), "new_1": run_with(new, 1), "new_2": run_with(new, 2)}
    best = _best(fns, repeats)
    from eventad.runtime.graph import event_graph as graph

    def build_with(k: int, parallel: bool):
        def go():
            keep = graph.PARALLEL_SEARCH_MIN_THREADS
            graph.PARALLEL_SEARCH_MIN_THREADS = k if parallel else 1 << 30
            try:
                return graph.build_event_graph(w["x"], w["y"], w["t"], net.params)
            finally:
                graph.PARALLEL_SEARCH_MIN_THREADS = keep

        return _with_threads(k, go)

    build = _best({"threads_1": build_with(1, False), "threads_2": build_with(2, True)}, repeats)
    a, b = fns["new_1"](), fns["new_2"]()
    same = all(np.array_equal(x.feats, y.feats) for x, y in zip(a.stages, b.stages, strict=True))
    return {"events": int(w.size), "edges_stage0": int(structure[0].src.size),
            "seconds": best, "graph_build_seconds": build,
            "identical_1_vs_2_threads": bool(same)}  # fmt: skip


def table(r: dict) -> str:
    peak = r["host_peak_gmacs"]
    lines = [f"host peak {peak:.1f} GMAC/s (dense fp32, all cores); load {r['load_average']}",
             f"{'layer':24} {'Cin':>4} {'Cout':>4} {'old1':>6} {'old2':>6} {'new1':>6} "
             f"{'new2':>6}  old2/peak  new2/peak  new1/old1  new2/old2  same"]  # fmt: skip
    for s in r["shapes"]:
        g = s["gmacs"]
        lines.append(
            f"{s['layer']:24} {s['c_in']:4d} {s['c_out']:4d} {g['old_1']:6.2f} {g['old_2']:6.2f} "
            f"{g['new_1']:6.2f} {g['new_2']:6.2f}  {g['old_2'] / peak:8.1%}  "
            f"{g['new_2'] / peak:8.1%}  {g['new_1'] / g['old_1']:9.2f}  "
            f"{g['new_2'] / g['old_2']:9.2f}  {s['identical_1_vs_2_threads']}"
        )
    for b in r.get("basis", []):
        g = b["gmacs"]
        lines.append(f"basis C_out {b['c_out']:3d} z {b['z']:7}: old(1) {g['old_1']:6.2f}, "
                     f"new(1) {g['new_1']:6.2f} GMAC/s, new/old {g['new_1'] / g['old_1']:.2f}")  # fmt: skip
    for row in r["launch"]:
        lines.append(f"launch rows {row['rows']:5d} macs {row['macs']:9d}: serial "
                     f"{row['us']['serial']:8.1f} us, prange(2) {row['us']['prange']:8.1f} us")  # fmt: skip
    if "batch" in r:
        b = r["batch"]
        s = b["seconds"]
        lines.append(f"GraphNetwork.run, {b['events']} events: old(1) {s['old_1']:.2f} s, "
                     f"new(1) {s['new_1']:.2f} s, new(2) {s['new_2']:.2f} s; identical 1 vs 2 "
                     f"threads: {b['identical_1_vs_2_threads']}")  # fmt: skip
        g = b["graph_build_seconds"]
        lines.append(f"build_event_graph: 1 thread (search_insert) {g['threads_1']:.3f} s, "
                     f"2 threads (parallel search) {g['threads_2']:.3f} s")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", help="a tiny bundle folder (batch GraphNetwork.run timing)")
    p.add_argument("--clip", help="a clip folder (eventad simulate) for --bundle")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="fewer rows (a smoke run)")
    p.add_argument("--out", default="bench/results/kernels.json")
    args = p.parse_args(argv)
    if bool(args.bundle) != bool(args.clip):
        sys.exit("--bundle and --clip go together")
    from eventad.benchmarks.async_runtime import host_peak_gmacs

    r: dict = {"load_average": [round(v, 2) for v in os.getloadavg()],
               "cpu_count": os.cpu_count(), "max_threads": threads.max_threads(),
               "threading_layer": None, "host_peak_gmacs": host_peak_gmacs()}  # fmt: skip
    tiny = layer_shapes("tiny")
    have = {(s["c_in"], s["c_out"], s["entries"], s["degree"]) for s in tiny}
    paper = [s for s in layer_shapes("paper")
             if (s["c_in"], s["c_out"], s["entries"], s["degree"]) not in have]  # fmt: skip
    shapes = tiny + paper  # paper's stage 0-1 shapes are tiny's
    r["shapes"] = []
    for s in shapes:
        rows = (20_000 if args.quick else 100_000) if s["degree"] == 16 else 20_000
        r["shapes"].append(bench_shape(s, args.repeats, rows))
        print(r["shapes"][-1]["layer"], {k: round(v, 2) for k, v in r["shapes"][-1]["gmacs"].items()},
              file=sys.stderr, flush=True)  # fmt: skip
    r["threading_layer"] = numba.threading_layer()
    r["launch"] = bench_launch(args.repeats)
    r["basis"] = bench_basis(args.repeats, 5_000 if args.quick else 20_000)
    if args.bundle:
        r["batch"] = bench_batch(args.bundle, args.clip, max(2, args.repeats // 2))
    r["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
    with atomic_path(args.out) as tmp:
        tmp.write_text(json.dumps(r, indent=1) + "\n")
    text = table(r)
    with atomic_path(Path(args.out).with_suffix(".txt")) as tmp:
        tmp.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
