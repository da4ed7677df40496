"""`eventad simulate`: synthetic traffic clips (OpenCV scenes + v2e events), or a dataset."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from eventad.sim.scenarios import CONDITIONS, SCENARIOS  # numpy only
from eventad.sim.v2e import PRESETS

HELP = "generate a synthetic traffic clip (frames, v2e events, boxes, ground truth) or a dataset"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        required=True,
        type=Path,
        help="clip folder to write (with --dataset: the dataset folder)",
    )
    parser.add_argument(
        "--scenario",
        choices=SCENARIOS,
        default=None,
        help="scenario of a single clip (default: rush-out)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of everything random (default: 0)"
    )
    parser.add_argument(
        "--frames", type=int, default=60, help="frames per clip (default: 60, 3 s at 20 fps)"
    )
    parser.add_argument("--fps", type=float, default=20.0, help="frame rate (default: 20)")
    parser.add_argument("--width", type=int, default=320, help="sensor width (default: 320)")
    parser.add_argument("--height", type=int, default=240, help="sensor height (default: 240)")
    parser.add_argument(
        "--condition",
        choices=CONDITIONS,
        default=None,
        help="lighting of a single clip (default: day)",
    )
    parser.add_argument(
        "--preset",
        choices=PRESETS,
        default="default",
        help="v2e parameters: default (v2e defaults), clean or noisy",
    )
    parser.add_argument(
        "--dataset",
        action="store_true",
        help="write a dataset of --count clips with train/val/test splits",
    )
    parser.add_argument(
        "--count", type=int, default=None, help="clips in the dataset (with --dataset; default: 20)"
    )
    parser.add_argument(
        "--force",
        "--overwrite",
        dest="overwrite",
        action="store_true",
        help="replace an existing --out",
    )


def run(args: argparse.Namespace) -> dict:
    from eventad.runtime.core.errors import InputError
    from eventad.runtime.core.progress import from_args
    from eventad.sim import writer

    prog = from_args(args)  # stderr in every output mode; off with --quiet

    if args.dataset:
        for flag, value in (("--scenario", args.scenario), ("--condition", args.condition)):
            if value is not None:
                raise InputError(flag, "not used with --dataset (the dataset mixes them)")
        count = 20 if args.count is None else args.count
        if count < 1:
            raise InputError("--count", "", expected=">= 1", got=count)
        # validates --seed/--frames/--fps/--width/--height before any work
        writer.ClipOptions(
            "normal", args.seed, args.frames, args.fps, args.width, args.height, "day", args.preset
        )
        result = writer.write_dataset(
            args.out,
            count,
            args.seed,
            args.frames,
            args.fps,
            args.width,
            args.height,
            args.preset,
            args.overwrite,
            prog.callback("simulate", "clip"),
        )
        result.pop("clips")
        result["splits"] = {k: len(v) for k, v in result["splits"].items()}
        result["kind"] = "dataset"
        return result
    if args.count is not None:
        raise InputError("--count", "only used with --dataset")
    opts = writer.ClipOptions(
        scenario=args.scenario or "rush-out",
        seed=args.seed,
        n_frames=args.frames,
        fps=args.fps,
        width=args.width,
        height=args.height,
        condition=args.condition or "day",
        preset=args.preset,
    )
    t0 = time.perf_counter()
    step = prog.callback("simulate", "frame")
    with prog.stage("simulate"):
        clip = writer.simulate_clip(opts, lambda i: step(i + 1, opts.n_frames))
    with prog.stage("write"):
        path = writer.write_clip(clip, args.out, overwrite=args.overwrite)
    result = {"kind": "clip", **writer.clip_summary(clip, path)}
    result["elapsed_s"] = round(time.perf_counter() - t0, 2)
    result["stage_s"] = dict(prog.elapsed)
    return result


def format_human(result: dict) -> str:
    if result.get("kind") == "dataset":
        splits = ", ".join(f"{k} {v}" for k, v in result["splits"].items())
        return (
            f"wrote dataset {result['path']}: {result['count']} clips ({splits}), "
            f"{result['n_events']} events, mean {result['mean_event_rate_mev_s']} Mev/s, "
            f"{result['elapsed_s']} s"
        )
    gt = result["ground_truth"]
    if gt["risky_track_ids"]:
        truth = (
            f"risky track {gt['risky_track_ids']}, anomaly {gt['anomaly_start_us'] / 1e6:.2f}"
            f"-{gt['anomaly_end_us'] / 1e6:.2f} s, accident {gt['accident_us'] / 1e6:.2f} s"
        )
    else:
        truth = "no risky object"
    return (
        f"wrote {result['path']}: {result['scenario']} ({result['condition']}, seed "
        f"{result['seed']}), {result['n_frames']} frames {result['width']}x{result['height']} "
        f"@ {result['fps']:g} fps\n"
        f"  {result['n_events']} events ({result['event_rate_mev_s']} Mev/s, "
        f"{100 * result['on_fraction']:.0f}% ON), {result['n_tracks']} tracks, "
        f"{result['n_track_rows']} boxes; {truth}; {result['elapsed_s']} s"
    )
