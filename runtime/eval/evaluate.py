"""Evaluate a bundle on a dataset split: the runtime loop over every clip, then the paper's table.

``evaluate_bundle(bundle, dataset, split)`` runs `eventad.runtime.loops.batch.run_clip` with the
bundle's `OnnxBackend` over every clip of the split (the same loop as `eventad run`), turns the
per-object scores *exactly as produced* into `eventad.runtime.eval.metrics.ClipScores` and computes
`evaluate_clips`. ``EvaluateOptions.score`` picks the score: ``"prob"`` (default: softmax
probability from head.onnx) or ``"logit"`` (the raw anomaly logit ``logits[:, 1]``, what
EventAD's utils/test.py evaluates and thresholds at 0.5). The metrics take scores in [0, 1], so a
logit l enters them as sigmoid(l) and every threshold th as sigmoid(th): sigmoid is strictly
increasing, so AUC, AP, ROL AUC-Frame (a max per frame) and every "score >= th" decision (mTTA,
mResponse, first alarm) are exactly those of the raw logits at th. The mTTA sweep then runs over
logit thresholds ln(p / (1 - p)) for its p grid; the DoTA min-max AUC-Frame is not invariant and
is refused with ``"logit"``. ``reset_every`` (6: the published test script's state reset,
head_state.py) is passed to `run_clip`.

- auc, ap: object level; auc_frame: ROL style (defaults of `EvalOptions`); mtta_s at 0.5.
- fps = frames of the whole loop / wall seconds of the loop (`metrics.throughput`): frame
  reading and preprocessing, CNN, graph, object features, head and detection decoding, summed
  over all clips; events_per_s beside it. One warm-up frame before the timed loop is not
  counted (it pays onnxruntime's lazy allocations).
- mresponse_s: each clip's T_inference (`ClipScores.latency_us`) is the mean measured latency
  of one frame of that clip (stage "total" of `run_clip`, microseconds), so the response is
  (T_detection - T_occurrence) in stream time plus the measured per-frame latency.

Where clips run: ``engine`` (`eventad.runtime.eval.worker_pool`): serial (this process) or Ray (one task
per clip on a pool of actors). Both run the same per-clip function (`ClipEvaluator`: opens the
bundle once per process) and the same merge (`merge_outcomes`, clips in the split's order), so
the rows and score metrics do not depend on the engine; a clip that raises is reported in
``clips_failed`` and left out (docs/scale.md). ``dataset_dir`` may be a DoTA or ROL folder
(`eventad.runtime.io.dataset_layouts`).

Object labels come from the clip (`Clip.object_labels`: risky track inside the anomaly window).
The result also carries per-clip score series and per-frame stage latencies for the report;
`write_run` stores them as a run folder (docs/report.md) that `eventad report` reads.
numpy + onnxruntime only (no torch).
"""

from __future__ import annotations

import datetime as _dt
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.atomic import atomic_dir
from eventad.runtime.core.errors import InputError
from eventad.runtime.eval.metrics import (
    ClipScores,
    EvalOptions,
    Throughput,
    evaluate_clips,
    throughput,
)
from eventad.runtime.loops.batch import STAGES, ClipResult, OnnxBackend, run_clip
from eventad.runtime.model.track_states import check_score_mode

RUN_FORMAT = "eventad-eval"
RUN_FORMAT_VERSION = 1
TABLE_KEYS = ("auc", "ap", "auc_frame", "mtta_s", "fps", "mresponse_s")
SUMMARY_FILE, CLIPS_FILE, SCORES_FILE, LATENCY_FILE = (
    "summary.json",
    "clips.json",
    "scores.jsonl",
    "latency.json",
)


@dataclass(frozen=True)
class EvaluateOptions:
    """How `evaluate_bundle` runs: metric options, onnxruntime threads, warm-up, decoding."""

    metrics: EvalOptions = field(default_factory=EvalOptions)
    threads: int | None = None  # onnxruntime intra-op threads (None = its default)
    warmup_frames: int = 1  # untimed frames run before the loop (not counted in fps)
    decode: bool = True  # decode detections in the loop (part of the whole loop)
    score: str = "prob"  # "prob" | "logit" (published evaluation: raw logits[:, 1])
    reset_every: int | None = None  # forget track states every k frames (published test: 6)
    published_eval: bool = False  # the published test script's batching/reset/ids (run_clip)
    sort_events: bool = False  # out-of-order events: sort stably by t (True) or fail the clip
    graph_engine: str = "numba"  # graph features: numba kernels or graph.onnx ("onnx")

    def __post_init__(self) -> None:
        src = "EvaluateOptions"
        check_score_mode(self.score, src)
        if self.score == "logit" and self.metrics.frame_style == "dota":
            raise InputError(
                src,
                "the DoTA min-max AUC-Frame is not invariant under sigmoid(logit)",
                field="score",
                expected="'prob' with frame_style 'dota'",
                got=repr(self.score),
            )
        r = self.reset_every
        if r is not None and (isinstance(r, bool) or not isinstance(r, int) or r < 1):
            raise InputError(src, "", field="reset_every", expected="None or >= 1", got=repr(r))
        if not isinstance(self.metrics, EvalOptions):
            raise InputError(
                src, "", field="metrics", expected="an EvalOptions", got=type(self.metrics).__name__
            )
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise InputError(
                src, "", field="threads", expected="None or an integer >= 1", got=repr(self.threads)
            )
        if self.graph_engine not in ("numba", "onnx"):
            raise InputError(
                src, "", field="graph_engine", expected="'numba' or 'onnx'", got=self.graph_engine
            )
        if not isinstance(self.warmup_frames, int) or self.warmup_frames < 0:
            raise InputError(
                src,
                "",
                field="warmup_frames",
                expected="an integer >= 0",
                got=repr(self.warmup_frames),
            )


def _options(options: object) -> EvaluateOptions:
    """None | EvaluateOptions | EvalOptions (metric options) | mapping of EvalOptions keys."""
    if options is None:
        return EvaluateOptions()
    if isinstance(options, EvaluateOptions):
        return options
    if isinstance(options, EvalOptions):
        return EvaluateOptions(metrics=options)
    if isinstance(options, Mapping):
        return EvaluateOptions(metrics=EvalOptions.from_dict(dict(options)))
    raise InputError(
        "evaluate_bundle",
        "",
        field="options",
        expected="None, EvaluateOptions, EvalOptions or a dict",
        got=type(options).__name__,
    )


# --------------------------------------------------------------------------------------------
# dataset access (eventad.runtime.io.clip_folders)
# --------------------------------------------------------------------------------------------


def read_clip_path(path: str | Path, *, sort_events: bool = False):
    """`eventad.runtime.io.clip_folders.read_clip` (imported lazily)."""
    from eventad.runtime.io.clip_folders import read_clip

    return read_clip(path, sort_events=sort_events)


def _get(obj: object, key: str) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(key)
    return getattr(obj, key, None)


def clip_truth(clip: object) -> dict[str, Any]:
    """Ground truth of a clip as a dict: risky_track_ids, anomaly_start_us, anomaly_end_us,
    accident_us (None where absent). Accepts a mapping or an object with those attributes."""
    gt = getattr(clip, "ground_truth", None) or {}
    out: dict[str, Any] = {"risky_track_ids": [int(k) for k in (_get(gt, "risky_track_ids") or [])]}
    for key in ("anomaly_start_us", "anomaly_end_us", "accident_us"):
        v = _get(gt, key)
        out[key] = None if v is None else int(v)
    return out


def clip_labels(clip: object, track_ids: np.ndarray, t_us: int) -> np.ndarray:
    """0/1 labels of the boxes ``track_ids`` at time ``t_us`` (the clip's own rule)."""
    ids = np.asarray(track_ids, dtype=np.int64)
    labels = np.asarray(clip.object_labels(ids, int(t_us)))  # type: ignore[attr-defined]
    if labels.shape != ids.shape:
        raise InputError(
            getattr(clip, "path", "clip"),
            "object_labels returned a wrong shape",
            field="labels",
            expected=str(ids.shape),
            got=labels.shape,
        )
    return labels.astype(np.int64)


def clip_name(clip: object, fallback: str) -> str:
    """A clip id: the clip folder's name when the clip has a ``path``, else ``fallback``."""
    path = getattr(clip, "path", None)
    return Path(path).name if path else fallback


# --------------------------------------------------------------------------------------------
# one clip
# --------------------------------------------------------------------------------------------


def metric_score(value: float, score: str = "prob") -> float:
    """A row's score in the metrics' [0, 1] space: a probability as is, a logit l as
    sigmoid(l) (strictly increasing, so ranks and ``>= threshold`` decisions are kept when the
    thresholds are mapped the same way, `metric_options`)."""
    if score == "prob":
        return value
    x = float(value)
    if x >= 0:
        return 1.0 / (1.0 + float(np.exp(-x)))
    e = float(np.exp(x))
    return e / (1.0 + e)


def metric_options(metrics: EvalOptions, score: str = "prob") -> EvalOptions:
    """The metric options for ``score``: with ``"logit"``, thresholds th -> sigmoid(th)."""
    if score == "prob":
        return metrics
    return replace(
        metrics,
        mtta_threshold=metric_score(metrics.mtta_threshold, score),
        mresponse_thresholds=tuple(metric_score(t, score) for t in metrics.mresponse_thresholds),
    )


def clip_scores(clip: object, result: ClipResult, clip_id: str, score: str = "prob") -> ClipScores:
    """The metrics record of one clip from the loop's rows (scores untouched; with ``score``
    "logit" the rows' logits enter as sigmoid(logit), `metric_score`)."""
    times = np.asarray(clip.frame_times_us, dtype=np.int64)  # type: ignore[attr-defined]
    per_frame: list[list[tuple[int, float, int]]] = [[] for _ in range(times.size)]
    by_frame: dict[int, list[dict]] = {}
    for row in result.rows:
        by_frame.setdefault(int(row["frame"]), []).append(row)
    for i, rows in by_frame.items():
        ids = np.array([r["track_id"] for r in rows], dtype=np.int64)
        labels = clip_labels(clip, ids, int(times[i]))
        per_frame[i] = [
            (int(r["track_id"]), metric_score(r["score"], score), int(lab))
            for r, lab in zip(rows, labels, strict=True)
        ]
    gt = clip_truth(clip)
    total = result.latency_ms.get("total") or [0.0]
    return ClipScores(
        clip_id=clip_id,
        frame_times_us=times,
        objects=per_frame,
        fps=float(clip.fps),  # type: ignore[attr-defined]
        anomaly_start_us=gt["anomaly_start_us"],
        anomaly_end_us=gt["anomaly_end_us"],
        accident_us=gt["accident_us"],
        latency_us=float(np.mean(total)) * 1e3,
    )


def clip_series(
    clip: object, cs: ClipScores, result: ClipResult, path: Path | None, threshold: float
) -> dict[str, Any]:
    """Per-clip score series for the report: per-track (t, score, label) and the frame max."""
    tracks: dict[str, dict[str, list]] = {}
    for t, objs in zip(cs.frame_times_us.tolist(), cs.objects, strict=True):
        for tid, score, label in objs:
            tr = tracks.setdefault(str(tid), {"t_us": [], "score": [], "label": []})
            tr["t_us"].append(int(t))
            tr["score"].append(float(score))
            tr["label"].append(int(label))
    fs = cs.frame_scores
    alarm = np.flatnonzero(np.nan_to_num(fs, nan=-1.0) >= threshold)
    gt = clip_truth(clip)
    scenario = None
    if path is not None and (path / "clip.json").is_file():
        try:
            scenario = json.loads((path / "clip.json").read_text()).get("scenario")
        except (json.JSONDecodeError, UnicodeDecodeError):
            scenario = None
    return {
        "clip_id": cs.clip_id,
        "path": None if path is None else str(path),
        "scenario": scenario,
        "fps": cs.fps,
        "frame_times_us": cs.frame_times_us.tolist(),
        "frame_scores": [None if np.isnan(v) else float(v) for v in fs],
        "tracks": tracks,
        **gt,
        "end_us": cs.end_us,
        "latency_us": cs.latency_us,
        "first_alarm_us": int(cs.frame_times_us[alarm[0]]) if alarm.size else None,
        "alarm_threshold": threshold,
        "wall_s": result.wall_s,
        "events": result.events,
        "frames": len(result.frames),
    }


def _warm_up(backend: OnnxBackend, clip: object, cfg, n_frames: int) -> None:
    """Run the loop's models on the first frames once, untimed (allocations, thread pools)."""
    from eventad.runtime.model.preprocess import preprocess_image

    img, a = cfg.image, cfg.anomaly
    times = np.asarray(clip.frame_times_us, dtype=np.int64)  # type: ignore[attr-defined]
    ev = clip.events  # type: ignore[attr-defined]
    for i in range(min(n_frames, times.size)):
        x = preprocess_image(clip.frame(i), img)
        maps, _ = backend.image(x)
        lo = np.searchsorted(ev["t"], times[i] - cfg.graph.window_us, side="right")
        hi = np.searchsorted(ev["t"], times[i], side="right")
        backend.graph(ev[lo:hi], maps)
        backend.head(
            np.zeros((1, cfg.object_feature_dim), np.float32),
            np.full((1, 4), 0.1, np.float32),
            np.zeros((a.event_layers, 1, a.event_hidden), np.float32),
            np.zeros((1, 1, a.box_hidden), np.float32),
        )


def _latency_summary(samples: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    out = {}
    for stage, v in samples.items():
        if v:
            arr = np.asarray(v, dtype=np.float64)
            out[stage] = {
                "p50": float(np.percentile(arr, 50)),
                "p90": float(np.percentile(arr, 90)),
                "p99": float(np.percentile(arr, 99)),
                "mean": float(arr.mean()),
                "max": float(arr.max()),
                "n": int(arr.size),
            }
    return out


def _precision_label(precision: dict[str, str]) -> str:
    values = sorted(set(precision.values()))
    if len(values) == 1:
        return values[0]
    return "+".join(f"{k}:{v}" for k, v in sorted(precision.items()))


# --------------------------------------------------------------------------------------------
# the evaluation
# --------------------------------------------------------------------------------------------


@dataclass
class ClipOutcome:
    """What one clip gives the merge: its metrics record, report series, per-frame stage
    latencies (ms), the loop's wall seconds, frames and events. Picklable (Ray ships it)."""

    index: int
    clip_id: str
    record: ClipScores
    series: dict[str, Any]
    latency_ms: dict[str, list[float]]
    wall_s: float
    n_frames: int
    n_events: int


@dataclass(frozen=True)
class ClipEvaluatorSpec:
    """How to build the per-clip function in a process: the bundle (the driver's loaded
    `Bundle` on the serial engine, a folder path, or `eventad.runtime.eval.worker_pool.FolderBytes`
    shipped through Ray's object store), the options and
    the onnxruntime providers (None: the process default)."""

    bundle: Any  # Bundle (serial) | str | FolderBytes
    options: EvaluateOptions
    providers: str | None = None

    def build(self) -> ClipEvaluator:
        return ClipEvaluator(self)


class ClipEvaluator:
    """The per-clip function of both engines: opens the bundle once (`OnnxBackend`), warms it
    up on its first clip, then ``evaluator(index, clip_id, item) -> ClipOutcome`` for a clip
    folder path or an in-memory clip ``item``."""

    def __init__(self, spec: ClipEvaluatorSpec) -> None:
        from eventad.runtime.model.bundle import Bundle, load_bundle

        t0 = time.perf_counter()
        bundle = spec.bundle
        if isinstance(bundle, Bundle):  # serial: the driver's bundle, already verified
            self.bundle = bundle
        else:
            if not isinstance(bundle, str | Path):
                bundle = bundle.materialise()
            self.bundle = load_bundle(bundle)
        self.cfg = self.bundle.config
        self.opt = spec.options
        self.metrics = metric_options(self.opt.metrics, self.opt.score)
        self.backend = OnnxBackend(
            self.bundle,
            threads=self.opt.threads,
            providers=spec.providers,
            graph_engine=self.opt.graph_engine,
        )
        self.warm = False
        self.open_s = time.perf_counter() - t0

    def __call__(self, index: int, clip_id: str, item: Any) -> ClipOutcome:
        opt, cfg = self.opt, self.cfg
        path = Path(item) if isinstance(item, str | Path) else None
        if path is not None:
            clip = read_clip_path(path, sort_events=opt.sort_events)
        elif hasattr(
            item, "load"
        ):  # a DoTA / ROL video (eventad.runtime.io.dataset_layouts.VideoRef)
            clip = item.load(sort_events=opt.sort_events)
        else:
            clip = item
        if (clip.width, clip.height) != (cfg.sensor.width, cfg.sensor.height):
            raise InputError(
                path or f"clip {index}",
                "clip sensor differs from the bundle's",
                field="sensor",
                expected=f"{cfg.sensor.width}x{cfg.sensor.height}",
                got=f"{clip.width}x{clip.height}",
            )
        if not self.warm and opt.warmup_frames:
            _warm_up(self.backend, clip, cfg, opt.warmup_frames)
        self.warm = True
        res = run_clip(
            clip,
            self.backend,
            cfg,
            decode=opt.decode,
            score=opt.score,
            reset_every=opt.reset_every,
            published_eval=opt.published_eval,
        )
        cs = clip_scores(clip, res, clip_id, opt.score)
        series = clip_series(clip, cs, res, path, self.metrics.mtta_threshold)
        return ClipOutcome(
            index,
            clip_id,
            cs,
            series,
            {s: list(res.latency_ms.get(s, [])) for s in STAGES},
            res.wall_s,
            len(res.frames),
            res.events,
        )


def clip_items(
    dataset_dir: str | Path | None, split: str, clips: list | None = None
) -> list[tuple[int, str, Any]]:
    """The work items of a split, in the split's order: (index, clip id, clip folder path, a
    DoTA / ROL `VideoRef`, or an in-memory clip). Ids are the folder / video names
    (``clip<i>`` for clips without a path), made unique by appending ``-<index>``."""
    if clips is None:
        from eventad.runtime.io.dataset_layouts import split_items

        pairs = split_items(dataset_dir, split)
        names = [n for n, _ in pairs]
        entries: list[Any] = [e for _, e in pairs]
    else:
        entries = list(clips)
        names = [clip_name(c, f"clip{i:04d}") for i, c in enumerate(entries)]
    seen: set[str] = set()
    items = []
    for i, (name, entry) in enumerate(zip(names, entries, strict=True)):
        cid = f"{name}-{i}" if name in seen else name
        seen.add(cid)
        items.append((i, cid, str(entry) if isinstance(entry, Path) else entry))
    return items


def merge_outcomes(
    outcomes: Sequence[ClipOutcome], metrics: EvalOptions
) -> tuple[dict[str, Any], Throughput, dict[str, list[float]], list[dict[str, Any]]]:
    """The one merge of both engines: clips in index order (the split's order) -> (metrics
    table, throughput, latency samples per stage, per-clip series)."""
    ordered = sorted(outcomes, key=lambda o: o.index)
    samples: dict[str, list[float]] = {s: [] for s in STAGES}
    for o in ordered:
        for s in STAGES:
            samples[s].extend(o.latency_ms.get(s, []))
    table = evaluate_clips([o.record for o in ordered], metrics)
    thr = throughput(
        sum(o.n_frames for o in ordered),
        sum(o.wall_s for o in ordered),
        sum(o.n_events for o in ordered),
    )
    return table, thr, samples, [o.series for o in ordered]


def evaluate_bundle(
    bundle_path: str | Path,
    dataset_dir: str | Path,
    split: str = "test",
    options: EvaluateOptions | EvalOptions | Mapping | None = None,
    *,
    progress: Callable[[int, int, str], None] | None = None,
    clips: list | None = None,
    engine: Any = None,
    providers: str | None = None,
) -> dict[str, Any]:
    """Run ``bundle_path`` over every clip of ``split`` and return the paper's table and more.

    Keys: auc, ap, auc_frame, mtta_s, fps, mresponse_s (the table), events_per_s, counts
    (clips, frames, objects, events ...), metrics (the full `evaluate_clips` output),
    throughput, latency_ms {stage: p50/p90/p99/mean/max/n} (per frame, milliseconds),
    latency_samples_ms {stage: [per-frame ms]}, clips (per-clip score series, with
    ``clip_s`` and ``worker``), bundle, dataset, split, options, and the run's engine,
    workers, wall_s, clips_failed [{clip, error}], clips_covered [ids] (the clips the metrics
    cover). ``options``: `EvaluateOptions`, or just the metric `EvalOptions` (or a dict of its
    keys). ``progress(i, n, clip_id)`` after each clip. ``clips``: in-memory clips to use
    instead of reading the split (tests); each needs the `eventad.runtime.io.clip_folders.Clip`
    interface. ``engine``: an open `eventad.runtime.eval.worker_pool` engine, or an `EngineOptions`
    (opened and closed here); None = serial. ``dataset_dir``: our dataset folder, or a
    DoTA / ROL folder (`eventad.runtime.io.dataset_layouts`). A clip that raises is reported in
    clips_failed and left out of the metrics; all clips failing is an InputError.
    """
    from eventad.runtime.eval.worker_pool import EngineOptions, FolderBytes, open_engine
    from eventad.runtime.model.bundle import load_bundle

    if engine is None or isinstance(engine, EngineOptions):
        with open_engine(engine) as eng:
            return evaluate_bundle(
                bundle_path,
                dataset_dir,
                split,
                options,
                progress=progress,
                clips=clips,
                engine=eng,
                providers=providers,
            )
    t0 = time.perf_counter()
    opt = _options(options)
    metrics = metric_options(opt.metrics, opt.score)
    bundle = load_bundle(bundle_path)  # verified once: a bad bundle fails before any clip
    cfg = bundle.config
    items = clip_items(dataset_dir, split, clips)
    if engine.name == "ray" and opt.threads is None:
        opt = replace(opt, threads=1)  # one onnxruntime thread per Ray worker (1 CPU each)
    if engine.name == "serial":  # same process: no second read and checksum of every file
        source: Any = bundle
    elif engine.options.ships_bytes:
        source = FolderBytes.from_dir(bundle_path)
    else:
        source = str(Path(bundle_path).resolve())
    spec = ClipEvaluatorSpec(source, opt, providers)
    mapped = engine.map(spec, items, progress)
    outcomes = list(mapped.values.values())
    failed = [{"clip": f["clip"], "error": f["error"]} for f in mapped.failed]
    if not outcomes:
        first = failed[0] if failed else {"clip": "-", "error": "no clips"}
        raise InputError(
            dataset_dir if clips is None else "clips",
            f"every clip failed ({len(failed)}); first: {first['clip']}: {first['error']}",
            field="split",
        )
    table, thr, samples, series = merge_outcomes(outcomes, metrics)
    for s, o in zip(series, sorted(outcomes, key=lambda o: o.index), strict=True):
        timing = mapped.timings.get(o.index, {})
        s["clip_s"] = timing.get("s")  # read + loop + scoring, seconds (with open_s)
        s["open_s"] = timing.get("open_s")  # opening the bundle (a worker's first clip)
        s["cpu_s"] = timing.get("cpu_s")  # CPU seconds of the worker process meanwhile
        s["worker"] = timing.get("worker")
    counts = {
        k: table[k]
        for k in (
            "n_clips",
            "n_positive_clips",
            "n_detected_clips",
            "n_frames",
            "n_frames_with_objects",
            "n_objects",
            "n_positive_objects",
        )
    }
    counts["n_events"] = sum(o.n_events for o in outcomes)
    counts["n_clips_failed"] = len(failed)
    prec = bundle.precision
    return {
        "auc": table["auc"],
        "ap": table["ap"],
        "auc_frame": table["auc_frame"],
        "mtta_s": table["mtta_s"],
        "fps": thr.fps,
        "mresponse_s": table["mresponse_s"],
        "events_per_s": thr.events_per_s,
        "counts": counts,
        "metrics": table,
        "throughput": thr.as_dict(),
        "latency_ms": _latency_summary(samples),
        "latency_samples_ms": samples,
        "clips": series,
        "bundle": {
            "path": str(bundle_path),
            "config": cfg.name,
            "precision": _precision_label(prec),
            "precision_files": dict(prec),
            "source": bundle.manifest.get("source"),
        },
        "dataset": None if clips is not None else str(dataset_dir),
        "dataset_layout": None if clips is not None else _layout(dataset_dir),
        "split": split,
        "score": opt.score,
        "metric_score": "prob" if opt.score == "prob" else "sigmoid(logits[1])",
        "options": _options_dict(opt),
        "engine": engine.name,
        "workers": mapped.workers,
        "engine_startup_s": round(engine.startup_s, 3),
        "wall_s": round(time.perf_counter() - t0, 3),
        "clips_failed": failed,
        "clips_covered": [o.clip_id for o in sorted(outcomes, key=lambda o: o.index)],
    }


def _layout(dataset_dir: str | Path) -> str:
    from eventad.runtime.io.dataset_layouts import detect_layout

    return detect_layout(dataset_dir)


def _options_dict(opt: EvaluateOptions) -> dict[str, Any]:
    d = asdict(opt)
    d["metrics"]["mresponse_thresholds"] = list(opt.metrics.mresponse_thresholds)
    return d


def scored_rows(result: Mapping[str, Any]):
    """Every scored object of an `evaluate_bundle` result, in its order: (clip_id, track_id,
    t_us, score, label) per clip, track and time (track_id as the result holds it)."""
    for c in result.get("clips", []):
        for tid, tr in c["tracks"].items():
            for t, s, lab in zip(tr["t_us"], tr["score"], tr["label"], strict=True):
                yield c["clip_id"], tid, t, s, lab


def summary_of(result: Mapping[str, Any]) -> dict[str, Any]:
    """The result without the bulky per-clip series and latency samples (what --json prints)."""
    return {k: v for k, v in result.items() if k not in ("clips", "latency_samples_ms")}


# --------------------------------------------------------------------------------------------
# run folder
# --------------------------------------------------------------------------------------------


def write_run(result: Mapping[str, Any], run_dir: str | Path, *, overwrite: bool = False) -> Path:
    """Write an evaluation as a run folder (atomically): summary.json, clips.json,
    scores.jsonl (one object per frame: clip, frame time, track, score, label), latency.json
    (per-frame stage latencies, ms). Layout: docs/report.md."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not overwrite:
        raise InputError(run_dir, "already exists (use --force to replace it)")
    summary = {
        "format": RUN_FORMAT,
        "format_version": RUN_FORMAT_VERSION,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        **summary_of(result),
    }
    with atomic_dir(run_dir, overwrite=overwrite) as tmp:
        (tmp / SUMMARY_FILE).write_text(json.dumps(summary, indent=1) + "\n")
        (tmp / CLIPS_FILE).write_text(json.dumps(result.get("clips", [])) + "\n")
        with open(tmp / SCORES_FILE, "w") as fh:
            for clip, tid, t, s, lab in scored_rows(result):
                row = {"clip": clip, "t_us": t, "track_id": int(tid), "score": s, "label": lab}
                fh.write(json.dumps(row) + "\n")
        (tmp / LATENCY_FILE).write_text(
            json.dumps(
                {"unit": "ms", "per": "frame", "stages": result.get("latency_samples_ms", {})}
            )
            + "\n"
        )
    return run_dir


def read_run(run_dir: str | Path) -> dict[str, Any]:
    """Read a run folder back: the summary plus ``clips`` and ``latency_samples_ms``."""
    run_dir = Path(run_dir)
    path = run_dir / SUMMARY_FILE
    if not path.is_file():
        raise InputError(run_dir, f"not an evaluation run folder (no {SUMMARY_FILE})")
    try:
        summary = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None
    if not isinstance(summary, dict) or summary.get("format") != RUN_FORMAT:
        raise InputError(
            path,
            "",
            field="format",
            expected=repr(RUN_FORMAT),
            got=repr(summary.get("format") if isinstance(summary, dict) else None),
        )
    out = dict(summary)
    for name, key, default in ((CLIPS_FILE, "clips", []), (LATENCY_FILE, "latency_samples_ms", {})):
        p = run_dir / name
        if p.is_file():
            try:
                data = json.loads(p.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise InputError(p, f"not valid JSON ({exc})") from None
            out[key] = data.get("stages", {}) if key == "latency_samples_ms" else data
        else:
            out[key] = default
    return out
