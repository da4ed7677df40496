"""Measurements of the asynchronous runtime (what `eventad bench async` reports; the fields are
documented in eventad/commands/bench_async.py): throughput and per-stage times, thread scaling,
incremental vs recompute, MACs per event, overload and detection delays (their inputs, when the
user gives none: eventad/benchmarks/fixtures.py). Imported by the command, tests and bench/.
"""

from __future__ import annotations

# --------------------------------------------------------------------------- measurements


def host_peak_gmacs(n: int = 2048, repeats: int = 5) -> float:
    """Dense float32 matmul n^3 MACs per second (best of ``repeats``), GMAC/s."""
    import time

    import numpy as np

    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(np.float32)
    b = rng.standard_normal((n, n)).astype(np.float32)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return n**3 / best / 1e9


def lut_kernel_isolated(
    c_in: int, c_out: int, entries: int, degree: int = 13, rows: int = 50_000
) -> float:
    """GMAC/s of the message kernel alone on random CSR data of one layer's shape (best of 3)."""
    import time

    import numpy as np

    from eventad.runtime.graph.message_kernels import csr_messages as _csr_messages

    rng = np.random.default_rng(0)
    feats = np.maximum(rng.standard_normal((rows, c_in)), 0).astype(np.float32)
    e = rows * degree
    src = np.sort(rng.integers(0, rows, e))
    widx = rng.integers(0, entries, e)
    ptr = np.arange(0, e + 1, degree)
    table = rng.standard_normal((entries, c_in, c_out)).astype(np.float32)
    out = np.zeros((rows, c_out), np.float32)
    _csr_messages(feats, src, widx, ptr, table, out)
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        _csr_messages(feats, src, widx, ptr, table, out)
        best = min(best, time.perf_counter() - t0)
    return e * c_in * c_out / best / 1e9


def random_maps(net, seed: int = 0):
    """Fusion maps with the bundle's channel counts (values do not change the work)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    chans = [net.stages[0].skip_weight.shape[0] - 3] + [
        st.skip_weight.shape[0] - 2 - net.stages[i].skip_weight.shape[1]
        for i, st in enumerate(net.stages[1:])
    ]
    sizes = [(64, 80), (32, 40), (16, 20), (8, 10), (4, 5)]
    return [
        rng.standard_normal((c, h, w)).astype(np.float32)
        for c, (h, w) in zip(chans, sizes, strict=True)
    ]


def feed_updates(gnn, events, t0: int, t1: int, step_us: int, record: list | None = None) -> float:
    """Update ``gnn`` with the events of (t0, t1] in steps of ``step_us``; wall seconds."""
    import time

    import numpy as np

    t = np.ascontiguousarray(events["t"])  # a structured array's field: searchsorted copies it
    total = 0.0
    b = t0
    while b < t1:
        e = min(b + step_us, t1)
        lo, hi = np.searchsorted(t, [b, e], side="right")
        t_a = time.perf_counter()
        st = gnn.update(events[lo:hi], e)
        dt = time.perf_counter() - t_a
        total += dt
        if record is not None:
            record.append((dt, int(hi - lo), st.macs.total(), st))
        b = e
    return total


def throughput(
    net,
    events,
    window_us: int,
    micro_us: int,
    t_start: int,
    stream_us: int,
    warm_us: int = 100_000,
    pipeline: bool = False,
) -> dict:
    """Full-speed updates of ``micro_us`` into ``window_us`` over ``stream_us`` of events.

    The row store is sized up front for the stream's largest window plus two micro-batches (as a
    deployment sizes it from ``max_window_events``), so no buffer growth lands in the timing.
    ``pipeline``: stages 1..4 run beside the next update (`IncrementalGNN(pipeline=True)`); the
    wall time then ends when the last update's stages are done, and their part times
    (``stages1_4`` and the pooled stages' spline kernels) overlap the others: ``stage_ms``
    "other" leaves them out, ``stages1_4_wait`` is what the updates waited for them."""
    import time

    import numpy as np

    from eventad.runtime.core.progress import StageTimer
    from eventad.runtime.incremental.network import UPDATE_PARTS
    from eventad.runtime.incremental.reference import IncrementalGNN

    t = events["t"]
    ticks = np.arange(t_start - warm_us, t_start + stream_us + micro_us, micro_us)
    upto = np.searchsorted(t, ticks, side="right")
    live = upto - np.searchsorted(t, ticks - window_us, side="right")
    # live window + the batch being inserted + (pipelined) the batch before, whose expired
    # rows a running worker still reads (`IncrementalEventGraph.update` keep_from); twice
    # that, since a move leaves half the buffer free
    need = 2 * int(live.max() + 2 * np.diff(upto).max(initial=0))
    gnn = IncrementalGNN(
        net,
        window_us,
        capacity=max(4096, 1 << max(need - 1, 1).bit_length()),
        pipeline=pipeline,
    )
    gnn.set_frame(random_maps(net))
    feed_updates(gnn, events, t_start - warm_us, t_start, micro_us)  # warm (and compile)
    gnn.wait()  # pipelined: the warm-up's last stages 1..4 stay out of the counts below
    convs = [c for pair in gnn.convs for c in pair]
    sec0 = {c.key: c.seconds for c in convs}
    search0 = gnn.graph.search_seconds
    mac0 = gnn.macs.copy()
    rec: list = []
    # exclusive parts of an update, timed by the runtime itself (network.UPDATE_PARTS); the
    # search is taken out of graph_build, the spline kernels out of stage0 / stages1_4 below
    gnn.timer = StageTimer(UPDATE_PARTS)
    cpu0 = time.process_time()  # every thread's CPU seconds (os.times ticks at 10 ms)
    wall = feed_updates(gnn, events, t_start, t_start + stream_us, micro_us, rec)
    t_a = time.perf_counter()
    gnn.wait()  # pipelined: the last update's stages 1..4
    wall += time.perf_counter() - t_a
    cpu_s = time.process_time() - cpu0
    gnn.timer, parts, part_cpu = None, gnn.timer.seconds, gnn.timer.cpu_seconds
    n = sum(r[1] for r in rec)
    ups = max(len(rec), 1)
    spline: dict[str, float] = {}
    for c in convs:  # spline message kernels, per stage
        stage = c.key.split(".")[0]
        spline[stage] = spline.get(stage, 0.0) + 1e3 * (c.seconds - sec0[c.key]) / ups
    stage_ms = {k: 1e3 * v / ups for k, v in parts.items()}
    # CPU ms of the thread that ran each part (search and spline kernels inside their parts)
    # and the part's wall ms off the CPU (waiting for the other lane, the lock or the OS)
    stage_cpu_ms = {k: 1e3 * part_cpu.get(k, 0.0) / ups for k in parts}
    stage_off_cpu_ms = {k: max(1e3 * v / ups - stage_cpu_ms[k], 0.0) for k, v in parts.items()}
    # the tiled neighbour search (parallel over column tiles) out of graph_build
    stage_ms["graph_build.search"] = 1e3 * (gnn.graph.search_seconds - search0) / ups
    stage_ms["graph_build"] -= stage_ms["graph_build.search"]
    first = net.stages[0].name
    if "stage0" in stage_ms:
        stage_ms["stage0"] -= spline.get(first, 0.0)
    if "stages1_4" in stage_ms:
        stage_ms["stages1_4"] -= sum(v for k, v in spline.items() if k != first)
    stage_ms.update({f"{k}.spline": v for k, v in spline.items()})
    beside = (
        set(BESIDE_PARTS) | {f"{k}.spline" for k in spline if k != first} if pipeline else set()
    )
    stage_ms["other"] = 1e3 * wall / ups - sum(v for k, v in stage_ms.items() if k not in beside)
    stage_ms["total"] = 1e3 * wall / ups
    macs = gnn.macs.minus(mac0)
    lut_keys = [c.key for c in convs if not c.kernel]
    lut_macs = sum(
        v
        for k, v in macs.counts.items()
        if any(k.startswith(key + ".") for key in lut_keys) and not k.endswith("skip")
    )
    lut_s = sum(c.seconds - sec0[c.key] for c in convs if not c.kernel)
    lat = np.array([r[0] for r in rec]) * 1e3
    return {
        "pipeline": bool(pipeline),
        "events": n,
        "wall_s": wall,
        "events_per_s": n / wall if wall else 0.0,
        # the process's CPU seconds over the updates' wall seconds: how many cores it kept busy
        # (OpenMP workers wait passively; a thread waiting for the interpreter lock is idle)
        "cores_busy": cpu_s / wall if wall else 0.0,
        # the process's CPU microseconds per event (every thread): events_per_s x this / 1e6
        # = cores_busy
        "cpu_us_per_event": 1e6 * cpu_s / max(n, 1),
        "latency_ms": {
            "p50": float(np.percentile(lat, 50)),
            "p99": float(np.percentile(lat, 99)),
            "mean": float(lat.mean()),
        },
        "macs": macs.total(),
        "macs_per_event": macs.total() / max(n, 1),
        "macs_per_stage_per_event": {k: v / max(n, 1) for k, v in macs.per_stage().items()},
        "gmacs_per_s": macs.total() / wall / 1e9 if wall else 0.0,
        "lut_gmacs_per_s": lut_macs / lut_s / 1e9 if lut_s else 0.0,
        "lut_layers": lut_keys,
        "window_events": gnn.graph.num_live,
        "stage_ms": stage_ms,
        "stage_cpu_ms": stage_cpu_ms,
        "stage_off_cpu_ms": stage_off_cpu_ms,
        "output_digest": _digest(gnn),
    }


def _digest(gnn) -> str:
    """SHA-256 of every stage's node positions and features after the run (bitwise identity)."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for i in range(len(gnn.net.stages)):
        st = gnn.stage(i)
        for a in (st.pos, st.feats):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


#: parts of a pipelined update that run on the worker thread, beside the next update (with the
#: pooled stages' spline kernels)
BESIDE_PARTS = ("pool1_features", "stages1_4")
#: `thread_scaling`'s key of the pipelined run at every core
PIPELINED = "pipelined"
PREDICT_CORES = (4, 8, 12)  # Amdahl predictions: 12 = AGX Orin's Cortex-A78AE cores
#: parts of an update (``stage_ms`` keys) whose work is split over the graph threads, besides
#: the spline kernels (``*.spline``): the tiled neighbour search
PARALLEL_PARTS = ("graph_build.search",)


def amdahl(p: float, n: float) -> float:
    """Speedup on n cores of work whose share p runs in parallel: 1 / ((1 - p) + p / n)."""
    return 1.0 / ((1.0 - p) + p / n)


def fit_fraction(t1: float, tn: float, n: float) -> float:
    """Amdahl's p through one point: t_n / t_1 = (1 - p) + p / n, clipped to [0, 1] (0 for
    n <= 1 or no time)."""
    if n <= 1 or t1 <= 0:
        return 0.0
    return max(0.0, min(1.0, (1 - tn / t1) / (1 - 1 / n)))


def _median(values: list[float]) -> float:
    import statistics

    return float(statistics.median(values))


def stage_scaling(serial: dict, parallel: dict, n: int, host_speedup: float) -> dict:
    """Per part of an update (``stage_ms`` keys): its serial (1 thread) and parallel (n
    threads) ms, speedup and fitted share p; the whole update's p fitted from the parts
    (sum of serial-time-weighted part shares, = the total's fit without clipping), the same
    with the host's measured parallel speedup as the core count (``host_speedup``: what n
    threads are worth here), the structural p (the share of the 1-thread time spent in the
    parts that split over the threads: PARALLEL_PARTS and the spline kernels; Amdahl's p if
    those parts scaled perfectly, an upper bound that no load on the host changes) and
    Amdahl's predictions at PREDICT_CORES for each."""
    parts = [k for k in serial if k not in ("total", "other")]
    t1 = sum(serial[k] for k in parts)
    stages = {}
    p_fit = p_host = 0.0
    n_eff = host_speedup if host_speedup > 1.05 else None
    for k in parts:
        a, b = serial[k], parallel.get(k, 0.0)
        pk = fit_fraction(a, b, n)
        ph = fit_fraction(a, b, n_eff) if n_eff else pk
        stages[k] = {
            "serial_ms": a,
            "parallel_ms": b,
            "speedup": a / b if b > 0 else None,
            "parallel_fraction": pk,
        }
        if t1 > 0:
            p_fit += a / t1 * pk
            p_host += a / t1 * ph
    par = [k for k in parts if k in PARALLEL_PARTS or k.endswith(".spline")]
    p_struct = sum(serial[k] for k in par) / t1 if t1 > 0 else 0.0
    # pipelined: two serial lanes (the update's thread, the worker's BESIDE_PARTS) beside the
    # parts that split; with unlimited cores an update takes the longer lane
    lanes = {
        "main_serial_ms": sum(serial[k] for k in parts if k not in par and k not in BESIDE_PARTS),
        "worker_serial_ms": sum(serial[k] for k in parts if k in BESIDE_PARTS),
        "parallel_ms": sum(serial[k] for k in par),
    }
    p_pipe = 1.0 - max(lanes["main_serial_ms"], lanes["worker_serial_ms"]) / t1 if t1 > 0 else 0.0
    # two cores, each lane on its own: the worker's whole update k (its parts and the pooled
    # stages' spline kernels; the first spline part is stage 0's) and the caller's pool 1 of
    # update k+1 run one after the other (each writes what the other reads), and the caller's
    # lane holds the rest; an update takes the longer. Only work one lane takes from the other
    # (threads.run_each chunks) gets below it
    splines = [k for k in parts if k.endswith(".spline")]
    worker_ms = sum(serial[k] for k in parts if k in BESIDE_PARTS or k in splines[1:])
    two = {"caller_lane_ms": t1 - worker_ms, "chain_ms": serial.get("pool1", 0.0) + worker_ms}
    longer = max(two.values())
    two["speedup_unshared"] = t1 / longer if longer > 0 else 1.0
    return {
        "threads": n,
        "stages": stages,
        "parallel_parts": par,
        "parallel_fraction_structural": p_struct,
        "predicted_speedup_structural": {str(c): amdahl(p_struct, c) for c in PREDICT_CORES},
        "pipelined_lanes": lanes,
        "pipelined_two_cores": two,
        "parallel_fraction_structural_pipelined": p_pipe,
        "predicted_speedup_structural_pipelined": {
            str(c): amdahl(p_pipe, c) for c in PREDICT_CORES
        },
        "serial_ms": serial.get("total", 0.0),
        "parallel_ms": parallel.get("total", 0.0),
        "parallel_fraction": p_fit,
        "host_parallel_speedup": host_speedup,
        "parallel_fraction_host_normalised": p_host,
        "predicted_speedup": {str(c): amdahl(p_fit, c) for c in PREDICT_CORES},
        "predicted_speedup_host_normalised": {str(c): amdahl(p_host, c) for c in PREDICT_CORES},
    }


def thread_scaling(
    net,
    events,
    window_us: int,
    micro_us: int,
    t_start: int,
    stream_us: int,
    repeats: int = 1,
    warm_us: int = 100_000,
) -> dict:
    """``throughput`` at 1 thread and at every core (numba kernels), alternating ``repeats``
    times (medians), the outputs compared bitwise, and Amdahl's model: from the totals,
    parallel fraction p = (1 - t_n/t_1) / (1 - 1/n), speedup(k) = 1 / ((1 - p) + p / k); and
    from the parts of an update (`stage_scaling`), with the host's parallel speedup measured
    in the same run. With more than one core, every core pipelined too
    (`IncrementalGNN(pipeline=True)`: stages 1..4 beside the next update), in the same
    alternation: ``pipelined`` holds that run and its speedups over 1 thread and over the
    eager run at every core. ``warm_us``: stream each run processes before it is timed."""
    from eventad.benchmarks import parallel_probe
    from eventad.runtime.core import threads as graph_threads

    n_max = graph_threads.max_threads()
    threads = sorted({1, n_max})
    modes = [(str(k), k, False) for k in threads]
    if n_max > 1:
        modes.append((PIPELINED, n_max, True))
    all_runs: dict[str, list[dict]] = {key: [] for key, _, _ in modes}
    for _ in range(max(1, int(repeats))):
        for key, k, pipe in modes:
            with graph_threads.use_threads(k):
                all_runs[key].append(
                    throughput(
                        net, events, window_us, micro_us, t_start, stream_us, warm_us, pipeline=pipe
                    )
                )
    runs = {}
    for k, rs in all_runs.items():  # the run of median events/s, with median part times
        order = sorted(rs, key=lambda r: r["events_per_s"])
        med = dict(order[len(order) // 2])
        for field in ("stage_ms", "stage_cpu_ms", "stage_off_cpu_ms"):
            med[field] = {key: _median([r[field][key] for r in rs]) for key in rs[0][field]}
        med["events_per_s_repeats"] = [r["events_per_s"] for r in rs]
        runs[k] = med
    digests = {r["output_digest"] for rs in all_runs.values() for r in rs}
    pipelined = runs.pop(PIPELINED, None)
    model: dict = {"threads_measured": threads, "repeats": max(1, int(repeats))}
    host = parallel_probe.host_parallel_speedup(n_max) if n_max > 1 else 1.0
    if pipelined is not None:
        speedup = _speedup(pipelined, runs["1"])
        pipelined = {
            "threads": n_max,
            "events_per_s": pipelined["events_per_s"],
            "speedup_vs_1_thread": speedup,
            "speedup_vs_eager": _speedup(pipelined, runs[str(n_max)]),
            "cores_busy": {
                "1": runs["1"]["cores_busy"],
                "eager": runs[str(n_max)]["cores_busy"],
                "pipelined": pipelined["cores_busy"],
            },  # fmt: skip
            # Amdahl's p through (1 thread, pipelined at n) and with the host's speedup as n
            "parallel_fraction": fit_fraction(1.0, 1.0 / speedup, n_max) if speedup else 0.0,
            "host_parallel_speedup": host,
            "parallel_fraction_host_normalised": (
                fit_fraction(1.0, 1.0 / speedup, host) if speedup and host > 1.05 else 0.0
            ),
            "cpu_limit": cpu_limit(runs["1"], pipelined, n_max),
            "run": pipelined,
        }
    if n_max > 1:
        t1 = runs["1"]["wall_s"] / max(runs["1"]["events"], 1)
        tn = runs[str(n_max)]["wall_s"] / max(runs[str(n_max)]["events"], 1)
        p = fit_fraction(t1, tn, n_max)
        model.update(
            parallel_fraction=p,
            speedup_measured=t1 / tn,
            speedup_12_cores=amdahl(p, 12),
            predicted_speedup={str(c): amdahl(p, c) for c in PREDICT_CORES},
            events_per_s_12_cores_host_clock=runs["1"]["events_per_s"] * amdahl(p, 12),
        )
        model["stages"] = stage_scaling(
            runs["1"]["stage_ms"],
            runs[str(n_max)]["stage_ms"],
            n_max,
            host,
        )
    return {
        "threads": threads,
        "runs": runs,
        "pipelined": pipelined,
        "identical": len(digests) == 1,
        "model": model,
    }


def cpu_limit(one: dict, run: dict, n: int) -> dict:
    """What ``n`` cores could give at the 1-thread run's CPU cost per event, and why ``run``
    (every core) gets less: events/s = (cores busy / CPU us per event) x 1e6, so
    ``fraction_of_limit`` = (cores busy / n) / ``cpu_per_event_vs_1_thread``: the share of the
    cores kept busy over how much more CPU an event costs when the work is split. Per part of
    an update (``stage_ms`` keys of the timer): the CPU ms of its thread at 1 thread and in
    ``run``, and ``run``'s wall ms off the CPU (``stage_off_cpu_ms``: waits for the other
    lane, the interpreter lock or the OS)."""
    cpu1 = one["cpu_us_per_event"]
    limit = n * 1e6 / cpu1 if cpu1 > 0 else 0.0
    return {
        "cores": n,
        "cpu_us_per_event_1_thread": cpu1,
        "cpu_us_per_event": run["cpu_us_per_event"],
        "cpu_per_event_vs_1_thread": run["cpu_us_per_event"] / cpu1 if cpu1 > 0 else 0.0,
        "events_per_s_limit": limit,
        "cores_busy": run["cores_busy"],
        "fraction_of_limit": run["events_per_s"] / limit if limit else 0.0,
        "parts": {
            k: {
                "cpu_ms_1_thread": one["stage_cpu_ms"].get(k, 0.0),
                "cpu_ms": v,
                "off_cpu_ms": run["stage_off_cpu_ms"].get(k, 0.0),
            }
            for k, v in run["stage_cpu_ms"].items()
            if v > 0 or one["stage_cpu_ms"].get(k, 0.0) > 0
        },
    }


def _speedup(run: dict, base: dict) -> float:
    """events/s of ``run`` over ``base`` (0.0 when ``base`` processed nothing)."""
    return run["events_per_s"] / base["events_per_s"] if base["events_per_s"] else 0.0


def constant_rate_events(
    rate_hz: float, duration_us: int, width: int, height: int, blobs: int = 40, noise: float = 0.1
):
    """The synthetic constant-rate stream (runtime/loops/realtime.py SyntheticStream) as one array."""
    from eventad.runtime.loops.realtime import SyntheticStream

    src = SyntheticStream(rate_hz, duration_us, width, height, seed=5, blobs=blobs, noise=noise)
    return src.read_until(src.t_end)


def incremental_vs_recompute(net, events, t_start: int, batch_runtime: bool) -> dict:
    """A 1 s window, then one 50 ms micro-batch: incremental vs from-scratch cost.

    ``macs_ceiling``: recompute MACs over the inserted events' own stage-0 MACs (no exact update
    does less); ``lazy_5ms_read_50ms`` / ``eager_5ms``: the same 50 ms as 5 ms micro-batches
    read once at 50 ms, stages 1..4 computed at the read / at every micro-batch.
    """
    import copy
    import time

    import numpy as np

    from eventad.runtime.incremental.reference import IncrementalGNN, batch_macs

    window = 1_000_000
    maps = random_maps(net)
    gnn = IncrementalGNN(net, window)
    gnn.set_frame(maps)
    feed_updates(gnn, events, t_start - window - 1, t_start, 50_000)
    # the same 50 ms as 10 micro-batches of 5 ms, read once at 50 ms (a 50 ms head tick):
    # lazy (stages 1..4 computed at the read) and eager (every stage at every micro-batch),
    # each from a copy of the filled window (one copy at a time: 0.7 GB for tiny)
    variants = {}
    for name, lazy in (("lazy_5ms_read_50ms", True), ("eager_5ms", False)):
        g2 = copy.deepcopy(gnn)
        g2.lazy = lazy
        rec2: list = []
        t2 = feed_updates(g2, events, t_start, t_start + 50_000, 5_000, rec2)
        t0 = time.perf_counter()
        fl = g2.flush()
        t2 += time.perf_counter() - t0
        variants[name] = (sum(r[2] for r in rec2) + (fl.macs.total() if fl else 0), t2)
        del g2
    rec: list = []
    t_inc = feed_updates(gnn, events, t_start, t_start + 50_000, 50_000, rec)
    m_inc = rec[0][2]
    win = gnn.graph.window_events()
    fresh = IncrementalGNN(net, window)
    fresh.set_frame(maps)
    t0 = time.perf_counter()
    st = fresh.update(win, t_start + 50_000)
    t_scratch = time.perf_counter() - t0
    m_rec = batch_macs(net, net.structure(win)).total()
    out = {
        "window_events": int(win.size),
        "micro_batch_events": rec[0][1],
        "incremental_macs": m_inc,
        "recompute_macs": m_rec,
        "macs": m_rec / m_inc if m_inc else 0.0,
        "incremental_s": t_inc,
        "recompute_s": t_scratch,
        "wall": t_scratch / t_inc if t_inc else 0.0,
        "recompute_engine_macs": st.macs.total(),
    }
    if batch_runtime:
        t0 = time.perf_counter()
        net.run(win, maps)
        t_batch = time.perf_counter() - t0
        out.update(batch_runtime_s=t_batch, wall_vs_batch_runtime=t_batch / t_inc)
    # ceiling of "macs": the inserted events' own stage-0 rows (root, skip, every in-edge) are
    # computed by any exact update, so recompute / incremental <= recompute / their MACs
    st0 = net.stages[0]
    per_row = sum(w.root.shape[0] * w.root.shape[1] for w in (st0.conv_a, st0.conv_b))
    _, dst = gnn.graph.window_edges()
    n_new = rec[0][1]
    e_new = int(np.count_nonzero(dst >= win.size - n_new))
    m_floor = n_new * (per_row + int(np.prod(st0.skip_weight.shape))) + e_new * per_row
    out["stage0_new_events_macs"] = m_floor
    out["macs_ceiling"] = m_rec / m_floor if m_floor else 0.0
    out.update(_pooled_bound(net, rec[0][3], m_rec, m_floor))
    for name, (m2, t2) in variants.items():
        out[name] = {"incremental_macs": m2, "macs": m_rec / m2 if m2 else 0.0, "seconds": t2}
    return out


def _pooled_bound(net, stats, m_rec: int, m_floor: int) -> dict:
    """What bounds ``macs`` for this update: per pooled stage its live nodes, the rows whose
    inputs changed (new max or mean, newly alive), moved or whose in-edge set changed, the rows
    recomputed and the MACs; ``macs_without_pooled``: recompute / (the update's MACs less every
    pooled stage's), the ratio even free pooled stages would give; ``target_0_9_ceiling``:
    0.9 x ``macs_ceiling``, and ``pooled_macs_allowed`` for it (MACs the pooled stages may
    cost then; negative: out of reach whatever they cost)."""
    per_stage = stats.macs.per_stage()
    first = net.stages[0].name
    pooled = {}
    for st in net.stages[1:]:
        r = stats.rows
        pooled[st.name] = {
            "alive": r.get(f"{st.name}.alive", 0),
            "inputs_changed": r.get(f"{st.name}.inputs_changed", 0),
            "moved": r.get(f"{st.name}.moved", 0),
            "edges_changed": r.get(f"{st.name}.edges_changed", 0),
            "rows_conv_a": r.get(f"{st.name}.conv_a", 0),
            "rows_conv_b": r.get(f"{st.name}.conv_b", 0),
            "macs": per_stage.get(st.name, 0),
        }
    m_pool = sum(v["macs"] for v in pooled.values())
    m_inc = stats.macs.total()
    target = 0.9 * (m_rec / m_floor) if m_floor else 0.0
    return {
        "pooled_stages": pooled,
        "stage0_macs": per_stage.get(first, 0),
        "pooled_macs": m_pool,
        "macs_without_pooled": m_rec / (m_inc - m_pool) if m_inc > m_pool else 0.0,
        "target_0_9_ceiling": target,
        "pooled_macs_allowed": (m_rec / target - (m_inc - m_pool)) if target else 0.0,
    }


def single_event_macs(
    net, events, window_us: int, t_start: int, count: int, expiry: bool = False
) -> dict:
    """DAGr style: all events before one processed, then that one alone; ``count`` times.

    Without ``expiry`` the window is widened by the span of the measured events so that none
    leaves it (insertion cost only, as DAGr and AEGNN count); with it, each event also expires
    what slid out of the window.
    """
    import time

    import numpy as np

    from eventad.runtime.incremental.reference import IncrementalGNN

    j = int(np.searchsorted(events["t"], t_start, side="right"))
    span = int(events["t"][min(j + count, events.size - 1)] - t_start) + 1
    gnn = IncrementalGNN(net, window_us if expiry else window_us + span)
    gnn.set_frame(random_maps(net))
    feed_updates(gnn, events, t_start - window_us, t_start, 5_000)
    macs, lat, per_stage = [], [], {}
    for ev in events[j : j + count]:
        one = np.array([ev])
        t0 = time.perf_counter()
        st = gnn.update(one, int(ev["t"]))
        lat.append(time.perf_counter() - t0)
        macs.append(st.macs.total())
        for k, v in st.macs.per_stage().items():
            per_stage[k] = per_stage.get(k, 0) + v
    n = max(len(macs), 1)
    return {
        "events": len(macs),
        "expiry": expiry,
        "single_event_mean": float(np.mean(macs)),
        "single_event_p50": float(np.percentile(macs, 50)),
        "single_event_p99": float(np.percentile(macs, 99)),
        "per_stage_mean": {k: v / n for k, v in per_stage.items()},
        "single_event_latency_us": {
            "p50": float(np.percentile(lat, 50) * 1e6),
            "p99": float(np.percentile(lat, 99) * 1e6),
        },
    }


def _peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM; reset at exec, unlike ru_maxrss), MB."""
    import resource

    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _overload_child(bundle: str, rate: float, stream_s: float, queue: int, cap: int) -> dict:
    from eventad.runtime.incremental.reference import IncrementalGNN
    from eventad.runtime.loops.realtime import RealtimeOptions, SyntheticStream, run_realtime
    from eventad.runtime.model.bundle import load_bundle

    b = load_bundle(bundle)
    net = b.graph_network()
    cfg = b.config
    gnn = IncrementalGNN(net, cfg.graph.window_us)
    gnn.set_frame(random_maps(net))
    warm = SyntheticStream(50_000, 20_000, cfg.sensor.width, cfg.sensor.height, seed=9)
    run_realtime(warm, IncrementalGNN(net, cfg.graph.window_us), RealtimeOptions())  # compile
    rss0 = _peak_rss_mb()
    src = SyntheticStream(rate, int(stream_s * 1e6), cfg.sensor.width, cfg.sensor.height, seed=1)
    opts = RealtimeOptions(
        micro_batch_us=5_000,
        head_rate_ms=None,
        max_speed=False,
        queue_events=queue,
        max_lag_ms=50.0,
        overload="drop-oldest",
        max_window_events=cap,
    )
    res = run_realtime(src, gnn, opts)
    s = res.summary()
    s.update(
        rss_before_mb=rss0,
        peak_rss_mb=_peak_rss_mb(),
        state_bound_mb=gnn.bytes_bound(cap, queue) / 2**20,
        rate_hz=rate,
        stream_s=stream_s,
        generated=src.generated,
        queue_events=queue,
        max_window_events=cap,
        max_lag_ms=50.0,
        policy="drop-oldest",
    )
    return s


def overload(bundle, rate: float, stream_s: float, window_us: int) -> dict:
    """The overload run in a child process (clean peak RSS)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    queue = max(2_000, int(rate / 10 * 0.05))  # 50 ms of the sustainable rate
    cap = max(20_000, int(rate / 10 * window_us / 1e6 * 10))
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as ex:
        return ex.submit(_overload_child, str(bundle), rate, stream_s, queue, cap).result()


class _ClipView:
    """Frames in [t0, t1] of a clip and its events in (t0 - window, t1] (a ClipSource)."""

    def __init__(self, clip, t0: int, t1: int, window_us: int) -> None:
        import numpy as np

        self.clip = clip
        ft = np.asarray(clip.frame_times_us, np.int64)
        self.idx = np.flatnonzero((ft >= t0) & (ft <= t1))
        self.frame_times_us = ft[self.idx]
        ev = clip.events
        self.events = ev[(ev["t"] > t0 - window_us) & (ev["t"] <= t1)]
        self.width, self.height = clip.width, clip.height

    def frame(self, i: int):
        return self.clip.frame(int(self.idx[i]))

    def boxes_at_frame(self, i: int):
        return self.clip.boxes_at_frame(int(self.idx[i]))


SCORE_RISE = 0.005  # "score rise" criterion: risky track's score this much above its first
SCORE_CHANGE = 0.001  # "score change": the first time the head output moved this much


def detection(
    bundle, clip_dirs: dict, seeds: list[int], before_ms: int = 300, after_ms: int = 600
) -> dict:
    """Detection delay with head updates every 5 ms vs at frames only, per rush-out seed."""
    import numpy as np

    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.loops.batch import OnnxBackend
    from eventad.runtime.loops.realtime import RealtimeOptions, detection_delay_ms, run_clip_async
    from eventad.runtime.model.bundle import load_bundle

    b = load_bundle(bundle)
    cfg = b.config
    backend = OnnxBackend(b, threads=1)
    modes = {"with_inter_frame": 5.0, "frames_only": None}
    out: dict = {
        m: {
            "per_seed": {},
            "fixed_0.5": {},
            "score_rise": {},
            "score_change": {},
            "half_excursion": {},
            "response_ms": {},
        }
        for m in modes
    }
    lat: dict = {m: [] for m in modes}
    for seed in seeds:
        clip = read_clip(clip_dirs[seed])
        gt = clip.ground_truth
        onset = int(gt["anomaly_start_us"])
        view = _ClipView(
            clip, onset - before_ms * 1000, onset + after_ms * 1000, cfg.graph.window_us
        )
        runs = {
            m: run_clip_async(
                view, backend, cfg, RealtimeOptions(micro_batch_us=5_000, head_rate_ms=rate)
            )
            for m, rate in modes.items()
        }
        pre = [r["score"] for res in runs.values() for r in res.rows if r["t_us"] < onset]
        thr = max(pre) + 1e-6 if pre else 0.5
        risky = {int(k) for k in gt["risky_track_ids"]}
        at_onset = [
            r["score"]
            for r in runs["frames_only"].rows
            if r["t_us"] >= onset and r["track_id"] in risky
        ]
        post = [
            r["score"]
            for res in runs.values()
            for r in res.rows
            if r["t_us"] >= onset and r["track_id"] in risky
        ]
        ext = max(post, key=lambda v: abs(v - at_onset[0])) if at_onset else None
        out.setdefault("excursion", {})[str(seed)] = (ext - at_onset[0]) if at_onset else None
        for m, res in runs.items():
            rows = res.rows
            if at_onset and ext != at_onset[0]:  # half way from the onset score to its extreme
                half = 0.5 * (ext - at_onset[0])
                hit = [
                    r["t_us"]
                    for r in rows
                    if r["t_us"] >= onset
                    and r["track_id"] in risky
                    and (r["score"] - at_onset[0]) * np.sign(half) >= abs(half)
                ]
                out[m]["half_excursion"][str(seed)] = (min(hit) - onset) / 1e3 if hit else None
            if at_onset:  # the risky track's score has risen by SCORE_RISE over its first value
                out[m]["score_rise"][str(seed)] = detection_delay_ms(
                    rows, onset, risky, at_onset[0] + SCORE_RISE
                )
                moved = [
                    r["t_us"]
                    for r in rows
                    if r["t_us"] >= onset
                    and r["track_id"] in risky
                    and abs(r["score"] - at_onset[0]) >= SCORE_CHANGE
                ]
                out[m]["score_change"][str(seed)] = (min(moved) - onset) / 1e3 if moved else None
            out[m]["per_seed"][str(seed)] = detection_delay_ms(
                rows, onset, gt["risky_track_ids"], thr
            )
            out[m]["fixed_0.5"][str(seed)] = detection_delay_ms(
                rows, onset, gt["risky_track_ids"], 0.5
            )
            out[m]["response_ms"][str(seed)] = detection_delay_ms(
                rows, onset, gt["risky_track_ids"], -1.0
            )
            lat[m] += [u["latency_ms"] for u in res.updates]
        out.setdefault("threshold", {})[str(seed)] = thr
        out.setdefault("onset_us", {})[str(seed)] = onset
    for m in modes:
        for crit in ("per_seed", "fixed_0.5", "score_rise", "score_change", "half_excursion"):
            got = [v for v in out[m][crit].values() if v is not None]
            out[m][f"{crit}_detected"] = len(got)
            out[m][f"{crit}_mean_ms"] = float(np.mean(got)) if got else None
        out[m]["update_latency_ms_p50"] = float(np.percentile(lat[m], 50)) if lat[m] else 0.0
    out["model"] = b.manifest.get("source", {})
    return out


def _ratio(runs: dict, n_max: str) -> float:
    """events/s at every core over 1 thread (1.0 with one core)."""
    one = runs["1"]["events_per_s"]
    return runs[n_max]["events_per_s"] / one if one else 0.0


def run_all(
    bundles: dict,
    clip_dirs: dict,
    *,
    stream_s: float,
    single_events: int,
    overload_s: float,
    seeds: list[int],
    batch_runtime: bool,
    graph: bool = True,
    simulate_at=None,
    repeats: int = 3,
    warm_s: float = 1.0,
) -> dict:
    """Every measurement above; the JSON result.

    Each throughput run first processes ``warm_s`` of stream untimed: compilation, and the
    kernel-mode offset caches filled as a running deployment has them (from empty they build
    most offsets of the first second).

    Each config's stream is the seed-0 rush-out clip simulated at that config's sensor size
    (``simulate_at(width, height)`` -> clip folder; clip_dirs[0] where the sizes match)."""
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    peak = host_peak_gmacs()
    clip = read_clip(clip_dirs[0])
    ev = clip.events
    out: dict = {
        "host_peak_gmacs_per_s": peak,
        "stream": {
            "clip": "rush-out seed 0 (simulated)",
            "events": int(ev.size),
            "mean_rate_hz": float(ev.size / ((ev["t"][-1] - ev["t"][0]) / 1e6)),
        },
        "warm_s": float(warm_s),
        "configs": {},
    }
    streams: dict = {}

    def stream_at(width: int, height: int) -> dict:
        """The clip stream and the two constant-rate streams at one sensor size (cached)."""
        if (width, height) not in streams:
            c = clip
            if (c.width, c.height) != (width, height):
                if simulate_at is None:
                    raise ValueError(f"no clip at {width}x{height} (pass simulate_at)")
                c = read_clip(simulate_at(width, height))
            e = c.events
            streams[width, height] = {
                "events": e,
                "t_mid": int(e["t"][0] + 1_100_000),
                "const": constant_rate_events(500_000, 1_200_000, width, height),
                "local": constant_rate_events(
                    500_000, 1_200_000, width, height, blobs=4, noise=0.0
                ),
                "info": {
                    "clip": f"rush-out seed 0 (simulated, {width}x{height})",
                    "events": int(e.size),
                    "mean_rate_hz": float(e.size / ((e["t"][-1] - e["t"][0]) / 1e6)),
                },
            }
        return streams[width, height]

    out["constant_rate_stream"] = {
        "rate_hz": 500_000,
        "duration_us": 1_200_000,
        "blobs": 40,
        "noise": 0.1,
        "localized_blobs": 4,
        "localized_noise": 0.0,
    }
    for name, path in bundles.items() if graph else ():
        b = load_bundle(path)
        net = b.graph_network()
        window = b.config.graph.window_us
        stream_us = int(stream_s * 1e6)
        sm = stream_at(b.config.sensor.width, b.config.sensor.height)
        ev, t_mid, const, local = sm["events"], sm["t_mid"], sm["const"], sm["local"]
        warm = int(warm_s * 1e6)
        by_threads = thread_scaling(net, ev, window, 50_000, t_mid, stream_us, repeats, warm)
        by_threads_5 = thread_scaling(net, ev, window, 5_000, t_mid, stream_us, repeats, warm)
        n_max = str(max(by_threads["threads"]))
        runs = {"1ms": throughput(net, ev, window, 1_000, t_mid, stream_us, warm)}
        runs["5ms"] = by_threads_5["runs"][n_max]
        runs["50ms"] = by_threads["runs"][n_max]
        r5 = runs["5ms"]
        c = {
            "stream": sm["info"],
            "window_us": window,
            "events_per_s": runs["50ms"]["events_per_s"],
            "threads": max(by_threads["threads"]),
            "events_per_s_by_threads": {
                k: v["events_per_s"] for k, v in by_threads["runs"].items()
            },
            "events_per_s_by_threads_5ms": {
                k: v["events_per_s"] for k, v in by_threads_5["runs"].items()
            },
            "thread_speedup": {
                "50ms": _ratio(by_threads["runs"], n_max),
                "5ms": _ratio(by_threads_5["runs"], n_max),
            },
            "events_per_s_pipelined": {
                "50ms": by_threads["pipelined"],
                "5ms": by_threads_5["pipelined"],
            },
            "identical_across_threads": by_threads["identical"] and by_threads_5["identical"],
            "scaling_model": by_threads["model"],
            "scaling_model_5ms": by_threads_5["model"],
            "stage_ms": runs["50ms"]["stage_ms"],
            "stage_ms_by_threads": {k: v["stage_ms"] for k, v in by_threads["runs"].items()},
            "stage_ms_5ms_by_threads": {k: v["stage_ms"] for k, v in by_threads_5["runs"].items()},
            "events_per_s_by_micro_batch": {k: v["events_per_s"] for k, v in runs.items()},
            "batch_latency_ms": r5["latency_ms"],
            "throughput_runs": runs,
            "incremental_vs_recompute": incremental_vs_recompute(net, ev, t_mid, batch_runtime),
            "incremental_vs_recompute_constant_rate": incremental_vs_recompute(
                net, const, 1_100_000, False
            ),
            "incremental_vs_recompute_localized": incremental_vs_recompute(
                net, local, 1_100_000, False
            ),
            "macs_per_event": {
                **single_event_macs(net, ev, window, t_mid, single_events),
                "with_expiry": single_event_macs(
                    net, ev, window, t_mid, single_events, expiry=True
                ),
                "sustained_5ms": r5["macs_per_event"],
                "sustained_50ms": runs["50ms"]["macs_per_event"],
            },
            "achieved_gmacs_per_s": r5["gmacs_per_s"],
            "lut_gmacs_per_s": r5["lut_gmacs_per_s"],
            "lut_fraction_of_peak": r5["lut_gmacs_per_s"] / peak if peak else 0.0,
            "lut_fraction_of_peak_50ms": runs["50ms"]["lut_gmacs_per_s"] / peak if peak else 0.0,
        }
        st0 = net.stages[0]
        if st0.conv_a.mode == "lut":
            iso = lut_kernel_isolated(*st0.conv_a.root.shape, st0.conv_a.table.shape[0] + 1)
            c["lut_kernel_isolated_gmacs_per_s"] = iso
            c["lut_kernel_isolated_fraction_of_peak"] = iso / peak if peak else 0.0
        if overload_s > 0:
            c["overload"] = overload(path, 10 * r5["events_per_s"], overload_s, window)
        out["configs"][name] = c
    if seeds and "tiny" in bundles:
        out["detection"] = detection(bundles["tiny"], clip_dirs, seeds)
    return out
