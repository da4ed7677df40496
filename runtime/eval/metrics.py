"""The paper's evaluation metrics, numpy only (no torch, no scikit-learn).

Table keys: object-level AUC and AP, AUC-Frame (ROL or DoTA style), mTTA (s), mResponse (s) and
FPS. Every metric is computed on the scores exactly as given: nothing is rescaled, shifted or
clipped; the one transform is DoTA's per-video min-max normalisation, an explicit option of
`auc_frame_dota`. Times are integer microseconds of stream time (the project's clock, as in
``clip.json``); results are in seconds. Full definitions and how they differ from published
scripts: docs/metrics.md.

Sections: binary ranking metrics (`roc_auc`, `average_precision`), the per-clip record
(`ClipScores`), object / frame pooling, mTTA (fixed threshold and threshold sweep), mResponse,
throughput, and `evaluate_clips`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np

from eventad.runtime.core.errors import InputError

US_PER_S = 1_000_000
DOTA_EPS = 1e-6  # DoTA's min-max normalisation: (s - min) / (max - min + 1e-6)
MRESPONSE_THRESHOLDS: tuple[float, ...] = tuple(k / 10 for k in range(1, 10))  # 0.1 .. 0.9

EmptyFrames = Literal["skip", "zero"]
Normalise = Literal["minmax", "none"]
Undetected = Literal["penalise", "exclude"]
Early = Literal["ignore", "clamp"]
Occurrence = Literal["anomaly_start", "accident"]
FrameStyle = Literal["rol", "dota"]


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------


def _check_choice(source: str, name: str, value: object, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise InputError(
            source, "", field=name, expected=" or ".join(map(repr, allowed)), got=repr(value)
        )


def _as_labels(labels: object, source: str, name: str = "labels") -> np.ndarray:
    """1-D int64 copy of 0/1 (or bool) labels; the input is never written."""
    arr = np.asarray(labels)
    if arr.ndim != 1:
        raise InputError(
            source, "", field=name, expected="a 1-D sequence", got=f"shape {arr.shape}"
        )
    if arr.size and arr.dtype.kind not in "biuf":
        raise InputError(source, "", field=name, expected="0/1 or bool labels", got=arr.dtype)
    if arr.dtype.kind == "f":
        bad = np.flatnonzero(~np.isin(arr, (0.0, 1.0)))
        if bad.size:
            i = int(bad[0])
            raise InputError(source, f"label {i}", field=name, expected="0 or 1", got=arr[i].item())
    out = arr.astype(np.int64)
    bad = np.flatnonzero((out != 0) & (out != 1))
    if bad.size:
        i = int(bad[0])
        raise InputError(source, f"label {i}", field=name, expected="0 or 1", got=arr[i].item())
    return out


def _as_scores(scores: object, source: str, name: str = "scores") -> np.ndarray:
    """1-D float64 view/copy of finite scores; the input is never written."""
    arr = np.asarray(scores)
    if arr.ndim != 1:
        raise InputError(
            source, "", field=name, expected="a 1-D sequence", got=f"shape {arr.shape}"
        )
    if arr.size and arr.dtype.kind not in "biuf":
        raise InputError(source, "", field=name, expected="real numbers", got=arr.dtype)
    out = arr.astype(np.float64, copy=False)
    bad = np.flatnonzero(~np.isfinite(out))
    if bad.size:
        i = int(bad[0])
        what = "NaN" if math.isnan(out[i]) else "infinite"
        raise InputError(
            source,
            f"{what} score at index {i}",
            field=name,
            expected="finite scores",
            got=out[i].item(),
        )
    return out


def _check_binary(labels: object, scores: object, source: str) -> tuple[np.ndarray, np.ndarray]:
    y = _as_labels(labels, source)
    s = _as_scores(scores, source)
    if y.shape != s.shape:
        raise InputError(
            source,
            "labels and scores differ in length",
            field="scores",
            expected=f"{y.size} scores (one per label)",
            got=s.size,
        )
    if y.size == 0:
        raise InputError(source, "no samples", field="labels", expected="at least 2 samples", got=0)
    n_pos = int(y.sum())
    if n_pos == 0 or n_pos == y.size:
        present = 1 if n_pos else 0
        raise InputError(
            source,
            f"only one class present (all {y.size} labels are {present})",
            field="labels",
            expected="both 0 and 1",
        )
    return y, s


def _tie_groups(y: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative (true positives, false positives) at each distinct score, highest first.

    Shapes: y, s (n,) -> tp, fp (g,) int64, g = number of distinct scores. Entry j counts the
    samples with score >= the j-th highest distinct score (ties enter together).
    """
    order = np.argsort(-s, kind="stable")
    s_sorted = s[order]
    ends = np.r_[np.flatnonzero(np.diff(s_sorted) != 0), s.size - 1]
    tp = np.cumsum(y[order])[ends]
    fp = ends + 1 - tp
    return tp, fp


# --------------------------------------------------------------------------------------------
# binary ranking metrics
# --------------------------------------------------------------------------------------------


def roc_auc(labels: object, scores: object, *, source: str = "roc_auc") -> float:
    """Area under the ROC curve, exact and tie-aware (= sklearn ``roc_auc_score``).

    With P positives, N negatives and the ROC curve through the points (FP_j / N, TP_j / P) at
    each distinct score threshold (highest first, from (0, 0)), the trapezoid area is
    ``AUC = sum_j (FP_j - FP_{j-1}) (TP_j + TP_{j-1}) / (2 P N)`` - equal to the Mann-Whitney
    probability P(s+ > s-) + 0.5 P(s+ = s-). The sum is done in integers; only the final
    division rounds. Args: labels (n,) 0/1 or bool; scores (n,) finite reals (any scale).
    Raises InputError: lengths differ, NaN / inf score, labels not 0/1, one class only.
    """
    y, s = _check_binary(labels, scores, source)
    tp, fp = _tie_groups(y, s)
    tp_prev = np.r_[0, tp[:-1]]
    fp_step = np.diff(np.r_[0, fp])
    twice_area = int(np.sum(fp_step * (tp + tp_prev)))
    n_pos = int(tp[-1])
    n_neg = int(fp[-1])
    return twice_area / (2 * n_pos * n_neg)


def average_precision(
    labels: object, scores: object, *, source: str = "average_precision"
) -> float:
    """Average precision, not interpolated (= sklearn ``average_precision_score``).

    ``AP = sum_j (R_j - R_{j-1}) P_j`` over distinct score thresholds (highest first), with
    recall R_j = TP_j / P and precision P_j = TP_j / (TP_j + FP_j); tied scores enter together.
    Nothing is subtracted or interpolated. Args and errors as `roc_auc`.
    """
    y, s = _check_binary(labels, scores, source)
    tp, fp = _tie_groups(y, s)
    tp_step = np.diff(np.r_[0, tp])
    keep = tp_step > 0
    terms = tp_step[keep] * (tp[keep] / (tp[keep] + fp[keep]))
    return math.fsum(terms.tolist()) / int(tp[-1])


def positive_probability(logits: object, *, source: str = "logits") -> np.ndarray:
    """softmax(logits, axis=-1)[..., 1] for two-class logits of shape (..., 2).

    For producers that hand over raw logits: metrics take probabilities, never logits.
    Computed stably as 1 / (1 + exp(l0 - l1)). Returns float64 of shape (...).
    """
    arr = np.asarray(logits, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise InputError(source, "", field="logits", expected="shape (..., 2)", got=arr.shape)
    if not np.all(np.isfinite(arr)):
        raise InputError(source, "", field="logits", expected="finite values", got="NaN or inf")
    diff = arr[..., 0] - arr[..., 1]
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(diff))


# --------------------------------------------------------------------------------------------
# the per-clip record
# --------------------------------------------------------------------------------------------

ObjectScore = tuple[int, float, int]  # (track_id, score = softmax probability, label 0/1)


def _time_us(value: object, source: str, name: str, *, optional: bool = False) -> int | None:
    if value is None and optional:
        return None
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not ok and isinstance(value, (float, np.floating)) and float(value).is_integer():
        ok = True
    if not ok:
        raise InputError(
            source, "", field=name, expected="an integer time in microseconds", got=repr(value)
        )
    return int(value)


def _times_array(value: object, source: str, name: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 1:
        raise InputError(
            source,
            "",
            field=name,
            expected="a 1-D sequence of microseconds",
            got=f"shape {arr.shape}",
        )
    if arr.size and arr.dtype.kind not in "iuf":
        raise InputError(source, "", field=name, expected="integer microseconds", got=arr.dtype)
    out = np.array(arr, dtype=np.int64)  # always a private copy
    if arr.dtype.kind == "f":
        bad = np.flatnonzero(~np.isfinite(arr) | (out != arr))
        if bad.size:
            i = int(bad[0])
            raise InputError(
                source,
                f"{name}[{i}]",
                field=name,
                expected="integer microseconds",
                got=arr[i].item(),
            )
    out.setflags(write=False)
    return out


def _probability(value: object, source: str, name: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise InputError(source, "", field=name, expected="a probability (float)", got=repr(value))
    x = float(value)
    if not (0.0 <= x <= 1.0):  # also rejects NaN
        raise InputError(
            source,
            "",
            field=name,
            expected="a probability in [0, 1] (softmax output, not a logit)",
            got=x,
        )
    return x


@dataclass(frozen=True, eq=False)
class ClipScores:
    """One clip's scores and ground truth; validated on construction (InputError names the clip).

    Fields (times are integer microseconds of stream time):
      clip_id: unique name of the clip.
      frame_times_us: (F,) frame timestamps, strictly increasing (never frame-id constants).
      objects: F entries, one per frame: a sequence of (track_id, score, label) per object in
        that frame; score = softmax probability of "risky" as the model produced it, in [0, 1];
        label 1 if that object is the risky one at that frame. Track ids are unique per frame.
      fps: nominal frame rate (frames per second); gives the frame period 1e6 / fps.
      anomaly_start_us, anomaly_end_us: anomaly window [start, end) or both None (no anomaly).
      accident_us: accident time (t_accident of mTTA); None for a negative clip.
      update_times_us, update_scores: optional (U,) score stream of clip-level risk scores with
        their timestamps, for mResponse: updates between frames count. Both or neither; times
        non-decreasing and <= the clip end. Without them mResponse uses the frame scores.
      latency_us: T_inference, the model's per-update latency added to each response (>= 0).
      end_us: clip end (used to penalise undetected clips); default last frame + one period.
    Input sequences are copied; arrays stored here are read-only.
    """

    clip_id: str
    frame_times_us: np.ndarray
    objects: tuple[tuple[ObjectScore, ...], ...]
    fps: float
    anomaly_start_us: int | None = None
    anomaly_end_us: int | None = None
    accident_us: int | None = None
    update_times_us: np.ndarray | None = None
    update_scores: np.ndarray | None = None
    latency_us: float = 0.0
    end_us: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.clip_id, str) or not self.clip_id:
            raise InputError(
                "ClipScores",
                "",
                field="clip_id",
                expected="a non-empty string",
                got=repr(self.clip_id),
            )
        src = f"clip {self.clip_id!r}"
        times = _times_array(self.frame_times_us, src, "frame_times_us")
        if times.size == 0:
            raise InputError(src, "", field="frame_times_us", expected="at least one frame", got=0)
        bad = np.flatnonzero(np.diff(times) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise InputError(
                src,
                f"frame {i} is not after frame {i - 1}",
                field="frame_times_us",
                expected=f"> {int(times[i - 1])} (strictly increasing)",
                got=int(times[i]),
            )
        set_ = object.__setattr__
        set_(self, "frame_times_us", times)
        set_(self, "objects", self._checked_objects(src, times.size))
        fps = self.fps
        if (
            isinstance(fps, (bool, np.bool_))
            or not isinstance(fps, (int, float, np.number))
            or not math.isfinite(float(fps))
            or float(fps) <= 0
        ):
            raise InputError(src, "", field="fps", expected="a finite number > 0", got=repr(fps))
        set_(self, "fps", float(fps))
        start = _time_us(self.anomaly_start_us, src, "anomaly_start_us", optional=True)
        end = _time_us(self.anomaly_end_us, src, "anomaly_end_us", optional=True)
        if (start is None) != (end is None):
            raise InputError(
                src,
                "give both ends of the anomaly window or neither",
                field="anomaly_end_us" if end is None else "anomaly_start_us",
                expected="an integer time in microseconds",
                got=None,
            )
        if start is not None and end is not None and end <= start:
            raise InputError(
                src,
                "empty anomaly window [start, end)",
                field="anomaly_end_us",
                expected=f"> anomaly_start_us = {start}",
                got=end,
            )
        set_(self, "anomaly_start_us", start)
        set_(self, "anomaly_end_us", end)
        set_(self, "accident_us", _time_us(self.accident_us, src, "accident_us", optional=True))
        lat = self.latency_us
        if (
            isinstance(lat, (bool, np.bool_))
            or not isinstance(lat, (int, float, np.number))
            or not math.isfinite(float(lat))
            or float(lat) < 0
        ):
            raise InputError(
                src, "", field="latency_us", expected="a finite number >= 0", got=repr(lat)
            )
        set_(self, "latency_us", float(lat))
        clip_end = _time_us(self.end_us, src, "end_us", optional=True)
        if clip_end is None:
            clip_end = int(times[-1]) + round(US_PER_S / self.fps)
        elif clip_end < int(times[-1]):
            raise InputError(
                src,
                "clip ends before its last frame",
                field="end_us",
                expected=f">= {int(times[-1])}",
                got=clip_end,
            )
        set_(self, "end_us", clip_end)
        self._check_updates(src, clip_end)

    def _checked_objects(self, src: str, n_frames: int) -> tuple[tuple[ObjectScore, ...], ...]:
        objs = self.objects
        if isinstance(objs, (str, bytes)) or not isinstance(objs, Sequence):
            raise InputError(
                src, "", field="objects", expected="one sequence per frame", got=type(objs).__name__
            )
        if len(objs) != n_frames:
            raise InputError(
                src,
                "one entry per frame",
                field="objects",
                expected=f"{n_frames} frames (as frame_times_us)",
                got=len(objs),
            )
        frames = []
        for f, frame in enumerate(objs):
            if isinstance(frame, (str, bytes)) or not isinstance(frame, Sequence):
                raise InputError(
                    src,
                    "",
                    field=f"objects[{f}]",
                    expected="a sequence of (track_id, score, label)",
                    got=type(frame).__name__,
                )
            seen: set[int] = set()
            row = []
            for k, obj in enumerate(frame):
                name = f"objects[{f}][{k}]"
                if isinstance(obj, (str, bytes)) or not isinstance(obj, Sequence) or len(obj) != 3:
                    raise InputError(
                        src, "", field=name, expected="(track_id, score, label)", got=repr(obj)
                    )
                tid, score, label = obj
                if isinstance(tid, (bool, np.bool_)) or not isinstance(tid, (int, np.integer)):
                    raise InputError(
                        src, "", field=f"{name}.track_id", expected="an integer", got=repr(tid)
                    )
                if int(tid) in seen:
                    raise InputError(
                        src,
                        f"track {int(tid)} appears twice in frame {f}",
                        field=f"{name}.track_id",
                        expected="unique ids per frame",
                    )
                seen.add(int(tid))
                is_int = isinstance(label, (bool, np.bool_, int, np.integer))
                if not is_int or int(label) not in (0, 1):
                    raise InputError(
                        src, "", field=f"{name}.label", expected="0 or 1", got=repr(label)
                    )
                row.append((int(tid), _probability(score, src, f"{name}.score"), int(label)))
            frames.append(tuple(row))
        return tuple(frames)

    def _check_updates(self, src: str, clip_end: int) -> None:
        times, scores = self.update_times_us, self.update_scores
        if times is None and scores is None:
            return
        if times is None or scores is None:
            raise InputError(
                src,
                "give update_times_us and update_scores together",
                field="update_scores" if scores is None else "update_times_us",
                expected="a 1-D sequence",
                got=None,
            )
        t = _times_array(times, src, "update_times_us")
        s = np.array(_as_scores(scores, src, "update_scores"), dtype=np.float64)
        if t.shape != s.shape:
            raise InputError(
                src,
                "one score per update time",
                field="update_scores",
                expected=f"{t.size} scores",
                got=s.size,
            )
        bad = np.flatnonzero((s < 0) | (s > 1))
        if bad.size:
            i = int(bad[0])
            raise InputError(
                src,
                "",
                field=f"update_scores[{i}]",
                expected="a probability in [0, 1] (softmax output, not a logit)",
                got=float(s[i]),
            )
        bad = np.flatnonzero(np.diff(t) < 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise InputError(
                src,
                f"update {i} goes back in time",
                field="update_times_us",
                expected=f">= {int(t[i - 1])}",
                got=int(t[i]),
            )
        if t.size and int(t[-1]) > clip_end:
            raise InputError(
                src,
                "update after the clip end",
                field="update_times_us",
                expected=f"<= end_us = {clip_end}",
                got=int(t[-1]),
            )
        s.setflags(write=False)
        object.__setattr__(self, "update_times_us", t)
        object.__setattr__(self, "update_scores", s)

    # derived views (read-only arrays, computed once) ------------------------------------------

    @cached_property
    def _flat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        counts = [len(fr) for fr in self.objects]
        frame_index = np.repeat(np.arange(len(counts)), counts)
        scores = np.array([o[1] for fr in self.objects for o in fr], dtype=np.float64)
        labels = np.array([o[2] for fr in self.objects for o in fr], dtype=np.int64)
        for a in (frame_index, scores, labels):
            a.setflags(write=False)
        return frame_index, scores, labels

    @property
    def object_frames(self) -> np.ndarray:
        """(n_objects,) frame index of every object, in frame order."""
        return self._flat[0]

    @property
    def object_scores(self) -> np.ndarray:
        """(n_objects,) every object's score, as given."""
        return self._flat[1]

    @property
    def object_labels(self) -> np.ndarray:
        """(n_objects,) every object's label (0/1)."""
        return self._flat[2]

    @cached_property
    def frame_scores(self) -> np.ndarray:
        """(F,) max object score per frame; NaN for a frame with no object."""
        out = np.full(len(self.objects), np.nan)
        for f, fr in enumerate(self.objects):
            if fr:
                out[f] = max(o[1] for o in fr)
        out.setflags(write=False)
        return out

    @cached_property
    def frame_risky(self) -> np.ndarray:
        """(F,) 1 if any object of the frame has label 1 (ROL frame label)."""
        out = np.array([int(any(o[2] for o in fr)) for fr in self.objects], dtype=np.int64)
        out.setflags(write=False)
        return out

    @cached_property
    def frame_in_window(self) -> np.ndarray:
        """(F,) 1 if anomaly_start_us <= t < anomaly_end_us (DoTA frame label); 0 without one."""
        t = self.frame_times_us
        if self.anomaly_start_us is None:
            out = np.zeros(t.size, dtype=np.int64)
        else:
            out = ((t >= self.anomaly_start_us) & (t < self.anomaly_end_us)).astype(np.int64)
        out.setflags(write=False)
        return out

    @property
    def has_objects(self) -> np.ndarray:
        """(F,) True where the frame has at least one object."""
        return ~np.isnan(self.frame_scores)

    def score_stream(self) -> tuple[np.ndarray, np.ndarray]:
        """(times_us, scores) used by mResponse: the update stream if given, else frame scores
        at the frame times (frames without objects give no update)."""
        if self.update_times_us is not None:
            return self.update_times_us, self.update_scores
        keep = self.has_objects
        return self.frame_times_us[keep], self.frame_scores[keep]


def frame_times_us(n_frames: int, fps: float, start_us: int = 0) -> np.ndarray:
    """Timestamps of frames 0..n-1 at a fixed rate: start_us + round(i * 1e6 / fps), int64.

    Use the same formula (`frame_time_us`) for a window given in frame indices, so that
    DoTA's [anomaly_start, anomaly_end) frame window maps to the same frames.
    """
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 0:
        raise InputError(
            "frame_times_us", "", field="n_frames", expected="an integer >= 0", got=repr(n_frames)
        )
    if not (isinstance(fps, (int, float, np.number)) and math.isfinite(fps) and fps > 0):
        raise InputError(
            "frame_times_us", "", field="fps", expected="a finite number > 0", got=repr(fps)
        )
    return np.array([frame_time_us(i, fps, start_us) for i in range(int(n_frames))], dtype=np.int64)


def frame_time_us(index: int, fps: float, start_us: int = 0) -> int:
    """start_us + round(index * 1e6 / fps): the time of frame `index` at a fixed rate."""
    return int(start_us) + round(int(index) * US_PER_S / float(fps))


def _checked_clips(clips: Iterable[ClipScores], source: str) -> tuple[ClipScores, ...]:
    out = tuple(clips)
    if not out:
        raise InputError(
            source, "no clips", field="clips", expected="at least one ClipScores", got=0
        )
    seen: set[str] = set()
    for i, c in enumerate(out):
        if not isinstance(c, ClipScores):
            raise InputError(
                source, "", field=f"clips[{i}]", expected="a ClipScores", got=type(c).__name__
            )
        if c.clip_id in seen:
            raise InputError(
                source,
                "duplicate clip id",
                field=f"clips[{i}].clip_id",
                expected="unique ids",
                got=c.clip_id,
            )
        seen.add(c.clip_id)
    return out


# --------------------------------------------------------------------------------------------
# object level and frame level
# --------------------------------------------------------------------------------------------


def pooled_objects(clips: Iterable[ClipScores]) -> tuple[np.ndarray, np.ndarray]:
    """(labels, scores) of every object in every frame of every clip, clip order then frame."""
    cs = _checked_clips(clips, "object metrics")
    labels = np.concatenate([c.object_labels for c in cs])
    scores = np.concatenate([c.object_scores for c in cs])
    return labels, scores


def object_auc(clips: Iterable[ClipScores]) -> float:
    """Object-level AUC (AM-Net / ROL): `roc_auc` over every object in every frame."""
    return roc_auc(*pooled_objects(clips), source="object AUC")


def object_ap(clips: Iterable[ClipScores]) -> float:
    """Object-level AP (AM-Net / ROL): `average_precision` over every object in every frame."""
    return average_precision(*pooled_objects(clips), source="object AP")


def _frame_samples(
    c: ClipScores, empty_frames: EmptyFrames, labels: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    if empty_frames == "skip":
        keep = c.has_objects
        return labels[keep], c.frame_scores[keep]
    return labels, np.where(c.has_objects, c.frame_scores, 0.0)


def frames_rol(
    clips: Iterable[ClipScores], empty_frames: EmptyFrames = "skip"
) -> tuple[np.ndarray, np.ndarray]:
    """(labels, scores) per frame, ROL style: score = max object score of the frame, label = 1
    if any object in it is risky. Frames with no object: "skip" (AM-Net) or "zero" (score 0,
    label 0)."""
    _check_choice("AUC-Frame", "empty_frames", empty_frames, ("skip", "zero"))
    cs = _checked_clips(clips, "AUC-Frame")
    pairs = [_frame_samples(c, empty_frames, c.frame_risky) for c in cs]
    return np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])


def frames_dota(
    clips: Iterable[ClipScores], normalise: Normalise = "minmax", empty_frames: EmptyFrames = "skip"
) -> tuple[np.ndarray, np.ndarray]:
    """(labels, scores) per frame, DoTA style: label = 1 for frame times in the anomaly window
    [anomaly_start_us, anomaly_end_us); score = max object score of the frame (frames with no
    object: "skip", or "zero" = score 0 with the window label). normalise="minmax" maps each
    clip's frame scores s to (s - min) / (max - min + 1e-6) over that clip's pooled frames
    (DoTA's code); "none" pools them as given (DoTA's STAUC variant)."""
    _check_choice("AUC-Frame", "empty_frames", empty_frames, ("skip", "zero"))
    _check_choice("AUC-Frame", "normalise", normalise, ("minmax", "none"))
    cs = _checked_clips(clips, "AUC-Frame")
    ys, ss = [], []
    for c in cs:
        y, s = _frame_samples(c, empty_frames, c.frame_in_window)
        if normalise == "minmax" and s.size:
            s = (s - s.min()) / (s.max() - s.min() + DOTA_EPS)
        ys.append(y)
        ss.append(s)
    return np.concatenate(ys), np.concatenate(ss)


def auc_frame_rol(clips: Iterable[ClipScores], empty_frames: EmptyFrames = "skip") -> float:
    """AUC-Frame, ROL / AM-Net style: `roc_auc` on `frames_rol`."""
    return roc_auc(*frames_rol(clips, empty_frames), source="AUC-Frame (ROL)")


def auc_frame_dota(
    clips: Iterable[ClipScores], normalise: Normalise = "minmax", empty_frames: EmptyFrames = "skip"
) -> float:
    """AUC-Frame, DoTA style: `roc_auc` on `frames_dota`."""
    return roc_auc(*frames_dota(clips, normalise, empty_frames), source="AUC-Frame (DoTA)")


# --------------------------------------------------------------------------------------------
# mTTA
# --------------------------------------------------------------------------------------------


def _positive(cs: Sequence[ClipScores], source: str) -> list[ClipScores]:
    pos = [c for c in cs if c.accident_us is not None]
    if not pos:
        raise InputError(
            source,
            "no positive clip",
            field="accident_us",
            expected="at least one clip with an accident time",
            got="none",
        )
    return pos


@dataclass(frozen=True)
class MTTAResult:
    """mTTA at one threshold. tta_s: per positive clip (clip order), None if never detected."""

    threshold: float
    mtta_s: float | None  # mean over detected positive clips; None if none detected
    n_positive: int
    n_detected: int  # clips with a frame score >= threshold anywhere in the clip
    n_detected_before: int  # ... of which the first alarm is strictly before the accident
    clip_ids: tuple[str, ...]
    tta_s: tuple[float | None, ...]

    def as_dict(self) -> dict[str, Any]:
        return {
            "threshold": self.threshold,
            "mtta_s": self.mtta_s,
            "n_positive": self.n_positive,
            "n_detected": self.n_detected,
            "n_detected_before": self.n_detected_before,
            "tta_s": dict(zip(self.clip_ids, self.tta_s, strict=True)),
        }


def mtta(clips: Iterable[ClipScores], threshold: float = 0.5) -> MTTAResult:
    """mTTA at a fixed threshold (DRIVE's mTTA@0.5), in true seconds.

    For each positive clip (accident_us set): t_first = time of the first frame whose frame
    score (max object score) is >= threshold; TTA = max(t_accident - t_first, 0) / 1e6 s.
    mTTA = mean TTA over the positive clips with such a frame; frames without objects never
    alarm. Negative clips are ignored.
    """
    thr = _threshold(threshold, "mTTA")
    pos = _positive(_checked_clips(clips, "mTTA"), "mTTA")
    ttas: list[float | None] = []
    n_before = 0
    for c in pos:
        hit = np.flatnonzero(c.has_objects & (np.nan_to_num(c.frame_scores, nan=-1.0) >= thr))
        if hit.size == 0:
            ttas.append(None)
            continue
        lead_us = c.accident_us - int(c.frame_times_us[hit[0]])
        n_before += lead_us > 0
        ttas.append(max(lead_us, 0) / US_PER_S)
    found = [t for t in ttas if t is not None]
    return MTTAResult(
        thr,
        math.fsum(found) / len(found) if found else None,
        len(pos),
        len(found),
        n_before,
        tuple(c.clip_id for c in pos),
        tuple(ttas),
    )


def _threshold(value: object, source: str, name: str = "threshold") -> float:
    if (
        isinstance(value, (bool, np.bool_))
        or not isinstance(value, (int, float, np.number))
        or not (0.0 <= float(value) <= 1.0)
    ):
        raise InputError(source, "", field=name, expected="a number in [0, 1]", got=repr(value))
    return float(value)


@dataclass(frozen=True)
class MTTASweepResult:
    """mTTA over a threshold sweep (DSA / UString protocol, in true seconds).

    Per threshold k: recall[k] = detected positive clips / positive clips, precision[k] =
    detected positive clips / clips with any alarm, mean_tta_s[k] = mean over detected positive
    clips of (t_accident - t_first_tp) / 1e6 (NaN if none). Then per distinct recall r > 0:
    tta_by_recall_s = max of mean_tta_s over the thresholds with recall r; mtta_s = mean of
    those; tta_at_recall_s = tta_by_recall_s at the distinct recall nearest recall_target
    (ties: the lower recall), recall_used says which.
    """

    thresholds: np.ndarray
    recall: np.ndarray
    precision: np.ndarray
    mean_tta_s: np.ndarray
    recalls: np.ndarray  # distinct recall values > 0, ascending
    tta_by_recall_s: np.ndarray
    mtta_s: float | None
    recall_target: float
    recall_used: float | None
    tta_at_recall_s: float | None
    n_positive: int

    def as_dict(self, *, curves: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "mtta_s": self.mtta_s,
            "recall_target": self.recall_target,
            "recall_used": self.recall_used,
            "tta_at_recall_s": self.tta_at_recall_s,
            "n_positive": self.n_positive,
            "n_thresholds": int(self.thresholds.size),
            "recalls": self.recalls.tolist(),
            "tta_by_recall_s": self.tta_by_recall_s.tolist(),
        }
        if curves:
            out |= {
                "thresholds": self.thresholds.tolist(),
                "recall": self.recall.tolist(),
                "precision": self.precision.tolist(),
                "mean_tta_s": [None if math.isnan(v) else v for v in self.mean_tta_s],
            }
        return out


def sweep_thresholds(min_score: float, step: float = 0.001) -> np.ndarray:
    """max(min_score, 0) + k * step for k = 0, 1, ... while the value is < 1 (DSA's range)."""
    start = max(float(min_score), 0.0)
    k = np.arange(max(math.ceil((1.0 - start) / step) + 1, 0))
    th = start + k * step
    return th[th < 1.0]


def mtta_sweep(
    clips: Iterable[ClipScores], *, step: float = 0.001, recall_target: float = 0.8
) -> MTTASweepResult:
    """mTTA over thresholds from the minimum score to 1 (DSA / UString), in true seconds.

    Counted frames: a positive clip's frames strictly before t_accident, a negative clip's
    frames, each with at least one object; frame score = max object score. Thresholds:
    `sweep_thresholds(min counted score, step)`. A positive clip is detected at threshold th if
    a counted frame has score >= th; its TTA is (t_accident - time of the first such frame) / 1e6
    seconds (true seconds: not scaled by a clip length). A negative clip only adds to the
    alarms of precision. See `MTTASweepResult` for the recall de-duplication.
    """
    src = "mTTA sweep"
    if not (isinstance(step, (int, float)) and 0 < step < 1):
        raise InputError(src, "", field="step", expected="a number in (0, 1)", got=repr(step))
    target = _threshold(recall_target, src, "recall_target")
    cs = _checked_clips(clips, src)
    pos = _positive(cs, src)
    streams = []  # (is_positive, counted frame times, counted scores)
    for c in cs:
        keep = c.has_objects.copy()
        if c.accident_us is not None:
            keep &= c.frame_times_us < c.accident_us
        streams.append(
            (c.accident_us is not None, c.frame_times_us[keep], c.frame_scores[keep], c.accident_us)
        )
    counted = [s for _, _, s, _ in streams if s.size]
    if not counted:
        raise InputError(
            src,
            "no scored frame (before the accident) in any clip",
            field="objects",
            expected="frames with objects",
            got=0,
        )
    th = sweep_thresholds(min(float(s.min()) for s in counted), step)
    n_th = th.size
    detected = np.zeros(n_th, dtype=np.int64)
    alarmed = np.zeros(n_th, dtype=np.int64)
    tta_sum = np.zeros(n_th)
    for is_pos, t, s, t_acc in streams:
        if s.size == 0:
            continue
        run_max = np.maximum.accumulate(s)
        first = np.searchsorted(run_max, th, side="left")  # first frame with score >= th
        hit = first < s.size
        alarmed += hit
        if is_pos:
            detected += hit
            tta_sum[hit] += (t_acc - t[first[hit]]) / US_PER_S
    recall = detected / len(pos)
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(alarmed > 0, detected / np.maximum(alarmed, 1), 0.0)
        mean_tta = np.where(detected > 0, tta_sum / np.maximum(detected, 1), np.nan)
    recalls = np.unique(recall[recall > 0])
    by_recall = np.array([float(np.max(mean_tta[recall == r])) for r in recalls])
    if recalls.size:
        mtta_s: float | None = float(np.mean(by_recall))
        j = int(np.argmin(np.abs(recalls - target)))
        used: float | None = float(recalls[j])
        at: float | None = float(by_recall[j])
    else:
        mtta_s = used = at = None
    for a in (th, recall, precision, mean_tta, recalls, by_recall):
        a.setflags(write=False)
    return MTTASweepResult(
        th, recall, precision, mean_tta, recalls, by_recall, mtta_s, target, used, at, len(pos)
    )


# --------------------------------------------------------------------------------------------
# mResponse
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MResponseResult:
    """mResponse and its per-threshold parts (all times in seconds).

    response_s[k]: mean response over the clips counted at thresholds[k] (None if none);
    n_detected / n_undetected / n_early per threshold; mresponse_s: mean of the defined
    response_s values (None if none is defined).
    """

    thresholds: tuple[float, ...]
    response_s: tuple[float | None, ...]
    n_detected: tuple[int, ...]
    n_undetected: tuple[int, ...]
    n_early: tuple[int, ...]
    n_clips: int
    undetected: Undetected
    early: Early
    occurrence: Occurrence
    mresponse_s: float | None

    def as_dict(self) -> dict[str, Any]:
        return {
            "mresponse_s": self.mresponse_s,
            "thresholds": list(self.thresholds),
            "response_s": list(self.response_s),
            "n_detected": list(self.n_detected),
            "n_undetected": list(self.n_undetected),
            "n_early": list(self.n_early),
            "n_clips": self.n_clips,
            "undetected": self.undetected,
            "early": self.early,
            "occurrence": self.occurrence,
        }


def mresponse(
    clips: Iterable[ClipScores],
    thresholds: Sequence[float] = MRESPONSE_THRESHOLDS,
    *,
    undetected: Undetected = "penalise",
    early: Early = "ignore",
    occurrence: Occurrence = "anomaly_start",
) -> MResponseResult:
    """mResponse = mean over thresholds th of the mean over clips of
    (T_detection - T_occurrence) + T_inference, in seconds of stream time.

    Clips: those with T_occurrence = anomaly_start_us (occurrence="anomaly_start") or
    accident_us ("accident"); others are ignored. Score stream: `ClipScores.score_stream`
    (update timestamps as given, so updates between frames count; else the frame times).
    T_inference = the clip's latency_us. At threshold th, an alarm is an update with score >= th:
      early="ignore": T_detection = first alarm at t >= T_occurrence (earlier alarms are not a
        response; they are counted in n_early);
      early="clamp": T_detection = first alarm anywhere; T_detection - T_occurrence is clamped
        at 0 (n_early counts the clips whose first alarm is before T_occurrence).
    A clip with no such alarm is undetected: undetected="penalise" uses T_detection = the clip's
    end_us; "exclude" leaves the clip out at that threshold (a threshold with no clip left has
    response None and is left out of the mean).
    """
    src = "mResponse"
    _check_choice(src, "undetected", undetected, ("penalise", "exclude"))
    _check_choice(src, "early", early, ("ignore", "clamp"))
    _check_choice(src, "occurrence", occurrence, ("anomaly_start", "accident"))
    ths = tuple(_threshold(t, src, "thresholds") for t in thresholds)
    if not ths:
        raise InputError(src, "", field="thresholds", expected="at least one threshold", got=0)
    attr = "anomaly_start_us" if occurrence == "anomaly_start" else "accident_us"
    cs = [c for c in _checked_clips(clips, src) if getattr(c, attr) is not None]
    if not cs:
        raise InputError(
            src,
            "no clip with an occurrence time",
            field=attr,
            expected="at least one clip with it set",
            got="none",
        )
    resp, n_det, n_und, n_early = [], [], [], []
    for th in ths:
        values: list[float] = []
        det = und = ear = 0
        for c in cs:
            t_occ = getattr(c, attr)
            times, scores = c.score_stream()
            alarms = times[scores >= th]
            before = alarms[alarms < t_occ]
            ear += before.size > 0
            cand = alarms if early == "clamp" else alarms[alarms >= t_occ]
            if cand.size:
                det += 1
                delay = max(int(cand[0]) - t_occ, 0)
            else:
                und += 1
                if undetected == "exclude":
                    continue
                delay = max(c.end_us - t_occ, 0)
            values.append((delay + c.latency_us) / US_PER_S)
        resp.append(math.fsum(values) / len(values) if values else None)
        n_det.append(det)
        n_und.append(und)
        n_early.append(ear)
    defined = [r for r in resp if r is not None]
    total = math.fsum(defined) / len(defined) if defined else None
    return MResponseResult(
        ths,
        tuple(resp),
        tuple(n_det),
        tuple(n_und),
        tuple(n_early),
        len(cs),
        undetected,
        early,
        occurrence,
        total,
    )


# --------------------------------------------------------------------------------------------
# throughput
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Throughput:
    """Rates of the whole loop: fps = frames / wall seconds (frames, not boxes)."""

    n_frames: int
    wall_s: float
    fps: float
    n_events: int | None = None
    events_per_s: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "fps": self.fps,
            "events_per_s": self.events_per_s,
            "n_frames": self.n_frames,
            "n_events": self.n_events,
            "wall_s": self.wall_s,
        }


def throughput(n_frames: int, wall_s: float, n_events: int | None = None) -> Throughput:
    """FPS of the whole loop (frames processed end to end / wall seconds) and events/s beside.

    wall_s is the wall time of the loop that produced the n_frames outputs (reading, graph,
    model, post-processing), not the model call alone; boxes are never counted as frames.
    """
    src = "throughput"
    counts = (
        {"n_frames": n_frames} if n_events is None else {"n_frames": n_frames, "n_events": n_events}
    )
    for name, v in counts.items():
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise InputError(src, "", field=name, expected="an integer >= 0", got=repr(v))
    if (
        isinstance(wall_s, bool)
        or not isinstance(wall_s, (int, float, np.number))
        or not math.isfinite(float(wall_s))
        or float(wall_s) <= 0
    ):
        raise InputError(
            src, "", field="wall_s", expected="a finite number of seconds > 0", got=repr(wall_s)
        )
    w = float(wall_s)
    ev = None if n_events is None else int(n_events) / w
    return Throughput(
        int(n_frames), w, int(n_frames) / w, None if n_events is None else int(n_events), ev
    )


# --------------------------------------------------------------------------------------------
# the table
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalOptions:
    """Options of `evaluate_clips` (defaults: AM-Net-style AUC-Frame, mTTA@0.5, mResponse over
    0.1..0.9 with undetected clips penalised by the clip end)."""

    frame_style: FrameStyle = "rol"
    empty_frames: EmptyFrames = "skip"
    normalise: Normalise = "minmax"  # DoTA style only
    mtta_threshold: float = 0.5
    sweep: bool = True
    sweep_step: float = 0.001
    recall_target: float = 0.8
    mresponse_thresholds: tuple[float, ...] = field(default=MRESPONSE_THRESHOLDS)
    undetected: Undetected = "penalise"
    early: Early = "ignore"
    occurrence: Occurrence = "anomaly_start"

    def __post_init__(self) -> None:
        src = "EvalOptions"
        _check_choice(src, "frame_style", self.frame_style, ("rol", "dota"))
        _check_choice(src, "empty_frames", self.empty_frames, ("skip", "zero"))
        _check_choice(src, "normalise", self.normalise, ("minmax", "none"))
        _check_choice(src, "undetected", self.undetected, ("penalise", "exclude"))
        _check_choice(src, "early", self.early, ("ignore", "clamp"))
        _check_choice(src, "occurrence", self.occurrence, ("anomaly_start", "accident"))
        _threshold(self.mtta_threshold, src, "mtta_threshold")
        _threshold(self.recall_target, src, "recall_target")
        object.__setattr__(
            self,
            "mresponse_thresholds",
            tuple(_threshold(t, src, "mresponse_thresholds") for t in self.mresponse_thresholds),
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "EvalOptions") -> EvalOptions:
        """Build from a mapping; an unknown key is an InputError naming it."""
        known = set(cls.__dataclass_fields__)
        for key in data:
            if key not in known:
                raise InputError(
                    source, "unknown option", field=str(key), expected=", ".join(sorted(known))
                )
        return cls(**data)


def evaluate_clips(
    clips: Iterable[ClipScores], options: EvalOptions | None = None
) -> dict[str, Any]:
    """The paper's table from per-clip records: auc, ap, auc_frame, mtta_s, mresponse_s + counts.

    auc / ap: object level (`object_auc`, `object_ap`); auc_frame: `auc_frame_rol` or
    `auc_frame_dota` per options.frame_style; mtta_s: `mtta` at options.mtta_threshold;
    mtta_sweep_s / tta_r80_s: `mtta_sweep` (if options.sweep); mresponse_s: `mresponse`.
    Values are plain floats / ints / None (JSON-ready). FPS comes from `throughput`.
    """
    opt = options or EvalOptions()
    cs = _checked_clips(clips, "evaluate_clips")
    labels, scores = pooled_objects(cs)
    if opt.frame_style == "rol":
        auc_frame = auc_frame_rol(cs, opt.empty_frames)
    else:
        auc_frame = auc_frame_dota(cs, opt.normalise, opt.empty_frames)
    fixed = mtta(cs, opt.mtta_threshold)
    resp = mresponse(
        cs,
        opt.mresponse_thresholds,
        undetected=opt.undetected,
        early=opt.early,
        occurrence=opt.occurrence,
    )
    out: dict[str, Any] = {
        "auc": roc_auc(labels, scores, source="object AUC"),
        "ap": average_precision(labels, scores, source="object AP"),
        "auc_frame": auc_frame,
        "auc_frame_style": opt.frame_style,
        "mtta_s": fixed.mtta_s,
        "mtta_threshold": fixed.threshold,
        "mresponse_s": resp.mresponse_s,
        "n_clips": len(cs),
        "n_positive_clips": fixed.n_positive,
        "n_detected_clips": fixed.n_detected,
        "n_frames": int(sum(c.frame_times_us.size for c in cs)),
        "n_frames_with_objects": int(sum(int(c.has_objects.sum()) for c in cs)),
        "n_objects": int(labels.size),
        "n_positive_objects": int(labels.sum()),
        "mresponse": resp.as_dict(),
    }
    if opt.frame_style == "dota":
        out["auc_frame_normalise"] = opt.normalise
    if opt.sweep:
        sw = mtta_sweep(cs, step=opt.sweep_step, recall_target=opt.recall_target)
        out["mtta_sweep_s"] = sw.mtta_s
        out["tta_at_recall_s"] = sw.tta_at_recall_s
        out["tta_recall_target"] = sw.recall_target
        out["tta_recall_used"] = sw.recall_used
    return out
