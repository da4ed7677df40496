"""`eventad bench eval`: the dataset evaluation on the serial engine vs Ray workers, same clips.

    eventad bench eval [--clips 8] [--workers 2] [--frames 30] [--work DIR] --json
    .venv/bin/python bench/bench_eval.py [same options] [--out bench/results/eval.json]

``--clips`` simulated clips (`eventad.sim.writer`, 320x240, ``--frames`` frames at 20 fps, all
events; scenarios alternate normal / rush-out / cut-in / lane-merge) and a seeded random-init
tiny bundle, both made once under ``--work``. Then, in this order:

1. ``serial_s``: `evaluate_bundle` on the serial engine (onnxruntime's default threads, as
   `eventad eval` runs today; ``--serial-threads N`` sets them), wall seconds of the call;
2. ``ray_s``: the same on ``--engine ray`` with ``--workers`` actors of 1 CPU and 1
   onnxruntime thread each, wall seconds from starting Ray to shutting it down (what a user
   waits); ``ray_eval_s`` the evaluation alone; ``startup_s`` starting Ray and the actors;
   ``open_s``: each worker opening the bundle from its path and from bytes in the object
   store (`FolderBytes`, the cluster transfer), measured on the same pool.

With ``--repeats R`` the two alternate R times and the least wall time of each is kept (the
other runs are listed). ``speedup`` = serial_s / ray_s (``speedup_eval`` without start-up);
``identical``: in every run every scored row equal and AUC, AP, AUC-Frame, mTTA within 1e-12
(fps and mResponse are timings). ``cpu_share``: CPU seconds / wall seconds, serial (this
process, all onnxruntime threads) and Ray (the workers' CPU seconds summed over clips): how
many cores each run actually got; on a machine shared with other work the Ray share, not the
worker count, bounds the speedup.
``per_clip_s``: serial seconds per clip; ``projection_4677_clips_s``: a DoTA-sized run from the
measured costs: serial = 4677 * per_clip_s; Ray with N workers = startup_s + 4677 *
(ray_eval_s * workers / clips) / N (the measured worker-seconds per clip, spread over N; it
assumes N CPUs and no other load). ``loadavg``: the 1-minute load before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

HELP = "eval on a simulated dataset: serial vs Ray workers (speedup, identical, projection)"
SCENARIOS = ("normal", "rush-out", "cut-in", "lane-merge")
DOTA_CLIPS = 4677
PROJECT_WORKERS = (2, 8, 32, 128)
EXACT = 1e-12


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clips", type=int, default=8, help="simulated clips (default 8)")
    p.add_argument("--workers", type=int, default=2, help="Ray workers (default 2)")
    p.add_argument("--frames", type=int, default=30, help="frames per clip at 20 fps (default 30)")
    p.add_argument(
        "--work",
        type=Path,
        default=None,
        help="folder for the clips and the bundle, reused across runs (default: a temp folder)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="serial / ray runs, alternating; the best (least) wall time of each counts",
    )
    p.add_argument(
        "--serial-threads",
        type=int,
        default=0,
        help="onnxruntime threads of the serial run (0: its default, as eventad eval)",
    )


def _dataset(work: Path, n: int, frames: int, log) -> Path:
    """``n`` clips in one split "test" of a dataset folder (made once)."""
    from eventad.benchmarks.fixtures import simulated_clip

    root = work / f"ds-{n}x{frames}"
    if (root / "dataset.json").is_file():
        return root
    rels = []
    for i in range(n):
        scenario = SCENARIOS[i % len(SCENARIOS)]
        rel = f"test/{i:03d}-{scenario}"
        if not (root / rel / "clip.json").is_file():
            log(f"simulating clip {i + 1}/{n} ({scenario}) ...")
        simulated_clip(root / rel, scenario=scenario, seed=i, n_frames=frames, fps=20.0)
        rels.append(rel)
    (root / "dataset.json").write_text(
        json.dumps({"format": "eventad-dataset", "format_version": 1, "splits": {"test": rels}})
    )
    return root


def _bundle(work: Path, log) -> Path:
    from eventad.benchmarks.fixtures import random_init_bundle

    if not (work / "bundle-tiny" / "manifest.json").is_file():
        log("exporting a random-init tiny bundle ...")
    return random_init_bundle("tiny", work)


@dataclass(frozen=True)
class _OpenProbe:
    """A spec whose worker opens the bundle (path or FolderBytes) and returns the seconds."""

    source: Any

    def build(self):
        from eventad.runtime.eval.evaluate import ClipEvaluator, ClipEvaluatorSpec, EvaluateOptions

        t0 = time.perf_counter()
        ev = ClipEvaluator(ClipEvaluatorSpec(self.source, EvaluateOptions(threads=1)))
        opened = time.perf_counter() - t0
        return lambda index, name, payload: {"open_s": opened, "bundle_open_s": ev.open_s}


def _identical(a: dict, b: dict) -> bool:
    from eventad.runtime.eval.evaluate import scored_rows

    if list(scored_rows(a)) != list(scored_rows(b)):
        return False
    for k in ("auc", "ap", "auc_frame", "mtta_s"):
        if (a[k] is None) != (b[k] is None):
            return False
        if a[k] is not None and abs(a[k] - b[k]) > EXACT:
            return False
    return True


def run(args: argparse.Namespace) -> dict[str, Any]:
    import tempfile

    from eventad.runtime.core.errors import InputError
    from eventad.runtime.core.progress import from_args
    from eventad.runtime.eval.evaluate import EvaluateOptions, evaluate_bundle
    from eventad.runtime.eval.worker_pool import EngineOptions, FolderBytes, open_engine

    for flag, v in (
        ("--clips", args.clips),
        ("--workers", args.workers),
        ("--frames", args.frames),
    ):
        if v < 1:
            raise InputError(flag, "", expected=">= 1", got=v)
    prog = from_args(args)
    log = prog.write
    tmp = None
    if args.work is None:
        tmp = tempfile.TemporaryDirectory(prefix="eventad-bench-eval-")
        work = Path(tmp.name)
    else:
        work = Path(args.work)
        work.mkdir(parents=True, exist_ok=True)
    try:
        data = _dataset(work, args.clips, args.frames, log)
        bundle = _bundle(work, log)
        load_before = os.getloadavg()[0]

        serial_runs, ray_runs = [], []
        for rep in range(args.repeats):
            log(f"serial: {args.clips} clips (run {rep + 1}/{args.repeats}) ...")
            t0, c0 = time.perf_counter(), time.process_time()
            serial = evaluate_bundle(
                bundle,
                data,
                "test",
                EvaluateOptions(threads=args.serial_threads or None),
                progress=prog.callback("serial", "clip"),
            )
            serial_runs.append((time.perf_counter() - t0, time.process_time() - c0, serial))

            log(f"ray: {args.workers} workers (run {rep + 1}/{args.repeats}) ...")
            t0 = time.perf_counter()
            with open_engine(EngineOptions(engine="ray", workers=args.workers)) as eng:
                startup_s = eng.startup_s
                t1 = time.perf_counter()
                ray = evaluate_bundle(
                    bundle, data, "test", progress=prog.callback("ray", "clip"), engine=eng
                )
                ray_eval_s = time.perf_counter() - t1
                t_close = time.perf_counter()
            ray_s = time.perf_counter() - t0
            ray_runs.append((ray_s, ray_eval_s, startup_s, time.perf_counter() - t_close, ray))
        serial_s, serial_cpu_s, serial = min(serial_runs, key=lambda r: r[0])
        ray_s, ray_eval_s, startup_s, close_s, ray = min(ray_runs, key=lambda r: r[0])
        identical = all(_identical(serial, r[4]) for r in ray_runs) and all(
            _identical(serial, r[2]) for r in serial_runs
        )

        # bundle transfer, measured on a fresh pool (outside the timings above)
        with open_engine(EngineOptions(engine="ray", workers=args.workers)) as eng:
            items = [(i, f"w{i}", None) for i in range(args.workers)]
            by_path = eng.map(_OpenProbe(str(bundle.resolve())), items)
            t2 = time.perf_counter()
            fb = FolderBytes.from_dir(bundle)
            pack_s = time.perf_counter() - t2
            by_bytes = eng.map(_OpenProbe(fb), items)
        load_after = os.getloadavg()[0]
    finally:
        if tmp is not None:
            tmp.cleanup()

    n = args.clips
    per_clip = serial_s / n
    worker_s_per_clip = ray_eval_s * args.workers / n
    ray_clip_s = [c["clip_s"] - (c["open_s"] or 0.0) for c in ray["clips"]]
    return {
        "kind": "eval",
        "clips": n,
        "frames_per_clip": args.frames,
        "workers": args.workers,
        "cpus": os.cpu_count(),
        "serial_s": round(serial_s, 3),
        "ray_s": round(ray_s, 3),
        "ray_eval_s": round(ray_eval_s, 3),
        "startup_s": round(startup_s, 3),
        "shutdown_s": round(close_s, 3),
        "speedup": round(serial_s / ray_s, 3),
        "speedup_eval": round(serial_s / ray_eval_s, 3),
        "identical": identical,
        "repeats": args.repeats,
        "serial_threads": args.serial_threads or "onnxruntime default",
        "serial_runs_s": [round(r[0], 3) for r in serial_runs],
        "ray_runs_s": [round(r[0], 3) for r in ray_runs],
        "cpu_share": {
            "serial": round(serial_cpu_s / serial_s, 3),
            "ray": round(sum(c["cpu_s"] for c in ray["clips"]) / ray_eval_s, 3),
        },
        "fps_serial": serial["fps"],
        "fps_ray_per_worker": ray["fps"],
        "per_clip_s": round(per_clip, 3),
        "ray_per_clip_s": [round(v, 3) for v in ray_clip_s],
        "ray_worker_s_per_clip": round(worker_s_per_clip, 3),
        "open_s": {
            "path": [round(v["open_s"], 3) for v in by_path.values.values()],
            "object_store": [round(v["open_s"], 3) for v in by_bytes.values.values()],
            "pack_s": round(pack_s, 3),
            "bundle_bytes": fb.n_bytes,
        },
        "projection_4677_clips_s": {
            "serial": round(DOTA_CLIPS * per_clip, 1),
            **{
                f"ray_{w}_workers": round(startup_s + DOTA_CLIPS * worker_s_per_clip / w, 1)
                for w in PROJECT_WORKERS
            },
        },
        "loadavg": {"before": load_before, "after": load_after},
    }


def format_human(r: dict[str, Any]) -> str:
    p = r["projection_4677_clips_s"]
    return "\n".join(
        [
            f"{r['clips']} clips x {r['frames_per_clip']} frames, {r['cpus']} CPUs "
            f"(load {r['loadavg']['before']:.2f} -> {r['loadavg']['after']:.2f})",
            f"serial {r['serial_s']:.2f} s; ray x{r['workers']} {r['ray_s']:.2f} s "
            f"(start-up {r['startup_s']:.2f} s, eval {r['ray_eval_s']:.2f} s)",
            f"speedup {r['speedup']:.2f} (eval only {r['speedup_eval']:.2f}); "
            f"identical {r['identical']}; cores used: serial {r['cpu_share']['serial']:.2f}, "
            f"ray {r['cpu_share']['ray']:.2f}",
            f"bundle open per worker: path {r['open_s']['path']} s, object store "
            f"{r['open_s']['object_store']} s ({r['open_s']['bundle_bytes']} bytes)",
            "4,677 clips: " + ", ".join(f"{k} {v / 3600:.2f} h" for k, v in p.items()),
        ]
    )
