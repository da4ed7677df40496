"""Host calibration of the asynchronous runtime: its achieved MAC rate and its fixed cost per
micro-batch update, measured on a real stream.

``measure_async`` times ``IncrementalGNN.update`` (runtime/incremental/network.py), the kernels the
asynchronous loop runs, in two regimes of one stream, after a warm-up that fills the window:

    segment: updates of ``micro_batch_us`` over ``segment_us`` ending at the stream's midpoint
             (n_seg updates, M_seg MACs, T_seg seconds)
    singles: ``singles`` updates of one event each, right after the segment (n_1, M_1, T_1)

and solves the two-point model  T = n * overhead + M / rate  for (overhead, rate):

    [n_seg  M_seg] [overhead]   [T_seg]
    [n_1    M_1  ] [1 / rate] = [T_1  ]

If the solution has a negative overhead (noise), overhead = 0 and rate = M_seg / T_seg. MACs are
the runtime's own counters (the budget counts the same MACs: runtime/capacity/layer_macs.py). Image
features are those of cnn.onnx on a zero frame (their values only change which rows change).
"""

from __future__ import annotations

import time

import numpy as np

from eventad.runtime.capacity.host_calibration import Measurement, zero_frame_maps
from eventad.runtime.core.errors import InputError


def _timed_updates(gnn, events: np.ndarray, bounds: np.ndarray) -> tuple[int, int, float]:
    """(updates, MACs, seconds) of gnn.update on the events of each (previous, b] interval."""
    t = events["t"]
    cut = np.searchsorted(t, bounds, side="right")
    prev, macs, seconds = 0, 0, 0.0
    for b, stop in zip(bounds.tolist(), cut.tolist(), strict=True):
        t0 = time.perf_counter()
        stats = gnn.update(events[prev:stop], int(b))
        seconds += time.perf_counter() - t0
        macs += stats.macs.total()
        prev = max(prev, stop)
    return int(bounds.size), int(macs), seconds


def solve_overhead(
    n_seg: int, m_seg: int, t_seg: float, n_1: int, m_1: int, t_1: float
) -> tuple[float, float]:
    """(overhead s per update, MAC/s) of T = n overhead + M / rate through both points (module
    doc); overhead 0 and rate M_seg / T_seg when the solution is not physical."""
    a = np.array([[n_seg, m_seg], [n_1, m_1]], np.float64)
    try:
        overhead, inv_rate = np.linalg.solve(a, np.array([t_seg, t_1]))
    except np.linalg.LinAlgError:
        overhead, inv_rate = -1.0, 0.0
    if overhead < 0 or inv_rate <= 0:
        return 0.0, m_seg / t_seg
    return float(overhead), float(1.0 / inv_rate)


def measure_async(
    bundle,
    events: np.ndarray,
    *,
    micro_batch_us: int = 5_000,
    segment_us: int = 250_000,
    singles: int = 40,
) -> list[Measurement]:
    """``async_graph`` (work = 2 x MACs, seconds net of the fixed overhead) and
    ``update_overhead`` (work = updates, seconds = updates x overhead) on sorted ``events``
    (EVENT_DTYPE) of one stream; the layout runtime/calibrate.profile_toml reads."""
    from eventad.runtime.incremental.network import IncrementalGNN

    t = events["t"]
    window_us = int(bundle.config.graph.window_us)
    if t.size == 0:
        raise InputError(
            "--clip", "no events: cannot calibrate the asynchronous runtime", field="events"
        )
    mid = int(t[0]) + (int(t[-1]) - int(t[0])) // 2
    seg0 = mid - segment_us
    if seg0 - window_us < int(t[0]):
        raise InputError(
            "--clip",
            "",
            field="events",
            expected=f"a stream of at least {2 * (segment_us + window_us) / 1e6:g} s",
            got=f"{(int(t[-1]) - int(t[0])) / 1e6:g} s",
        )
    gnn = IncrementalGNN(bundle.graph_network(), window_us)
    gnn.set_frame(zero_frame_maps(bundle))
    lo, s0, s1 = np.searchsorted(t, [seg0 - window_us, seg0, mid], side="right")
    gnn.update(events[lo:s0], seg0)  # warm-up: compiles the kernels, fills the window
    bounds = np.arange(seg0 + micro_batch_us, mid + 1, micro_batch_us, dtype=np.int64)
    n_seg, m_seg, t_seg = _timed_updates(gnn, events[s0:s1], bounds)
    tail = events[s1 : s1 + singles]
    if tail.shape[0] < 2:
        raise InputError("--clip", "no events after the calibration segment", field="events")
    n_1, m_1, t_1 = _timed_updates(gnn, tail, tail["t"].astype(np.int64))
    if m_seg <= 0 or t_seg <= 0:
        raise InputError("--clip", "the calibration segment did no graph work", field="events")
    overhead, rate = solve_overhead(n_seg, m_seg, t_seg, n_1, m_1, t_1)
    what = (
        f"runtime IncrementalGNN.update, {n_seg} updates of {micro_batch_us / 1000:g} ms "
        f"({s1 - s0} events, {m_seg / 1e6:.4g} M MACs, {t_seg:.3g} s) and {n_1} one-event "
        f"updates ({t_1 * 1e3:.3g} ms) at the stream's midpoint; T = n overhead + MACs / rate"
    )
    return [
        Measurement(
            "async_graph",
            2.0 * m_seg,
            max(t_seg - n_seg * overhead, 1e-9),
            what + f"; rate {rate / 1e9:.4g} GMAC/s",
        ),
        Measurement(
            "update_overhead",
            float(n_seg),
            max(n_seg * overhead, 1e-12),
            what + f"; overhead {overhead * 1e6:.4g} us per update",
        ),
    ]
