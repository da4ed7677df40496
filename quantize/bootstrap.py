"""How well a held-out split resolves an AUC drop: a paired bootstrap over clips.

The object AUC of a split pools every object of every frame of its clips
(`eventad.runtime.eval.metrics.object_auc`). Objects of one clip are strongly correlated (the same
tracks, frame after frame), so the unit of resampling is the clip: one resample draws
``n_clips`` clips with replacement (``counts[b, j]`` = times clip j was drawn), pools their
objects (a clip drawn twice enters twice) and computes

    drop_b = AUC_fp32(resample b) - AUC_int8(resample b)

on the *same* clips for both bundles (paired). Resamples whose pooled objects hold a single
class have no AUC and are left out (``valid`` counts the rest). The interval is the percentile
interval ``[P_(1-level)/2, P_(1+level)/2]`` of the valid ``drop_b`` (numpy's linear
interpolation). A split of one clip has no interval (every resample is that clip).

The pooled AUC with duplicate clips is a weighted Mann-Whitney statistic with integer weights
(the counts), computed for all resamples at once from one sort of the scores: per distinct
score g, W+_g and W-_g (weighted positives and negatives), and

    AUC = sum_g W+_g (sum_{g' < g} W-_g' + W-_g / 2) / (W+ W-)

which equals `roc_auc` on the concatenated duplicates (every sum is an integer or half
integer below 2^53: exact in float64 until the final division).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

DEFAULT_RESAMPLES = 1000
DEFAULT_LEVEL = 0.95


def clip_objects(ev: Mapping[str, Any]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per clip of an `evaluate_bundle` result: (labels int64 (n,), scores float64 (n,)).

    Read from the per-clip series ``clips[*].tracks[tid] = {t_us, score, label}``; the pooled
    objects of all clips are the ones the object AUC is computed on.
    """
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for c in ev.get("clips") or []:
        labels: list[int] = []
        scores: list[float] = []
        for tr in c["tracks"].values():
            labels += [int(v) for v in tr["label"]]
            scores += [float(v) for v in tr["score"]]
        out[str(c["clip_id"])] = (np.asarray(labels, np.int64), np.asarray(scores, np.float64))
    return out


def resample_counts(n_clips: int, resamples: int, seed: int) -> np.ndarray:
    """(resamples, n_clips) int64: how often each clip is drawn in each resample.

    Resample b draws ``rng.integers(0, n_clips, n_clips)`` (row b of one (resamples, n_clips)
    draw from ``np.random.default_rng(seed)``).
    """
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, n_clips, size=(resamples, n_clips))
    counts = np.zeros((resamples, n_clips), np.int64)
    np.add.at(counts, (np.arange(resamples)[:, None], draws), 1)
    return counts


def weighted_auc(labels: np.ndarray, scores: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """AUC of (labels (N,), scores (N,)) under each row of integer ``weights`` (B, N) -> (B,).

    Tie-aware (ties count one half, as `roc_auc`); NaN where a row has no positive or no
    negative weight.
    """
    y = np.asarray(labels, np.int64)
    s = np.asarray(scores, np.float64)
    w = np.atleast_2d(np.asarray(weights, np.float64))
    order = np.argsort(s, kind="stable")
    s, y, w = s[order], y[order], w[:, order]
    starts = np.r_[0, np.flatnonzero(np.diff(s) != 0) + 1]
    pos = np.add.reduceat(w * (y == 1), starts, axis=1)
    neg = np.add.reduceat(w * (y == 0), starts, axis=1)
    below = np.cumsum(neg, axis=1) - neg
    num = np.sum(pos * (below + 0.5 * neg), axis=1)
    den = pos.sum(axis=1) * neg.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _pooled_auc(objs: list[tuple[np.ndarray, np.ndarray]], counts: np.ndarray) -> np.ndarray:
    """Pooled AUC of each resample (rows of ``counts`` over the clips ``objs``)."""
    labels = np.concatenate([o[0] for o in objs])
    scores = np.concatenate([o[1] for o in objs])
    clip_of = np.repeat(np.arange(len(objs)), [o[0].size for o in objs])
    return weighted_auc(labels, scores, counts[:, clip_of])


@dataclass(frozen=True)
class DropInterval:
    """Bootstrap interval of the AUC drop; ``lo``/``hi`` None when it cannot be formed."""

    drop: float | None  # fp32 - int8 on the whole split (every clip once)
    lo: float | None
    hi: float | None
    level: float
    resamples: int
    valid: int
    n_clips: int
    seed: int

    @property
    def width(self) -> float:
        """hi - lo; infinite without an interval (one clip, or no valid resample)."""
        return math.inf if self.lo is None or self.hi is None else self.hi - self.lo

    def resolves(self, limit: float) -> bool:
        """True when the interval is no wider than ``limit`` (the split can tell drops apart)."""
        return self.width <= limit

    def as_dict(self) -> dict[str, Any]:
        return {
            "drop": self.drop,
            "lo": self.lo,
            "hi": self.hi,
            "width": None if math.isinf(self.width) else self.width,
            "level": self.level,
            "resamples": self.resamples,
            "valid": self.valid,
            "n_clips": self.n_clips,
            "seed": self.seed,
            "unit": "clip",
        }


def auc_drop_interval(
    fp32: Mapping[str, Any],
    int8: Mapping[str, Any],
    *,
    resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
    seed: int = 0,
) -> DropInterval:
    """Paired bootstrap interval over clips of AUC_fp32 - AUC_int8 (`evaluate_bundle` results).

    Only clips present in both results are used, in fp32's order.
    """
    a, b = clip_objects(fp32), clip_objects(int8)
    ids = [k for k in a if k in b]
    n = len(ids)
    if n == 0:
        return DropInterval(None, None, None, level, resamples, 0, 0, seed)
    oa, ob = [a[k] for k in ids], [b[k] for k in ids]
    ones = np.ones((1, n), np.int64)
    full = float((_pooled_auc(oa, ones) - _pooled_auc(ob, ones))[0])
    drop = None if math.isnan(full) else full
    if n < 2:
        return DropInterval(drop, None, None, level, resamples, 0, n, seed)
    counts = resample_counts(n, resamples, seed)
    d = _pooled_auc(oa, counts) - _pooled_auc(ob, counts)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return DropInterval(drop, None, None, level, resamples, 0, n, seed)
    q = 100.0 * np.array([(1 - level) / 2, (1 + level) / 2])
    lo, hi = np.percentile(d, q)
    return DropInterval(drop, float(lo), float(hi), level, resamples, int(d.size), n, seed)
