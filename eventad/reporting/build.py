"""`write_report(run_dir, out_dir)`: the report of one or more evaluation runs.

Writes ``report.md``, ``report.html`` and the PNGs they show into ``out_dir`` (atomically: a
temporary folder renamed at the end). Sections: the paper's table per run; fp32 vs int8 when
two runs of different precision cover the same clips; risk score over time per clip; latency
per stage; capacity per chip (when a profile JSON is present); training curve (when a training
JSON is present); how everything was measured. Layout of RUN_DIR: docs/report.md.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from eventad.reporting import plots
from eventad.reporting.capacity_section import capacity_blocks
from eventad.reporting.document import (
    Block,
    Bullets,
    Heading,
    Image,
    Para,
    Table,
    to_html,
    to_markdown,
    write_text,
)
from eventad.reporting.runs import ReportInputs, Run, find_inputs, reference_run
from eventad.runtime.core.atomic import atomic_dir

CLIPS_PER_FIGURE = 12
TABLE_COLUMNS = (
    ("AUC", "auc", 3),
    ("AP", "ap", 3),
    ("AUC-Frame", "auc_frame", 3),
    ("mTTA (s)", "mtta_s", 2),
    ("FPS", "fps", 2),
    ("mResponse (s)", "mresponse_s", 3),
)


def _num(v: Any, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not np.isfinite(v):
        return "-"
    if isinstance(v, int | np.integer):
        return f"{int(v):,}"
    return f"{float(v):.{digits}f}"


def _eng(v: Any) -> str:
    if v is None:
        return "-"
    v = float(v)
    for div, unit in ((1e6, "M"), (1e3, "k")):
        if abs(v) >= div:
            return f"{v / div:.3g}{unit}"
    return f"{v:.3g}"


def _results_table(runs: list[Run]) -> Table:
    header = ("run", *[c[0] for c in TABLE_COLUMNS], "events/s", "clips", "objects (risky)")
    rows = []
    for r in runs:
        d = r.data
        c = d.get("counts") or {}
        rows.append(
            (
                r.label,
                *[_num(d.get(k), n) for _, k, n in TABLE_COLUMNS],
                _eng(d.get("events_per_s")),
                f"{c.get('n_clips', '-')} ({c.get('n_positive_clips', '-')} with anomaly)",
                f"{_num(c.get('n_objects'))} ({_num(c.get('n_positive_objects'))})",
            )
        )
    return Table(header, tuple(rows), "The paper's columns, computed on the scores as produced")


def _runs_table(runs: list[Run]) -> Table:
    rows = []
    for r in runs:
        d, b = r.data, r.data.get("bundle") or {}
        src = b.get("source") or {}
        origin = src.get("checkpoint") or (
            f"random init (seed {src.get('random_init_seed')})" if src else "-"
        )
        rows.append(
            (
                r.label,
                str(r.path),
                str(b.get("path", "-")),
                str(b.get("config", "-")),
                r.precision,
                str(origin),
                f"{d.get('dataset', '-')} [{d.get('split', '-')}]",
                str(d.get("created", "-")),
            )
        )
    return Table(
        ("run", "folder", "bundle", "config", "precision", "weights", "data [split]", "evaluated"),
        tuple(rows),
    )


def _comparison(ref: Run, other: Run, out: Path, blocks: list[Block], k: int) -> list[str]:
    """fp32 vs int8 (or any two runs) on the shared clips: deltas, score scatter, series."""
    written = []
    shared = {c["clip_id"] for c in ref.clips} & {c["clip_id"] for c in other.clips}
    blocks.append(Heading(2, f"{ref.label} vs {other.label}"))
    if not shared:
        blocks.append(Para("The two runs share no clip: only the tables can be compared."))
    header = ("metric", ref.label, other.label, f"{other.label} - {ref.label}")
    rows = []
    for name, key, n in (*TABLE_COLUMNS, ("events/s", "events_per_s", 0)):
        a, b = ref.data.get(key), other.data.get(key)
        if a is None or b is None:
            delta = "-"
        elif key == "events_per_s":
            delta = ("+" if b >= a else "-") + _eng(abs(float(b) - float(a)))
        else:
            delta = f"{float(b) - float(a):+.{max(n, 3)}f}"
        rows.append(
            (
                name,
                _num(a, n) if key != "events_per_s" else _eng(a),
                _num(b, n) if key != "events_per_s" else _eng(b),
                delta,
            )
        )
    for stage in plots.STAGE_ORDER:
        a = (ref.data.get("latency_ms") or {}).get(stage, {}).get("p50")
        b = (other.data.get("latency_ms") or {}).get(stage, {}).get("p50")
        if a is not None and b is not None:
            rows.append((f"latency {stage} p50 (ms)", _num(a, 2), _num(b, 2), f"{b - a:+.2f}"))
    blocks.append(Table(header, tuple(rows)))
    if not shared:
        return written
    ca = [c for c in plots.clip_order(ref.clips) if c["clip_id"] in shared]
    cb = [c for c in other.clips if c["clip_id"] in shared]
    x, y, _ = plots.paired_scores(ca, cb)
    if x.size:
        d = np.abs(y - x)
        blocks.append(
            Para(
                f"{x.size} object scores matched by clip, track and frame time: max "
                f"|difference| {d.max():.3g}, mean {d.mean():.3g}, p99 "
                f"{np.percentile(d, 99):.3g}."
            )
        )
    name = f"compare_{k}_scores.png"
    plots.plot_compare_scatter(ca, cb, (ref.label, other.label), out / name)
    blocks.append(
        Image(
            name,
            f"{ref.label} vs {other.label} scores",
            "Each dot is one object in one frame; on the diagonal the two bundles agree.",
        )
    )
    written.append(name)
    name = f"compare_{k}_series.png"
    plots.plot_compare_series(
        ca[:CLIPS_PER_FIGURE], cb, (ref.label, other.label), out / name, threshold=_threshold(ref)
    )
    blocks.append(
        Image(
            name,
            f"{ref.label} vs {other.label} frame scores",
            "Frame score (max over objects) over time, both runs, shared clips.",
        )
    )
    written.append(name)
    return written


def _threshold(run: Run) -> float:
    m = run.data.get("metrics") or {}
    return float(m.get("mtta_threshold") or 0.5)


def _risk_section(run: Run, out: Path, blocks: list[Block], max_clips: int, k: int) -> list[str]:
    clips = plots.clip_order(run.clips)
    shown = clips[:max_clips]
    written = []
    blocks.append(
        Heading(
            3,
            f"{run.label}: {len(clips)} clips"
            + (f" (first {len(shown)} shown)" if len(shown) < len(clips) else ""),
        )
    )
    rows = []
    for c in clips:
        acc, alarm = c.get("accident_us"), c.get("first_alarm_us")
        tta = "-" if acc is None or alarm is None else f"{max(acc - alarm, 0) / 1e6:.2f}"
        fs = [v for v in c["frame_scores"] if v is not None]
        rows.append(
            (
                c["clip_id"],
                str(c.get("scenario") or "-"),
                ",".join(map(str, c.get("risky_track_ids") or [])) or "-",
                _num(max(fs) if fs else None),
                "no" if alarm is None else f"{alarm / 1e6:.2f} s",
                tta,
                _num(c.get("latency_us", 0) / 1e3, 1),
            )
        )
    blocks.append(
        Table(
            (
                "clip",
                "scenario",
                "risky track",
                "max frame score",
                "first alarm",
                "TTA (s)",
                "latency/frame (ms)",
            ),
            tuple(rows),
        )
    )
    for page in range(0, len(shown), CLIPS_PER_FIGURE):
        name = f"risk_{k}_{page // CLIPS_PER_FIGURE + 1}.png"
        plots.plot_risk(
            shown[page : page + CLIPS_PER_FIGURE], out / name, threshold=_threshold(run)
        )
        blocks.append(Image(name, f"risk over time, {run.label}"))
        written.append(name)
    return written


def _latency_section(runs: list[Run], out: Path, blocks: list[Block]) -> list[str]:
    blocks.append(Heading(2, "Latency per stage"))
    blocks.append(
        Para(
            "Wall time of each stage of the runtime loop for every frame "
            "(`eventad.runtime.loops.batch.run_clip`): preprocess (frame read + resize "
            "+ normalise), cnn (cnn.onnx), graph (event graph + LUT graph layers), "
            "objects (object features), head (head.onnx), total (the whole frame, "
            "detection decoding included)."
        )
    )
    rows = []
    for r in runs:
        for stage, v in (r.data.get("latency_ms") or {}).items():
            rows.append(
                (
                    r.label,
                    stage,
                    _num(v.get("p50"), 2),
                    _num(v.get("p90"), 2),
                    _num(v.get("p99"), 2),
                    _num(v.get("mean"), 2),
                    _num(v.get("max"), 2),
                )
            )
    blocks.append(
        Table(("run", "stage", "p50 ms", "p90 ms", "p99 ms", "mean ms", "max ms"), tuple(rows))
    )
    samples = [(r.label, r.data.get("latency_samples_ms") or {}) for r in runs]
    if not any(any(v) for _, d in samples for v in d.values()):
        blocks.append(Para("No per-frame latency samples in the run folders (latency.json)."))
        return []
    plots.plot_latency(samples, out / "latency.png")
    blocks.append(Image("latency.png", "latency histograms per stage"))
    return ["latency.png"]


def _capacity_section(
    profile: dict[str, Any] | None, origin: str, out: Path, blocks: list[Block]
) -> list[str]:
    if profile is None:
        blocks.append(Heading(2, "Capacity per chip"))
        blocks.append(
            Para(
                "No chip profile in the run folder. Add one with `eventad report RUN --capacity "
                "BUNDLE [--chip all] [--events CLIP]`, or `eventad profile BUNDLE --chip all "
                "--events EVENTS.npz --json > RUN_DIR/profile.json` (or pass it with `--profile`)."
            )
        )
        return []
    more, images = capacity_blocks(profile, origin, out, source=origin.strip("`"))
    blocks += more
    return images


def _training_section(inputs: ReportInputs, out: Path, blocks: list[Block]) -> list[str]:
    tr = inputs.training
    if tr is None:
        return []
    blocks.append(Heading(2, "Training"))
    splits = tr.get("splits") or {}
    blocks.append(
        Para(
            f"From `{inputs.training_path}`: checkpoint `{tr.get('checkpoint')}`, "
            f"config {tr.get('config')}, seed {tr.get('seed')}, trained "
            f"{', '.join(tr.get('trained') or ['anomaly'])}; best epoch "
            f"{tr.get('best_epoch')} (validation AUC {_num(tr.get('best_val_auc'))}); "
            f"features {_num(tr.get('feature_seconds'), 1)} s, training "
            f"{_num(tr.get('train_seconds'), 1)} s."
        )
    )
    if splits:
        blocks.append(
            Table(
                ("split", "clips", "frames", "objects", "risky objects"),
                tuple(
                    (
                        k,
                        _num(v.get("clips")),
                        _num(v.get("frames")),
                        _num(v.get("objects")),
                        _num(v.get("positive_objects")),
                    )
                    for k, v in splits.items()
                ),
            )
        )
    plots.plot_training(tr["history"], out / "training.png", tr.get("best_epoch"))
    blocks.append(Image("training.png", "training curves"))
    return ["training.png"]


def _details(runs: list[Run]) -> list[Block]:
    blocks: list[Block] = [Heading(2, "Details")]
    for r in runs:
        m = r.data.get("metrics") or {}
        resp = m.get("mresponse") or {}
        thr = resp.get("thresholds") or []
        if thr:
            blocks.append(
                Table(
                    ("threshold", *[f"{t:g}" for t in thr]),
                    (
                        ("response (s)", *[_num(v) for v in resp.get("response_s", [])]),
                        ("detected", *[str(v) for v in resp.get("n_detected", [])]),
                        ("undetected", *[str(v) for v in resp.get("n_undetected", [])]),
                        ("alarm before onset", *[str(v) for v in resp.get("n_early", [])]),
                    ),
                    f"{r.label}: mResponse per threshold (occurrence {resp.get('occurrence')}, "
                    f"undetected {resp.get('undetected')}, early {resp.get('early')})",
                )
            )
        extra = [
            f"AUC-Frame style {m.get('auc_frame_style')}"
            + (f", normalise {m['auc_frame_normalise']}" if m.get("auc_frame_normalise") else ""),
            f"mTTA@{m.get('mtta_threshold')}: {_num(m.get('mtta_s'), 2)} s over "
            f"{m.get('n_detected_clips')} of {m.get('n_positive_clips')} anomaly clips "
            "with an alarm",
        ]
        if m.get("mtta_sweep_s") is not None:
            extra.append(
                f"mTTA (threshold sweep): {_num(m.get('mtta_sweep_s'), 2)} s; TTA at "
                f"recall {_num(m.get('tta_recall_used'), 2)} (target "
                f"{m.get('tta_recall_target')}): {_num(m.get('tta_at_recall_s'), 2)} s"
            )
        thr_d = r.data.get("throughput") or {}
        extra.append(
            f"throughput: {_num(thr_d.get('n_frames'))} frames, "
            f"{_num(thr_d.get('n_events'))} events in {_num(thr_d.get('wall_s'), 1)} s "
            "of loop wall time"
        )
        blocks.append(Para(f"{r.label}:"))
        blocks.append(Bullets(tuple(extra)))
    return blocks


def write_report(
    run_dir: str | Path,
    out_dir: str | Path,
    *,
    max_clips: int = 24,
    overwrite: bool = False,
    profile: dict[str, Any] | None = None,
    profile_origin: str | None = None,
) -> dict[str, Any]:
    """Write report.md, report.html and the PNGs to ``out_dir``; returns what was written.
    ``profile``: a budget (`eventad profile --json`'s dict) to use instead of one found in
    RUN_DIR; ``profile_origin`` says where it came from (shown in the report)."""
    inputs = find_inputs(run_dir)
    if profile is not None:
        inputs = replace(inputs, profile=profile, profile_path=None)
    origin = profile_origin or (
        f"`{inputs.profile_path}`" if inputs.profile_path else "the given profile"
    )
    runs = inputs.runs
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        from eventad.runtime.core.errors import InputError

        raise InputError(out_dir, "already exists (use --force to replace it)")
    ref = reference_run(runs)
    others = [r for r in runs if r is not ref]
    created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    title = "EventAD evaluation report"
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        images: list[str] = []
        blocks: list[Block] = [
            Heading(1, title),
            Para(f"Generated {created} from `{inputs.root}` by `eventad report`."),
            Heading(2, "Results"),
            _results_table(runs),
            Bullets(
                (
                    "AUC / AP: object level, every object in every frame is one sample "
                    "(score = softmax probability of head.onnx, unmodified).",
                    f"AUC-Frame: {(ref.data.get('metrics') or {}).get('auc_frame_style', 'rol')}"
                    " style; mTTA at the alert threshold "
                    f"{_threshold(ref):g}; mResponse over thresholds 0.1..0.9 with the "
                    "measured per-frame latency added (docs/metrics.md).",
                    "FPS: frames of the whole runtime loop per wall second on the machine "
                    "that ran `eventad eval` (not boxes per second).",
                )
            ),
            _runs_table(runs),
        ]
        for k, other in enumerate(others, start=1):
            images += _comparison(ref, other, tmp, blocks, k)
        blocks.append(Heading(2, "Risk score over time"))
        blocks.append(
            Para(
                "Grey: each tracked object's risk score; red: the risky object; "
                "dashed black: the frame score (max over objects) that raises the "
                "alert; shaded: the ground-truth anomaly window; dotted red: the "
                "accident; dash-dot blue: the alert threshold; triangle: first "
                "alarm."
            )
        )
        for k, r in enumerate(runs, start=1):
            images += _risk_section(r, tmp, blocks, max_clips, k)
        images += _latency_section(runs, tmp, blocks)
        images += _capacity_section(inputs.profile, origin, tmp, blocks)
        images += _training_section(inputs, tmp, blocks)
        blocks += _details(runs)
        write_text(tmp / "report.md", to_markdown(blocks))
        write_text(tmp / "report.html", to_html(blocks, title))
    return {
        "out": str(out_dir),
        "report_md": str(out_dir / "report.md"),
        "report_html": str(out_dir / "report.html"),
        "images": images,
        "runs": [{"label": r.label, "path": str(r.path)} for r in runs],
        "profile": None
        if inputs.profile is None
        else str(inputs.profile_path)
        if inputs.profile_path
        else profile_origin,
        "training": None if inputs.training_path is None else str(inputs.training_path),
    }
