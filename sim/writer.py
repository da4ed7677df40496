"""Generate simulated clips (scene -> frames -> v2e events) and write the clip layout.

``simulate_clip(ClipOptions)`` renders a scenario, runs the v2e emulator on the noise-free luma
of each frame (the event sensor sees the scene, not the RGB camera's quantised, noisy frames),
collects the visible boxes as DSEC tracks and the ground truth. ``write_clip`` writes it
atomically (docs/data.md); ``write_dataset`` writes a folder of clips with train/val/test splits.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from eventad import __version__
from eventad.runtime.core.atomic import atomic_dir
from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.io.clip_folders import (
    CLIP_FORMAT,
    DATASET_FORMAT,
    FORMAT_VERSION,
    SPLITS,
    TRACKS_DTYPE,
)
from eventad.runtime.io.readers.npz import write_npz
from eventad.sim.scenarios import (
    CLASSES,
    CONDITIONS,
    SCENARIOS,
    SceneSpec,
    build_scene,
    ground_truth,
)
from eventad.sim.scene import SceneRenderer, to_uint8
from eventad.sim.v2e import PRESETS, V2EEmulator, V2EParams, rgb_to_luma

LOW_LIGHT_EXTRA_SHOT_NOISE_HZ = 1.0  # the dark adds shot noise on top of the preset


@dataclass(frozen=True)
class ClipOptions:
    """One clip: scenario, seed, length, sensor size, condition and emulator preset."""

    scenario: str = "rush-out"
    seed: int = 0
    n_frames: int = 60
    fps: float = 20.0
    width: int = 320
    height: int = 240
    condition: str = "day"
    preset: str = "default"

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise InputError(
                "--scenario", "", expected=" | ".join(SCENARIOS), got=repr(self.scenario)
            )
        if self.condition not in CONDITIONS:
            raise InputError(
                "--condition", "", expected=" | ".join(CONDITIONS), got=repr(self.condition)
            )
        if self.preset not in PRESETS:
            raise InputError("--preset", "", expected=" | ".join(PRESETS), got=repr(self.preset))
        if self.n_frames < 2:
            raise InputError("--frames", "", expected=">= 2", got=self.n_frames)
        if not (math.isfinite(self.fps) and 0 < self.fps <= 10_000):
            raise InputError("--fps", "", expected="0 < fps <= 10000", got=self.fps)
        for flag, v in (("--width", self.width), ("--height", self.height)):
            if not 32 <= v <= 4096:
                raise InputError(flag, "", expected="32..4096 pixels", got=v)
        if self.seed < 0:
            raise InputError("--seed", "", expected=">= 0", got=self.seed)

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.fps

    def frame_times_us(self) -> np.ndarray:
        return np.round(np.arange(self.n_frames) * (1e6 / self.fps)).astype(np.int64)


def emulator_params(preset: str, condition: str) -> V2EParams:
    """The preset's parameters, with extra shot noise in low light."""
    p = PRESETS[preset]
    if condition == "low-light":
        p = dataclasses.replace(
            p, shot_noise_rate_hz=p.shot_noise_rate_hz + LOW_LIGHT_EXTRA_SHOT_NOISE_HZ
        )
    return p


@dataclass(frozen=True, eq=False)
class SimulatedClip:
    """A generated clip in memory: frames (RGB uint8), events, tracks and metadata."""

    options: ClipOptions
    spec: SceneSpec
    frames: list[np.ndarray]
    frame_times_us: np.ndarray
    events: np.ndarray
    tracks: np.ndarray
    ground_truth: dict[str, Any]
    params: V2EParams

    @property
    def clip_end_us(self) -> int:
        return int(round(self.options.n_frames * 1e6 / self.options.fps))

    def meta(self) -> dict[str, Any]:
        o = self.options
        return {
            "format": CLIP_FORMAT,
            "format_version": FORMAT_VERSION,
            "scenario": o.scenario,
            "condition": o.condition,
            "seed": o.seed,
            "fps": float(o.fps),
            "sensor": {"width": o.width, "height": o.height},
            "n_frames": o.n_frames,
            "duration_us": self.clip_end_us,
            "ground_truth": self.ground_truth,
            "classes": list(CLASSES),
            "emulator": {"model": "v2e", "preset": o.preset, **self.params.to_dict()},
            "scene": self.spec.details,
            "counts": {
                "events": int(self.events.size),
                "track_rows": int(self.tracks.size),
                "tracks": int(np.unique(self.tracks["track_id"]).size),
            },
            "generator": f"eventad-deploy {__version__}",
        }


def simulate_clip(
    options: ClipOptions, progress: Callable[[int], None] | None = None
) -> SimulatedClip:
    """Render ``options.scenario`` and emulate its events; everything seeded by options.seed."""
    o = options
    spec = build_scene(o.scenario, o.seed, o.duration_s, o.condition)
    renderer = SceneRenderer(spec, o.width, o.height)
    params = emulator_params(o.preset, o.condition)
    emu = V2EEmulator(o.width, o.height, params, seed=(o.seed * 7919 + 17) % 2**63)
    noise_rng = np.random.default_rng([o.seed & 0xFFFFFFFF, 11])
    times = o.frame_times_us()
    frames, chunks, rows = [], [], []
    first_visible: dict[int, int] = {}
    for i, t_us in enumerate(times):
        f = renderer.render(t_us * 1e-6)
        frames.append(to_uint8(f.rgb, o.condition, noise_rng))
        chunks.append(emu.feed(rgb_to_luma(f.rgb), int(t_us)))
        for tid, cls, x, y, w, h in f.boxes:
            rows.append((int(t_us), x, y, w, h, cls, 1.0, tid))
            first_visible.setdefault(tid, int(t_us))
        if progress is not None:
            progress(i)
    events = np.concatenate(chunks) if chunks else np.empty(0, EVENT_DTYPE)
    tracks = np.array(rows, dtype=TRACKS_DTYPE) if rows else np.empty(0, TRACKS_DTYPE)
    clip_end = int(round(o.n_frames * 1e6 / o.fps))
    gt = ground_truth(spec, first_visible, clip_end)
    return SimulatedClip(o, spec, frames, times, events, tracks, gt, params)


def write_clip_files(clip: SimulatedClip, folder: Path) -> None:
    """Write the clip layout into the existing (temporary) ``folder``."""
    images = folder / "images"
    images.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(clip.frames):
        if not cv2.imwrite(str(images / f"{i:06d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{images / f'{i:06d}.png'}: could not write the image")
    (images / "timestamps.txt").write_text("".join(f"{int(t)}\n" for t in clip.frame_times_us))
    write_npz(
        folder / "events.npz", clip.events, width=clip.options.width, height=clip.options.height
    )
    np.save(folder / "tracks.npy", clip.tracks, allow_pickle=False)
    (folder / "clip.json").write_text(json.dumps(clip.meta(), indent=1) + "\n")


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not overwrite:
        raise InputError(out, "already exists (use --overwrite to replace it)", field="--out")
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder", field="--out")


def write_clip(clip: SimulatedClip, out: str | Path, overwrite: bool = False) -> Path:
    """Write ``clip`` to the folder ``out`` atomically (temp folder + rename)."""
    out = Path(out)
    _check_out(out, overwrite)
    with atomic_dir(out, overwrite=overwrite) as tmp:
        write_clip_files(clip, tmp)
    return out


def clip_summary(clip: SimulatedClip, path: Path | None = None) -> dict[str, Any]:
    """Counts and rates of a generated clip (the JSON result of ``eventad simulate``)."""
    ev = clip.events
    span_s = (clip.frame_times_us[-1] - clip.frame_times_us[0]) * 1e-6
    return {
        "path": None if path is None else str(path),
        "scenario": clip.options.scenario,
        "condition": clip.options.condition,
        "seed": clip.options.seed,
        "preset": clip.options.preset,
        "n_frames": clip.options.n_frames,
        "fps": clip.options.fps,
        "width": clip.options.width,
        "height": clip.options.height,
        "n_events": int(ev.size),
        "event_rate_mev_s": round(ev.size / span_s / 1e6, 4) if span_s > 0 else 0.0,
        "on_fraction": round(float(np.mean(ev["p"] == 1)), 4) if ev.size else 0.0,
        "n_track_rows": int(clip.tracks.size),
        "n_tracks": int(np.unique(clip.tracks["track_id"]).size),
        "ground_truth": clip.ground_truth,
    }


# scenario mix of a dataset: half normal, a quarter rush-out, a quarter other anomalies
_SCHEDULE = (
    "normal",
    "rush-out",
    "normal",
    "cut-in",
    "normal",
    "rush-out",
    "normal",
    "lane-merge",
    "normal",
    "rush-out",
    "normal",
    "oncoming-veer",
)
_CONDITION_CYCLE = ("day", "low-light", "day", "glare")
SPLIT_FRACTIONS = {"val": 0.15, "test": 0.15}


def dataset_plan(count: int, seed: int) -> list[dict[str, Any]]:
    """Clip list of a dataset: id, split, scenario, condition and clip seed for each clip.

    Scenarios follow ``_SCHEDULE`` (50 % normal, 25 % rush-out, 25 % other anomalies);
    conditions are balanced (50 % day, 25 % low-light, 25 % glare) and shuffled by ``seed``.
    Splits are stratified by scenario: about 15 % val and 15 % test of each scenario, with at
    least one clip in val and test once ``count >= 3``.
    """
    if count < 1:
        raise InputError("--count", "", expected=">= 1", got=count)
    rng = np.random.default_rng([seed & 0xFFFFFFFF, 4242])
    scenarios = [_SCHEDULE[i % len(_SCHEDULE)] for i in range(count)]
    conditions = [_CONDITION_CYCLE[i % len(_CONDITION_CYCLE)] for i in range(count)]
    conditions = [conditions[i] for i in rng.permutation(count)]
    seeds: list[int] = []
    while len(seeds) < count:
        s = int(rng.integers(0, 2**31))
        if s not in seeds:
            seeds.append(s)
    splits = ["train"] * count
    for sc in SCENARIOS:
        idx = [i for i in range(count) if scenarios[i] == sc]
        idx = [idx[j] for j in rng.permutation(len(idx))]
        n_val = int(math.floor(SPLIT_FRACTIONS["val"] * len(idx) + 0.5))
        n_test = int(math.floor(SPLIT_FRACTIONS["test"] * len(idx) + 0.5))
        for j in idx[:n_val]:
            splits[j] = "val"
        for j in idx[n_val : n_val + n_test]:
            splits[j] = "test"
    if count >= 3:
        for need in ("val", "test"):
            if need not in splits:
                counts = Counter(scenarios[i] for i in range(count) if splits[i] == "train")
                biggest = counts.most_common(1)[0][0]
                j = max(i for i in range(count) if splits[i] == "train" and scenarios[i] == biggest)
                splits[j] = need
    return [
        {
            "id": f"{i:05d}-{scenarios[i]}-{conditions[i]}",
            "split": splits[i],
            "scenario": scenarios[i],
            "condition": conditions[i],
            "seed": seeds[i],
        }
        for i in range(count)
    ]


def write_dataset(
    out: str | Path,
    count: int,
    seed: int = 0,
    n_frames: int = 60,
    fps: float = 20.0,
    width: int = 320,
    height: int = 240,
    preset: str = "default",
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Write ``count`` clips to ``out``/<split>/<clip_id>/ plus ``out``/dataset.json, atomically.

    Returns the dataset.json content plus totals (events, mean event rate, elapsed time).
    """
    out = Path(out)
    plan = dataset_plan(count, seed)
    # validate every option before any work
    opts = [
        ClipOptions(p["scenario"], p["seed"], n_frames, fps, width, height, p["condition"], preset)
        for p in plan
    ]
    for o in opts:
        if o.scenario != "normal":
            build_scene(o.scenario, o.seed, o.duration_s, o.condition)
            break
    _check_out(out, overwrite)
    t0 = time.perf_counter()
    entries, total_events, rates = [], 0, []
    with atomic_dir(out, overwrite=overwrite) as tmp:
        for k, (p, o) in enumerate(zip(plan, opts, strict=True)):
            clip = simulate_clip(o)
            rel = f"{p['split']}/{p['id']}"
            folder = tmp / rel
            folder.mkdir(parents=True)
            write_clip_files(clip, folder)
            s = clip_summary(clip)
            total_events += s["n_events"]
            rates.append(s["event_rate_mev_s"])
            entries.append(
                {
                    **p,
                    "path": rel,
                    "n_events": s["n_events"],
                    "risky_track_ids": clip.ground_truth["risky_track_ids"],
                }
            )
            if progress is not None:
                progress(k + 1, count)
        meta = {
            "format": DATASET_FORMAT,
            "format_version": FORMAT_VERSION,
            "seed": seed,
            "count": count,
            "n_frames": n_frames,
            "fps": float(fps),
            "sensor": {"width": width, "height": height},
            "preset": preset,
            "splits": {s: [e["path"] for e in entries if e["split"] == s] for s in SPLITS},
            "clips": entries,
        }
        (tmp / "dataset.json").write_text(json.dumps(meta, indent=1) + "\n")
    return {
        **meta,
        "path": str(out),
        "n_events": total_events,
        "mean_event_rate_mev_s": round(float(np.mean(rates)), 4),
        "elapsed_s": round(time.perf_counter() - t0, 2),
    }
