"""The common event-source interface: validated, time-ordered slices in bounded memory.

A format module subclasses `EventSource` and implements `_raw_chunks(start_index)`, which yields
EVENT_DTYPE arrays in file order, each of at most ``chunk_events`` events, decoded from a bounded
read. The base class checks every chunk as it passes (sensor bounds, polarity, time order across
chunk boundaries, with the global event index in the error) and re-cuts the stream:

- ``slices(count=N)``: arrays of exactly N events (the last one may be shorter);
- ``slices(duration_us=D)``: the events of one window [t0 + k D, t0 + (k+1) D) per array, where
  t0 is ``t_start_us`` or the first event's time; windows without events are skipped;
- ``slices()``: the reader's own chunks.

Memory: one raw chunk plus the slice being assembled (for a duration slice, all events of that
window), never the whole file.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import (
    EVENT_DTYPE,
    BackwardStep,
    check_time_order,
    first_backward_step,
    sort_by_time,
)

DEFAULT_CHUNK_EVENTS = 1 << 19  # 524288 events = 6.5 MiB decoded
# read_all preallocates the output from the header's count only up to this size, so a header
# that claims more events than the file holds cannot trigger a huge allocation up front
PREALLOCATE_MAX_BYTES = 1 << 30
U2_MAX = int(np.iinfo(np.uint16).max)
I8_MAX = int(np.iinfo(np.int64).max)


class _SizeOptional:
    """Type of `SIZE_OPTIONAL` (one instance)."""

    def __repr__(self) -> str:
        return "SIZE_OPTIONAL"


SIZE_OPTIONAL: Any = _SizeOptional()
"""Pass as both ``width`` and ``height`` of a reader to accept a file that does not store its
sensor size: the source then has ``width = height = None`` (`EventSource.size_known` False) and
x/y are checked only against the uint16 range. `open_events(..., size_optional=True)` does this."""


def resolve_size(
    source: str | Path,
    file_size: tuple[int, int] | None,
    width: int | None,
    height: int | None,
    hint: str = "",
) -> tuple[int, int] | tuple[None, None]:
    """Sensor size: the file's where it has one (arguments must then agree), else the arguments.

    Raises InputError naming ``--width``/``--height`` when neither gives it, unless both
    arguments are `SIZE_OPTIONAL`: then an unstored size is ``(None, None)``.
    """
    optional = width is SIZE_OPTIONAL and height is SIZE_OPTIONAL
    width = None if width is SIZE_OPTIONAL else width
    height = None if height is SIZE_OPTIONAL else height
    if file_size is None and optional:
        return None, None
    if file_size is not None:
        fw, fh = int(file_size[0]), int(file_size[1])
        for flag, given, found in (("--width", width, fw), ("--height", height, fh)):
            if given is not None and int(given) != found:
                raise InputError(
                    source,
                    f"{flag} {given} disagrees with the file",
                    field=flag,
                    expected=str(found),
                    got=given,
                )
        w, h = fw, fh
    else:
        if width is None or height is None:
            flag = "--width" if width is None else "--height"
            raise InputError(
                source,
                "this file does not store the sensor size" + (f" ({hint})" if hint else ""),
                field=flag,
                expected="--width W --height H",
            )
        w, h = int(width), int(height)
    for flag, v in (("--width", w), ("--height", h)):
        if not 0 < v <= U2_MAX + 1:
            raise InputError(source, "", field=flag, expected=f"1..{U2_MAX + 1}", got=v)
    return w, h


def pack_columns(
    source: str | Path,
    x: np.ndarray,
    y: np.ndarray,
    t: np.ndarray,
    p: np.ndarray,
    *,
    first_index: int = 0,
    t_add: int = 0,
) -> np.ndarray:
    """Check raw columns (integer x/y in 0..65535, integer t, p in {0,1} or {-1,+1} or bool) and
    pack them into EVENT_DTYPE with t + t_add. ``first_index`` makes error indices global."""
    n = len(x)
    if not (len(y) == n and len(t) == n and len(p) == n):
        raise InputError(
            source,
            "columns of different lengths",
            field="events",
            expected=f"x, y, t, p of equal length {n}",
            got=f"{len(x)}, {len(y)}, {len(t)}, {len(p)}",
        )
    out = np.empty(n, dtype=EVENT_DTYPE)
    for name, col in (("x", x), ("y", y)):
        if not np.issubdtype(col.dtype, np.integer):
            raise InputError(source, "", field=name, expected="integer pixels", got=col.dtype)
        if n and (col.dtype.itemsize > 2 or np.issubdtype(col.dtype, np.signedinteger)):
            bad = np.flatnonzero((col < 0) | (col > U2_MAX))
            if bad.size:
                i = int(bad[0])
                raise InputError(
                    source,
                    f"event {first_index + i}",
                    field=name,
                    expected=f"0..{U2_MAX}",
                    got=int(col[i]),
                )
        out[name] = col
    if not np.issubdtype(t.dtype, np.integer):
        raise InputError(source, "", field="t", expected="integer microseconds", got=t.dtype)
    if n:
        if t.dtype == np.uint64 and int(t.max()) > I8_MAX - max(t_add, 0):
            i = int(np.argmax(t))
            raise InputError(
                source,
                f"event {first_index + i}",
                field="t",
                expected="a timestamp below 2**63 us",
                got=int(t[i]),
            )
        tt = t.astype(np.int64, copy=False)
        if t_add:
            lo, hi = int(tt.min()), int(tt.max())
            if hi + t_add > I8_MAX or lo + t_add < -I8_MAX:
                raise InputError(
                    source,
                    "t + t_offset overflows int64",
                    field="t_offset",
                    expected="a value that keeps t within int64",
                    got=t_add,
                )
            out["t"] = tt + t_add
        else:
            out["t"] = tt
    if p.dtype == bool:
        out["p"] = np.where(p, 1, -1)
    elif np.issubdtype(p.dtype, np.integer):
        bad = np.flatnonzero((p != 0) & (p != 1) & (p != -1)) if n else ()
        if len(bad):
            i = int(bad[0])
            raise InputError(
                source,
                f"event {first_index + i}",
                field="p",
                expected="0/1 or -1/+1",
                got=int(p[i]),
            )
        out["p"] = np.where(p > 0, 1, -1)
    else:
        raise InputError(source, "", field="p", expected="bool or integer polarity", got=p.dtype)
    return out


class StreamChecker:
    """Checks consecutive chunks of one stream: bounds, polarity, non-decreasing t.

    Error indices are global (counted from ``start_index``), times in microseconds. With
    ``require_order`` False a backward step is not an error: the first one is kept in
    ``first_step`` and every one is counted in ``backward_steps`` (for summaries and sorting).
    """

    def __init__(
        self,
        source: str | Path,
        width: int | None,
        height: int | None,
        start_index: int = 0,
        *,
        require_order: bool = True,
    ) -> None:
        self.source = source
        self.width = width
        self.height = height
        self.index = start_index
        self.t_last: int | None = None
        self.require_order = require_order
        self.first_step: BackwardStep | None = None
        self.backward_steps = 0

    @property
    def ordered(self) -> bool:
        """Whether every timestamp seen so far is >= the one before it."""
        return self.first_step is None

    def check(self, ev: np.ndarray) -> np.ndarray:
        n = len(ev)
        if n == 0:
            return ev
        if self.width is None or self.height is None:  # size unknown: uint16 range only
            limits = ()
        else:
            limits = (("x", self.width), ("y", self.height))
        for name, limit in limits:
            col = ev[name]
            if int(col.max()) >= limit:
                i = int(np.flatnonzero(col >= limit)[0])
                raise InputError(
                    self.source,
                    f"event {self.index + i} (t={int(ev['t'][i])} us) outside the "
                    f"{self.width}x{self.height} sensor",
                    field=name,
                    expected=f"0 <= {name} < {limit}",
                    got=int(col[i]),
                )
        pol = ev["p"]
        if not np.all((pol == 1) | (pol == -1)):
            i = int(np.flatnonzero((pol != 1) & (pol != -1))[0])
            raise InputError(
                self.source,
                f"event {self.index + i}",
                field="p",
                expected="-1 or +1",
                got=int(pol[i]),
            )
        self._check_order(ev["t"])
        self.index += n
        self.t_last = int(ev["t"][-1])
        return ev

    def _check_order(self, t: np.ndarray) -> None:
        """Raise at the first backward step (``require_order``), else record it."""
        if self.require_order:
            check_time_order(t, self.source, first_index=self.index, t_previous=self.t_last)
            return
        if self.first_step is None:
            self.first_step = first_backward_step(t, first_index=self.index, t_previous=self.t_last)
        if self.first_step is not None:
            back = int(np.count_nonzero(t[1:] < t[:-1]))
            self.backward_steps += back + int(self.t_last is not None and t[0] < self.t_last)


def bisect_time(n: int, t_at: Callable[[int], int], t_us: int) -> int:
    """First index i in [0, n] with t_at(i) >= t_us for non-decreasing t (O(log n) reads)."""
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) // 2
        if t_at(mid) < t_us:
            lo = mid + 1
        else:
            hi = mid
    return lo


def _concat(parts: list[np.ndarray]) -> np.ndarray:
    if not parts:
        return np.empty(0, dtype=EVENT_DTYPE)
    if len(parts) == 1:
        return parts[0]
    return np.concatenate(parts)


class EventSource:
    """A readable event file: sensor size, metadata, validated time-ordered slices.

    Attributes: ``path``, ``format`` (short name), ``width``, ``height`` (pixels; both None when
    opened with `SIZE_OPTIONAL` and the file does not store them), ``count`` (events, when known
    without decoding, else None), ``metadata`` (format facts, JSON-able).
    """

    format = "?"
    chunk_events = DEFAULT_CHUNK_EVENTS

    def __init__(
        self,
        path: str | Path,
        width: int | None,
        height: int | None,
        *,
        count: int | None = None,
        metadata: dict[str, Any] | None = None,
        chunk_events: int | None = None,
    ) -> None:
        self.path = Path(path)
        if (width is None) != (height is None):
            raise ValueError("width and height are both known or both None")
        self.width = None if width is None else int(width)
        self.height = None if height is None else int(height)
        self.count = count
        self.metadata = dict(metadata or {})
        if chunk_events is not None:
            if chunk_events < 1:
                raise ValueError("chunk_events must be >= 1")
            self.chunk_events = int(chunk_events)

    # -- to implement -------------------------------------------------------------------------
    def _raw_chunks(self, start_index: int = 0) -> Iterator[np.ndarray]:
        """EVENT_DTYPE chunks in file order from event ``start_index`` (unchecked order/bounds)."""
        raise NotImplementedError

    def _seek_index(self, t_us: int) -> int | None:
        """An event index at or before the first event with t >= t_us, or None (scan)."""
        return None

    # -- shared ---------------------------------------------------------------------------------
    @property
    def size_known(self) -> bool:
        """Whether the sensor size is known (stored in the file or given)."""
        return self.width is not None

    def __repr__(self) -> str:
        size = f"{self.width}x{self.height}" if self.size_known else "size unknown"
        return f"{type(self).__name__}({str(self.path)!r}, {size}, count={self.count})"

    def chunks(
        self, *, t_start_us: int | None = None, t_end_us: int | None = None
    ) -> Iterator[np.ndarray]:
        """Checked chunks in time order, restricted to [t_start_us, t_end_us) when given."""
        start = 0
        if t_start_us is not None:
            start = self._seek_index(int(t_start_us)) or 0
        checker = StreamChecker(self.path, self.width, self.height, start)
        for ev in self._raw_chunks(start):
            ev = checker.check(ev)
            if len(ev) == 0:
                continue
            if t_start_us is not None and int(ev["t"][0]) < t_start_us:
                ev = ev[int(np.searchsorted(ev["t"], t_start_us, "left")) :]
                if len(ev) == 0:
                    continue
            if t_end_us is not None and int(ev["t"][-1]) >= t_end_us:
                ev = ev[: int(np.searchsorted(ev["t"], t_end_us, "left"))]
                if len(ev):
                    yield ev
                return
            if len(ev):
                yield ev

    def slices(
        self,
        duration_us: int | None = None,
        count: int | None = None,
        *,
        t_start_us: int | None = None,
        t_end_us: int | None = None,
    ) -> Iterator[np.ndarray]:
        """Yield EVENT_DTYPE arrays in time order: by ``count`` events or ``duration_us`` windows
        (give at most one; neither yields the reader's chunks). See the module docstring."""
        if duration_us is not None and count is not None:
            raise ValueError("give duration_us or count, not both")
        src = self.chunks(t_start_us=t_start_us, t_end_us=t_end_us)
        if count is not None:
            if count < 1:
                raise ValueError("count must be >= 1")
            yield from _by_count(src, int(count))
        elif duration_us is not None:
            if duration_us < 1:
                raise ValueError("duration_us must be >= 1")
            yield from _by_duration(src, int(duration_us), t_start_us)
        else:
            yield from src

    def read_all(
        self,
        *,
        t_start_us: int | None = None,
        t_end_us: int | None = None,
        sort_events: bool = False,
    ) -> np.ndarray:
        """All events (or those in [t_start_us, t_end_us)) in one EVENT_DTYPE array.

        A file whose timestamps go backwards is an InputError naming the first such event,
        unless ``sort_events``: then the events are sorted stably by t (``--sort-events``)."""
        if sort_events:
            return self._read_sorted(t_start_us, t_end_us)[0]
        chunks = self.chunks(t_start_us=t_start_us, t_end_us=t_end_us)
        if (
            self.count is None
            or t_start_us is not None
            or t_end_us is not None
            or self.count * EVENT_DTYPE.itemsize > PREALLOCATE_MAX_BYTES
        ):
            return _concat(list(chunks))
        out = np.empty(self.count, dtype=EVENT_DTYPE)  # one copy per chunk, no final concat
        n = 0
        for ev in chunks:
            if n + len(ev) > len(out):
                raise InputError(
                    self.path,
                    "more events than the header says",
                    field="events",
                    expected=f"{self.count} events",
                )
            out[n : n + len(ev)] = ev
            n += len(ev)
        return out[:n]

    def _unordered_chunks(self, checker: StreamChecker) -> Iterator[np.ndarray]:
        """Every chunk, checked by ``checker`` (made with ``require_order=False``)."""
        for ev in self._raw_chunks(0):
            ev = checker.check(ev)
            if len(ev):
                yield ev

    def _read_sorted(
        self, t_start_us: int | None, t_end_us: int | None
    ) -> tuple[np.ndarray, StreamChecker]:
        """(all events sorted stably by t, within the range; the checker that saw the file)."""
        checker = StreamChecker(self.path, self.width, self.height, require_order=False)
        ev = sort_by_time(_concat(list(self._unordered_chunks(checker))))
        if t_start_us is not None:
            ev = ev[int(np.searchsorted(ev["t"], t_start_us, "left")) :]
        if t_end_us is not None:
            ev = ev[: int(np.searchsorted(ev["t"], t_end_us, "left"))]
        return ev, checker

    def info(self, window_us: int = 10_000, *, sort_events: bool = False) -> dict[str, Any]:
        """Streamed statistics (see `eventad.runtime.io.readers._stats`) plus format, path and
        time order: ``time_ordered``, ``first_backwards`` (index, t_previous_us, t_us of the
        first event earlier than the one before it, or None) and ``backward_steps``.

        A file out of time order is summarised without its p99 window rate (windows need time
        order), unless ``sort_events``: then all events are read, sorted and summarised."""
        from eventad.runtime.io.readers._stats import EventStats

        stats = EventStats(window_us)
        if sort_events:
            ev, checker = self._read_sorted(None, None)
            stats.update(ev)
        else:
            checker = StreamChecker(self.path, self.width, self.height, require_order=False)
            for ev in self._unordered_chunks(checker):
                stats.update(ev, ordered=checker.ordered)
        out: dict[str, Any] = {"path": str(self.path), "format": self.format}
        out.update(stats.result(self.width, self.height))
        step = checker.first_step
        out["time_ordered"] = step is None
        out["first_backwards"] = None if step is None else step.to_dict()
        out["backward_steps"] = checker.backward_steps
        out["sorted"] = bool(sort_events)
        return out


def _by_count(src: Iterator[np.ndarray], count: int) -> Iterator[np.ndarray]:
    parts: list[np.ndarray] = []
    have = 0
    for ev in src:
        while len(ev):
            take = min(count - have, len(ev))
            parts.append(ev[:take])
            have += take
            ev = ev[take:]
            if have == count:
                yield _concat(parts)
                parts, have = [], 0
    if have:
        yield _concat(parts)


def _by_duration(src: Iterator[np.ndarray], d: int, t0: int | None) -> Iterator[np.ndarray]:
    parts: list[np.ndarray] = []
    w_end: int | None = None
    for ev in src:
        while len(ev):
            t = ev["t"]
            if w_end is None:
                base = int(t[0]) if t0 is None else t0
                w_end = base + ((int(t[0]) - base) // d + 1) * d
            i = int(np.searchsorted(t, w_end, "left"))
            if i:
                parts.append(ev[:i])
            if i == len(ev):
                break
            if parts:
                yield _concat(parts)
                parts = []
            ev = ev[i:]
            # jump straight to the window holding the next event
            w_end += ((int(ev["t"][0]) - w_end) // d + 1) * d
    if parts:
        yield _concat(parts)
