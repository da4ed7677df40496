"""The one event array every reader yields and every consumer takes.

``EVENT_DTYPE``: structured numpy dtype with fields
  x (uint16, pixels), y (uint16, pixels), t (int64, microseconds), p (int8, -1 or +1).
Arrays are sorted by t (non-decreasing). Ties keep file order; "older" means lower index.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eventad.runtime.core.errors import InputError

EVENT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "i1")])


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
    t = events["t"]
    if t_previous is not None and t[0] < t_previous:
        raise InputError(
            source,
            "timestamps go backwards at the start of a slice",
            field="t",
            expected=f">= {t_previous}",
            got=int(t[0]),
        )
    bad = np.flatnonzero(np.diff(t) < 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(
            source,
            f"timestamps not sorted at event {i}",
            field="t",
            expected=f">= {int(t[i - 1])}",
            got=int(t[i]),
        )
    return events
