"""Streamed summary statistics of an event stream (private helper of `EventSource.info`).

The rate definitions are those of ``eventad.runtime.capacity.stream_rates`` (the tests check that the
two agree); this helper differs in memory: it keeps one count per *non-empty* window, so a
stream with huge time gaps (a corrupt or concatenated file) costs O(events), not O(span / W).

Definitions (t in microseconds, W = ``window_us``, default 10 ms):
- windows k = floor((t - t_first) / W), k = 0 .. K with K = floor((t_last - t_first) / W);
  every window in that range counts, empty ones included (K + 1 windows, the last partial);
- rate of window k = n_k * 1e6 / W events per second;
- rate_mean_ev_per_s = count * 1e6 / (t_last - t_first) (None when all events share one t);
- rate_p99_ev_per_s = the 99th percentile of the K + 1 window rates, numpy's default linear
  interpolation;
- on_fraction = (number of events with p = +1) / count.

A stream out of time order (``update(..., ordered=False)``) has no p99 window rate (None): its
windows are not those of the sorted stream (the mean rate needs no order). Its t_first_us /
t_last_us are then the earliest and the latest timestamps (for a time-ordered stream the first
and the last event's).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def _percentile_with_zeros(nonzero: np.ndarray, zeros: int, q: float) -> float:
    """np.percentile(concat(zeros x 0, nonzero), q) (linear) without building the zeros."""
    v = np.sort(nonzero)
    n = zeros + len(v)
    pos = q / 100.0 * (n - 1)
    lo, hi = math.floor(pos), math.ceil(pos)

    def at(i: int) -> float:
        return 0.0 if i < zeros else float(v[i - zeros])

    a, b = at(lo), at(hi)
    return a + (b - a) * (pos - lo)


class EventStats:
    """Accumulates count, time range, bounds, polarity and per-window counts chunk by chunk."""

    def __init__(self, window_us: int = 10_000) -> None:
        if window_us < 1:
            raise ValueError("window_us must be >= 1")
        self.window_us = int(window_us)
        self.count = 0
        self.n_on = 0
        self.t_first: int | None = None
        self.t_last: int | None = None
        self.bounds = [None, None, None, None]  # x_min, x_max, y_min, y_max
        self._counts: list[np.ndarray] = []  # counts of non-empty windows, in window order
        self._last_k: int | None = None
        self.ordered = True
        self.t_min: int | None = None
        self.t_max: int | None = None

    def update(self, ev: np.ndarray, *, ordered: bool = True) -> None:
        """Add one EVENT_DTYPE chunk (chunks given in stream order). ``ordered``: whether the
        stream is still in time order up to and including this chunk (once False, the window
        rates are dropped and the later chunks only add counts, bounds and the time range)."""
        n = len(ev)
        if n == 0:
            return
        t = ev["t"]
        lo, hi = int(t.min()), int(t.max())
        self.t_min = lo if self.t_min is None else min(self.t_min, lo)
        self.t_max = hi if self.t_max is None else max(self.t_max, hi)
        if self.t_first is None:
            self.t_first = int(t[0])
        self.t_last = int(t[-1])
        self.count += n
        self.n_on += int(np.count_nonzero(ev["p"] > 0))
        for j, (name, fn) in enumerate(
            (("x", np.min), ("x", np.max), ("y", np.min), ("y", np.max))
        ):
            v = int(fn(ev[name]))
            cur = self.bounds[j]
            self.bounds[j] = v if cur is None else (min(cur, v) if j % 2 == 0 else max(cur, v))
        self.ordered = self.ordered and ordered
        if self.ordered:
            self._count_windows(t)

    def _count_windows(self, t: np.ndarray) -> None:
        """Add the per-window counts of one time-ordered chunk."""
        n = len(t)
        k = (t - self.t_first) // self.window_us
        starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
        keys = k[starts]
        cnt = np.diff(np.r_[starts, n])
        if self._last_k is not None and int(keys[0]) == self._last_k:
            self._counts[-1][-1] += cnt[0]
            keys, cnt = keys[1:], cnt[1:]
        if len(cnt):
            self._counts.append(cnt.astype(np.int64))
            self._last_k = int(keys[-1])

    def result(self, width: int | None, height: int | None) -> dict[str, Any]:
        """The `eventad info` fields (None where the stream is empty or the size unknown)."""
        out: dict[str, Any] = {
            "count": self.count,
            "t_first_us": self.t_first,
            "t_last_us": self.t_last,
            "width": None if width is None else int(width),
            "height": None if height is None else int(height),
            "x_min": self.bounds[0],
            "x_max": self.bounds[1],
            "y_min": self.bounds[2],
            "y_max": self.bounds[3],
            "rate_mean_ev_per_s": None,
            "rate_p99_ev_per_s": None,
            "on_fraction": None,
            "rate_window_us": self.window_us,
        }
        if self.count == 0:
            return out
        out["on_fraction"] = self.n_on / self.count
        if not self.ordered:  # the time range is min .. max; the mean needs no order
            out["t_first_us"], out["t_last_us"] = self.t_min, self.t_max
            if self.t_max > self.t_min:
                out["rate_mean_ev_per_s"] = self.count * 1e6 / (self.t_max - self.t_min)
            return out
        span = self.t_last - self.t_first
        n_windows = span // self.window_us + 1
        counts = np.concatenate(self._counts)
        if span > 0:
            out["rate_mean_ev_per_s"] = self.count * 1e6 / span
        p99 = _percentile_with_zeros(counts, n_windows - len(counts), 99)
        out["rate_p99_ev_per_s"] = p99 * 1e6 / self.window_us
        return out
