"""`eventad v2e`: convert a video file or a folder of frames to DVS events (.npz)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path

from eventad.sim.v2e import PRESETS

HELP = "convert a video or a folder of frames to events with the v2e pixel model (.npz)"

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_OVERRIDES = (  # flag, V2EParams field, type
    ("--pos-thres", "pos_thres", float),
    ("--neg-thres", "neg_thres", float),
    ("--sigma-thres", "sigma_thres", float),
    ("--cutoff-hz", "cutoff_hz", float),
    ("--leak-rate-hz", "leak_rate_hz", float),
    ("--shot-noise-rate-hz", "shot_noise_rate_hz", float),
    ("--refractory-us", "refractory_us", int),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "source",
        type=Path,
        metavar="VIDEO|FRAME_DIR",
        help="a video file OpenCV can read, or a folder of PNG/JPG frames "
        "(sorted by name; optional timestamps.txt, one integer us per line)",
    )
    parser.add_argument("--out", required=True, type=Path, help="events file to write (.npz)")
    parser.add_argument(
        "--preset",
        choices=tuple(PRESETS),
        default="default",
        help="v2e parameter set (default: the v2e defaults)",
    )
    for flag, name, kind in _OVERRIDES:
        parser.add_argument(
            flag, dest=name, type=kind, default=None, help=f"override the preset's {name}"
        )
    parser.add_argument(
        "--fps",
        type=float,
        default=None,
        help="frame rate; needed for a folder without timestamps.txt, "
        "overrides timestamps.txt or a video's own rate",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the emulator (default: 0)")


def _params(args: argparse.Namespace):
    from eventad.runtime.core.errors import InputError

    base = PRESETS[args.preset]
    changes = {
        name: getattr(args, name) for _, name, _ in _OVERRIDES if getattr(args, name) is not None
    }
    try:
        return dataclasses.replace(base, **changes)
    except InputError as exc:  # name the flag, not the dataclass field
        flag = next((f for f, n, _ in _OVERRIDES if n == exc.field), None)
        raise InputError(flag or "v2e parameters", str(exc).split(": ", 2)[-1]) from None


def _frame_folder(folder: Path, fps: float | None):
    """(list of image paths, timestamps us) of a frame folder."""
    import numpy as np

    from eventad.runtime.core.errors import InputError

    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(paths) < 2:
        raise InputError(
            folder, "", field="frames", expected="at least 2 PNG/JPG images", got=len(paths)
        )
    ts_path = folder / "timestamps.txt"
    if ts_path.is_file() and fps is None:
        lines = [ln.strip() for ln in ts_path.read_text().splitlines() if ln.strip()]
        try:
            times = np.array([int(ln) for ln in lines], dtype=np.int64)
        except ValueError:
            raise InputError(
                ts_path, "", field="timestamp", expected="integer microseconds per line"
            ) from None
        if times.size != len(paths):
            raise InputError(
                ts_path,
                "",
                field="timestamps",
                expected=f"{len(paths)} lines (one per image)",
                got=times.size,
            )
    elif fps is not None:
        times = np.round(np.arange(len(paths)) * (1e6 / fps)).astype(np.int64)
    else:
        raise InputError(
            folder, "no timestamps.txt in the folder", field="--fps", expected="a frame rate"
        )
    bad = np.flatnonzero(np.diff(times) <= 0)
    if bad.size:
        raise InputError(
            ts_path, f"timestamps must increase (line {int(bad[0]) + 2})", field="timestamp"
        )
    return paths, times


def _iter_folder(paths, times):
    import cv2

    from eventad.runtime.core.errors import InputError

    for p, t in zip(paths, times, strict=True):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(p, "not a readable image")
        yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB), int(t)


def _iter_video(path: Path, fps: float | None):
    import cv2

    from eventad.runtime.core.errors import InputError

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(path, "not a video OpenCV can open")
    rate = fps if fps is not None else cap.get(cv2.CAP_PROP_FPS)
    if not rate or not math.isfinite(rate) or rate <= 0:
        cap.release()
        raise InputError(
            path, "the video has no frame rate", field="--fps", expected="a frame rate"
        )
    try:
        i = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB), int(round(i * 1e6 / rate))
            i += 1
    finally:
        cap.release()


def run(args: argparse.Namespace) -> dict:
    import numpy as np

    from eventad.runtime.core.errors import InputError
    from eventad.runtime.core.events import EVENT_DTYPE
    from eventad.runtime.io.readers.npz import write_npz
    from eventad.sim.v2e import V2EEmulator, rgb_to_luma

    params = _params(args)
    if args.fps is not None and not (math.isfinite(args.fps) and args.fps > 0):
        raise InputError("--fps", "", expected="> 0", got=args.fps)
    if args.out.suffix != ".npz":
        raise InputError(
            args.out, "", field="--out", expected="a .npz file", got=args.out.suffix or "no suffix"
        )
    src = args.source
    if src.is_dir():
        frames = _iter_folder(*_frame_folder(src, args.fps))
    elif src.is_file():
        frames = _iter_video(src, args.fps)
    else:
        raise InputError(src, "no such video file or frame folder")
    t0 = time.perf_counter()
    emu = None
    chunks, n_frames, first_t, last_t, size = [], 0, 0, 0, None
    for rgb, t_us in frames:
        if emu is None:
            size = (rgb.shape[1], rgb.shape[0])
            emu = V2EEmulator(size[0], size[1], params, seed=args.seed)
            first_t = t_us
        elif (rgb.shape[1], rgb.shape[0]) != size:
            raise InputError(
                src,
                f"frame {n_frames} has another size",
                field="frame size",
                expected=f"{size[0]}x{size[1]}",
                got=f"{rgb.shape[1]}x{rgb.shape[0]}",
            )
        chunks.append(emu.feed(rgb_to_luma(rgb), t_us))
        n_frames += 1
        last_t = t_us
    if n_frames < 2:
        raise InputError(src, "", field="frames", expected="at least 2 frames", got=n_frames)
    events = np.concatenate(chunks) if chunks else np.empty(0, EVENT_DTYPE)
    write_npz(args.out, events, width=size[0], height=size[1])
    span = (last_t - first_t) * 1e-6
    return {
        "path": str(args.out),
        "source": str(src),
        "n_frames": n_frames,
        "width": size[0],
        "height": size[1],
        "duration_s": round(span, 6),
        "n_events": int(events.size),
        "event_rate_mev_s": round(events.size / span / 1e6, 4) if span > 0 else 0.0,
        "on_fraction": round(float(np.mean(events["p"] == 1)), 4) if events.size else 0.0,
        "preset": args.preset,
        "params": params.to_dict(),
        "seed": args.seed,
        "elapsed_s": round(time.perf_counter() - t0, 2),
    }


def format_human(result: dict) -> str:
    return (
        f"wrote {result['path']}: {result['n_events']} events from {result['n_frames']} "
        f"frames {result['width']}x{result['height']} over {result['duration_s']:.3f} s "
        f"({result['event_rate_mev_s']} Mev/s, {100 * result['on_fraction']:.0f}% ON), "
        f"preset {result['preset']}, {result['elapsed_s']} s"
    )
