"""Work of the asynchronous runtime on a stream, read from its own MAC counters.

``measure_async_work`` replays a stream through ``IncrementalGNN`` (runtime/incremental/network.py)
with the update boundaries the asynchronous loop uses (runtime/realtime.update_boundaries:
micro-batch ends, head ticks, frame times) and records, per graph layer, what the counters
``<stage>.<conv>.{msg,root,lutbuild}`` and ``<stage>.skip`` say:

    rows_c      = root MACs / (c_in x c_out)       output rows recomputed by conv c
    messages_c  = msg MACs / (c_in x c_out)        edge messages of conv c (one c_in x c_out
                                                   matrix-vector product each)
    lutbuild    MACs building per-offset weight matrices (kernel-mode layers, cached)

and, per update, the events inserted and the MACs performed. Image features do not change the
counts (they only change values), so no frames are needed: only their times, which are update
boundaries. With ``micro_batch_events = 0`` and nothing dropped (``max_speed``), the counts equal
those of ``run_realtime`` on the same stream exactly when the frames' fusion maps are given
(``frame_maps``; tests/test_async_work.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from eventad.runtime.core.errors import InputError


@dataclass(frozen=True)
class ConvCounts:
    """One spline conv of a layer: widths and counted rows, messages and MACs."""

    name: str  # "conv_a" | "conv_b"
    c_in: int
    c_out: int
    rows: int
    messages: int
    lutbuild_macs: int


@dataclass(frozen=True)
class AsyncLayerCounts:
    """One graph layer over the whole measured stream."""

    name: str
    convs: tuple[ConvCounts, ...]
    skip_rows: int
    skip_c_in: int
    macs: int  # every MAC of the layer (messages, roots, lutbuild, skip)


@dataclass(frozen=True)
class AsyncWorkMeasurement:
    """Counts of the asynchronous runtime on ``events`` events over ``stream_s`` seconds."""

    events: int
    stream_s: float
    micro_batch_us: int
    head_rate_ms: float | None
    layers: tuple[AsyncLayerCounts, ...]
    update_events: tuple[int, ...]  # per update (boundary), events inserted
    update_macs: tuple[int, ...]  # per update, MACs of the graph branch
    update_is_frame: tuple[bool, ...]  # the boundary is a frame time (CNN + head step)
    update_is_head_tick: tuple[bool, ...]  # a head tick that is not a frame (a head peek)
    source: str

    @property
    def updates(self) -> int:
        return len(self.update_events)

    @property
    def macs(self) -> int:
        return int(sum(lay.macs for lay in self.layers))

    @property
    def macs_per_event(self) -> float:
        return self.macs / self.events if self.events else 0.0

    @property
    def updates_per_s(self) -> float:
        return self.updates / self.stream_s if self.stream_s > 0 else 0.0

    @property
    def head_ticks_per_s(self) -> float:
        return sum(self.update_is_head_tick) / self.stream_s if self.stream_s > 0 else 0.0

    def to_dict(self) -> dict:
        return {
            "events": self.events,
            "stream_s": self.stream_s,
            "updates": self.updates,
            "micro_batch_us": self.micro_batch_us,
            "head_rate_ms": self.head_rate_ms,
            "macs": self.macs,
            "macs_per_event": self.macs_per_event,
            "updates_per_s": self.updates_per_s,
            "head_ticks_per_s": self.head_ticks_per_s,
            "source": self.source,
            "layers": [
                {
                    "name": lay.name,
                    "macs": lay.macs,
                    "macs_per_event": lay.macs / self.events if self.events else 0.0,
                    "convs": [c.__dict__ for c in lay.convs],
                    "skip_rows": lay.skip_rows,
                }
                for lay in self.layers
            ],
        }


def _layer_counts(gnn, counts: dict[str, int]) -> tuple[AsyncLayerCounts, ...]:
    out = []
    for st, pair in zip(gnn.net.stages, gnn.convs, strict=True):
        convs = []
        for conv in pair:
            part = conv.key.split(".", 1)[1]
            mat = conv.c_in * conv.c_out
            convs.append(
                ConvCounts(
                    part,
                    conv.c_in,
                    conv.c_out,
                    counts.get(f"{conv.key}.root", 0) // mat,
                    counts.get(f"{conv.key}.msg", 0) // mat,
                    counts.get(f"{conv.key}.lutbuild", 0),
                )
            )
        c_in, c_out = st.skip_weight.shape
        macs = sum(v for k, v in counts.items() if k.split(".")[0] == st.name)
        out.append(
            AsyncLayerCounts(
                st.name,
                tuple(convs),
                counts.get(f"{st.name}.skip", 0) // (c_in * c_out),
                c_in,
                int(macs),
            )
        )
    return tuple(out)


def measure_async_work(
    events: np.ndarray,
    net,
    window_us: int,
    *,
    micro_batch_us: int = 5_000,
    head_rate_ms: float | None = 5.0,
    frame_times_us: Sequence[int] = (),
    t_start: int | None = None,
    t_end: int | None = None,
    source: str = "events",
    frame_maps: Callable[[int], Sequence[np.ndarray]] | None = None,
    lazy: bool = False,
) -> AsyncWorkMeasurement:
    """Replay sorted ``events`` (EVENT_DTYPE) through a fresh IncrementalGNN of ``net`` (the
    bundle's GraphNetwork) over the stream [t_start, t_end] (default: just before the first event
    or frame to the last; runtime/realtime.stream_span) and count its work (see module doc).

    ``frame_maps(i)``: the 5 fusion maps of frame i, made current after the update at its time,
    as the loop does. Without them image features are zero; since only rows whose values change
    are recomputed downstream of pooling, the counts then differ slightly (about 0.3 % on the
    demo clip) from a run with frames.

    ``lazy``: the state computes stages 1..4 only when read (IncrementalGNN ``lazy``); they are
    read at every frame and every head tick (the loop reads them there while a track is
    visible), and a read's MACs count in the update at that boundary."""
    from eventad.runtime.incremental.network import IncrementalGNN
    from eventad.runtime.loops.realtime import RealtimeOptions, stream_span, update_boundaries

    t = events["t"]
    frames = np.asarray(frame_times_us, np.int64)
    if t.size == 0:
        raise InputError(
            source, "no events: cannot measure the asynchronous runtime's work", field="t"
        )
    s0, s1 = stream_span(t, frames)
    t0 = s0 if t_start is None else int(t_start)
    t1 = s1 if t_end is None else int(t_end)
    if t1 <= t0:
        raise InputError(
            source, "", field="t", expected="a stream longer than 0 us", got=f"[{t0}, {t1}]"
        )
    opts = RealtimeOptions(micro_batch_us=micro_batch_us, head_rate_ms=head_rate_ms)
    bounds = update_boundaries(t0, t1, opts, frames)
    gnn = IncrementalGNN(net, window_us, lazy=lazy)
    cut = np.searchsorted(t, bounds, side="right")
    start = int(np.searchsorted(t, t0, side="right"))
    frame_index = {int(v): i for i, v in enumerate(frames.tolist())}
    head_us = int(round(head_rate_ms * 1000)) if head_rate_ms is not None else 0
    first_frame = int(frames[(frames > t0)].min()) if np.any(frames > t0) else None
    n_ev, n_mac, is_frame, is_tick = [], [], [], []
    prev = start
    for b, stop in zip(bounds.tolist(), cut.tolist(), strict=True):
        stats = gnn.update(events[prev:stop], int(b))
        prev = max(prev, stop)
        n_ev.append(stats.inserted)
        fr = b in frame_index
        if fr and frame_maps is not None:
            gnn.set_frame(frame_maps(frame_index[b]))
        tick = bool(
            head_us and not fr and b % head_us == 0 and first_frame is not None and b > first_frame
        )
        macs = stats.macs.total()
        if lazy and (fr or tick):
            read = gnn.flush()
            macs += read.macs.total() if read is not None else 0
        n_mac.append(macs)
        is_frame.append(fr)
        is_tick.append(tick)
    n_events = int(sum(n_ev))
    return AsyncWorkMeasurement(
        events=n_events,
        stream_s=(t1 - t0) / 1e6,
        micro_batch_us=micro_batch_us,
        head_rate_ms=head_rate_ms,
        layers=_layer_counts(gnn, gnn.macs.counts),
        update_events=tuple(n_ev),
        update_macs=tuple(n_mac),
        update_is_frame=tuple(is_frame),
        update_is_head_tick=tuple(is_tick),
        source=f"{source}: asynchronous runtime counters, {n_events} events, {len(n_ev)} updates "
        f"of {micro_batch_us / 1000:g} ms",
    )
