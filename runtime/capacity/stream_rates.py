"""Event-rate statistics of a stream: mean rate, and p50/p99/peak over fixed time windows.

Windows are aligned on the first timestamp t0: window k covers [t0 + k*w, t0 + (k+1)*w) us, for
k = 0 .. K-1 with K = (t_last - t0) // w + 1, so empty windows inside the stream count (rate 0) and
the last window may be partial. Window rate = count_k * 1e6 / w (events/s). Percentiles use linear
interpolation between order statistics (numpy's default). The mean rate is
n_events * 1e6 / (t_last - t0). ``RateAccumulator`` gives the same numbers over slices of a stream.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import check_time_order

DEFAULT_WINDOW_US = 10_000


@dataclass(frozen=True)
class RateStats:
    """Rates in events per second; times in microseconds unless the name says seconds."""

    n_events: int
    t_first_us: int
    t_last_us: int
    duration_s: float  # (t_last - t_first) / 1e6
    window_us: int
    n_windows: int
    mean_ev_per_s: float
    p50_ev_per_s: float
    p99_ev_per_s: float
    peak_ev_per_s: float

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


class RateAccumulator:
    """Window counts over a stream fed in time-ordered slices (``update``), read by ``result``.

    Memory: one int64 per window (36 MB per 10 h of stream at 10 ms windows).
    """

    def __init__(self, window_us: int = DEFAULT_WINDOW_US, source: str | Path = "<events>") -> None:
        is_int = isinstance(window_us, int | np.integer) and not isinstance(window_us, bool)
        if not is_int or window_us <= 0:
            raise InputError(
                source, "", field="window_us", expected="an integer > 0 (us)", got=repr(window_us)
            )
        self.window_us = int(window_us)
        self.source = str(source)
        self._counts = np.zeros(0, dtype=np.int64)
        self._t0: int | None = None
        self._t_last: int | None = None
        self._n = 0

    def update(self, t_us: np.ndarray) -> None:
        """Add one slice of timestamps (1-D integers, us, non-decreasing, after earlier slices)."""
        t = np.asarray(t_us)
        if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
            raise InputError(
                self.source,
                "",
                field="t",
                expected="a 1-D integer array (us)",
                got=f"{t.dtype} shape {t.shape}",
            )
        if t.size == 0:
            return
        t = t.astype(np.int64, copy=False)
        check_time_order(t, self.source, first_index=self._n, t_previous=self._t_last, hint=None)
        if self._t0 is None:
            self._t0 = int(t[0])
        idx = (t - self._t0) // self.window_us
        first, last = int(idx[0]), int(idx[-1])
        if last >= self._counts.size:
            grown = np.zeros(max(last + 1, 2 * self._counts.size), dtype=np.int64)
            grown[: self._counts.size] = self._counts
            self._counts = grown
        self._counts[first : last + 1] += np.bincount(idx - first, minlength=last - first + 1)
        self._n += int(t.size)
        self._t_last = int(t[-1])

    def result(self) -> RateStats:
        """Statistics of everything seen so far; the stream must span more than 0 us."""
        if self._t0 is None or self._t_last is None:
            raise InputError(self.source, "no events: a rate needs events", field="t")
        span = self._t_last - self._t0
        if span <= 0:
            raise InputError(
                self.source,
                "all events share one timestamp: a rate needs a stream spanning more than 0 us",
                field="t",
                got=self._t0,
            )
        n_windows = span // self.window_us + 1
        rates = self._counts[:n_windows] * (1e6 / self.window_us)
        p50, p99 = np.percentile(rates, [50.0, 99.0])
        return RateStats(
            n_events=self._n,
            t_first_us=self._t0,
            t_last_us=self._t_last,
            duration_s=span / 1e6,
            window_us=self.window_us,
            n_windows=int(n_windows),
            mean_ev_per_s=self._n * 1e6 / span,
            p50_ev_per_s=float(p50),
            p99_ev_per_s=float(p99),
            peak_ev_per_s=float(rates.max()),
        )


def event_rate_stats(
    t_us: np.ndarray, window_us: int = DEFAULT_WINDOW_US, source: str | Path = "<events>"
) -> RateStats:
    """Rate statistics of one whole stream of sorted timestamps ``t_us`` (int, us).

    See the module docstring for the window alignment and the definitions.
    """
    acc = RateAccumulator(window_us, source)
    acc.update(t_us)
    return acc.result()


# --------------------------------------------------------------------------- the stream of a budget


def manifest_sensor(manifest: dict[str, Any], source: str | Path) -> tuple[int, int]:
    """(width, height) of a bundle manifest's ``config.sensor``; InputError naming ``source``."""
    config = manifest.get("config")
    sensor = config.get("sensor") if isinstance(config, dict) else None
    if not isinstance(sensor, dict):
        raise InputError(source, "missing key", field="config.sensor")
    dims = []
    for k in ("width", "height"):
        v = sensor.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise InputError(
                source, "", field=f"config.sensor.{k}", expected="an integer > 0", got=repr(v)
            )
        dims.append(v)
    return dims[0], dims[1]


def read_stream(
    path: str | Path, manifest: dict[str, Any], mpath: str | Path, *, sort_events: bool = False
):
    """(events, frame times, mean objects per frame, fps) of a clip folder; (events, None, None,
    None) of an events file (`eventad profile --events`), at the sensor of the bundle whose
    manifest (read from ``mpath``) is given. ``sort_events``: sort events that go back in time
    (stably by t)."""
    width, height = manifest_sensor(manifest, mpath)
    if Path(path).is_dir():
        from eventad.runtime.io.clip_folders import read_clip

        clip = read_clip(path, sort_events=sort_events)
        objects = (
            float(np.mean([len(clip.boxes_at_frame(i)[0]) for i in range(clip.n_frames)]))
            if clip.n_frames
            else None
        )
        return clip.events, np.asarray(clip.frame_times_us, np.int64), objects, float(clip.fps)
    from eventad.runtime.io.readers.npz import read_npz

    return read_npz(path, width, height, sort_events=sort_events), None, None, None
