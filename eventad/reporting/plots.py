"""The report's figures (matplotlib, Agg backend; PNG files).

- `plot_risk`: risk score over time per clip: every tracked object's score (grey), the risky
  object's (red), the ground-truth anomaly window (shaded), the accident time, the alert
  threshold and the first alarm.
- `plot_latency`: per-frame latency histogram per pipeline stage, p50 / p99 marked.
- the capacity figure: `capacity_plot.plot_capacity`; the parity gate: `parity_plot`.
- `plot_compare_series` / `plot_compare_scatter`: two runs on the same clips (fp32 vs int8).
- `plot_training`: loss and validation AUC per epoch.
Times are seconds of stream time from the clip's first frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.errors import require_module

RISKY = "#d62728"
OTHER = "#9a9a9a"
FRAME_MAX = "#222222"
WINDOW = "#ffbf69"
THRESH = "#1f77b4"
RUN_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b")
VERDICT_COLOURS = {  # fills (capacity_plot)
    "fits": "#2ca02c",
    "fits normal only": "#ffb000",
    "does not fit": "#d62728",
    "unknown": "#9a9a9a",
}
STAGE_ORDER = ("preprocess", "cnn", "graph", "objects", "head", "total")


def _plt():
    mpl = require_module("matplotlib", "report")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(
        {
            "font.size": 9,
            "axes.titlesize": 9.5,
            "axes.labelsize": 9,
            "legend.fontsize": 8,
            "axes.spines.top": False,
            "axes.spines.right": False,
            "figure.dpi": 110,
        }
    )
    return plt


def _save(fig, path: Path) -> Path:
    from eventad.runtime.core.atomic import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    fig.clf()
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def clip_order(clips: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Clips with an anomaly first (by id), then the normal ones (by id)."""
    return sorted(clips, key=lambda c: (c.get("anomaly_start_us") is None, c["clip_id"]))


def _t0(clip: dict[str, Any]) -> int:
    """Origin of the time axis: stream time 0, so times read like clip.json's."""
    return 0


def _scenario(clip: dict[str, Any]) -> str:
    return clip.get("scenario") or (
        "anomaly" if clip.get("anomaly_start_us") is not None else "normal"
    )


def _risk_panel(ax, clip: dict[str, Any], threshold: float, *, legend: bool) -> None:
    t0 = _t0(clip)

    def sec(us):
        return (np.asarray(us, dtype=np.float64) - t0) / 1e6

    risky = {str(k) for k in clip.get("risky_track_ids") or []}
    start, end, acc = (clip.get(k) for k in ("anomaly_start_us", "anomaly_end_us", "accident_us"))
    if start is not None and end is not None:
        ax.axvspan(
            sec(start), sec(end), color=WINDOW, alpha=0.35, lw=0, label="anomaly window (GT)"
        )
    if acc is not None:
        ax.axvline(sec(acc), color=RISKY, ls=":", lw=1.2, label="accident")
    for tid, tr in sorted(clip["tracks"].items(), key=lambda kv: kv[0] in risky):
        is_risky = tid in risky
        ax.plot(
            sec(tr["t_us"]),
            tr["score"],
            color=RISKY if is_risky else OTHER,
            lw=2.0 if is_risky else 0.8,
            alpha=1.0 if is_risky else 0.7,
            marker="." if len(tr["t_us"]) < 4 else None,
            zorder=3 if is_risky else 2,
            label=f"risky object (track {tid})" if is_risky else None,
        )
    fs = [np.nan if v is None else v for v in clip["frame_scores"]]
    ax.plot(
        sec(clip["frame_times_us"]),
        fs,
        color=FRAME_MAX,
        lw=0.9,
        ls="--",
        zorder=4,
        label="frame score (max)",
    )
    ax.axhline(threshold, color=THRESH, ls="-.", lw=1.0, label=f"alert threshold {threshold:g}")
    alarm = clip.get("first_alarm_us")
    if alarm is not None:
        ax.plot(
            [sec(alarm)], [threshold], marker="v", ms=7, color=THRESH, zorder=5, label="first alarm"
        )
    ax.set_ylim(-0.02, 1.02)
    dur = float(sec(clip.get("end_us") or clip["frame_times_us"][-1]))
    ax.set_xlim(0, dur if dur > 0 else 1.0)
    if any(k not in risky for k in clip["tracks"]):
        ax.plot([], [], color=OTHER, lw=0.8, label="other objects")
    scen = _scenario(clip)
    note = ""
    if acc is not None:
        note = (
            "no alarm"
            if alarm is None
            else f"alarm {max(acc - alarm, 0) / 1e6:.2f} s before the accident"
            if alarm <= acc
            else f"alarm {(alarm - acc) / 1e6:.2f} s after the accident"
        )
    elif alarm is not None:
        note = "false alarm"
    ax.set_title(f"{clip['clip_id']} [{scen}]" + (f"\n{note}" if note else "\n "), loc="left")
    if legend:
        ax.legend(loc="upper left", frameon=False, ncol=1)


def plot_risk(
    clips: Sequence[dict[str, Any]],
    path: str | Path,
    *,
    threshold: float = 0.5,
    cols: int = 3,
    title: str | None = None,
) -> Path:
    """Small multiples of risk over time, one panel per clip (order as given)."""
    plt = _plt()
    n = max(1, len(clips))
    cols = min(cols, n)
    rows = math.ceil(n / cols)
    height = 2.9 * rows + 0.7
    fig, axes = plt.subplots(
        rows, cols, figsize=(max(4.4 * cols, 9.0), height), squeeze=False, sharey=True
    )
    for k, ax in enumerate(axes.flat):
        if k >= len(clips):
            ax.axis("off")
            continue
        _risk_panel(ax, clips[k], threshold, legend=False)
        if k % cols == 0:
            ax.set_ylabel("risk score")
        if k // cols == rows - 1 or k + cols >= len(clips):
            ax.set_xlabel("time (s)")
    handles, labels = {}, []
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            key = "risky object" if lab.startswith("risky object") else lab
            if key not in handles:
                handles[key] = h
                labels.append(key)
    ncol = len(labels) if cols >= 3 else (len(labels) + 1) // 2
    fig.legend(
        [handles[k] for k in labels],
        labels,
        loc="upper center",
        ncol=ncol,
        frameon=False,
        bbox_to_anchor=(0.5, 1.0),
    )
    if title:
        fig.suptitle(title, y=1.04, fontsize=11)
    legend_rows = 1 if ncol == len(labels) else 2
    fig.tight_layout(rect=(0, 0, 1, 1 - (0.12 + 0.22 * legend_rows) / height))
    return _save(fig, Path(path))


def plot_latency(samples: Sequence[tuple[str, dict[str, list[float]]]], path: str | Path) -> Path:
    """Histograms of per-frame latency per stage; ``samples``: (run label, {stage: [ms]})."""
    plt = _plt()
    stages = [s for s in STAGE_ORDER if any(d.get(s) for _, d in samples)]
    stages += sorted({s for _, d in samples for s in d if d.get(s)} - set(stages))
    n = max(1, len(stages))
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.6 * rows + 0.4), squeeze=False)
    for k, ax in enumerate(axes.flat):
        if k >= len(stages):
            ax.axis("off")
            continue
        stage = stages[k]
        values = [np.asarray(d.get(stage) or [], dtype=np.float64) for _, d in samples]
        allv = (
            np.concatenate([v for v in values if v.size])
            if any(v.size for v in values)
            else np.zeros(1)
        )
        lo, hi = float(np.min(allv)), float(np.max(allv))
        log = hi > 0 and lo > 0 and hi / lo > 50
        bins = np.geomspace(lo, hi, 40) if log else np.linspace(lo, hi if hi > lo else lo + 1, 40)
        lines = []
        for j, ((label, _), v) in enumerate(zip(samples, values, strict=True)):
            if not v.size:
                continue
            c = RUN_COLOURS[j % len(RUN_COLOURS)]
            ax.hist(
                v,
                bins=bins,
                histtype="stepfilled" if len(samples) == 1 else "step",
                color=c,
                alpha=0.55 if len(samples) == 1 else 1.0,
                lw=1.4,
                label=label if len(samples) > 1 else None,
            )
            p50, p99 = np.percentile(v, [50, 99])
            ax.axvline(p50, color=c, ls="-", lw=1.0)
            ax.axvline(p99, color=c, ls="--", lw=1.0)
            lines.append(
                f"{label + ': ' if len(samples) > 1 else ''}p50 {p50:.3g}  p99 {p99:.3g} ms"
            )
        if log:
            ax.set_xscale("log")
        ax.set_title(stage, loc="left", fontweight="bold")
        ax.set_title("\n".join(lines), loc="right", fontsize=7.5)
        ax.set_xlabel("ms per frame")
        if k % cols == 0:
            ax.set_ylabel("frames")
        if len(samples) > 1 and k == 0:
            ax.legend(loc="center right", frameon=False)
    fig.suptitle(
        "Latency per frame and stage (solid: p50, dashed: p99)", x=0.01, ha="left", fontsize=10.5
    )
    fig.tight_layout()
    return _save(fig, Path(path))


def _by_key(clip: dict[str, Any]) -> dict[tuple[str, int], float]:
    return {
        (tid, int(t)): s
        for tid, tr in clip["tracks"].items()
        for t, s in zip(tr["t_us"], tr["score"], strict=True)
    }


def paired_scores(
    a: Sequence[dict[str, Any]], b: Sequence[dict[str, Any]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-object scores of the same (clip, track, frame time) in two runs, and their labels."""
    lut = {c["clip_id"]: c for c in b}
    xs, ys, labels = [], [], []
    for ca in a:
        cb = lut.get(ca["clip_id"])
        if cb is None:
            continue
        kb = _by_key(cb)
        for tid, tr in ca["tracks"].items():
            for t, s, lab in zip(tr["t_us"], tr["score"], tr["label"], strict=True):
                other = kb.get((tid, int(t)))
                if other is not None:
                    xs.append(s)
                    ys.append(other)
                    labels.append(lab)
    return np.asarray(xs), np.asarray(ys), np.asarray(labels, dtype=np.int64)


def plot_compare_scatter(
    a: Sequence[dict[str, Any]],
    b: Sequence[dict[str, Any]],
    labels: tuple[str, str],
    path: str | Path,
) -> Path:
    """Per-object score in run A vs run B (same clip, track, frame); risky objects in red."""
    plt = _plt()
    x, y, lab = paired_scores(a, b)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(9.2, 4.0), gridspec_kw={"width_ratios": [1, 1.2]})
    ax.plot([0, 1], [0, 1], color="black", lw=0.8, ls="--")
    ax.scatter(x[lab == 0], y[lab == 0], s=6, color=OTHER, alpha=0.6, lw=0, label="negative")
    ax.scatter(x[lab == 1], y[lab == 1], s=9, color=RISKY, alpha=0.8, lw=0, label="risky")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_aspect("equal")
    ax.set_xlabel(f"score, {labels[0]}")
    ax.set_ylabel(f"score, {labels[1]}")
    ax.set_title(f"Per-object score ({x.size} pairs)", loc="left")
    ax.legend(loc="upper left", frameon=False)
    d = y - x
    if d.size:
        ax2.hist(d, bins=60, color=THRESH, alpha=0.8, log=True)
        ax2.axvline(0, color="black", lw=0.8)
        ax2.set_title(
            f"mean {d.mean():+.2e}   max |d| {np.abs(d).max():.2e}   "
            f"p99 |d| {np.percentile(np.abs(d), 99):.2e}",
            loc="right",
            fontsize=8,
        )
    ax2.set_xlabel(f"score difference ({labels[1]} - {labels[0]})")
    ax2.set_ylabel("objects (log)")
    ax2.set_title("Difference", loc="left")
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_compare_series(
    a: Sequence[dict[str, Any]],
    b: Sequence[dict[str, Any]],
    labels: tuple[str, str],
    path: str | Path,
    *,
    threshold: float = 0.5,
    cols: int = 3,
) -> Path:
    """Frame score (max over objects) over time in two runs, one panel per shared clip."""
    plt = _plt()
    lut = {c["clip_id"]: c for c in b}
    pairs = [(ca, lut[ca["clip_id"]]) for ca in a if ca["clip_id"] in lut]
    n = max(1, len(pairs))
    cols = min(cols, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(4.4 * cols, 2.5 * rows + 0.6), squeeze=False, sharey=True
    )
    for k, ax in enumerate(axes.flat):
        if k >= len(pairs):
            ax.axis("off")
            continue
        ca, cb = pairs[k]
        t0 = _t0(ca)
        start, end = ca.get("anomaly_start_us"), ca.get("anomaly_end_us")
        if start is not None and end is not None:
            ax.axvspan(
                (start - t0) / 1e6,
                (end - t0) / 1e6,
                color=WINDOW,
                alpha=0.35,
                lw=0,
                label="anomaly window (GT)",
            )
        for c, lab, colour, ls in (
            (ca, labels[0], RUN_COLOURS[0], "-"),
            (cb, labels[1], RUN_COLOURS[1], "--"),
        ):
            t = (np.asarray(c["frame_times_us"], dtype=np.float64) - t0) / 1e6
            fs = [np.nan if v is None else v for v in c["frame_scores"]]
            ax.plot(t, fs, color=colour, ls=ls, lw=1.3, label=f"frame score, {lab}")
        ax.axhline(threshold, color="black", ls="-.", lw=0.8, label=f"threshold {threshold:g}")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{ca['clip_id']} [{_scenario(ca)}]", loc="left")
        if k % cols == 0:
            ax.set_ylabel("risk score")
        ax.set_xlabel("time (s)")
    h, lab = axes.flat[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="upper center", ncol=len(lab), frameon=False, bbox_to_anchor=(0.5, 1.0))
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    return _save(fig, Path(path))


def plot_training(
    history: Sequence[dict[str, Any]], path: str | Path, best_epoch: int | None = None
) -> Path:
    """Training loss, validation loss and validation AUC per epoch."""
    plt = _plt()
    ep = [h["epoch"] for h in history]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(9.0, 3.2))
    ax.plot(ep, [h["train_loss"] for h in history], marker="o", ms=3, label="train")
    if any(h.get("val_loss") is not None for h in history):
        ax.plot(
            ep,
            [np.nan if h.get("val_loss") is None else h["val_loss"] for h in history],
            marker="o",
            ms=3,
            label="validation",
        )
    from matplotlib.ticker import MaxNLocator

    for a in (ax, ax2):
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("class-weighted cross-entropy")
    ax.set_title("Loss", loc="left")
    ax.legend(frameon=False)
    auc = [np.nan if h.get("val_auc") is None else h["val_auc"] for h in history]
    ax2.plot(ep, auc, marker="o", ms=3, color=RUN_COLOURS[2], label="validation AUC")
    ax2.axhline(0.5, color=OTHER, ls="--", lw=0.8, label="chance")
    if best_epoch:
        ax2.axvline(best_epoch, color=RISKY, ls=":", lw=1.0, label=f"kept (epoch {best_epoch})")
    ax2.set_ylim(0.0, 1.0)
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("object AUC")
    ax2.set_title("Validation AUC", loc="left")
    ax2.legend(frameon=False, loc="lower right")
    fig.tight_layout()
    return _save(fig, Path(path))
