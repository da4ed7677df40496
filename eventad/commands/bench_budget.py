"""`eventad bench budget`: does the budget model predict what the runtime achieves here?

Per config (default tiny and paper, random-init bundles exported into a temp folder unless given
with --bundle CONFIG=DIR; any built-in config, runtime/configs/*.toml), in one process, on a
clip at the bundle's own sensor size (simulated once per size: rush-out, seed 0, --sim-frames
frames; or --clip, which must match every config's sensor):

1. calibrate this host with that bundle (runtime/capacity/host_calibration.py; with async, also
   runtime/capacity/async_calibration.py) before the runs and again after them; the host profile takes the
   mean of the two (a shared host drifts). The graph stage (batch) and the incremental updates
   (async) are timed at the clip's midpoint: outside the first --frames frames when the clip is
   long enough, but the same stream;
2. work on the span of the first --frames frames: batch graphs (budget.measure_event_graph) for
   the batch runtime; the asynchronous runtime's counters (async_work.measure_async_work, with
   the frames' fusion maps, so the counts equal the run's) for the async runtime;
3. predicted events/s = R / u, u = binding utilisation of the host profile at the fixed load R
   (fp32, engine total), R = events of the span / its stream duration; u is the predicted
   seconds of work per second of stream, so R / u is the max-speed event rate;
4. measured events/s = events / wall time of runtime/loops/batch.run_clip (batch: `eventad run`)
   or of runtime/loops/realtime.run_clip_async at max speed (`eventad run --mode async --max-speed`);
5. prediction_error = predicted / measured - 1 (positive: the model is optimistic). The
   per-config top-level keys are those of the async run (the batch run's when only batch runs).

Async also compares per-update latencies: predicted (overhead + counted MACs / calibrated rate,
plus the CNN at frames and the head at ticks) against those the run recorded.
No constant is fitted to the measured run: the profile comes from the calibration only.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from eventad.commands.cadence import add_cadence_arguments, cadence
from eventad.runtime.core.errors import InputError

HELP = "predicted (budget + host calibration) vs measured events/s of the batch runtime"
TARGET_ERROR = 0.15
SIM_FRAMES = 60  # the simulator's default clip: 3 s at 20 fps
MIN_SIM_FRAMES = 30  # rush-out needs 1.5 s


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--clip",
        metavar="DIR",
        help="simulated clip folder at every config's sensor size (default: simulate "
        "rush-out, seed 0, at each config's sensor size, in a temp dir)",
    )
    p.add_argument(
        "--sim-frames",
        type=int,
        default=SIM_FRAMES,
        help=f"frames of each simulated clip (default {SIM_FRAMES}; rush-out needs >= "
        f"{MIN_SIM_FRAMES} at 20 fps); with --frames, what keeps a run small",
    )
    p.add_argument(
        "--bundle",
        action="append",
        default=[],
        metavar="CONFIG=DIR",
        help="use this bundle for CONFIG (default: export --random-init tiny, paper)",
    )
    p.add_argument("--configs", default="tiny,paper", help="comma-separated (default tiny,paper)")
    p.add_argument("--frames", type=int, default=20, help="frames of the clip to run (default 20)")
    p.add_argument(
        "--quick-calibration",
        action="store_true",
        help="calibrate with the small sizes (less accurate)",
    )
    p.add_argument(
        "--modes",
        default="batch,async",
        help="runtimes to validate: batch (eventad run), async (eventad run --mode "
        "async --max-speed), or both (default)",
    )
    add_cadence_arguments(p)
    p.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="calibrate-and-run trials per config; the median error is reported (default 1)",
    )


def _cli(*argv: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "eventad.cli", *argv], capture_output=True, text=True
    )
    if proc.returncode != 0:
        raise InputError(f"eventad {argv[0]}", proc.stderr.strip()[-500:] or "failed")


def _bundles(args: argparse.Namespace, configs: list[str], tmp: Path) -> dict[str, Path]:
    given = {}
    for item in args.bundle:
        name, sep, folder = item.partition("=")
        if not sep or not folder:
            raise InputError("--bundle", "", expected="CONFIG=DIR", got=item)
        given[name] = Path(folder)
    out = {}
    for c in configs:
        if c not in given:
            given[c] = tmp / f"bundle-{c}"
            _cli("export", "--random-init", "--config", c, "--out", str(given[c]))
        out[c] = given[c]
    return out


def _sensor(bundle) -> tuple[int, int]:
    """(width, height) of a bundle's config."""
    return bundle.config.sensor.width, bundle.config.sensor.height


def _clips(args: argparse.Namespace, bundles: dict[str, Any], tmp: Path) -> dict[str, Any]:
    """config -> its clip: ``--clip`` (checked against every config's sensor), else one
    simulated rush-out clip (seed 0, ``--sim-frames``) per distinct sensor size."""
    from eventad.runtime.io.clip_folders import read_clip

    if args.clip:
        clip = read_clip(args.clip)
        for config, bundle in bundles.items():
            if (clip.width, clip.height) != _sensor(bundle):
                w, h = _sensor(bundle)
                raise InputError(
                    Path(args.clip) / "clip.json",
                    f"clip sensor differs from config {config}'s",
                    field="sensor",
                    expected=f"{w}x{h} (or leave --clip out: a clip is simulated per sensor size)",
                    got=f"{clip.width}x{clip.height}",
                )
        return dict.fromkeys(bundles, clip)
    by_size: dict[tuple[int, int], Any] = {}
    out = {}
    for config, bundle in bundles.items():
        w, h = _sensor(bundle)
        if (w, h) not in by_size:
            clip_dir = tmp / f"clip-{w}x{h}"
            _cli(
                "simulate", "--scenario", "rush-out", "--seed", "0", "--frames",
                str(args.sim_frames), "--width", str(w), "--height", str(h),
                "--out", str(clip_dir), "--quiet",
            )  # fmt: skip
            by_size[w, h] = read_clip(clip_dir)
        out[config] = by_size[w, h]
    return out


def _span(clip, frames: int):
    """(clip cut to its first ``frames`` frames and their events, events of the span, stream s).
    The span is (first frame - 1 / fps, last frame]: the events the batch runtime uses."""
    import numpy as np

    n = min(frames, clip.n_frames)
    times = clip.frame_times_us[:n]
    t = clip.events["t"]
    lo = np.searchsorted(t, times[0] - 1e6 / clip.fps, side="right")
    hi = np.searchsorted(t, times[-1], side="right")
    span = clip.events[lo:hi]
    sub = dataclasses.replace(
        clip, frame_times_us=times, frame_paths=clip.frame_paths[:n], events=span
    )
    return sub, span, n / clip.fps


def _prediction(
    config: str, mode: str, rate: float, row: dict, measured: float, work, extra: dict
) -> dict[str, Any]:
    util = row["binding_utilisation"]["normal"]
    predicted = rate / util
    err = predicted / measured - 1.0
    return {
        "config": config,
        "mode": mode,
        "stream_ev_per_s": rate,
        "predicted_events_per_s": predicted,
        "measured_events_per_s": measured,
        "prediction_error": err,
        "within_target": abs(err) <= TARGET_ERROR,
        "bound": row["bound"],
        "predicted_s_per_stream_s": util,
        "graph_mflops_per_event": 2 * work.graph_macs_per_event / 1e6,
        "efficiency": row["efficiency"],
        **extra,
    }


def _batch(config: str, bundle, clip, frames: int) -> Callable[[Any], dict[str, Any]]:
    """Batch runtime: work from the batch graphs of the span, measured by run_clip now;
    returns the prediction to make once the host profile is known."""
    import numpy as np

    from eventad.runtime.capacity.budget import (
        BudgetOptions,
        StreamLoad,
        estimate_work,
        evaluate_chip,
        measure_event_graph,
        model_spec_from_manifest,
    )
    from eventad.runtime.loops.batch import OnnxBackend, run_clip

    sub, span, stream_s = _span(clip, frames)
    rate = span.shape[0] / stream_s
    objects = float(np.mean([len(sub.boxes_at_frame(i)[0]) for i in range(sub.n_frames)]))
    graph = measure_event_graph(span, bundle.manifest, source=f"{config} clip span")
    options = BudgetOptions(
        precision="fp32",
        engine="total",
        fps=clip.fps,
        mode="batch",
        objects=int(round(objects)),
        power_modes=False,
    ).check()
    model = model_spec_from_manifest(bundle.manifest)
    work = estimate_work(model, options, graph)
    res = run_clip(sub, OnnxBackend(bundle), bundle.config, decode=True)
    measured = span.shape[0] / res.wall_s
    lat = {k: float(np.sum(v)) / 1e3 / stream_s for k, v in res.latency_ms.items()}

    def finish(profile) -> dict[str, Any]:
        row = evaluate_chip(profile, work, StreamLoad.fixed(rate), options, model)[0]
        return _prediction(
            config,
            "batch",
            rate,
            row,
            measured,
            work,
            {
                "frames": sub.n_frames,
                "events": int(span.shape[0]),
                "stream_s": stream_s,
                "objects_per_frame": objects,
                "measured_s_per_stream_s": lat,
                "measured_with": "runtime/loops/batch.run_clip (eventad run --mode batch)",
            },
        )

    return finish


def _async(
    config: str, bundle, clip, frames: int, micro_batch_ms: float, head_rate_ms: float | None
) -> Callable[[Any], dict[str, Any]]:
    """Asynchronous runtime: work from its own counters on the span (with the frames' fusion
    maps, so the counts are the run's), measured by run_clip_async at max speed now; returns
    the prediction to make once the host profile is known."""
    import numpy as np

    from eventad.runtime.capacity.budget import (
        BudgetOptions,
        estimate_work,
        model_spec_from_manifest,
    )
    from eventad.runtime.capacity.layer_macs import measure_async_work
    from eventad.runtime.loops.batch import OnnxBackend
    from eventad.runtime.loops.realtime import RealtimeOptions, run_clip_async, stream_span
    from eventad.runtime.model.preprocess import preprocess_image

    sub, span, _ = _span(clip, frames)
    t0, t1 = stream_span(span["t"], sub.frame_times_us)
    stream_s = (t1 - t0) / 1e6
    rate = span.shape[0] / stream_s
    objects = float(np.mean([len(sub.boxes_at_frame(i)[0]) for i in range(sub.n_frames)]))
    backend = OnnxBackend(bundle)
    img = bundle.config.image

    def maps(i: int):
        frame = preprocess_image(sub.frame(i), img)
        return backend.image(frame)[0]

    mb_us = int(round(micro_batch_ms * 1000))
    counted = measure_async_work(
        span,
        backend.gnn,
        bundle.config.graph.window_us,
        micro_batch_us=mb_us,
        head_rate_ms=head_rate_ms,
        frame_times_us=sub.frame_times_us,
        frame_maps=maps,
        source=f"{config} clip span",
    )
    options = BudgetOptions(
        precision="fp32",
        engine="total",
        fps=clip.fps,
        mode="async",
        micro_batch_ms=micro_batch_ms,
        head_rate_ms=head_rate_ms,
        objects=int(round(objects)),
        power_modes=False,
    ).check()
    model = model_spec_from_manifest(bundle.manifest)
    work = estimate_work(model, options, async_work=counted)
    opts = RealtimeOptions(micro_batch_us=mb_us, head_rate_ms=head_rate_ms, max_speed=True)
    res = run_clip_async(sub, backend, bundle.config, opts)
    measured = res.summary()["events_processed"] / res.wall_s
    got = np.array([u["latency_ms"] for u in res.updates])
    return lambda profile: _async_prediction(
        config,
        profile,
        work,
        options,
        model,
        rate,
        measured,
        counted,
        got,
        res.macs,
        {
            "frames": sub.n_frames,
            "events": int(span.shape[0]),
            "stream_s": stream_s,
            "objects_per_frame": objects,
            "updates": counted.updates,
            "micro_batch_ms": micro_batch_ms,
            "head_rate_ms": head_rate_ms,
        },
    )


def _async_prediction(
    config: str,
    profile,
    work,
    options,
    model,
    rate: float,
    measured: float,
    counted,
    got,
    run_macs: int,
    extra: dict[str, Any],
) -> dict[str, Any]:
    import numpy as np

    from eventad.runtime.capacity.budget import (
        FLOPS_PER_MAC,
        StreamLoad,
        evaluate_chip,
        update_service_s,
    )

    row = evaluate_chip(profile, work, StreamLoad.fixed(rate), options, model)[0]
    # per update: overhead + its counted MACs at the calibrated rate (+ CNN/head at frames and
    # ticks), against the update latencies the run recorded
    eff, peak = row["efficiency"], row["available_tops"] * 1e12
    lat = row["latency"]
    per_update = 1e3 * update_service_s(  # the budget's own per-update model, per update
        np.asarray(counted.update_macs, np.float64),
        eff["gather"] * peak,
        overhead_s=eff.get("update_overhead_us", 0.0) / 1e6,
        head_ticks=np.asarray(counted.update_is_head_tick, np.float64),
        head_tick_s=FLOPS_PER_MAC * work.head_tick_macs / (eff["dense"] * peak),
        frames=np.asarray(counted.update_is_frame, np.float64),
        frame_s=lat["frame_ms"] / 1e3,
    )
    latency = {
        "predicted_p50": float(np.percentile(per_update, 50)),
        "measured_p50": float(np.percentile(got, 50)),
        "predicted_p99": float(np.percentile(per_update, 99)),
        "measured_p99": float(np.percentile(got, 99)),
        "predicted_mean": float(per_update.mean()),
        "measured_mean": float(got.mean()),
    }
    return _prediction(
        config,
        "async",
        rate,
        row,
        measured,
        work,
        {
            **extra,
            "counted_macs": counted.macs,
            "run_macs": run_macs,
            "counters_match_run": counted.macs == run_macs,
            "update_latency_ms": latency,
            "measured_with": "runtime/loops/realtime.run_clip_async, max speed "
            "(eventad run --mode async --max-speed)",
        },
    )


def _mean_measurements(before: list, after: list) -> list:
    """Each measurement with the mean of its seconds in two calibrations (same work)."""
    from eventad.runtime.capacity.host_calibration import Measurement

    by_name = {m.name: m for m in after}
    return [
        Measurement(
            m.name,
            m.work,
            (m.seconds + by_name[m.name].seconds) / 2,
            m.detail + "; mean of the calibrations before and after the runs",
        )
        for m in before
    ]


def _trial(
    config: str,
    bundle,
    clip,
    frames: int,
    quick: bool,
    tmp: Path,
    modes: list[str],
    micro_batch_ms: float,
    head_rate_ms: float | None,
) -> dict[str, Any]:
    """Calibrate, run, calibrate again; predict with the mean of the two calibrations (a
    shared host drifts: the bracket keeps calibration and run at the same time)."""
    from eventad.runtime.capacity.async_calibration import measure_async
    from eventad.runtime.capacity.chip_profiles import load_profile
    from eventad.runtime.capacity.host_calibration import (
        CalibrateOptions,
        calibrate,
        clip_window,
        write_host_profile,
    )

    window = clip_window(clip.events, bundle.manifest["graph"]["window_us"])
    extra = []
    if "async" in modes:
        extra.append(
            lambda: measure_async(
                bundle,
                clip.events,
                micro_batch_us=int(round(micro_batch_ms * 1000)),
                segment_us=100_000 if quick else 250_000,
            )
        )
    opts = CalibrateOptions.quick() if quick else CalibrateOptions()
    before = calibrate(opts, bundle, window, extra=extra)
    finish = {}
    if "batch" in modes:
        finish["batch"] = _batch(config, bundle, clip, frames)
    if "async" in modes:
        finish["async"] = _async(config, bundle, clip, frames, micro_batch_ms, head_rate_ms)
    after = calibrate(opts, bundle, window, extra=extra)
    meas = _mean_measurements(before, after)
    profile = load_profile(write_host_profile(tmp / f"host-{config}.toml", meas))
    out: dict[str, Any] = {
        "host_profile": {
            "peak_tflops": profile.headline.value,
            "measurements": [
                {
                    "name": m.name,
                    "rate_per_s": m.rate,
                    "rate_before": b.rate,
                    "rate_after": a.rate,
                    "detail": m.detail,
                }
                for m, b, a in zip(meas, before, after, strict=True)
            ],
        }
    }
    for mode, fn in finish.items():
        out[mode] = fn(profile)
    return out


def _one(
    config: str,
    bundle,
    clip,
    frames: int,
    quick: bool,
    tmp: Path,
    modes: list[str],
    micro_batch_ms: float,
    head_rate_ms: float | None,
    repeats: int = 1,
) -> dict[str, Any]:
    """``repeats`` trials (calibration + runs each); per mode the trial with the median
    prediction error is reported, every trial's error is listed (``errors``)."""
    import numpy as np

    trials = [
        _trial(config, bundle, clip, frames, quick, tmp, modes, micro_batch_ms, head_rate_ms)
        for _ in range(repeats)
    ]
    out: dict[str, Any] = {
        "config": config,
        "bundle": str(bundle.path),
        "sensor": "{}x{}".format(*_sensor(bundle)),
        "clip_events": int(clip.events.size),
        "repeats": repeats,
    }
    for mode in modes:
        errs = [t[mode]["prediction_error"] for t in trials]
        k = int(np.argsort(errs)[(len(errs) - 1) // 2])  # the median trial (lower for even n)
        out[mode] = {
            **trials[k][mode],
            "errors": errs,
            "within_target_all": all(abs(e) <= TARGET_ERROR for e in errs),
        }
        out.setdefault("host_profile", trials[k]["host_profile"])
    primary = "async" if "async" in modes else "batch"  # `eventad run --max-speed` is async
    out["primary_mode"] = primary
    for key in (
        "predicted_events_per_s",
        "measured_events_per_s",
        "prediction_error",
        "within_target",
    ):
        out[key] = out[primary][key]
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    from eventad.runtime.model.bundle import load_bundle

    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    if not configs:
        raise InputError("--configs", "", expected="tiny,paper or a subset", got=args.configs)
    if args.frames < 1:
        raise InputError("--frames", "", expected=">= 1", got=args.frames)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or any(m not in ("batch", "async") for m in modes):
        raise InputError("--modes", "", expected="batch,async or one of them", got=args.modes)
    micro_batch_ms, head_rate_ms = cadence(args)
    if args.repeats < 1:
        raise InputError("--repeats", "", expected=">= 1", got=args.repeats)
    if not args.clip and args.sim_frames < MIN_SIM_FRAMES:
        raise InputError(
            "--sim-frames",
            "rush-out needs 1.5 s",
            expected=f">= {MIN_SIM_FRAMES}",
            got=args.sim_frames,
        )
    with tempfile.TemporaryDirectory(prefix="eventad-bench-budget-") as d:
        tmp = Path(d)
        bundles = {c: load_bundle(f) for c, f in _bundles(args, configs, tmp).items()}
        clips = _clips(args, bundles, tmp)
        results = [
            _one(
                c,
                bundles[c],
                clips[c],
                args.frames,
                args.quick_calibration,
                tmp,
                modes,
                micro_batch_ms,
                head_rate_ms,
                args.repeats,
            )
            for c in configs
        ]
    return {
        "kind": "budget",
        "clip": str(
            args.clip or f"simulated rush-out seed 0, {args.sim_frames} frames, per sensor"
        ),
        "target_error": TARGET_ERROR,
        "configs": {r["config"]: r for r in results},
        "note": "host profile from calibration kernels only; nothing fitted to the run",
    }


def format_human(result: dict[str, Any]) -> str:
    lines = [
        f"{'config':<8} {'mode':<6} {'predicted ev/s':>15} {'measured ev/s':>14} "
        f"{'error':>8}  bound      notes"
    ]
    for c, r in result["configs"].items():
        for mode in ("batch", "async"):
            if mode not in r:
                continue
            m = r[mode]
            note = ""
            if mode == "async":
                lat = m["update_latency_ms"]
                note = (
                    f"update latency p50 predicted {lat['predicted_p50']:.3g} / measured "
                    f"{lat['measured_p50']:.3g} ms; counters match run: "
                    f"{m['counters_match_run']}"
                )
            if len(m.get("errors", [])) > 1:
                note += "; errors " + " ".join(f"{e:+.1%}" for e in m["errors"])
            lines.append(
                f"{c:<8} {mode:<6} {m['predicted_events_per_s']:15.4g} "
                f"{m['measured_events_per_s']:14.4g} {m['prediction_error']:+8.1%}  "
                f"{m['bound']:<10} {note}"
            )
    return "\n".join(lines)
