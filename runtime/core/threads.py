"""How many threads the graph kernels use: one process-wide setting, read by every kernel.

``graph_threads(n)`` sets it (None or 0: every core, ``os.cpu_count()`` capped by numba's
``NUMBA_NUM_THREADS``) and returns the count in effect; ``use_threads(n)`` sets it for a
``with`` block. The parallel kernels (runtime/graph/message_kernels.py, numba ``prange`` over destination
rows) call ``apply()`` first: ``numba.set_num_threads`` is per calling thread, so a worker
thread that runs graph work gets the process-wide count too, not numba's default.

The same count limits numpy's BLAS (the dense peak of the benchmarks, float64 object pooling)
through threadpoolctl: BLAS pools start when numpy is imported, so an environment variable set
later (``OPENBLAS_NUM_THREADS``) would not reach them.

Results do not depend on the count: every output row is written by one thread, which sums its
edges in a fixed order (tests/test_threads.py checks bitwise equality for 1 and 2 threads). The
graph's dense products (root, skip, mode "kernel"'s x @ [K_0 | ...]) therefore go through the
same row kernel (`kernels.linear_rows`), not BLAS: OpenBLAS sums in a different order at 1 and
at 2 threads (measured on AVX2: 12 % of the batch runtime's stage-1 features differed).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from typing import TypeVar

import numba

T = TypeVar("T")

# numba's OpenMP workers spin-wait between parallel regions by default; on a host whose cores
# other jobs share, the spinning worker takes the cycles of the serial work in between (`eventad
# bench async`, tiny, 50 ms, 2 cores at load ~3.4: 2 threads 0.70x of 1 thread spinning, 0.95x
# passive, alternating runs; docs/threads.md). Passive unless the user chose; read when the
# OpenMP library starts, i.e. before the first parallel kernel runs.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

_LOCK = threading.Lock()
_THREADS: int | None = None  # None: not set yet (all cores at first use)
_BLAS_FIRST = None  # the first threadpool_limits object: it restores the libraries' defaults
# called with the new count (None: unset again) when it changes; graph/int8_layers.py registers
# the threads of its integer product here (core imports no room above it)
_LISTENERS: list[Callable[[int | None], None]] = []
_POOL: ThreadPoolExecutor | None = None  # worker threads of `run_each` (made at first use)
_POOL_WORKERS = [0]  # its worker count
_BACKGROUND: ThreadPoolExecutor | None = None  # the one worker of `run_beside` (first use)
_RUNNING_BESIDE = [0]  # background work items running now: each holds one core (`apply`)
_LOCAL = threading.local()  # .background: this thread is the background worker


def _set_blas_threads(n: int | None) -> None:
    """Limit the loaded BLAS libraries to n threads (None: back to their own defaults)."""
    global _BLAS_FIRST
    from threadpoolctl import threadpool_limits

    if n is None:
        if _BLAS_FIRST is not None:
            _BLAS_FIRST.restore_original_limits()
            _BLAS_FIRST = None
        return
    limiter = threadpool_limits(limits=int(n), user_api="blas")
    if _BLAS_FIRST is None:
        _BLAS_FIRST = limiter


def max_threads() -> int:
    """Cores numba may use here: ``os.cpu_count()`` capped by ``NUMBA_NUM_THREADS``."""
    return max(1, min(os.cpu_count() or 1, int(numba.config.NUMBA_NUM_THREADS)))


def on_count_change(listener: Callable[[int | None], None]) -> None:
    """Call ``listener(count)`` whenever the process-wide count changes (``None``: unset again).

    When a count is already set, ``listener`` is called with it at once, so a module imported
    after `graph_threads` starts in step (graph/int8_layers.py: its integer product's threads).
    """
    _LISTENERS.append(listener)
    if _THREADS is not None:
        listener(_THREADS)


def _notify(count: int | None) -> None:
    for listener in _LISTENERS:
        listener(count)


def graph_threads(n: int | None = None) -> int:
    """Set the graph kernels' thread count (None or 0: all cores); returns the count in effect.

    Values above ``max_threads()`` are capped (numba cannot start more); negative values raise
    ValueError. Also sets the threads of the int8 integer product (onnxruntime intra-op) and
    of numpy's BLAS.
    """
    global _THREADS
    if n is not None and int(n) < 0:
        raise ValueError(f"threads {n!r}; expected a count >= 1, or 0/None for all cores")
    count = max_threads() if not n else min(int(n), max_threads())
    with _LOCK:
        changed = count != _THREADS
        _THREADS = count
    if changed:
        _notify(count)
        _set_blas_threads(count)
    numba.set_num_threads(count)
    return count


def get_graph_threads() -> int:
    """The process-wide count (all cores until `graph_threads` is called)."""
    return max_threads() if _THREADS is None else _THREADS


def apply() -> int:
    """Make numba's count in the calling thread the process-wide one; returns it.

    Until `graph_threads` is first called, the calling thread's own numba count is left as it
    is (numba's default: all cores; or what ``numba.set_num_threads`` set in this thread).
    While `run_beside` work runs it holds one core: its own kernels run on one thread and every
    other thread's on one fewer (at least one), so the two lanes do not share a core; the
    count is back when it ends.
    """
    beside = _RUNNING_BESIDE[0]
    if getattr(_LOCAL, "background", False):
        n = 1
    else:
        n = _THREADS
        own = getattr(_LOCAL, "own_count", None)  # this thread's count while it was reduced
        if n is None:
            if not beside:
                if own is not None:  # a reduction ended: this thread's own count is back
                    numba.set_num_threads(own)
                    _LOCAL.own_count = None
                return numba.get_num_threads()
            if own is None:
                _LOCAL.own_count = own = numba.get_num_threads()
            n = own
        n = max(1, n - beside)
    if numba.get_num_threads() != n:
        numba.set_num_threads(n)
    return n


@contextmanager
def use_threads(n: int | None) -> Iterator[int]:
    """``with use_threads(2) as k:`` the graph kernels use k threads inside; after the block the
    previous setting is back (unset included: then this thread's numba count is restored)."""
    global _THREADS
    old, old_numba = _THREADS, numba.get_num_threads()
    try:
        yield graph_threads(n)
    finally:
        if old is None:
            with _LOCK:
                _THREADS = None
            _notify(None)
            _set_blas_threads(None)
            numba.set_num_threads(old_numba)
        else:
            graph_threads(old)


class _Items:
    """The items 0..count-1 of one `run_each` call: each taken once, by whichever thread drains
    next; ``done`` is set when every taken item has finished. The first error is kept and the
    items not yet taken are skipped."""

    def __init__(self, work: Callable[[int], None], count: int) -> None:
        self.work, self.count = work, count
        self._next = 0
        self._left = count
        self._lock = threading.Lock()
        self.done = threading.Event()
        self.error: BaseException | None = None

    def _take(self) -> int:
        with self._lock:
            i = self._next
            if i >= self.count:
                return -1
            self._next = i + 1
            return i

    @property
    def open(self) -> bool:
        """Some item is not taken yet."""
        return self._next < self.count

    def drain(self) -> None:
        """Run items until none is left to take."""
        while (i := self._take()) >= 0:
            try:
                if self.error is None:
                    self.work(i)
            except BaseException as e:  # noqa: BLE001 - raised by the caller of run_each
                if self.error is None:
                    self.error = e
            finally:
                with self._lock:
                    self._left -= 1
                    if self._left == 0:
                        self.done.set()


_COND = threading.Condition()  # the background worker's offered items, and its ends
_OFFERED: list[_Items] = []  # run_each items of the background worker, open to a waiting caller
_WAITING = [0]  # callers in `wait_beside` now


def run_each(work: Callable[[int], None], count: int, n: int | None = None) -> None:
    """``work(i)`` for i in 0..count-1 on ``n`` threads (default `apply()`): the calling thread
    and n - 1 pool workers each take the next i until none is left (items of uneven cost, or a
    core another job holds, balance). ``work`` should release the GIL (a ``nogil`` numba
    kernel); what it writes must not depend on which thread runs it. Exceptions propagate.

    The two lanes of `run_beside` share their cores here: items of the caller's lane are also
    offered to the background worker (taken when its current work ends), and items of the
    background worker to a caller waiting for it in `wait_beside`. So a lane that finishes
    first helps the other instead of idling."""
    global _POOL
    if count <= 0:
        return
    n = apply() if n is None else int(n)
    n = max(1, min(n, count))
    items = _Items(work, count)
    futures: Sequence = ()
    if n > 1:
        with _LOCK:
            if _POOL is None or _POOL_WORKERS[0] < n - 1:  # grown to the largest count asked
                # a smaller pool is dropped, not shut down: a caller on another thread may hold it
                _POOL = ThreadPoolExecutor(n - 1, thread_name_prefix="graph")
                _POOL_WORKERS[0] = n - 1
            pool = _POOL
        futures = [pool.submit(items.drain) for _ in range(n - 1)]
    background = getattr(_LOCAL, "background", False)
    if count > 1 and background:
        with _COND:
            _OFFERED.append(items)
            _COND.notify_all()
    elif count > 1 and _RUNNING_BESIDE[0] and _BACKGROUND is not None:
        _BACKGROUND.submit(items.drain)  # after the worker's current work: its core, then free
    try:
        items.drain()
        items.done.wait()
    finally:
        if background and count > 1:
            with _COND:
                _OFFERED.remove(items)
    for f in futures:
        f.result()
    if items.error is not None:
        raise items.error


def lanes_share() -> bool:
    """Work split into `run_each` items now may be shared by the other lane, so work worth
    splitting should go through `run_each` even at one thread (`apply()` == 1): on the
    caller's thread while `run_beside` work runs (the worker takes items when its work ends),
    on the worker while a caller waits for it in `wait_beside` (else one call is cheaper)."""
    if getattr(_LOCAL, "background", False):
        return bool(_WAITING[0])
    return bool(_RUNNING_BESIDE[0])


def wait_beside(future: Future[T]) -> T:
    """``future.result()`` for `run_beside` work, this thread helping meanwhile with the items
    the background worker's `run_each` calls offer (the core would idle otherwise)."""
    if _BACKGROUND is None:
        return future.result()

    def wake(_: Future) -> None:
        with _COND:
            _COND.notify_all()

    future.add_done_callback(wake)
    with _LOCK:
        _WAITING[0] += 1
    try:
        while True:
            with _COND:
                while not future.done() and not any(it.open for it in _OFFERED):
                    _COND.wait()
                if future.done():
                    break
                items = next(it for it in _OFFERED if it.open)
            items.drain()
    finally:
        with _LOCK:
            _WAITING[0] -= 1
    return future.result()


def _mark_background() -> None:
    _LOCAL.background = True


def run_beside(work: Callable[[], T]) -> Future[T]:
    """``work()`` on the process's one background worker thread (made at first use), in
    submission order, beside the caller (the pipelined asynchronous runtime's pool-1 features
    and stages 1..4, runtime/incremental/network.py). While it runs it holds one core (`apply`):
    its kernels use one thread, the other threads' kernels one fewer. Its result or error comes
    from the returned future."""
    global _BACKGROUND
    with _LOCK:
        if _BACKGROUND is None:
            _BACKGROUND = ThreadPoolExecutor(
                1, thread_name_prefix="graph-beside", initializer=_mark_background
            )
        pool = _BACKGROUND
        _RUNNING_BESIDE[0] += 1

    def held() -> T:
        try:
            return work()
        finally:
            with _LOCK:
                _RUNNING_BESIDE[0] -= 1

    try:
        return pool.submit(held)
    except BaseException:
        with _LOCK:
            _RUNNING_BESIDE[0] -= 1
        raise
