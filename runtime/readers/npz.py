"""NumPy structured arrays (``.npy``) and archives (``.npz``) with fields x, y, t, p.

Accepted: any integer dtype for x/y, integer t in microseconds (or float seconds when the field
is floating point), p as bool, {0, 1} or {-1, +1}. An ``.npz`` must hold one structured array
named ``events`` (or exactly one array). Loading never unpickles (``allow_pickle=False``).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from eventad.runtime.errors import InputError
from eventad.runtime.events import EVENT_DTYPE, polarity_to_signed, validate_events

REQUIRED_FIELDS = ("x", "y", "t", "p")


def to_event_array(arr: np.ndarray, source: str | Path) -> np.ndarray:
    """Convert a structured array with fields x, y, t, p to EVENT_DTYPE (copying)."""
    names = arr.dtype.names or ()
    missing = [f for f in REQUIRED_FIELDS if f not in names]
    if missing:
        raise InputError(
            source, "", field=missing[0], expected="a structured array with fields x, y, t, p",
            got=f"fields {list(names)}",
        )
    out = np.empty(arr.shape[0], dtype=EVENT_DTYPE)
    for f in ("x", "y"):
        col = arr[f]
        if not np.issubdtype(col.dtype, np.integer):
            raise InputError(source, "", field=f, expected="integer pixels", got=col.dtype)
        if col.size and (col.min() < 0 or col.max() > np.iinfo(np.uint16).max):
            raise InputError(source, "", field=f, expected="0..65535", got=f"{col.min()}..{col.max()}")
        out[f] = col
    t = arr["t"]
    if np.issubdtype(t.dtype, np.floating):
        out["t"] = np.round(t * 1e6).astype(np.int64)
    elif np.issubdtype(t.dtype, np.integer):
        out["t"] = t
    else:
        raise InputError(source, "", field="t", expected="integer microseconds", got=t.dtype)
    p = arr["p"]
    if p.dtype != bool and not np.issubdtype(p.dtype, np.integer):
        raise InputError(source, "", field="p", expected="bool or integer polarity", got=p.dtype)
    if p.dtype != bool and p.size:
        bad = np.flatnonzero((p != 0) & (p != 1) & (p != -1))
        if bad.size:
            raise InputError(source, f"event {int(bad[0])}", field="p",
                             expected="0/1 or -1/+1", got=int(p[bad[0]]))
    out["p"] = polarity_to_signed(p)
    return out


def read_npz(path: str | Path, width: int, height: int) -> np.ndarray:
    """Read all events of a ``.npy``/``.npz`` file, validated against a width x height sensor."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        loaded = np.load(path, allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(path, f"not a readable .npy/.npz file ({exc})") from None
    if isinstance(loaded, np.lib.npyio.NpzFile):
        with loaded:
            keys = list(loaded.keys())
            if "events" in keys:
                key = "events"
            elif len(keys) == 1:
                key = keys[0]
            else:
                raise InputError(path, "", field="events", expected="an array named 'events'",
                                 got=f"arrays {keys}")
            try:
                arr = loaded[key]
            except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
                raise InputError(path, f"corrupt array ({exc})", field=key) from None
    else:
        arr = loaded
    if arr.ndim != 1:
        raise InputError(path, "", field="events", expected="a 1-D structured array", got=f"shape {arr.shape}")
    return validate_events(to_event_array(arr, path), width, height, path)


def write_npz(path: str | Path, events: np.ndarray) -> None:
    """Write events (EVENT_DTYPE) to ``path`` as ``.npz`` with one array ``events``, atomically."""
    from eventad.runtime.atomic import atomic_path

    if events.dtype != EVENT_DTYPE:
        raise InputError(path, "", field="events", expected=str(EVENT_DTYPE), got=events.dtype)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, events=events)
