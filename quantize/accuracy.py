"""fp32 vs int8: per-output agreement, end-to-end metrics, sensitivity and the float fallback.

Per output (on held-out probe inputs recorded from the fp32 runtime loop; each component gets
the fp32 inputs, so its own error is measured):
    max_abs = max |y_q - y|,  cosine = <y_q, y> / (|y_q| |y|),  nmse = |y_q - y|^2 / |y|^2
over all elements of all probe samples of that output. A component's ``cosine`` is the smallest
over its outputs.

End to end: `eventad.runtime.eval.evaluate.evaluate_bundle` on the held-out split for both bundles
(scores exactly as produced): ``auc_drop = auc_fp32 - auc_int8`` (same for ap, auc_frame),
``mtta_delta_s = mtta_int8 - mtta_fp32``, and the per-object score differences, matched by
(clip, track, frame time).

Sensitivity of a layer: the component's nmse over its probe outputs when only that layer is
int8 (everything else fp32). The fallback returns the k most sensitive layers to float, with
the smallest k for which the criterion holds. `bisect_search` finds it in
1 + ceil(log2(k_max)) checks when the criterion is monotone in k (k_max = the largest k
tried: every layer but one, or ``--max-float-layers``); `fallback_search` is the linear search
(one check per k, kept as the reference). If it never holds, `AccuracyError` (exit 2).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from eventad.runtime.core.errors import EventADError
from eventad.runtime.eval.evaluate import scored_rows


class AccuracyError(EventADError):
    """The int8 bundle cannot meet the accuracy criterion (exit 2)."""

    exit_code = 2


# --------------------------------------------------------------------------------------------
# per-output agreement
# --------------------------------------------------------------------------------------------


@dataclass
class OutputStats:
    """Accumulates max abs, dot products and squared norms of (reference, test) pairs."""

    max_abs: float = 0.0
    dot: float = 0.0
    ref2: float = 0.0
    test2: float = 0.0
    err2: float = 0.0
    count: int = 0

    def add(self, ref: np.ndarray, test: np.ndarray) -> None:
        """Float32 products (BLAS), accumulated in Python floats across samples."""
        r = np.asarray(ref, dtype=np.float32).ravel()
        t = np.asarray(test, dtype=np.float32).ravel()
        if r.shape != t.shape:
            raise ValueError(f"shape {t.shape} vs reference {r.shape}")
        if r.size == 0:
            return
        d = t - r
        self.max_abs = max(self.max_abs, float(np.max(np.abs(d))))
        self.dot += float(np.dot(r, t))
        self.ref2 += float(np.dot(r, r))
        self.test2 += float(np.dot(t, t))
        self.err2 += float(np.dot(d, d))
        self.count += int(r.size)

    @property
    def cosine(self) -> float:
        if self.ref2 == 0 and self.test2 == 0:
            return 1.0
        if self.ref2 == 0 or self.test2 == 0:
            return 0.0
        return self.dot / math.sqrt(self.ref2 * self.test2)

    @property
    def nmse(self) -> float:
        return self.err2 / self.ref2 if self.ref2 > 0 else (0.0 if self.err2 == 0 else math.inf)

    def as_dict(self) -> dict[str, float]:
        return {
            "max_abs": self.max_abs,
            "cosine": self.cosine,
            "nmse": self.nmse,
            "elements": self.count,
        }


def compare_runs(
    pairs: Iterable[tuple[Mapping[str, np.ndarray], Mapping[str, np.ndarray]]],
) -> dict[str, OutputStats]:
    """Per-output stats over (reference outputs, test outputs) pairs of dicts."""
    stats: dict[str, OutputStats] = {}
    for ref, test in pairs:
        for k, r in ref.items():
            stats.setdefault(k, OutputStats()).add(r, test[k])
    return stats


def component_summary(stats: Mapping[str, OutputStats]) -> dict[str, float]:
    """``cosine`` (smallest over outputs), ``max_abs`` (largest), ``nmse`` (pooled)."""
    if not stats:
        return {"cosine": 1.0, "max_abs": 0.0, "nmse": 0.0}
    err2 = sum(s.err2 for s in stats.values())
    ref2 = sum(s.ref2 for s in stats.values())
    return {
        "cosine": min(s.cosine for s in stats.values()),
        "max_abs": max(s.max_abs for s in stats.values()),
        "nmse": err2 / ref2 if ref2 > 0 else 0.0,
    }


def onnx_outputs(session, feeds: Sequence[Mapping[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """Run an onnxruntime session on each feed; outputs by name."""
    names = [o.name for o in session.get_outputs()]
    return [dict(zip(names, session.run(None, dict(f)), strict=True)) for f in feeds]


def graph_outputs(
    network, windows: Sequence[tuple[np.ndarray, list[np.ndarray]]]
) -> list[dict[str, np.ndarray]]:
    """Stage-4/5 node features and the two graph detection maps of each (events, maps) window."""
    out = []
    for events, maps in windows:
        g = network.run(events, maps)
        out.append(
            {"scale1": g.scale1.feats, "scale2": g.scale2.feats, "det0": g.det[0], "det1": g.det[1]}
        )
    return out


# --------------------------------------------------------------------------------------------
# end to end
# --------------------------------------------------------------------------------------------

METRIC_KEYS = ("auc", "ap", "auc_frame", "mtta_s", "mresponse_s", "fps")


def _num(v: Any) -> float | None:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def score_delta(fp32: Mapping[str, Any], int8: Mapping[str, Any]) -> dict[str, Any]:
    """Per-object |score_int8 - score_fp32| matched by (clip, track, time) from evaluate_bundle."""

    def scores(res: Mapping[str, Any]) -> dict[tuple[str, str, int], float]:
        return {(c, str(tid), int(t)): float(s) for c, tid, t, s, _ in scored_rows(res)}

    a, b = scores(fp32), scores(int8)
    keys = sorted(set(a) & set(b))
    d = np.array([b[k] - a[k] for k in keys], dtype=np.float64)
    return {
        "n_objects": len(keys),
        "unmatched": len(set(a) ^ set(b)),
        "mean_abs": float(np.abs(d).mean()) if d.size else 0.0,
        "max_abs": float(np.abs(d).max()) if d.size else 0.0,
        "mean": float(d.mean()) if d.size else 0.0,
    }


def end_to_end_delta(fp32: Mapping[str, Any], int8: Mapping[str, Any]) -> dict[str, Any]:
    """Metric deltas between two `evaluate_bundle` results (drops are fp32 - int8)."""
    out: dict[str, Any] = {}
    for k in METRIC_KEYS:
        out[f"{k}_fp32"], out[f"{k}_int8"] = _num(fp32.get(k)), _num(int8.get(k))
    for k in ("auc", "ap", "auc_frame"):
        a, b = out[f"{k}_fp32"], out[f"{k}_int8"]
        out[f"{k}_drop"] = None if a is None or b is None else a - b
    for k in ("mtta_s", "mresponse_s"):
        a, b = out[f"{k}_fp32"], out[f"{k}_int8"]
        out[f"{k.removesuffix('_s')}_delta_s"] = None if a is None or b is None else b - a
    out["score"] = score_delta(fp32, int8)
    return out


# --------------------------------------------------------------------------------------------
# sensitivity-driven fallback
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FallbackStep:
    """One evaluation of the fallback: the float layers then, its AUC drop, whether it holds."""

    float_layers: tuple[str, ...]
    auc_drop: float | None
    holds: bool
    added: str | None = None
    metrics: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FallbackResult:
    """The checks in the order they ran; ``chosen``: index of the answer (default the last)."""

    steps: tuple[FallbackStep, ...]
    met: bool
    chosen: int = -1
    method: str = "linear"

    @property
    def final(self) -> FallbackStep:
        return self.steps[self.chosen]

    @property
    def evaluations(self) -> int:
        """Number of checks run (the step for no float layer included)."""
        return len(self.steps)


def fallback_search(
    evaluate: Callable[[tuple[str, ...]], tuple[float, dict[str, Any]]],
    order: Sequence[str],
    max_drop: float,
    *,
    max_layers: int | None = None,
    first: tuple[float, dict[str, Any]] | None = None,
    log: Callable[[str], None] = lambda s: None,
) -> FallbackResult:
    """Return layers to float one at a time (``order``: most sensitive first) until it holds.

    ``evaluate(float_layers) -> (auc_drop, metrics)``; ``first``: the result for no float layer
    if already known. Stops when ``auc_drop <= max_drop``, when ``order`` is used up (every
    layer float: no int8 left, so that does not count as meeting it) or after ``max_layers``.
    """
    drop, metrics = first if first is not None else evaluate(())
    steps = [FallbackStep((), drop, drop <= max_drop, None, metrics)]
    limit = len(order) if max_layers is None else min(max_layers, len(order))
    floats: list[str] = []
    while not steps[-1].holds and len(floats) < limit:
        layer = order[len(floats)]
        floats.append(layer)
        drop, metrics = evaluate(tuple(floats))
        every = len(floats) == len(order)
        holds = drop <= max_drop and not every
        steps.append(FallbackStep(tuple(floats), drop, holds, layer, metrics))
        log(
            f"  fallback {len(floats)}: {layer} -> float, AUC drop {drop:+.4f}"
            f"{' (holds)' if holds else ''}"
        )
    return FallbackResult(tuple(steps), steps[-1].holds)


def rank_by_sensitivity(sensitivity: Mapping[str, float]) -> list[str]:
    """Layer names, most sensitive first (ties: name order)."""
    return sorted(sensitivity, key=lambda k: (-sensitivity[k], k))


Check = Callable[[tuple[str, ...]], tuple[bool, float | None, dict[str, Any]]]


def bisect_search(
    check: Check,
    order: Sequence[str],
    *,
    max_layers: int | None = None,
    first: tuple[bool, float | None, dict[str, Any]] | None = None,
    log: Callable[[str], None] = lambda s: None,
) -> FallbackResult:
    """Smallest k such that ``check(order[:k])`` holds, by bisection on k.

    ``check(float_layers) -> (holds, auc_drop or None, metrics)``; ``order``: most sensitive
    first; ``first``: the result for k = 0 if already known. k ranges over
    1..k_max, k_max = min(len(order) - 1, max_layers): every layer float leaves no int8, so it
    never counts. Runs k = 0, then k_max (if that fails nothing holds: not met), then bisects
    (lo fails, hi holds) down to hi - lo = 1: at most 2 + ceil(log2(k_max)) checks. For a
    criterion monotone in k this is the answer of the linear `fallback_search`; otherwise it
    is a k that holds with k - 1 failing, both checked.
    """
    steps: list[FallbackStep] = []

    def run(k: int, known: tuple[bool, float | None, dict[str, Any]] | None = None) -> bool:
        floats = tuple(order[:k])
        holds, drop, metrics = known if known is not None else check(floats)
        steps.append(FallbackStep(floats, drop, bool(holds), None, dict(metrics)))
        if k:
            what = (
                f"min cosine {metrics['min_cosine']:.5f}"
                if "min_cosine" in metrics
                else f"AUC drop {drop:+.4f}"
                if drop is not None
                else "checked"
            )
            log(
                f"  fallback check {len(steps) - 1}: {k} layer(s) float, {what}"
                + (" (holds)" if holds else "")
            )
        return bool(holds)

    if run(0, first):
        return FallbackResult(tuple(steps), True, 0, "bisect")
    k_max = len(order) - 1 if max_layers is None else min(max_layers, len(order) - 1)
    if k_max < 1:
        return FallbackResult(tuple(steps), False, len(steps) - 1, "bisect")
    if not run(k_max):
        return FallbackResult(tuple(steps), False, len(steps) - 1, "bisect")
    lo, hi, best = 0, k_max, len(steps) - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if run(mid):
            hi, best = mid, len(steps) - 1
        else:
            lo = mid
    return FallbackResult(tuple(steps), True, best, "bisect")
