"""The report `eventad demo` leaves: report.html (+ report.md) and its PNGs in the demo folder.

Four parts, each from what the demo's steps wrote:
1. the clip's per-object scores over time against the ground-truth anomaly window and the alert
   threshold (scores.jsonl of `eventad run`, the clip's clip.json);
2. the capacity figure and a verdict line per chip (`eventad profile --json`'s dict);
3. the latency distribution per stage (`eventad run --latency-out`);
4. the bundle's export parity gate and the checks `load_bundle` made (manifest.json).
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass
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
from eventad.reporting.parity_plot import gate_rows, plot_parity
from eventad.runtime.core.errors import InputError

TITLE = "EventAD demo report"


@dataclass(frozen=True)
class DemoInputs:
    """Where the demo's steps wrote their outputs."""

    out: Path  # the demo folder: report.html and the PNGs go here
    clip: Path  # clip folder (eventad simulate)
    scores: Path  # scores JSONL (eventad run --out)
    latency: Path  # latency JSON (eventad run --latency-out)
    bundle: Path  # bundle folder (eventad export)
    profile: dict[str, Any]  # eventad profile --json
    profile_origin: str = "the demo's `eventad profile` step"
    engine_profiles: dict[str, dict[str, Any]] | None = None  # "cpu"/"gpu": profile --json
    threshold: float = 0.5  # the alert threshold (EvalOptions.mtta_threshold)


def read_scores(path: Path) -> list[dict[str, Any]]:
    """Rows of a scores JSONL; InputError names the line and the field."""
    rows = []
    with open(path) as fh:
        for i, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                raise InputError(path, f"line {i}: not valid JSON ({exc})") from None
            for key in ("t_us", "track_id", "score"):
                if not isinstance(row, dict) or not isinstance(row.get(key), int | float):
                    raise InputError(path, f"line {i}: missing or not a number", field=key)
            rows.append(row)
    return rows


def clip_series(clip, rows: list[dict[str, Any]], threshold: float) -> dict[str, Any]:
    """The clip as `plots.plot_risk` draws it: each track's score over time, the frame score
    (max over objects), the ground truth and the first frame at or above ``threshold``."""
    from eventad.runtime.eval.evaluate import clip_truth

    tracks: dict[str, dict[str, list]] = {}
    best: dict[int, float] = {}
    for r in sorted(rows, key=lambda r: r["t_us"]):
        tr = tracks.setdefault(str(r["track_id"]), {"t_us": [], "score": []})
        t, s = int(r["t_us"]), float(r["score"])
        tr["t_us"].append(t)
        tr["score"].append(s)
        best[t] = max(best.get(t, -np.inf), s)
    times = [int(t) for t in np.asarray(clip.frame_times_us)]
    frame_scores = [best.get(t) for t in times]
    alarm = next(
        (t for t, s in zip(times, frame_scores, strict=True) if s is not None and s >= threshold),
        None,
    )
    meta = Path(clip.path) / "clip.json" if getattr(clip, "path", None) else None
    scenario = json.loads(meta.read_text()).get("scenario") if meta and meta.is_file() else None
    return {
        "clip_id": Path(clip.path).name if getattr(clip, "path", None) else "clip",
        "scenario": scenario,
        "frame_times_us": times,
        "frame_scores": frame_scores,
        "tracks": tracks,
        **clip_truth(clip),
        "end_us": times[-1] if times else None,
        "first_alarm_us": alarm,
    }


def _scores_section(inp: DemoInputs, blocks: list[Block]) -> list[str]:
    from eventad.runtime.io.clip_folders import read_clip

    series = clip_series(read_clip(inp.clip), read_scores(inp.scores), inp.threshold)
    plots.plot_risk([series], inp.out / "risk.png", threshold=inp.threshold, cols=1)
    start, acc = series["anomaly_start_us"], series["accident_us"]
    alarm = series["first_alarm_us"]
    facts = [
        f"risky track(s): {', '.join(map(str, series['risky_track_ids'])) or 'none'}",
        "anomaly window: "
        + (
            "none"
            if start is None
            else f"{start / 1e6:.2f} s to {(series['anomaly_end_us'] or 0) / 1e6:.2f} s"
        ),
        f"accident: {'none' if acc is None else f'{acc / 1e6:.2f} s'}",
        f"first alarm (frame score >= {inp.threshold:g}): "
        + ("none" if alarm is None else f"{alarm / 1e6:.2f} s"),
    ]
    blocks += [
        Heading(2, "Scores over time"),
        Para(
            f"Every tracked object's score in `{inp.scores}` (grey; the risky object red), the "
            "frame score (max over objects, dashed), the clip's ground-truth anomaly window "
            "(shaded), the accident (dotted) and the alert threshold (dash-dot)."
        ),
        Image("risk.png", "risk score over time"),
        Bullets(tuple(facts)),
    ]
    return ["risk.png"]


def _latency_section(inp: DemoInputs, blocks: list[Block]) -> list[str]:
    try:
        data = json.loads(inp.latency.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(inp.latency, f"not a latency JSON ({exc})") from None
    stages = data.get("stages") if isinstance(data, dict) else None
    if not isinstance(stages, dict):
        raise InputError(inp.latency, "missing key", field="stages")
    blocks += [
        Heading(2, "Latency per stage"),
        Para(
            f"Wall time of each stage of the runtime loop for every {data.get('per', 'frame')} "
            f"on this machine (`{inp.latency}`): preprocess, cnn (cnn.onnx), graph (event graph "
            "+ graph layers), objects, head (head.onnx), total (the whole frame) and period "
            "(wall time between consecutive frames' results; the next frame's CNN overlaps the "
            "graph work)."
        ),
    ]
    rows = []
    for stage in [s for s in plots.STAGE_ORDER if s in stages] + sorted(
        set(stages) - set(plots.STAGE_ORDER)
    ):
        v = np.asarray(stages[stage], dtype=np.float64)
        if v.size:
            p50, p99 = np.percentile(v, [50, 99])
            rows.append((stage, f"{p50:.2f}", f"{p99:.2f}", f"{v.mean():.2f}", f"{v.max():.2f}"))
    blocks.append(Table(("stage", "p50 ms", "p99 ms", "mean ms", "max ms"), tuple(rows)))
    if not rows:
        return []
    plots.plot_latency([("demo", stages)], inp.out / "latency.png")
    blocks.append(Image("latency.png", "latency histograms per stage"))
    return ["latency.png"]


def _parity_section(inp: DemoInputs, blocks: list[Block]) -> list[str]:
    from eventad.runtime.model.bundle import load_bundle

    bundle = load_bundle(inp.bundle)  # verifies every listed file's size and sha256
    m = bundle.manifest
    source = str(bundle.path / "manifest.json")
    gate = m.get("parity_gate")
    rows = gate_rows(gate, source)
    plot_parity(gate, inp.out / "parity.png", source)
    parity = m.get("parity") or {}
    blocks += [
        Heading(2, "Bundle parity and verification"),
        Para(
            f"Measured by `eventad export` on `{inp.bundle}` against {gate.get('reference')}: "
            f"{gate.get('rule')} (docs/checkpoints.md, the parity gate)."
        ),
        Image("parity.png", "export parity gate"),
        Table(
            ("output", "max abs error", "max abs ref", "bound", "ok"),
            tuple(
                (
                    name,
                    f"{e['max_abs_error']:.3g}",
                    f"{e.get('max_abs_ref', float('nan')):.3g}",
                    f"{e['bound']:.3g}",
                    "yes" if e["ok"] else "NO",
                )
                for name, e in rows
            ),
        ),
    ]
    if "lut" in parity:
        blocks.append(Para(f"LUT vs direct basis evaluation: max abs error {parity['lut']:.3g}."))
    files = m.get("files") or {}
    prec = m.get("precision") or {}
    blocks += [
        Table(
            ("file", "precision", "bytes", "sha256"),
            tuple(
                (
                    name,
                    str(prec.get(name, "-")),
                    f"{int(f.get('size', 0)):,}",
                    str(f.get("sha256", ""))[:16],
                )
                for name, f in files.items()
            ),
            "Verified on load (`load_bundle`): each file's size and sha256 match the manifest"
            if bundle.verified
            else "Not verified",
        ),
        Para(
            "`eventad verify BUNDLE REFERENCE_DIR` compares the bundle stage by stage with "
            "outputs recorded from your own training code (docs/verify.md); the demo has no "
            "such reference, so it is not run here."
        ),
    ]
    return ["parity.png"]


def write_demo_report(inp: DemoInputs) -> dict[str, Any]:
    """Write report.html, report.md and the PNGs into ``inp.out``; returns what was written."""
    created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    blocks: list[Block] = [
        Heading(1, TITLE),
        Para(
            f"Generated {created} by `eventad demo`: clip `{inp.clip}`, bundle `{inp.bundle}`, "
            f"scores `{inp.scores}`."
        ),
    ]
    images = _scores_section(inp, blocks)
    cap, more = capacity_blocks(
        inp.profile, inp.profile_origin, inp.out, engines=inp.engine_profiles
    )
    blocks += cap
    images += more
    images += _latency_section(inp, blocks)
    images += _parity_section(inp, blocks)
    write_text(inp.out / "report.md", to_markdown(blocks))
    write_text(inp.out / "report.html", to_html(blocks, TITLE))
    return {
        "report_html": str(inp.out / "report.html"),
        "report_md": str(inp.out / "report.md"),
        "images": images,
    }
