"""`eventad bench async`: throughput, latency, work and overload of the asynchronous runtime.

Arguments, the run and the table only; the measurements are eventad/benchmarks/async_runtime.py.

Measured per config (tiny, paper; bundles exported from random init unless given) on the events
of a simulated rush-out clip (seed 0), graph branch only unless said otherwise; every
throughput run first processes ``--warm-s`` of stream untimed (``warm_s``: compilation, and
the kernel-mode offset caches filled as in a running deployment):

* ``events_per_s``: events processed per wall second at full speed into the config's window at
  50 ms micro-batches on every core; ``events_per_s_by_threads`` {"1", "<cores>"} the same at 1
  thread and at every core, ``events_per_s_by_threads_5ms`` at 5 ms micro-batches, each the
  median of ``--repeats`` alternating runs (``thread_speedup`` {"50ms", "5ms"}: their ratio;
  ``identical_across_threads``: the outputs' SHA-256 agree in every run, the pipelined runs
  included); ``events_per_s_pipelined`` {"50ms", "5ms"}: every core with stages 1..4 of each
  update beside the next one (``IncrementalGNN(pipeline=True)``), in the same alternation, and
  its speedups over 1 thread and over the eager run at every core, ``cores_busy`` (process CPU
  seconds / wall seconds of the 1-thread, eager and pipelined runs), Amdahl's p through it (and
  host-normalised), ``cpu_limit``: what every core gives at the 1-thread run's CPU
  microseconds per event (``events_per_s_limit`` = cores x 1e6 / that) and the pipelined run's
  ``fraction_of_limit`` = (cores busy / cores) / ``cpu_per_event_vs_1_thread``, with per part
  of an update (medians over the repeats) the CPU ms of its thread at 1 thread and pipelined and
  the pipelined wall ms off the CPU (each run also holds ``cpu_us_per_event``,
  ``stage_cpu_ms`` and ``stage_off_cpu_ms``);
  ``stages.parallel_fraction_structural_pipelined``: 1 - (the longer serial
  lane: the update's own thread or the worker's pool-1 features and stages 1..4) / the 1-thread
  time, with its predictions (``pipelined_lanes`` holds the lanes' 1-thread ms);
  ``scaling_model`` / ``scaling_model_5ms``: Amdahl's law fitted to the totals
  (``parallel_fraction``, ``predicted_speedup`` at 4, 8, 12 cores) and, under ``stages``, per
  part of an update its serial (1 thread) and parallel ms, speedup and share p, the update's p
  fitted from the parts, the host's own parallel speedup on an ideal kernel in the same run
  (``host_parallel_speedup``: a shared machine gives less than its core count), p with that
  speedup as the core count (``parallel_fraction_host_normalised``), the structural p (the
  1-thread time share of the parts that split over the threads: the tiled search and the spline
  kernels; ``parallel_fraction_structural``) and the predictions of each; ``stage_ms``: mean
  ms per 50 ms update by part (graph build, its tiled neighbour search
  ``graph_build.search``, row insertion, stage-0 and pool-1 bookkeeping, pooled stages, the
  spline kernels of each stage, the rest; timed by the runtime itself:
  ``IncrementalGNN.timer``, a ``StageTimer`` over ``UPDATE_PARTS``), ``stage_ms_by_threads`` /
  ``stage_ms_5ms_by_threads`` the same per thread count; ``events_per_s_by_micro_batch``
  at 1, 5, 50 ms; ``batch_latency_ms`` {p50, p99}: time of one 5 ms micro-batch update;
* ``incremental_vs_recompute``: a 1 s window, then one 50 ms micro-batch (with the expiry it
  causes): cost of the incremental update vs a from-scratch pass over the new window, in MACs
  and in wall time (our engine from empty, and the batch runtime ``GraphNetwork.run``); what
  bounds it: ``macs_ceiling`` (the new events' own stage-0 rows), per pooled stage its live
  nodes, the rows whose inputs changed, moved or whose in-edges changed and the rows
  recomputed (``pooled_stages``), ``macs_without_pooled`` (the ratio with free pooled stages)
  and ``pooled_macs_allowed`` for ``target_0_9_ceiling`` (negative: out of reach); the
  clip's rate rises over time, so ``incremental_vs_recompute_constant_rate`` repeats it on a
  synthetic 0.5 Mev/s stream (the window then holds 20 micro-batches' worth of events), and
  ``incremental_vs_recompute_localized`` on one whose activity stays in 4 moving blobs;
* ``macs_per_event``: DAGr/AEGNN style, all events but the last processed, then the last alone
  (repeated for ``--single-events`` events), mean and per layer; plus the sustained MACs per
  event of the 5 ms run;
* ``achieved_gmacs_per_s`` (all layers, 5 ms run), ``lut_gmacs_per_s`` (the LUT-mode layers'
  kernel time) and ``host_peak_gmacs_per_s`` (dense float32 matmul, 2048^3, best of 5);
* ``overload``: a synthetic stream at 10x the sustained 5 ms rate for ``--overload-s`` of stream
  time, paced in real time, drop-oldest, in a child process: drops, lag, peak RSS vs the bound;
* ``detection``: rush-out clips (``--seeds``), tiny bundle, full loop (CNN, head) at full speed,
  with head updates every 5 ms and at frames only, in stream time from the anomaly onset (the
  first frame showing the risky object) to the first risky-track evaluation that meets a
  criterion: ``per_seed`` score above the highest score any track had before the onset;
  ``score_rise`` 0.005 above its score at the onset frame; ``score_change`` moved by 0.001
  either way (the first time the head output reflects post-onset events); ``half_excursion``
  half way from the onset score to the risky track's most extreme later score (both runs);
  ``fixed_0.5``.
  With a random-init bundle only the timing criteria mean anything.

The machine's load average is recorded: timings from a shared machine are lower bounds.
"""

from __future__ import annotations

import argparse

HELP = "asynchronous runtime: events/s, latency, incremental vs recompute, MACs, overload"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--configs", default="tiny,paper", help="comma-separated (default tiny,paper)")
    p.add_argument(
        "--bundle",
        action="append",
        default=[],
        metavar="CONFIG=PATH",
        help="use this bundle for a config instead of a random-init export",
    )
    p.add_argument(
        "--stream-s",
        type=float,
        default=0.5,
        help="stream seconds per throughput run (default 0.5)",
    )
    p.add_argument(
        "--warm-s",
        type=float,
        default=1.0,
        help="stream seconds each throughput run processes before it is timed, so the "
        "kernel-mode offset caches are filled as in a running deployment (default 1.0)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="alternating 1-thread / all-core throughput runs per micro-batch size; medians "
        "(default 3)",
    )
    p.add_argument(
        "--single-events",
        type=int,
        default=100,
        help="events processed one at a time for macs_per_event (default 100)",
    )
    p.add_argument(
        "--overload-s",
        type=float,
        default=10.0,
        help="stream seconds of the 10x overload run (default 10; 0 = skip)",
    )
    p.add_argument("--seeds", default="0,1,2", help="rush-out seeds for detection delays")
    p.add_argument(
        "--skip-batch-runtime",
        action="store_true",
        help="do not time GraphNetwork.run on the 1 s window",
    )
    p.add_argument(
        "--parts",
        default="graph,overload,detection",
        help="what to run: graph (throughput, ratios, MACs), overload, detection",
    )


def run(args: argparse.Namespace) -> dict:
    import os
    import tempfile
    from pathlib import Path

    from eventad.benchmarks.async_runtime import run_all
    from eventad.benchmarks.fixtures import random_init_bundle, simulated_clip
    from eventad.runtime.core.errors import InputError

    configs = [c for c in args.configs.split(",") if c]
    given = {}
    for item in args.bundle:
        if "=" not in item:
            raise InputError("--bundle", "", expected="CONFIG=PATH", got=repr(item))
        k, v = item.split("=", 1)
        given[k] = v
    seeds = [int(s) for s in args.seeds.split(",") if s != ""]
    parts = {p for p in args.parts.split(",") if p}
    if parts - {"graph", "overload", "detection"}:
        raise InputError("--parts", "", expected="graph, overload, detection", got=args.parts)
    if "overload" in parts and "graph" not in parts:
        raise InputError("--parts", "overload needs graph (it runs at 10x the measured rate)")
    if "detection" not in parts:
        seeds = []
    overload_s = args.overload_s if "overload" in parts else 0.0
    with tempfile.TemporaryDirectory(prefix="eventad-bench-") as tmp:
        tmp = Path(tmp)
        bundles = {c: Path(given[c]) if c in given else random_init_bundle(c, tmp) for c in configs}
        clip_dirs = {
            s: simulated_clip(tmp / f"rush-out-{s}", seed=s) for s in sorted(set(seeds) | {0})
        }
        result = run_all(
            bundles,
            clip_dirs,
            simulate_at=lambda w, h: simulated_clip(tmp / f"rush-out-0-{w}x{h}", width=w, height=h),
            stream_s=args.stream_s,
            single_events=args.single_events,
            overload_s=overload_s,
            seeds=seeds,
            batch_runtime=not args.skip_batch_runtime,
            graph="graph" in parts,
            repeats=max(1, args.repeats),
            warm_s=args.warm_s,
        )
    result["kind"] = "async"
    result["load_average"] = list(os.getloadavg())
    return result


def format_human(r: dict) -> str:
    if not r.get("configs"):
        return _format_detection(r)
    lines = [
        f"host peak {r['host_peak_gmacs_per_s']:.1f} GMAC/s (dense fp32 matmul), "
        f"load average {r['load_average'][0]:.1f}"
    ]
    head = (
        f"{'config':7s} {'ev/s 1ms':>10s} {'ev/s 5ms':>10s} {'ev/s 50ms':>10s} "
        f"{'p50 ms':>7s} {'p99 ms':>7s} {'inc/rec*':>8s} {'MAC/ev':>9s} {'GMAC/s':>7s} "
        f"{'LUT %pk':>7s}"
    )
    lines.append(head)
    for name, c in r["configs"].items():
        e = c["events_per_s_by_micro_batch"]
        lines.append(
            f"{name:7s} {e['1ms']:10.0f} {e['5ms']:10.0f} {e['50ms']:10.0f} "
            f"{c['batch_latency_ms']['p50']:7.2f} {c['batch_latency_ms']['p99']:7.2f} "
            f"{c['incremental_vs_recompute_constant_rate']['macs']:8.1f} "
            f"{c['macs_per_event']['single_event_mean']:9.0f} "
            f"{c['achieved_gmacs_per_s']:7.2f} {100 * c['lut_fraction_of_peak']:6.1f}%"
        )
        for label, key, mkey in (
            ("50 ms", "events_per_s_by_threads", "scaling_model"),
            (" 5 ms", "events_per_s_by_threads_5ms", "scaling_model_5ms"),
        ):
            bt, model = c.get(key, {}), c.get(mkey, {})
            if bt:
                lines.append(f"        {label} by threads: " + _scaling_line(bt, model))
            pipe = (c.get("events_per_s_pipelined") or {}).get(label.strip().replace(" ", ""))
            if pipe:
                st = model.get("stages", {})
                lines.append(
                    f"        {label} pipelined ({pipe['threads']} threads, pool-1 features and "
                    f"stages 1..4 beside the next update): {pipe['events_per_s']:.0f} ev/s, "
                    f"{pipe['speedup_vs_1_thread']:.2f}x 1 thread, "
                    f"{pipe['speedup_vs_eager']:.2f}x eager; cores busy "
                    + " / ".join(f"{v:.2f}" for v in pipe["cores_busy"].values())
                    + " (1 thread / eager / pipelined); Amdahl p "
                    f"{pipe['parallel_fraction']:.2f}, normalised "
                    f"{pipe['parallel_fraction_host_normalised']:.2f}; structural p "
                    f"{st.get('parallel_fraction_structural_pipelined', 0.0):.2f} -> "
                    + ", ".join(
                        f"{k} cores {v:.2f}x"
                        for k, v in st.get("predicted_speedup_structural_pipelined", {}).items()
                    )
                    + (
                        f"; 2 cores, lanes unshared <= {two['speedup_unshared']:.2f}x (caller "
                        f"{two['caller_lane_ms']:.1f} ms, worker + pool 1 {two['chain_ms']:.1f} ms)"
                        if (two := st.get("pipelined_two_cores"))
                        else ""
                    )
                )
            if pipe and (lim := pipe.get("cpu_limit")):
                lines.append(f"        {label} " + _cpu_limit_line(lim))
            st = model.get("stages")
            if st and label == "50 ms":
                lines.append(
                    "        ms per 50 ms update, serial / parallel: "
                    + ", ".join(
                        f"{k} {v['serial_ms']:.1f}/{v['parallel_ms']:.1f}"
                        for k, v in st["stages"].items()
                    )
                )
        ivr = c.get("incremental_vs_recompute", {})
        if "pooled_stages" in ivr:
            first = next(iter(ivr["pooled_stages"].items()), None)
            lines.append(
                f"        inc/rec MACs (clip, 50 ms after 1 s): {ivr['macs']:.2f}, ceiling "
                f"{ivr['macs_ceiling']:.2f}, 0.9 x ceiling {ivr['target_0_9_ceiling']:.2f}; "
                f"free pooled stages would give {ivr['macs_without_pooled']:.2f}"
                + (
                    f"; {first[0]} inputs changed on {first[1]['inputs_changed']} of "
                    f"{first[1]['alive']} nodes"
                    if first
                    else ""
                )
            )
        sm = c.get("stage_ms")
        if sm:
            lines.append(
                "        ms per 50 ms update: "
                + ", ".join(f"{k} {v:.1f}" for k, v in sm.items() if k != "total")
                + f"; total {sm['total']:.1f}"
            )
        ov = c.get("overload")
        if ov:
            lines.append(
                f"        overload {ov['rate_hz'] / 1e6:.2f} Mev/s for "
                f"{ov['stream_s']} s: "
                f"dropped {ov['events_dropped']}/{ov['events_in']}, lag p99 "
                f"{ov['lag_ms']['p99']:.0f} ms max {ov['lag_ms']['max']:.0f} ms, peak RSS "
                f"{ov['peak_rss_mb']:.0f} MB (state bound {ov['state_bound_mb']:.0f} MB)"
            )
    lines.append("inc/rec*: MAC ratio at a constant 0.5 Mev/s; MAC/ev: one event alone (DAGr)")
    return "\n".join(lines + [_format_detection(r)])


def _cpu_limit_line(lim: dict) -> str:
    """One line of ``cpu_limit``: the cores' limit at the 1-thread CPU cost, the pipelined
    run's share of it (cores busy, CPU per event), the caller's wait and the worker's CPU."""
    from eventad.benchmarks.async_runtime import BESIDE_PARTS

    parts = lim["parts"]
    wait = parts.get("stages1_4_wait", {}).get("off_cpu_ms", 0.0)
    w1 = sum(parts.get(k, {}).get("cpu_ms_1_thread", 0.0) for k in BESIDE_PARTS)
    wn = sum(parts.get(k, {}).get("cpu_ms", 0.0) for k in BESIDE_PARTS)
    return (
        f"{lim['cores']} cores at the 1-thread CPU cost ({lim['cpu_us_per_event_1_thread']:.2f} "
        f"us/event): <= {lim['events_per_s_limit']:.0f} ev/s; pipelined "
        f"{100 * lim['fraction_of_limit']:.0f}% of it (cores busy {lim['cores_busy']:.2f}, "
        f"CPU per event {lim['cpu_per_event_vs_1_thread']:.2f}x); per update the caller waits "
        f"{wait:.1f} ms off the CPU, the worker's parts take {w1:.1f} -> {wn:.1f} CPU ms"
    )


def _scaling_line(by_threads: dict, model: dict) -> str:
    """events/s per thread count, their ratio and the Amdahl fit (fraction, predictions)."""
    out = ", ".join(f"{k}: {v:.0f} ev/s" for k, v in by_threads.items())
    ks = sorted(by_threads, key=int)
    if len(ks) > 1 and by_threads[ks[0]]:
        out += f" ({by_threads[ks[-1]] / by_threads[ks[0]]:.2f}x)"
    st = model.get("stages")
    if st:
        pred = st["predicted_speedup_host_normalised"]
        out += (
            f"; Amdahl p {st['parallel_fraction']:.2f} (host gave "
            f"{st['host_parallel_speedup']:.2f}x on an ideal kernel; normalised p "
            f"{st['parallel_fraction_host_normalised']:.2f} -> "
            + ", ".join(f"{k} cores {v:.2f}x" for k, v in pred.items())
            + f"; structural p {st['parallel_fraction_structural']:.2f} -> "
            + ", ".join(
                f"{k} cores {v:.2f}x" for k, v in st["predicted_speedup_structural"].items()
            )
            + ")"
        )
    return out


def _format_detection(r: dict) -> str:
    lines = []
    d = r.get("detection")
    if d:
        for crit, label in (
            ("half_excursion", "half excursion"),
            ("per_seed", "calibrated threshold"),
            ("score_rise", "score rise"),
            ("score_change", "score change"),
            ("fixed_0.5", "score >= 0.5"),
        ):
            lines.append(
                f"detection delay ms ({label}): with inter-frame updates "
                f"{d['with_inter_frame'][crit]}, frames only {d['frames_only'][crit]}"
            )
    return "\n".join(lines)
