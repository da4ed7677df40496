"""The one event array every reader yields and every consumer takes.

``EVENT_DTYPE``: structured numpy dtype with fields
  x (uint16, pixels), y (uint16, pixels), t (int64, microseconds), p (int8, -1 or +1).
Arrays are sorted by t (non-decreasing). Ties keep file order; "older" means lower index.

Time order is checked in one place, `check_time_order` (every reader, `validate_events`, the
rate statistics, the writers and the graph builders call it); `sort_by_time` is what
``--sort-events`` does (a stable sort by t, so ties keep file order).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eventad.runtime.core.errors import InputError

EVENT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "i1")])
SORT_HINT = "pass --sort-events to sort them"
# the same advice for a command without --sort-events (train, quantize): sort a copy first
CONVERT_HINT = (
    "this command does not sort: write a sorted copy with eventad convert IN OUT --sort-events"
)


@dataclass(frozen=True)
class BackwardStep:
    """The first event of a stream whose timestamp is earlier than the one before it."""

    index: int  # the event's index in the stream (global, counted from the first event)
    t_previous_us: int  # t[index - 1]
    t_us: int  # t[index] < t_previous_us

    def to_dict(self) -> dict[str, int]:
        return {"index": self.index, "t_previous_us": self.t_previous_us, "t_us": self.t_us}


def first_backward_step(
    t: np.ndarray, *, first_index: int = 0, t_previous: int | None = None
) -> BackwardStep | None:
    """The first i with t[i] < t[i - 1], or None when ``t`` is non-decreasing.

    ``t``: 1-D integer timestamps, the slice of a stream that starts at event ``first_index``;
    ``t_previous``: the last timestamp of the slice before it (None at the stream's start).
    """
    t = np.asarray(t)
    if t.size == 0:
        return None
    if t_previous is not None and int(t[0]) < int(t_previous):
        return BackwardStep(first_index, int(t_previous), int(t[0]))
    bad = np.flatnonzero(t[1:] < t[:-1])  # compares, no subtraction: no unsigned wrap-around
    if bad.size == 0:
        return None
    i = int(bad[0]) + 1
    return BackwardStep(first_index + i, int(t[i - 1]), int(t[i]))


def time_order_error(
    source: str | Path, step: BackwardStep, *, hint: str | None = SORT_HINT
) -> InputError:
    """The InputError of a stream that goes back in time at ``step`` (field ``t``)."""
    i = step.index
    return InputError(
        source,
        f"timestamps go backwards at index {i} "
        f"(t[{i - 1}] = {step.t_previous_us} us > t[{i}] = {step.t_us} us)",
        field="t",
        expected="non-decreasing times",
        hint=hint,
    )


def check_time_order(
    t: np.ndarray,
    source: str | Path,
    *,
    first_index: int = 0,
    t_previous: int | None = None,
    hint: str | None = SORT_HINT,
) -> None:
    """Raise `time_order_error` at the first backward step of ``t`` (see `first_backward_step`).

    ``hint`` ends the message (default: how to sort with ``--sort-events``; None for streams
    that the user cannot sort, such as the runtime's own micro-batches)."""
    step = first_backward_step(t, first_index=first_index, t_previous=t_previous)
    if step is not None:
        raise time_order_error(source, step, hint=hint)


def sort_by_time(events: np.ndarray) -> np.ndarray:
    """``events`` sorted stably by t (ties keep their order); the array itself when sorted."""
    if first_backward_step(events["t"]) is None:
        return events
    return events[np.argsort(events["t"], kind="stable")]


def make_events(x, y, t, p) -> np.ndarray:
    """Pack columns into an EVENT_DTYPE array (no validation; use `validate_events`)."""
    x = np.asarray(x)
    out = np.empty(x.shape[0], dtype=EVENT_DTYPE)
    out["x"] = x
    out["y"] = y
    out["t"] = t
    out["p"] = p
    return out


def polarity_to_signed(p: np.ndarray) -> np.ndarray:
    """Map polarity {0,1} or bool or {-1,+1} to int8 {-1,+1}."""
    p = np.asarray(p)
    if p.dtype == bool:
        return np.where(p, 1, -1).astype(np.int8)
    return np.where(p > 0, 1, -1).astype(np.int8)


def validate_events(
    events: np.ndarray,
    width: int,
    height: int,
    source: str | Path = "<events>",
    *,
    t_previous: int | None = None,
) -> np.ndarray:
    """Check dtype, sensor bounds, polarity and time order; return the array unchanged.

    Raises InputError naming ``source``, the field, the first offending index and value.
    ``t_previous`` is the last timestamp of the previous slice of the same stream (streaming).
    """
    if not isinstance(events, np.ndarray) or events.dtype != EVENT_DTYPE:
        got = getattr(events, "dtype", type(events).__name__)
        raise InputError(source, "", field="events", expected=f"dtype {EVENT_DTYPE}", got=got)
    if events.size == 0:
        return events
    for name, limit in (("x", width), ("y", height)):
        bad = np.flatnonzero(events[name] >= limit)
        if bad.size:
            i = int(bad[0])
            raise InputError(
                source,
                f"event {i} outside the {width}x{height} sensor",
                field=name,
                expected=f"0 <= {name} < {limit}",
                got=int(events[name][i]),
            )
    bad = np.flatnonzero((events["p"] != 1) & (events["p"] != -1))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            source, f"event {i}", field="p", expected="-1 or +1", got=int(events["p"][i])
        )
    check_time_order(events["t"], source, t_previous=t_previous)
    return events
