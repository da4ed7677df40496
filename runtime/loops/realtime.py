"""The asynchronous runtime loop: events at their timestamps, a bounded queue, an overload
policy, RGB frames as they come, and anomaly-head updates between frames.

Stream time (us) advances through *boundaries*, in order: micro-batch ends (multiples of
``micro_batch_us``), frame times, and head ticks (multiples of ``head_rate_ms``, if set). At each
boundary b the events of (previous boundary, b] are handed to the incremental graph branch
(`IncrementalGNN.update`, window (b - window_us, b]; with ``micro_batch_events`` in updates of
at most that many events, each up to its last event's time); at a frame the CNN runs and its fusion
maps become current, and the anomaly head steps once per track (hidden states committed, as the
batch runtime does); at a head tick the head is evaluated on the latest event features with
each track's box carried forward by its velocity, from the hidden state of the last frame
(a "peek": the GRUs are stepped once per frame, as in training, and never between frames).

Pacing. With ``max_speed`` events are processed as fast as possible. Otherwise the source
delivers events at their timestamps (scaled by ``speed``): at wall time w the stream time
available is ``t0 + (w - w0) * speed``. The lag at a boundary b is (available stream time - b).
When the lag exceeds ``max_lag_ms`` or more than ``queue_events`` events wait, the overload
policy applies (every dropped event is counted):

* ``drop-oldest``: the waiting events older than (available time - max lag) are dropped, and
  boundaries before that time are skipped (of skipped frames only the newest is processed);
  the queue keeps its newest ``queue_events`` events;
* ``subsample``: events are kept on a spatial lattice (x % f == 0 and y % f == 0); f grows by 1
  while the lag exceeds the limit and shrinks when it falls below a quarter of it; past 4x the
  limit drop-oldest applies as a backstop;
* ``block``: nothing is dropped; the source is held (the stream clock pauses) while the queue is
  full or the lag exceeds the limit; the time the source was held is reported.

A hard cap ``max_window_events`` on the live window bounds memory whatever the policy: new events
beyond it are dropped (counted as ``dropped_window``).

Overlap (``overlap_frames``, default on). The graph update at a frame's boundary samples the
previous frame's maps (the new maps become current after it), so the frame's preprocessing and
CNN run on a second thread while that update runs; with ``max_speed`` (a replay: every frame is
already there) the next frame's CNN also starts as soon as the current one is taken, so it runs
beside all the updates between the two frames. The maps still become current at the frame's
boundary, so the results are those of the serial loop, bit for bit; onnxruntime and the numba
kernels release the GIL. The update's ``latency_ms`` includes any wait for the CNN
(``frame_wait_ms``).

Pipeline (``pipeline``, default on; `run_clip_async` builds the graph state with it). With more
than one graph thread, pool 1's features and stages 1..4 of an update run on a worker thread
beside the next update's search and stage 0 (`IncrementalGNN(pipeline=True)`); a head
evaluation waits for them, so a boundary that reads the graph output (a frame, a head tick with
visible tracks) costs what it did, and the gain is at the boundaries that do not read (the head
at frames only, no tracks).
Same bits, the same ``macs`` per boundary (an update's stats are complete once its stages 1..4
are waited for); a boundary's ``latency_ms`` holds its own work on the loop's thread and what it
waited for of the boundary before.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.events import EVENT_DTYPE
from eventad.runtime.incremental.network import IncrementalGNN
from eventad.runtime.model.object_features import frame_objects, node_xy
from eventad.runtime.model.track_states import HeadScores, TrackStates, check_score_mode, score_rows

OVERLOAD_POLICIES = ("drop-oldest", "subsample", "block")


@dataclass(frozen=True)
class RealtimeOptions:
    """Options of the asynchronous loop (units in the names)."""

    micro_batch_us: int = 5_000
    micro_batch_events: int = 0  # > 0: also split a micro-batch into updates of at most this
    head_rate_ms: float | None = 5.0  # None: the head runs at frames only
    max_speed: bool = True
    speed: float = 1.0  # stream seconds per wall second when paced
    queue_events: int = 200_000
    max_lag_ms: float = 50.0
    overload: str = "drop-oldest"
    max_window_events: int = 1_000_000
    max_subsample: int = 8
    overlap_frames: bool = True  # the CNN of a frame runs beside the graph update (docstring)
    pipeline: bool = True  # run_clip_async: stages 1..4 beside the next update (docstring)

    def __post_init__(self) -> None:
        if self.micro_batch_us <= 0:
            raise InputError("micro_batch_us", "", expected="> 0", got=self.micro_batch_us)
        if self.micro_batch_events < 0:
            raise InputError(
                "micro_batch_events",
                "",
                expected=">= 0 (0: by duration only)",
                got=self.micro_batch_events,
            )
        if self.head_rate_ms is not None and self.head_rate_ms <= 0:
            raise InputError("head_rate_ms", "", expected="> 0 (or none)", got=self.head_rate_ms)
        if self.overload not in OVERLOAD_POLICIES:
            raise InputError(
                "overload", "", expected=" | ".join(OVERLOAD_POLICIES), got=repr(self.overload)
            )
        if self.speed <= 0 or self.max_lag_ms <= 0 or self.queue_events <= 0:
            raise InputError(
                "speed/max_lag_ms/queue_events",
                "",
                expected="> 0",
                got=(self.speed, self.max_lag_ms, self.queue_events),
            )


class EventSource(Protocol):
    """Events in time order, read up to a time."""

    t_start: int
    t_end: int

    def read_until(self, t_us: int) -> np.ndarray:
        """The not yet read events with t <= t_us (EVENT_DTYPE, time-sorted)."""

    def skip_until(self, t_us: int) -> int:
        """Discard unread events with t <= t_us; returns how many."""


class ArraySource:
    """An EventSource over an in-memory event array."""

    def __init__(
        self, events: np.ndarray, t_start: int | None = None, t_end: int | None = None
    ) -> None:
        if events.dtype != EVENT_DTYPE:
            raise InputError("events", "", expected=f"dtype {EVENT_DTYPE}", got=events.dtype)
        self.events = events
        self._t = events["t"]
        self.pos = 0
        self.t_start = int(t_start if t_start is not None else (self._t[0] if events.size else 0))
        self.t_end = int(t_end if t_end is not None else (self._t[-1] if events.size else 0))

    def read_until(self, t_us: int) -> np.ndarray:
        stop = int(np.searchsorted(self._t, t_us, side="right"))
        out = self.events[self.pos : max(stop, self.pos)]
        self.pos = max(stop, self.pos)
        return out

    def skip_until(self, t_us: int) -> int:
        return int(self.read_until(t_us).shape[0])


class SyntheticStream:
    """Seeded synthetic events at ``rate_hz`` for ``duration_us``, generated 1 ms at a time.

    Events come from ``blobs`` moving Gaussian blobs (sigma 6 px) plus a fraction ``noise`` of
    uniform noise; the stream is never held in memory as a whole.
    """

    def __init__(
        self,
        rate_hz: float,
        duration_us: int,
        width: int,
        height: int,
        seed: int = 0,
        blobs: int = 40,
        t_start: int = 0,
        noise: float = 0.1,
    ) -> None:
        self.rate = float(rate_hz)
        self.noise = float(noise)
        self.width, self.height = width, height
        self.t_start = int(t_start)
        self.t_end = int(t_start + duration_us)
        self.rng = np.random.default_rng(seed)
        self.centres = self.rng.uniform([0, 0], [width, height], size=(blobs, 2))
        self.vel = self.rng.normal(0, 200.0, size=(blobs, 2))  # px/s
        self.t_gen = self.t_start  # generated up to here (exclusive of later)
        self.buffer = np.zeros(0, EVENT_DTYPE)
        self.generated = 0

    def _generate(self, t_us: int) -> None:
        parts = [self.buffer]
        while self.t_gen < min(t_us, self.t_end):
            t1 = min(self.t_gen + 1000, self.t_end)
            n = int(self.rng.poisson(self.rate * (t1 - self.t_gen) / 1e6))
            ev = np.empty(n, EVENT_DTYPE)
            c = (self.centres + self.vel * (self.t_gen / 1e6)) % [self.width, self.height]
            k = self.rng.integers(0, c.shape[0], n)
            xy = c[k] + self.rng.normal(0, 6.0, size=(n, 2))
            noise = self.rng.random(n) < self.noise
            xy[noise] = self.rng.uniform(
                [0, 0], [self.width, self.height], size=(int(noise.sum()), 2)
            )
            ev["x"] = np.clip(np.rint(xy[:, 0]), 0, self.width - 1)
            ev["y"] = np.clip(np.rint(xy[:, 1]), 0, self.height - 1)
            ev["t"] = np.sort(self.rng.integers(self.t_gen + 1, t1 + 1, n))
            ev["p"] = np.where(self.rng.random(n) < 0.5, 1, -1)
            parts.append(ev)
            self.generated += n
            self.t_gen = t1
        self.buffer = np.concatenate(parts)

    def read_until(self, t_us: int) -> np.ndarray:
        self._generate(t_us)
        stop = int(np.searchsorted(self.buffer["t"], t_us, side="right"))
        out, self.buffer = self.buffer[:stop], self.buffer[stop:]
        return out

    def skip_until(self, t_us: int) -> int:
        return int(self.read_until(t_us).shape[0])


class TrackBook:
    """Boxes of each track at the frames it was seen; boxes carried forward by velocity.

    Velocity of a track = (box at its last frame - box at the frame before) / time between,
    per component (x, y, w, h); a track seen once has velocity 0. Carried boxes are clipped to
    the sensor with w, h >= 1.
    """

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        self.last: dict[int, tuple[int, np.ndarray]] = {}
        self.vel: dict[int, np.ndarray] = {}
        self.visible: np.ndarray = np.zeros(0, np.int64)

    def observe(self, t_us: int, ids: np.ndarray, boxes: np.ndarray) -> None:
        for k, b in zip(ids.tolist(), boxes.astype(np.float64), strict=True):
            prev = self.last.get(k)
            if prev is not None and t_us > prev[0]:
                self.vel[k] = (b - prev[1]) / ((t_us - prev[0]) / 1e6)
            else:
                self.vel[k] = np.zeros(4)
            self.last[k] = (t_us, b)
        self.visible = np.asarray(ids, np.int64)

    def boxes_at(self, t_us: int) -> tuple[np.ndarray, np.ndarray]:
        """Track ids visible at the last frame and their boxes carried to ``t_us``."""
        ids = self.visible
        out = np.zeros((ids.size, 4), np.float32)
        for j, k in enumerate(ids.tolist()):
            t0, b = self.last[k]
            c = b + self.vel[k] * ((t_us - t0) / 1e6)
            c[2:] = np.maximum(c[2:], 1.0)
            c[0] = np.clip(c[0], 0, self.width - 1)
            c[1] = np.clip(c[1], 0, self.height - 1)
            out[j] = c
        return ids, out


class HeadRunner:
    """One anomaly-head step over the scored tracks (a Backend's ``head``), as the batch
    runtime does it: object features of ids 1..max_objects (runtime/model/object_features.py), zero features
    skipped, attended states carried per track id (runtime/model/track_states.py)."""

    def __init__(
        self,
        head: Callable,
        event_layers: int,
        event_hidden: int,
        box_hidden: int,
        nearest: int,
        width: int,
        height: int,
        max_objects: int = 30,
        score: str = "prob",
    ) -> None:
        self.head = head
        self.tracks = TrackStates(event_layers, event_hidden, box_hidden)
        self.nearest = nearest
        self.width, self.height = width, height
        self.max_objects = max_objects
        self.score = check_score_mode(score)

    @property
    def states(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Carried states per track id (``h_event [L, 1, He]``, ``h_box [1, 1, Hb]``)."""
        return self.tracks.states

    def __call__(
        self,
        node_pos: np.ndarray,
        node_feats: np.ndarray,
        ids: np.ndarray,
        boxes: np.ndarray,
        commit: bool,
    ) -> HeadScores:
        """Scores of the tracks the head scores (a subset of ``ids``, ascending); with
        ``commit`` their carried states are replaced (without: a peek)."""
        objs = frame_objects(
            node_xy(node_pos, self.width, self.height),
            node_feats,
            np.asarray(boxes, np.float64).reshape(-1, 4),
            np.asarray(ids, np.int64),
            self.width,
            self.height,
            self.max_objects,
            self.nearest,
            published_ids=False,
        )
        return self.tracks.step(self.head, objs, self.width, self.height, commit=commit)


@dataclass
class FrameFeed:
    """RGB frames for the loop: times, a loader, boxes per frame and the image model."""

    times_us: np.ndarray
    load: Callable[[int], np.ndarray]  # frame i -> preprocessed CNN input
    boxes: Callable[[int], tuple[np.ndarray, np.ndarray]]
    image: Callable[[np.ndarray], tuple[list[np.ndarray], list[np.ndarray]]]


class FramePrefetch:
    """Frame i's (maps, detections) computed on one worker thread (``overlap``) or inline.

    ``start(i)`` begins frame i unless it is already running; ``take(i)`` returns its result
    (re-raising the worker's exception) and forgets it. One frame is held at a time."""

    def __init__(self, frames: FrameFeed, overlap: bool) -> None:
        self._frames = frames
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="eventad-cnn") if overlap else None
        self._index: int | None = None
        self._future: Future | None = None

    def _compute(self, i: int):
        return self._frames.image(self._frames.load(i))

    def start(self, i: int) -> None:
        if self._pool is None or self._index == i:
            return
        self._drop()
        self._index, self._future = i, self._pool.submit(self._compute, i)

    def take(self, i: int):
        if self._index != i or self._future is None:
            return self._compute(i)
        fut, self._index, self._future = self._future, None, None
        return fut.result()

    def _drop(self) -> None:
        if self._future is not None:
            self._future.cancel()
            with contextlib.suppress(Exception):  # a frame not taken: its error does not matter
                self._future.result()
        self._index, self._future = None, None

    def close(self) -> None:
        self._drop()
        if self._pool is not None:
            self._pool.shutdown(wait=True)


@dataclass
class RealtimeResult:
    """Rows (one per head evaluation and track), per-update records and counters."""

    rows: list[dict] = field(default_factory=list)
    updates: list[dict] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    peak_state_bytes: int = 0
    macs: int = 0
    blocked_s: float = 0.0

    def summary(self) -> dict:
        """Counts, throughput, latency and lag percentiles (ms), drops, MACs."""
        c = dict(self.counters)
        lat = [u["latency_ms"] for u in self.updates]
        lag = [u["lag_ms"] for u in self.updates]

        def pct(v: list[float]) -> dict:
            if not v:
                return {"p50": 0.0, "p99": 0.0, "max": 0.0}
            return {
                "p50": float(np.percentile(v, 50)),
                "p99": float(np.percentile(v, 99)),
                "max": float(np.max(v)),
            }

        processed = c.get("events_processed", 0)
        dropped = sum(v for k, v in c.items() if k.startswith("dropped"))
        return {
            "events_in": c.get("events_in", 0),
            "events_processed": processed,
            "events_dropped": dropped,
            "dropped": {k: v for k, v in c.items() if k.startswith("dropped")},
            "frames": c.get("frames", 0),
            "frames_skipped": c.get("frames_skipped", 0),
            "head_evaluations": c.get("head_frame", 0) + c.get("head_inter", 0),
            "head_inter": c.get("head_inter", 0),
            "head_ticks_skipped": c.get("ticks_skipped", 0),
            "updates": len(self.updates),
            "wall_s": self.wall_s,
            "events_per_s": processed / self.wall_s if self.wall_s else 0.0,
            "update_latency_ms": pct(lat),
            "lag_ms": pct(lag),
            "blocked_s": self.blocked_s,
            "peak_state_mb": self.peak_state_bytes / 2**20,
            "macs": self.macs,
            "macs_per_event": self.macs / processed if processed else 0.0,
            "objects": len(self.rows),
        }


def update_boundaries(
    t0: int, t1: int, opts: RealtimeOptions, frame_times: np.ndarray
) -> np.ndarray:
    """Sorted unique stream times at which the loop stops, in (t0, t1] and the first after t1:
    multiples of ``micro_batch_us`` and of the head period, and frame times."""

    def multiples(step: int) -> np.ndarray:
        return np.arange((t0 // step + 1) * step, t1 + step, step)

    parts = [multiples(opts.micro_batch_us)]
    if opts.head_rate_ms is not None:
        parts.append(multiples(max(1, int(round(opts.head_rate_ms * 1000)))))
    parts.append(frame_times[(frame_times > t0) & (frame_times <= t1)])
    return np.unique(np.concatenate(parts).astype(np.int64))


def run_realtime(
    source: EventSource,
    gnn: IncrementalGNN,
    opts: RealtimeOptions,
    *,
    frames: FrameFeed | None = None,
    head: HeadRunner | None = None,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> RealtimeResult:
    """Run the asynchronous loop over ``source`` (see the module docstring)."""
    res = RealtimeResult()
    c = res.counters
    for k in (
        "events_in",
        "events_processed",
        "dropped_lag",
        "dropped_queue",
        "dropped_subsample",
        "dropped_window",
        "dropped_late",
        "frames",
        "frames_skipped",
        "head_frame",
        "head_inter",
        "ticks_skipped",
    ):
        c[k] = 0
    ftimes = np.asarray(frames.times_us if frames else np.zeros(0), np.int64)
    tracks = TrackBook(gnn.width, gnn.height)
    bounds = update_boundaries(source.t_start, source.t_end, opts, ftimes)
    frame_at = {int(t): i for i, t in enumerate(ftimes)}
    head_step = int(round(opts.head_rate_ms * 1000)) if opts.head_rate_ms is not None else 0
    lag_us = opts.max_lag_ms * 1000.0
    sub = 1
    macs0 = gnn.macs.total()
    update_stats: list[list] = []  # per boundary: the UpdateStats of its updates
    w0 = clock()
    wall_start = w0
    last_frame = -1
    k = 0

    def available() -> float:
        return source.t_start + (clock() - w0) * 1e6 * opts.speed

    prefetch = FramePrefetch(frames, opts.overlap_frames) if frames is not None else None
    try:
        while k < bounds.size:
            b = int(bounds[k])
            lag = 0.0
            pending_frame = None
            if not opts.max_speed:
                now = available()
                if now < b:
                    sleep((b - now) / 1e6 / opts.speed)
                    now = available()
                lag = max(0.0, now - b)
                over = lag > lag_us
                if opts.overload == "block" and over:
                    w0 += (lag - lag_us) / 1e6 / opts.speed  # the source was held
                    res.blocked_s += (lag - lag_us) / 1e6 / opts.speed
                    lag = lag_us
                elif opts.overload == "subsample":
                    if over:
                        sub = min(sub + 1, opts.max_subsample)
                    elif lag < lag_us / 4 and sub > 1:
                        sub -= 1
                if (
                    opts.overload == "drop-oldest"
                    and over
                    or (opts.overload == "subsample" and lag > 4 * lag_us)
                ):
                    t_keep = int(now - lag_us)  # events at or before this time are dropped
                    skip = k
                    while skip + 1 < bounds.size and bounds[skip + 1] <= t_keep:
                        skip += 1
                    skipped = bounds[k:skip]
                    fr = [frame_at[int(t)] for t in skipped if int(t) in frame_at]
                    if int(bounds[skip]) in frame_at:  # the newest frame is processed
                        c["frames_skipped"] += len(fr)
                    elif fr:
                        c["frames_skipped"] += len(fr) - 1
                        pending_frame = fr[-1]
                    if head_step:
                        c["ticks_skipped"] += int(np.count_nonzero(skipped % head_step == 0))
                    dropped = source.skip_until(min(t_keep, int(bounds[skip])))
                    c["dropped_lag"] += dropped
                    c["events_in"] += dropped
                    k = skip
                    b = int(bounds[k])
            t_up0 = clock()
            frame_wait = 0.0
            fi = frame_at.get(b, pending_frame)
            if frames is not None and fi is not None and fi > last_frame:
                prefetch.start(fi)  # runs beside this boundary's update (module docstring)
            ev = source.read_until(b)
            c["events_in"] += int(ev.shape[0])
            if ev.shape[0] > opts.queue_events:
                c["dropped_queue"] += int(ev.shape[0] - opts.queue_events)
                ev = ev[-opts.queue_events :]
            if sub > 1 and ev.shape[0]:
                keep = (ev["x"] % sub == 0) & (ev["y"] % sub == 0)
                c["dropped_subsample"] += int(ev.shape[0] - np.count_nonzero(keep))
                ev = ev[keep]
            room = opts.max_window_events - gnn.graph.num_live
            if ev.shape[0] > room:
                c["dropped_window"] += int(ev.shape[0] - max(room, 0))
                ev = ev[: max(room, 0)]
            step = opts.micro_batch_events or max(1, ev.shape[0])
            chunks = [ev[i : i + step] for i in range(0, ev.shape[0], step)] or [ev]
            inserted = 0
            boundary_stats: list = []  # complete once the pipelined worker is waited for
            for j, chunk in enumerate(chunks):  # by count: each chunk up to its last event's time
                t_now = b if j == len(chunks) - 1 else int(chunk["t"][-1])
                stats = gnn.update(chunk, t_now)
                c["dropped_late"] += stats.dropped_late
                inserted += stats.inserted
                boundary_stats.append(stats)
            c["events_processed"] += inserted
            if frames is not None and fi is not None and fi > last_frame:
                t_w = clock()
                maps, _det = prefetch.take(fi)
                frame_wait = clock() - t_w
                if opts.max_speed and fi + 1 < ftimes.size:
                    prefetch.start(fi + 1)  # a replay: the next frame is already there
                gnn.set_frame(maps)
                ids, boxes = frames.boxes(fi)
                tracks.observe(int(ftimes[fi]), np.asarray(ids, np.int64), boxes)
                c["frames"] += 1
                last_frame = fi
                if head is not None:
                    _evaluate(res, gnn, head, tracks, b, fi, boxes, commit=True)
                    c["head_frame"] += 1
            elif head is not None and head_step and b % head_step == 0 and last_frame >= 0:
                ids, boxes = tracks.boxes_at(b)
                if ids.size:
                    _evaluate(res, gnn, head, tracks, b, last_frame, boxes, commit=False)
                    c["head_inter"] += 1
            t_up1 = clock()
            end_lag = 0.0 if opts.max_speed else max(0.0, available() - b)
            res.updates.append(
                {
                    "t_us": b,
                    "events": inserted,
                    "latency_ms": (t_up1 - t_up0) * 1e3,
                    "lag_ms": max(lag, end_lag) / 1e3,
                    "macs": 0,  # set below, from update_stats
                    "subsample": sub,
                    "updates": len(chunks),
                    "frame_wait_ms": frame_wait * 1e3,
                }
            )
            update_stats.append(boundary_stats)
            res.peak_state_bytes = max(res.peak_state_bytes, gnn.nbytes())
            k += 1
    finally:
        if prefetch is not None:
            prefetch.close()
    gnn.wait()  # pipelined: the last update's stages 1..4 complete its stats
    for u, stats_b in zip(res.updates, update_stats, strict=True):
        u["macs"] = sum(st.macs.total() for st in stats_b)
    res.wall_s = clock() - wall_start
    res.macs = gnn.macs.total() - macs0
    return res


def _evaluate(
    res: RealtimeResult,
    gnn: IncrementalGNN,
    head: HeadRunner,
    tracks: TrackBook,
    t_us: int,
    frame: int,
    boxes: np.ndarray,
    commit: bool,
) -> None:
    ids = tracks.visible
    if ids.size == 0:
        return
    last = gnn.stage(len(gnn.net.stages) - 1)
    scores = head(last.pos, last.feats, ids, boxes, commit)
    kind = "frame" if commit else "inter"
    for row in score_rows(scores, int(t_us), int(frame), head.score):
        row["kind"] = kind
        res.rows.append(row)


def detection_delay_ms(
    rows: list[dict], onset_us: int, risky_ids, threshold: float
) -> float | None:
    """Stream time from ``onset_us`` to the first evaluation at or after it that scores a
    risky track >= ``threshold`` (ms); None if never."""
    risky = {int(k) for k in risky_ids}
    times = [
        r["t_us"]
        for r in rows
        if r["t_us"] >= onset_us and r["track_id"] in risky and r["score"] >= threshold
    ]
    return (min(times) - onset_us) / 1e3 if times else None


def clip_feed(clip, backend, cfg) -> FrameFeed:
    """A FrameFeed over a ClipSource (runtime/loops/batch.py) and a Backend's image model."""
    from eventad.runtime.model.preprocess import preprocess_image

    img = cfg.image
    return FrameFeed(
        np.asarray(clip.frame_times_us, np.int64),
        lambda i: preprocess_image(clip.frame(i), img),
        clip.boxes_at_frame,
        backend.image,
    )


def stream_span(event_t: np.ndarray, frame_times_us) -> tuple[int, int]:
    """(t_start, t_end) of a clip's stream (us): just before its first event or frame, and its
    last event or frame (what ``run_clip_async`` runs over)."""
    times = np.asarray(frame_times_us, np.int64)
    firsts = [int(event_t[0])] if event_t.size else []
    lasts = [int(event_t[-1])] if event_t.size else []
    if times.size:
        firsts.append(int(times[0]))
        lasts.append(int(times[-1]))
    t0 = min(firsts) - 1 if firsts else 0
    return t0, max(lasts) if lasts else t0


def run_clip_async(
    clip,
    backend,
    cfg,
    opts: RealtimeOptions,
    *,
    frame_policy: str = "insertion",
    gnn: IncrementalGNN | None = None,
    score: str = "prob",
) -> RealtimeResult:
    """The asynchronous loop over a clip: its events, frames and boxes, a Backend's models.

    ``backend.gnn`` is the bundle's GraphNetwork (OnnxBackend has it). The stream starts just
    before the first event (or the first frame) and ends at the last event or frame.
    """
    net = backend.gnn
    gnn = gnn or IncrementalGNN(net, cfg.graph.window_us, frame_policy, pipeline=opts.pipeline)
    ev = clip.events
    t0, t1 = stream_span(ev["t"], clip.frame_times_us)
    source = ArraySource(ev, t0, t1)
    head = head_runner(backend, cfg, score)
    return run_realtime(source, gnn, opts, frames=clip_feed(clip, backend, cfg), head=head)


def head_runner(backend, cfg, score: str = "prob") -> HeadRunner:
    """The anomaly head of a Backend, sized by the config's [anomaly] and [sensor] sections."""
    a = cfg.anomaly
    return HeadRunner(
        backend.head,
        a.event_layers,
        a.event_hidden,
        a.box_hidden,
        a.nearest_nodes,
        cfg.sensor.width,
        cfg.sensor.height,
        a.max_objects,
        score,
    )
