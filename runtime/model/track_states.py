"""Per-track GRU states and one head step per frame, as EventAD's ``forward`` keeps them.

Published code: models/EventAD.py:178-333 (golden fixture README item 9). Per frame the head
runs once over the frame's scored objects (`eventad.runtime.model.object_features.FrameObjects`, ids
ascending); a track seen before starts from its carried state, a new one from zeros; the head
returns the *attended* states, which replace the scored tracks' carried states; tracks absent
from the frame (or skipped for a zero feature) keep theirs.

``forward`` starts from empty states on every call, and EventAD's test script
(utils/test.py, ``batch_size = 6``, ``shuffle=False``) calls it on consecutive batches of 6
frames, so its GRU memory resets every 6 frames: `score_frames(..., reset_every=6)` reproduces
that evaluation artifact (`PUBLISHED_TEST_BATCH`); the default is one continuous stream.

Scores: ``prob`` = softmax(logits)[:, 1] (alerts), ``logit`` = the raw ``logits[:, 1]`` (what
the published evaluation thresholds, at 0.5).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.model.object_features import FrameObjects, normalised_boxes

SCORE_MODES = ("prob", "logit")
PUBLISHED_TEST_BATCH = 6  # EventAD config/eventad_config.py:46, utils/test.py

# (feats [N, C], boxes [N, 4] normalised, h_event [L, N, He], h_box [1, N, Hb])
#   -> (prob [N], logits [N, 2], carried h_event [L, N, He], carried h_box [1, N, Hb])
HeadFn = Callable[
    [np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
]


def check_score_mode(mode: str, source: str = "score") -> str:
    """``mode`` if it is one of `SCORE_MODES`, else an InputError."""
    if mode not in SCORE_MODES:
        raise InputError(source, "", field="score", expected=" | ".join(SCORE_MODES), got=mode)
    return mode


@dataclass(frozen=True)
class HeadScores:
    """One frame's head outputs for its scored objects (order of `FrameObjects`)."""

    ids: np.ndarray  # int64 [N]
    boxes: np.ndarray  # float64 [N, 4] pixels
    prob: np.ndarray  # float32 [N] softmax(logits)[:, 1]
    logits: np.ndarray  # float32 [N, 2] (normal, anomaly)

    def score(self, mode: str = "prob") -> np.ndarray:
        """float32 [N]: ``prob`` or the raw anomaly ``logit`` (logits[:, 1])."""
        check_score_mode(mode)
        return self.prob if mode == "prob" else self.logits[:, 1]

    def __len__(self) -> int:
        return int(self.ids.size)


class TrackStates:
    """Carried GRU states per track id: ``h_event [L, 1, He]``, ``h_box [1, 1, Hb]`` each."""

    def __init__(self, event_layers: int, event_hidden: int, box_hidden: int) -> None:
        self.zero_event = np.zeros((event_layers, 1, event_hidden), np.float32)
        self.zero_box = np.zeros((1, 1, box_hidden), np.float32)
        self.states: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def from_config(cls, cfg) -> TrackStates:
        """Sizes from a ModelConfig's ``anomaly`` section."""
        a = cfg.anomaly
        return cls(a.event_layers, a.event_hidden, a.box_hidden)

    def reset(self) -> None:
        """Forget every track (a new ``forward`` call in the published code)."""
        self.states.clear()

    def __contains__(self, track_id: int) -> bool:
        return int(track_id) in self.states

    def __len__(self) -> int:
        return len(self.states)

    def gather(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States of ``ids`` (zeros for new tracks): ``[L, N, He]``, ``[1, N, Hb]``."""
        st = [self.states.get(int(k), (self.zero_event, self.zero_box)) for k in ids]
        return (
            np.concatenate([s[0] for s in st], axis=1),
            np.concatenate([s[1] for s in st], axis=1),
        )

    def commit(self, ids: np.ndarray, h_event: np.ndarray, h_box: np.ndarray) -> None:
        """Replace the carried states of ``ids`` by columns of ``h_event``, ``h_box``."""
        for j, k in enumerate(np.asarray(ids).tolist()):
            self.states[int(k)] = (
                np.array(h_event[:, j : j + 1], np.float32),
                np.array(h_box[:, j : j + 1], np.float32),
            )

    def step(
        self, head: HeadFn, objs: FrameObjects, width: int, height: int, *, commit: bool = True
    ) -> HeadScores:
        """One head call over the frame's scored objects; with ``commit`` the attended states
        become the tracks' carried states (without: a peek, states untouched)."""
        n = len(objs)
        if n == 0:
            z = np.zeros(0, np.float32)
            return HeadScores(objs.ids, objs.boxes, z, np.zeros((0, 2), np.float32))
        he, hb = self.gather(objs.ids)
        prob, logits, he2, hb2 = head(
            np.ascontiguousarray(objs.feats, np.float32),
            normalised_boxes(objs.boxes, width, height),
            he,
            hb,
        )
        if commit:
            self.commit(objs.ids, he2, hb2)
        return HeadScores(
            objs.ids, objs.boxes, np.asarray(prob, np.float32), np.asarray(logits, np.float32)
        )


def score_rows(scores: HeadScores, t_us: int, frame: int, score: str = "prob") -> list[dict]:
    """JSONL rows of one frame's `HeadScores`: t_us, frame, track_id, box, score, prob, logits."""
    value = scores.score(score)
    return [
        {
            "t_us": int(t_us),
            "frame": int(frame),
            "track_id": int(k),
            "box": [round(float(v), 3) for v in scores.boxes[j]],
            "score": float(value[j]),
            "prob": float(scores.prob[j]),
            "logits": [float(v) for v in scores.logits[j]],
        }
        for j, k in enumerate(scores.ids.tolist())
    ]


def score_frames(
    head: HeadFn,
    frames: Iterable[FrameObjects],
    states: TrackStates,
    width: int,
    height: int,
    *,
    reset_every: int | None = None,
) -> list[HeadScores]:
    """`TrackStates.step` over consecutive frames. ``reset_every = k`` forgets every track
    before frames 0, k, 2k, ... (``PUBLISHED_TEST_BATCH`` = the published test script)."""
    if reset_every is not None and (not isinstance(reset_every, int) or reset_every < 1):
        raise InputError("reset_every", "", expected="None or an integer >= 1", got=reset_every)
    out = []
    for i, objs in enumerate(frames):
        if reset_every is not None and i % reset_every == 0:
            states.reset()
        out.append(states.step(head, objs, width, height))
    return out
