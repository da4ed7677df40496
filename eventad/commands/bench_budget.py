"""`eventad bench budget`: does the budget model predict what the batch runtime achieves here?

Per config (default tiny and paper, random-init bundles exported into a temp folder unless given
with --bundle CONFIG=DIR), in one process:

1. calibrate this host with that bundle (runtime/calibrate.py, full sizes) -> host profile; the
   graph stage is timed on one window at the clip's midpoint (outside the first --frames
   frames when the clip is long enough, but the same stream: say so when reporting);
2. measure the bundle's graph on the clip's events (budget.measure_event_graph);
3. predicted events/s = R / u, u = binding utilisation of the host profile at the fixed load R
   (fp32, engine total), R = events of the processed span / its stream duration; u is the
   predicted seconds of work per second of stream, so R / u is the max-speed event rate;
4. measured events/s = events of the span / wall time of runtime/pipeline.run_clip (batch
   runtime, onnxruntime CNN/head + numpy graph) on the first --frames frames;
5. prediction_error = predicted / measured - 1 (positive: the model is optimistic).

No constant is fitted to the measurement: the profile comes from the calibration kernels only.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from eventad.runtime.errors import InputError

HELP = "predicted (budget + host calibration) vs measured events/s of the batch runtime"
TARGET_ERROR = 0.15


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clip", metavar="DIR",
                   help="simulated clip folder (default: simulate rush-out, seed 0, in a temp dir)")
    p.add_argument("--bundle", action="append", default=[], metavar="CONFIG=DIR",
                   help="use this bundle for CONFIG (default: export --random-init tiny, paper)")
    p.add_argument("--configs", default="tiny,paper", help="comma-separated (default tiny,paper)")
    p.add_argument("--frames", type=int, default=20,
                   help="frames of the clip to run (default 20)")
    p.add_argument("--quick-calibration", action="store_true",
                   help="calibrate with the small sizes (less accurate)")


def _cli(*argv: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "eventad.cli", *argv], capture_output=True,
                          text=True)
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


def _one(config: str, folder: Path, clip, frames: int, quick: bool, tmp: Path) -> dict[str, Any]:
    import numpy as np

    from eventad.runtime.budget import (
        BudgetOptions,
        StreamLoad,
        estimate_work,
        evaluate_chip,
        measure_event_graph,
        model_spec_from_manifest,
    )
    from eventad.runtime.bundle import load_bundle
    from eventad.runtime.calibrate import (
        CalibrateOptions,
        calibrate,
        clip_window,
        write_host_profile,
    )
    from eventad.runtime.pipeline import OnnxBackend, run_clip
    from eventad.runtime.profiles import load_profile

    bundle = load_bundle(folder)
    cfg = bundle.config
    n = min(frames, clip.n_frames)
    times = clip.frame_times_us[:n]
    sub = dataclasses.replace(clip, frame_times_us=times, frame_paths=clip.frame_paths[:n])
    t = clip.events["t"]
    lo = np.searchsorted(t, times[0] - 1e6 / clip.fps, side="right")
    hi = np.searchsorted(t, times[-1], side="right")
    span_events = clip.events[lo:hi]
    stream_s = n / clip.fps
    rate = span_events.shape[0] / stream_s
    objects = float(np.mean([len(sub.boxes_at_frame(i)[0]) for i in range(n)]))

    window = clip_window(clip.events, bundle.manifest["graph"]["window_us"])
    meas = calibrate(CalibrateOptions.quick() if quick else CalibrateOptions(), bundle, window)
    profile = load_profile(write_host_profile(tmp / f"host-{config}.toml", meas))
    graph = measure_event_graph(span_events, bundle.manifest, source=f"{config} clip span")
    options = BudgetOptions(precision="fp32", engine="total", fps=clip.fps,
                            objects=int(round(objects)), power_modes=False).check()
    model = model_spec_from_manifest(bundle.manifest)
    work = estimate_work(model, options, graph)
    row = evaluate_chip(profile, work, StreamLoad.fixed(rate), options, model)[0]
    util = row["binding_utilisation"]["normal"]
    eff = row["efficiency"]
    peak = row["available_tops"] * 1e12
    pred_graph_s = 2 * work.graph_macs_per_event * rate / (eff["gather"] * peak)
    pred_frame_s = 2 * work.frame_macs * clip.fps / (eff["dense"] * peak)

    res = run_clip(sub, OnnxBackend(bundle), cfg, decode=True)
    measured = span_events.shape[0] / res.wall_s
    predicted = rate / util
    lat = {k: float(np.sum(v)) / 1e3 / stream_s for k, v in res.latency_ms.items()}
    return {
        "config": config, "bundle": str(folder), "frames": n, "events": int(span_events.shape[0]),
        "stream_s": stream_s, "stream_ev_per_s": rate, "objects_per_frame": objects,
        "predicted_events_per_s": predicted, "measured_events_per_s": measured,
        "prediction_error": predicted / measured - 1.0,
        "within_target": abs(predicted / measured - 1.0) <= TARGET_ERROR,
        "bound": row["bound"],
        "predicted_s_per_stream_s": {"graph": pred_graph_s, "frame": pred_frame_s,
                                     "binding": util},
        "measured_s_per_stream_s": lat,
        "graph_mflops_per_event": 2 * work.graph_macs_per_event / 1e6,
        "host_profile": {"peak_tflops": row["available_tops"], "efficiency": eff,
                         "measurements": [{"name": m.name, "gflop_or_gb_per_s": m.rate / 1e9,
                                           "detail": m.detail} for m in meas]},
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    from eventad.runtime.clip import read_clip

    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    if not configs:
        raise InputError("--configs", "", expected="tiny,paper or a subset", got=args.configs)
    if args.frames < 1:
        raise InputError("--frames", "", expected=">= 1", got=args.frames)
    with tempfile.TemporaryDirectory(prefix="eventad-bench-budget-") as d:
        tmp = Path(d)
        clip_dir = Path(args.clip) if args.clip else tmp / "clip"
        if not args.clip:
            _cli("simulate", "--scenario", "rush-out", "--seed", "0", "--out", str(clip_dir))
        clip = read_clip(clip_dir)
        bundles = _bundles(args, configs, tmp)
        results = [_one(c, bundles[c], clip, args.frames, args.quick_calibration, tmp)
                   for c in configs]
    return {"kind": "budget", "clip": str(args.clip or "simulated rush-out seed 0"),
            "target_error": TARGET_ERROR, "configs": {r["config"]: r for r in results},
            "note": "host profile from calibration kernels only; nothing fitted to the run"}


def format_human(result: dict[str, Any]) -> str:
    lines = [f"{'config':<8} {'predicted ev/s':>15} {'measured ev/s':>14} {'error':>8}  "
             "pred graph/frame s per s   meas graph/frame s per s"]
    for c, r in result["configs"].items():
        p, m = r["predicted_s_per_stream_s"], r["measured_s_per_stream_s"]
        frame_m = sum(m.get(k, 0.0) for k in ("preprocess", "cnn", "objects", "head"))
        lines.append(f"{c:<8} {r['predicted_events_per_s']:15.4g} {r['measured_events_per_s']:14.4g}"
                     f" {r['prediction_error']:+8.1%}  {p['graph']:.3g} / {p['frame']:.3g}"
                     f"{'':14}{m.get('graph', 0.0):.3g} / {frame_m:.3g}")
    return "\n".join(lines)
