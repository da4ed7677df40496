"""`eventad bench quantize`: fp32 vs int8 times of the CNN, the anomaly head and the graph layers.

    eventad bench quantize [--configs tiny,paper] [--frames 4] [--reps 20] [--threads 1]
                           [--providers cpu] [--work DIR] --json
    .venv/bin/python bench/bench_quantize.py [same options] [--out bench/results/quantize.json]

Per config: a seeded random-init bundle (`eventad export --random-init`), one simulated
rush-out clip (`eventad simulate`, all events), calibration on ``--frames`` frames of it through
the runtime loop (`eventad.quantize.calibration.record`), then two int8 bundles: ``s8``
(symmetric int8 activations, TensorRT's form, the default of `eventad quantize`) and ``u8``
(``--no-symmetric``: uint8 activations). cnn.onnx and head.onnx run in four forms: ``fp32``;
``s8`` (the stored symmetric file as onnxruntime opens it: the old code); ``s8cpu`` (the same
file with the runtime's in-memory uint8 rewrite, runtime/onnx/sessions.py: what `eventad run` does
on the CPU provider); ``u8``. Times are the best of ``--reps`` passes over the recorded real
inputs, the variants taking turns (`race`): cnn per frame, head per step (real object counts),
graph layers per event window (structure built once, outside the timing), and each stage's
conv_a + conv_b + skip on their real inputs in the largest window (``stages``; ``lut``: the
stages of mode "lut").

Keys: ``speedup.cnn`` and ``speedup.head`` = fp32 / s8cpu, ``speedup.graph`` = fp32 / s8 graph
layers (the runtime's int8 kernels); ``speedup_old`` = fp32 / s8 (no rewrite), measured in the
same race. ``identical_across_threads``: s8cpu outputs at 1 and 2 intra-op threads are equal
bit for bit; ``s8cpu_equals_s8_unoptimised``: with graph optimisations off the rewritten and the
stored file give bit-identical outputs.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

from eventad.commands.providers import add_providers_argument, apply_providers

HELP = "fp32 vs int8 (TensorRT-form file, CPU rewrite, uint8) times of cnn, head and graph"


def _clip_for(work: Path, width: int, height: int, log) -> Path:
    """One simulated rush-out clip (seed 0, 30 frames) at the config's sensor size, made once."""
    from eventad.benchmarks.fixtures import simulated_clip

    clip_dir = work / f"clip-rush-out-0-{width}x{height}"
    if not (clip_dir / "clip.json").is_file():
        log(f"simulating a {width}x{height} rush-out clip ...")
    return simulated_clip(clip_dir, n_frames=30, width=width, height=height)


def _same_across_threads(path: Path, feeds: list, providers) -> bool:
    """s8cpu outputs at 1 and 2 intra-op threads, bit for bit, on every feed."""
    import numpy as np

    from eventad.runtime.onnx.sessions import create_session

    a, b = (create_session(path, threads=t, providers=providers) for t in (1, 2))
    return all(
        all(np.array_equal(x, y) for x, y in zip(a.run(None, f), b.run(None, f), strict=True))
        for f in feeds
    )


def _same_unoptimised(path: Path, feeds: list, providers) -> bool:
    """With graph optimisations off, the rewritten and the stored file agree bit for bit."""
    import numpy as np

    from eventad.runtime.onnx.sessions import create_session

    a, b = (
        create_session(path, providers=providers, cpu_qdq_rewrite=r, optimize=False)
        for r in (True, False)
    )
    return all(
        all(np.array_equal(x, y) for x, y in zip(a.run(None, f), b.run(None, f), strict=True))
        for f in feeds
    )


@dataclasses.dataclass
class _Capture:
    """A float spline conv that keeps its first call's arguments (gnn dispatches to apply)."""

    inner: object
    args: tuple | None = None

    def apply(self, x, pos, src, dst, width, height):
        from eventad.runtime.graph.network import spline_conv

        if self.args is None:
            self.args = (x.copy(), pos, src, dst, width, height)
        return spline_conv(x, pos, src, dst, self.inner, width, height)


def _part_inputs(net, events, maps):
    """The real inputs of every spline conv of ``net`` on one window: {stage.part: args}."""
    import copy

    caps = {}
    stages = []
    for st in net.stages:
        a, b = _Capture(st.conv_a), _Capture(st.conv_b)
        caps[f"{st.name}.conv_a"], caps[f"{st.name}.conv_b"] = a, b
        stages.append(dataclasses.replace(st, conv_a=a, conv_b=b))
    probe = copy.copy(net)
    probe.stages = stages
    probe.run(events, maps)
    return {k: c.args for k, c in caps.items()}


def race(fns: dict, inputs: list, reps: int) -> dict[str, float]:
    """Milliseconds per input of each ``fns[tag](x)``: the best of ``reps`` passes over
    ``inputs``, the variants taking turns within every pass (a shared machine's load then
    falls on all of them alike). One untimed warm-up call each."""
    import time as _time

    for fn in fns.values():
        fn(inputs[0])
    best = dict.fromkeys(fns, float("inf"))
    for rep in range(reps):
        order = list(fns) if rep % 2 == 0 else list(fns)[::-1]
        for tag in order:
            t0 = _time.perf_counter()
            for x in inputs:
                fns[tag](x)
            best[tag] = min(best[tag], (_time.perf_counter() - t0) / len(inputs))
    return {f"{tag}_ms": v * 1e3 for tag, v in best.items()}


def _stage_convs(st, a_in, b_in):
    """conv_a, conv_b and the skip product of one stage on their real inputs, as in
    GraphNetwork.run: fp32 shares the edge terms between the two convs; int8 starts with empty
    edge caches (its conv_a computes them, its conv_b reuses them)."""
    from eventad.runtime.graph import int8_layers as int8
    from eventad.runtime.graph.network import SplineWeights, edge_terms, spline_conv

    x, pos, src, dst, w, h = a_in
    int8.clear_edge_caches()
    terms = (
        edge_terms(pos, src, dst, st.conv_a, w, h) if isinstance(st.conv_a, SplineWeights) else None
    )
    spline_conv(x, pos, src, dst, st.conv_a, w, h, terms)
    spline_conv(b_in[0], pos, src, dst, st.conv_b, w, h, terms)
    return x @ st.skip_weight


def bench_config(
    name: str,
    work: Path,
    frames: int,
    reps: int,
    log,
    threads: int | None = None,
    providers=None,
) -> dict:
    """One config: export, calibrate, build s8/u8, race every component (see the module doc)."""
    from eventad.benchmarks.fixtures import random_init_bundle
    from eventad.quantize.builder import Int8Builder
    from eventad.quantize.calibration import ClipSlice, record
    from eventad.quantize.options import QuantOptions
    from eventad.runtime.core.config import load_config
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle
    from eventad.runtime.onnx.sessions import create_session, session_info

    cfg = load_config(name)
    if not (work / f"bundle-{name}" / "manifest.json").is_file():
        log(f"[{name}] exporting a random-init bundle ...")
    fp32 = load_bundle(random_init_bundle(name, work))
    clip = read_clip(_clip_for(work, cfg.sensor.width, cfg.sensor.height, log))
    n = len(clip.frame_times_us)
    sl = ClipSlice(clip, (n - frames) // 2, frames)
    log(f"[{name}] calibrating on {frames} frames ...")
    rec = record(fp32, [sl], observe_graph=True, keep_windows=frames)
    out: dict = {
        "config": name,
        "frames": frames,
        "head_steps": len(rec.head_feeds),
        "objects_per_step": [int(f["boxes"].shape[0]) for f in rec.head_feeds],
        "macs": fp32.manifest["macs"],
    }
    variants = {}
    for tag, symmetric in (("s8", True), ("u8", False)):
        opts = QuantOptions(symmetric=symmetric, calib_frames=frames)
        ranges = {k: o.value_range(opts.method, symmetric) for k, o in rec.observers.items()}
        scratch = Path(tempfile.mkdtemp(prefix=f".bench-{name}-{tag}-", dir=work))
        builder = Int8Builder(fp32, opts, rec, scratch, ranges)
        log(f"[{name}] building int8 ({tag}) ...")
        variants[tag] = load_bundle(builder.build((), work / f"{name}-int8-{tag}", overwrite=True))
    # cnn and head: onnxruntime sessions on the recorded inputs. s8 = the stored symmetric
    # file as onnxruntime opens it (the old code); s8cpu = the runtime's in-memory uint8 rewrite
    # of that same file (runtime/onnx/sessions.py); u8 = a --no-symmetric bundle.
    for comp, feeds in (("cnn", [{"frame": f} for f in rec.frames]), ("head", rec.head_feeds)):
        fns, sessions = {}, {}
        plan = (
            ("fp32", fp32, None),
            ("s8", variants["s8"], False),
            ("s8cpu", variants["s8"], True),
            ("u8", variants["u8"], None),
        )
        for tag, b, rewrite in plan:
            s = create_session(
                b.file(f"{comp}.onnx"),
                threads=threads,
                providers=providers,
                cpu_qdq_rewrite=rewrite,
            )
            sessions[tag] = s
            fns[tag] = lambda f, s=s: s.run(None, f)
        res = race(fns, feeds, reps)
        for tag in ("s8", "s8cpu", "u8"):
            res[f"speedup_{tag}"] = res["fp32_ms"] / res[f"{tag}_ms"]
        info = session_info(sessions["s8cpu"])
        res["rewrite"] = None if info is None else info.rewrite
        res["identical_across_threads"] = _same_across_threads(
            variants["s8"].file(f"{comp}.onnx"), feeds, providers
        )
        res["s8cpu_equals_s8_unoptimised"] = _same_unoptimised(
            variants["s8"].file(f"{comp}.onnx"), feeds[:2], providers
        )
        out[comp] = res
        log(
            f"[{name}] {comp}: "
            + ", ".join(f"{k} {v:.3f}" for k, v in res.items() if isinstance(v, float))
        )
    # graph layers: whole windows, then every part on its real inputs
    net32 = fp32.graph_network()
    nets = {tag: b.graph_network() for tag, b in variants.items()}
    wins = [(ev, maps, net32.structure(ev)) for ev, maps in rec.windows]
    g = {
        "events_per_window": [int(w[0].shape[0]) for w in wins],
        "edges_conv1": [int(w[2][0].src.shape[0]) for w in wins],
    }
    g.update(
        race(
            {
                tag: (lambda w, net=net: net.run(*w))
                for tag, net in (("fp32", net32), *nets.items())
            },
            wins,
            max(3, reps // 4),
        )
    )
    for tag in nets:
        g[f"speedup_{tag}"] = g["fp32_ms"] / g[f"{tag}_ms"]
    ev, maps, _ = max(wins, key=lambda w: w[0].shape[0])
    args = _part_inputs(net32, ev, maps)
    stages = {}
    for i, st in enumerate(net32.stages):
        a_in, b_in = args[f"{st.name}.conv_a"], args[f"{st.name}.conv_b"]
        row = {
            "mode": st.conv_a.mode,
            "nodes": int(a_in[0].shape[0]),
            "edges": int(a_in[2].shape[0]),
        }
        row.update(
            race(
                {
                    tag: (lambda ab, s=net.stages[i]: _stage_convs(s, *ab))
                    for tag, net in (("fp32", net32), *nets.items())
                },
                [(a_in, b_in)],
                reps,
            )
        )
        for tag in nets:
            row[f"speedup_{tag}"] = row["fp32_ms"] / row[f"{tag}_ms"]
        stages[st.name] = row
    g["stages"] = stages
    lut = [k for k, v in stages.items() if v["mode"] == "lut"]
    g["lut"] = {
        "stages": lut,
        **{f"{t}_ms": sum(stages[k][f"{t}_ms"] for k in lut) for t in ("fp32", *nets)},
    }
    for tag in nets:
        g["lut"][f"speedup_{tag}"] = g["lut"]["fp32_ms"] / g["lut"][f"{tag}_ms"]
    out["gnn"] = g
    log(
        f"[{name}] gnn: fp32 {g['fp32_ms']:.2f} ms, s8 {g['s8_ms']:.2f} ms, u8 {g['u8_ms']:.2f} "
        f"ms; LUT stage fp32 {g['lut']['fp32_ms']:.2f} ms, s8 {g['lut']['s8_ms']:.2f} ms"
    )
    out["speedup"] = {
        "cnn": out["cnn"]["speedup_s8cpu"],
        "head": out["head"]["speedup_s8cpu"],
        "graph": g["speedup_s8"],
    }
    out["speedup_old"] = {"cnn": out["cnn"]["speedup_s8"], "head": out["head"]["speedup_s8"]}
    out["size_bytes"] = {
        f: [fp32.file(f).stat().st_size, variants["s8"].file(f).stat().st_size]
        for f in ("cnn.onnx", "head.onnx", "graph.npz")
    }
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--configs", default="tiny,paper", help="comma-separated (default tiny,paper)")
    p.add_argument("--frames", type=int, default=4, help="calibration / timing frames (default 4)")
    p.add_argument("--reps", type=int, default=20, help="timing passes, the best is kept (20)")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="threads of onnxruntime, BLAS and numba (default 1: stable on a shared machine; "
        "0: each library's default)",
    )
    p.add_argument("--work", type=Path, default=None, help="work folder (default: a temp dir)")
    add_providers_argument(p)


def run(args: argparse.Namespace) -> dict:
    from eventad.runtime.core.errors import InputError

    if args.frames < 1 or args.reps < 1 or args.threads < 0:
        raise InputError("--frames/--reps/--threads", "", expected=">= 1, >= 1, >= 0")
    providers = apply_providers(args)
    threads = args.threads or None
    if threads:  # before numpy / numba start their thread pools (when not yet loaded)
        names = ["OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"]
        if "numba" not in sys.modules:
            names.append("NUMBA_NUM_THREADS")
        for var in names:
            os.environ.setdefault(var, str(threads))
    from eventad.quantize.report import cpu_features
    from eventad.runtime.graph.int8_layers import set_integer_matmul_threads

    def log(s: str) -> None:
        if not getattr(args, "quiet", False):
            print(s, file=sys.stderr, flush=True)

    work = args.work or Path(tempfile.mkdtemp(prefix="eventad-bench-quantize-"))
    work.mkdir(parents=True, exist_ok=True)
    set_integer_matmul_threads(threads)
    if threads:  # numpy (and its BLAS pool) is loaded by now: the env variables came too late
        from eventad.runtime.core.threads import graph_threads

        graph_threads(threads)
    t0 = time.perf_counter()
    results: dict = {
        "kind": "quantize",
        "cpu": cpu_features(),
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "reps": args.reps,
        "threads": threads or "library defaults",
        "providers": providers,
        "configs": [],
    }
    for name in args.configs.split(","):
        results["configs"].append(
            bench_config(name, work, args.frames, args.reps, log, threads, None)
        )
    first = results["configs"][0]
    results["speedup"] = first["speedup"]  # the first config's (by_config: every config's)
    results["speedup_by_config"] = {r["config"]: r["speedup"] for r in results["configs"]}
    results["load_average_after"] = [round(v, 2) for v in os.getloadavg()]
    results["seconds"] = round(time.perf_counter() - t0, 1)
    return results


def format_human(results: dict) -> str:
    lines = [
        f"CPU: {results['cpu']['model']} ({os.cpu_count()} logical, threads "
        f"{results['threads']}), AVX-512 VNNI "
        f"{'yes' if results['cpu']['avx512_vnni'] else 'no'}, AVX-VNNI "
        f"{'yes' if results['cpu']['avx_vnni'] else 'no'}; load average "
        f"{results['load_average']}",
        f"{'config':7s} {'component':10s} {'fp32 ms':>9s} {'s8 ms':>9s} {'s8cpu ms':>9s} "
        f"{'u8 ms':>9s} {'s8 x':>6s} {'s8cpu x':>7s} {'u8 x':>6s}",
    ]
    for r in results["configs"]:
        for comp, row in (("cnn", r["cnn"]), ("head", r["head"])):
            lines.append(
                f"{r['config']:7s} {comp:10s} {row['fp32_ms']:9.3f} {row['s8_ms']:9.3f} "
                f"{row['s8cpu_ms']:9.3f} {row['u8_ms']:9.3f} {row['speedup_s8']:6.2f} "
                f"{row['speedup_s8cpu']:7.2f} {row['speedup_u8']:6.2f}"
            )
        for comp, row in (("gnn", r["gnn"]), ("gnn LUT", r["gnn"]["lut"])):
            lines.append(
                f"{r['config']:7s} {comp:10s} {row['fp32_ms']:9.3f} {row['s8_ms']:9.3f} "
                f"{'-':>9s} {row['u8_ms']:9.3f} {row['speedup_s8']:6.2f} {'-':>7s} "
                f"{row['speedup_u8']:6.2f}"
            )
        lines.append(f"{r['config']}: speedup {r['speedup']} (old code: {r['speedup_old']})")
    return "\n".join(lines)
